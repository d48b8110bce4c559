"""LightningDataModules over a bivo cache: DriverSensor samples and occluded trajectories.

Both are a map-style dataset over the rows of a split (`bivo.data.block_rows.BlockRows`, which
reads chunk-aligned blocks whole) fed by torch's `DataLoader` with
`bivo.data.sampler.ChunkBlockSampler` (chunk-local shuffling, rank shares): the cache is
opened lazily in every worker process, and rank and world size come from the Lightning
trainer, so multi-GPU and multi-node training need no extra code. `cache` is a path or any
fsspec URL Zarr opens. The generator's block source, `OccludedSource`, is in
`bivo.data.occluded_source` (imported here too); the split policy below is `bivo.data.splits`.

## Split policy (`split_policy`)

nuScenes' own test split has no annotations, so the DataModules make their `val` and `test`
sets from the official `val` scenes. Scenes are taken in cache order (scene rows):

- `"official"` (default): `train` = the scenes of split `train` (or `mini_train`); the
  scenes of split `val` (or `mini_val`), in order, alternate: the 1st, 3rd, 5th, ... (even
  positions 0, 2, 4, ... of the val list) are `val`, the 2nd, 4th, ... (odd positions) are
  `test`. A cache with no val scenes falls back to `"holdout"`.
- `"holdout"`: from the train scenes (in order), every 5th one (positions 4, 9, 14, ...) is
  held out and the rest are `train`; the held-out scenes alternate into `val` (even
  positions) and `test` (odd positions), as above.

Scenes of any other split (e.g. nuScenes `test`) are not used. A split is a whole number of
scenes, so no scene is in two sets. `split_scenes` implements this; each DataModule keeps the
result in `.scenes` and the sample rows of each set in `.split_rows`.

## Batches and DDP

Training batches are reshuffled every epoch from `(seed, epoch)` (Lightning calls the
sampler's `set_epoch`; outside a Trainer call `loader.sampler.set_epoch(e)` yourself): the
blocks are permuted, and the rows of each window of `shuffle_buffer_blocks` blocks are
permuted together. Under W ranks each epoch drops `N mod W` (< W) random training samples so
that every rank gets `N // W` samples and the same number of batches, and every kept sample
is seen exactly once per epoch across ranks. `val`, `test` and `predict` keep every row, in
row order; ranks then get `N // W` or `N // W + 1` rows, so one rank may run one evaluation
batch more: metrics logged per epoch (Lightning's default in evaluation) are fine, a
collective operation in every evaluation step is not. Within a batch, rows come grouped by
block (their order inside a batch carries no meaning). With loader workers, worker w fetches
the w-th contiguous share of an epoch's batches (so it decodes only its own blocks): the
batches are the same for any `num_workers`, their order is not. `in_memory=True` reads the
group (and, for the generator, every frame's grids) into RAM once in `setup`, for small
caches; batches are the same.

## Compact batches, finished on the device

The Trainer's loaders (`train_dataloader()` ... `predict_dataloader()`) send batches compact:
arrays in their stored dtypes (uint8 grids), and the generator's frame grids once per frame
of the batch with a per-row `grid_index` (a frame has several occluded rows). The
DataModule's `on_after_batch_transfer` hook (Lightning calls it after moving the batch to the
model's device) turns them into the batches documented on each class (`finish`), so the
widening to float32 and the per-row copies happen on the GPU, and the loader moves about the
bytes it decodes. A LightningModule always sees final batches. Outside a Trainer, use
`dm.loader(split)`, whose batches are final (finished on the CPU in the loader), or call
`dm.finish(batch)` on a compact one.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, Literal

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader

from bivo.data.block_rows import ArraySource, Batch, BlockRows, BlockSource, FinishBatch, keep_batch
from bivo.data.cache import Cache, open_cache
from bivo.data.encoding import Conditioning
from bivo.data.grid import GridSpec
from bivo.data.occluded_source import OccludedSource
from bivo.data.sampler import ChunkBlockSampler
from bivo.data.splits import require_rows, split_scenes
from bivo.data.trajectories import ROAD_USER_CLASSES, class_codes, road_user_categories, road_user_class
from bivo.errors import BivoError

__all__ = [
    "DriverSensorDataModule", "GeneratorDataModule", "OccludedSource", "SplitPolicy", "scene_rows",
    "split_scenes", "vehicle_categories",
]

SplitPolicy = Literal["official", "holdout"]


def scene_rows(cache: Cache, scenes: np.ndarray, interval: str) -> np.ndarray:
    """Rows (ascending) of a per-frame CSR group for `scenes`: `interval` is `driver` or `occluded`.

    A scene's frames are contiguous and the CSR intervals tile the group in frame order, so
    a scene's rows are one contiguous run `[start[first frame], stop[last frame])`.
    """
    f_start, f_stop = cache.scenes["frame_start"][:], cache.scenes["frame_stop"][:]
    start, stop = cache.frames[f"{interval}_start"][:], cache.frames[f"{interval}_stop"][:]
    runs = [np.arange(start[f_start[s]], stop[f_stop[s] - 1], dtype=np.int64) for s in scenes if f_stop[s] > f_start[s]]
    return np.concatenate(runs) if runs else np.zeros(0, np.int64)


class _BlockDataModule(L.LightningDataModule, ABC):
    """Shared machinery: splits, the block source, rank-aware loaders."""

    #: The per-frame CSR interval (`frames/<interval>_start`) that maps scenes to sample rows.
    interval: str

    def __init__(
        self,
        cache: str,
        batch_size: int,
        num_workers: int,
        shuffle_buffer_blocks: int,
        in_memory: bool,
        seed: int,
        split_policy: str,
        storage_options: dict[str, Any] | None,
    ) -> None:
        super().__init__()
        if batch_size < 1 or num_workers < 0 or shuffle_buffer_blocks < 1:
            raise BivoError(
                f"batch_size ({batch_size}) and shuffle_buffer_blocks ({shuffle_buffer_blocks}) must be >= 1, "
                f"num_workers ({num_workers}) >= 0"
            )
        self.cache = str(cache)
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.shuffle_buffer_blocks = shuffle_buffer_blocks
        self.in_memory = in_memory
        self.seed = seed
        self.split_policy = split_policy
        self.storage_options = storage_options
        self.source: BlockSource | None = None
        self.scenes: dict[str, np.ndarray] = {}
        self.split_rows: dict[str, np.ndarray] = {}
        #: What setup found and filtered: row counts per set and per filter.
        self.stats: dict[str, Any] = {}

    @abstractmethod
    def _make_source(self, cache: Cache) -> tuple[BlockSource, np.ndarray]:
        """(source, keep): the block source and a bool mask over its rows of usable samples."""

    def setup(self, stage: str | None = None) -> None:
        """Open the cache, make the splits and the source; idempotent (every rank calls it)."""
        if self.source is not None:
            return
        cache = open_cache(self.cache, self.storage_options)
        self.scenes = split_scenes(cache.scene_splits, self.split_policy)
        source, keep = self._make_source(cache)
        self.split_rows = {}
        for name, scenes in self.scenes.items():
            rows = scene_rows(cache, scenes, self.interval)
            self.split_rows[name] = rows[keep[rows]]
            self.stats[f"{name}_scenes"] = len(scenes)
            self.stats[f"{name}_samples"] = len(self.split_rows[name])
        if self.in_memory:
            source.load()  # once, here: forked workers share it, spawned ones get a copy
        self.source = source

    def _distributed(self) -> tuple[int | None, int | None]:
        trainer = self.trainer
        if trainer is None:
            return None, None
        return trainer.global_rank, trainer.world_size

    def dataset(self, split: str) -> BlockRows:
        """The map-style dataset of `train`, `val`, `test` or `predict` (all rows of the group)."""
        self.setup()
        assert self.source is not None
        if split == "predict":
            rows = np.arange(self.source.n_rows, dtype=np.int64)
        elif split in self.split_rows:
            rows = self.split_rows[split]
        else:
            raise BivoError(f"unknown split {split!r} (train, val, test or predict)")
        if split == "train" and not len(rows):
            raise BivoError(f"{self.cache}: no training samples (split_policy {self.split_policy!r})")
        # Two shuffle windows: a batch at a window's end touches the next window's blocks too.
        return BlockRows(self.source, rows, keep_blocks=2 * self.shuffle_buffer_blocks)

    def sampler(self, split: str, dataset: BlockRows | None = None) -> ChunkBlockSampler:
        """The sampler of a split's loader: shuffled for `train`, row order otherwise; this rank's share."""
        rank, world = self._distributed()
        ds = self.dataset(split) if dataset is None else dataset
        return ChunkBlockSampler(
            ds.block_ids(), shuffle=split == "train", seed=self.seed, window=self.shuffle_buffer_blocks,
            num_replicas=world, rank=rank, batch_size=self.batch_size, num_workers=self.num_workers,
        )

    def loader(self, split: str) -> DataLoader:
        """A loader of any split outside a Trainer (train is shuffled, the rest in row order):
        its batches are final (the dtypes and shapes documented on the class), finished in the
        loader. Set a training epoch with `loader.sampler.set_epoch(e)`."""
        return self._loader(split, finish=True)

    def _loader(self, split: str, finish: bool = False) -> DataLoader:
        ds = self.dataset(split)
        assert self.source is not None
        return DataLoader(
            ds,
            batch_size=self.batch_size,
            sampler=self.sampler(split, ds),
            collate_fn=FinishBatch(self.source) if finish else keep_batch,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
            pin_memory=torch.cuda.is_available(),
        )

    def finish(self, batch: Batch) -> Batch:
        """A compact batch of the Trainer's loaders -> the final batch, on the batch's device."""
        self.setup()
        assert self.source is not None
        return self.source.finish(batch)

    def on_after_batch_transfer(self, batch: Batch, dataloader_idx: int) -> Batch:
        # The Trainer's loaders send compact batches (stored dtypes; the generator's grids once
        # per frame); they are widened here, after the copy to the device (Lightning's hook).
        return self.finish(batch)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train")

    def val_dataloader(self) -> DataLoader:
        return self._loader("val")

    def test_dataloader(self) -> DataLoader:
        self.setup()
        require_rows(self.split_rows["test"], "test", self.cache, unit="samples")  # else bivo test exits 0, no metrics
        return self._loader("test")


class DriverSensorDataModule(_BlockDataModule):
    """DriverSensor samples (`drivers` rows): a visible agent's past -> occupancy ahead of it.

    Batch (B rows of `drivers`):

    - `past` float32 [B, Td, 7]: the driver's states x_{t-T:t} `[x, y, yaw, vx, vy, ax, ay]` (m, m,
      rad, m/s, m/s, m/s^2, m/s^2) in the driver's frame at t, oldest first, the last being the
      state at t (Td = attrs `driver_steps`, `input_steps` after setup; 5 by default);
    - `past_mask` bool [B, Td]: where `past` is valid;
    - `gt_ogm` float32 [B, 20, 30]: true occupancy (0/1) of the driver grid (ahead of the driver);
    - `pose_in_ego` float32 [B, 3]: the driver's pose (m, m, rad) in the ego frame at t;
    - `frame` int64 [B] (frames row), `row` int64 [B] (global drivers row).

    Parked vehicles are no samples (`bivo preprocess` leaves them out, docs/preprocessing.md).
    `min_speed_mps` > 0 drops training/val/test samples whose driver moves slower than that
    (speed `hypot(vx, vy)` of `agents/state`, m/s); the count is in `stats["slow_dropped"]`.
    `predict` yields every drivers row in row order, unfiltered (for `bivo fuse`).
    The small arrays `HELD` (`past_mask`, `pose_in_ego`, `frame`: 24 bytes per row) are read
    into RAM in setup (72 MB for 3 million rows); `past` and `gt_ogm` are read per block.
    Blocks are `block_rows` rows (default: the longest chunk of `past` and `gt_ogm`, 8192 rows
    in bivo's caches, chunk-aligned; see `ArraySource`); a shuffle window holds
    `shuffle_buffer_blocks` of them. Memory per loader process: the decoded blocks of two
    windows, e.g. 2 x 4 x 8192 rows x ~0.7 kB = 46 MB.
    """

    interval = "driver"
    ARRAYS = ("past", "past_mask", "gt_ogm", "pose_in_ego", "frame")
    #: Held in RAM from setup (24 bytes per row; their long chunks would set the block length).
    HELD = ("past_mask", "pose_in_ego", "frame")

    def __init__(
        self,
        cache: str,
        batch_size: int = 256,
        num_workers: int = 0,
        shuffle_buffer_blocks: int = 4,
        in_memory: bool = False,
        seed: int = 0,
        split_policy: SplitPolicy = "official",
        min_speed_mps: float = 0.0,
        block_rows: int | None = None,
        storage_options: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            cache, batch_size, num_workers, shuffle_buffer_blocks, in_memory, seed, split_policy, storage_options
        )
        self.min_speed_mps = min_speed_mps
        self.block_rows = block_rows
        #: Rows of `past` (the cache's `driver_steps`), known after setup.
        self.input_steps: int | None = None
        self.save_hyperparameters()

    def _make_source(self, cache: Cache) -> tuple[BlockSource, np.ndarray]:
        self.input_steps = int(cache.attrs["driver_steps"])
        source = ArraySource(
            self.cache,
            "drivers",
            self.ARRAYS,
            as_float=("gt_ogm",),
            block_rows=self.block_rows,
            storage_options=self.storage_options,
            hold=self.HELD,
        )
        keep = np.ones(source.n_rows, bool)
        if self.min_speed_mps > 0 and source.n_rows:
            state = cache.agents["state"][:]  # [A, 7]; one pass, a few tens of MB for nuScenes
            v = state[cache.drivers["agent"][:], 3:5]
            keep = np.hypot(v[:, 0], v[:, 1]) >= self.min_speed_mps
        self.stats["slow_dropped"] = int((~keep).sum())
        return source, keep

    def predict_dataloader(self) -> DataLoader:
        return self._loader("predict")


def vehicle_categories(names: Sequence[str]) -> list[str]:
    """The categories of the road-user class "vehicle" (`vehicle.*` but bicycles and motorcycles)."""
    return road_user_categories(names, ("vehicle",))


def _frame_chunk(arrays: Sequence[Any]) -> int:
    return max(int(a.chunks[0]) for a in arrays)


class GeneratorDataModule(_BlockDataModule):
    """Occluded trajectories (`occluded` rows) with a full future, for the trajectory generator.

    Samples are agents whose trajectory starts in occluded space, whose `agents/future_mask`
    is all true, and whose category is in `categories` (default: every road user,
    `bivo.data.trajectories.road_user_categories`: vehicles, cyclists and pedestrians; each
    category given must belong to one of those classes). Batch (B rows), all in the ego frame
    at t of the sample's frame:

    - `traj` float32 [B, Tf+1, 2]: position (m) at t, then the Tf future positions;
    - `traj_state` float32 [B, Tf+1, 7]: the full states `[x, y, yaw, vx, vy, ax, ay]`;
    - `category` int64 [B]: code into the cache's `category_names`;
    - `cls` int64 [B]: the road-user class, code into `ROAD_USER_CLASSES` (vehicle 0, cyclist
      1, pedestrian 2);
    - `road` float32 [B, C, H, W]: the frame's map layers (0/1), channels `road_channels`;
    - `cond` float32 [B, 1, H, W]: the conditioning occupancy: `fused/ego_ogm` (M_ego of
      `bivo fuse`) for `"fused"`, the line-of-sight grid as probabilities for `"obs"`,
      zeros for `"none"`;
    - `obs` float32 [B, H, W]: `frames/obs_ogm` as probabilities: 0 free, 1 occupied, 0.5
      occluded (samplers need the occluded mask);
    - `frame` int64, `row` int64 (occluded row), `agent` int64 (agents row).

    A block is the occluded rows of `frames_per_block` frames (default: the largest chunk of
    the frame grids read, so each grid chunk is decoded once per epoch); a shuffle window holds
    `shuffle_buffer_blocks` blocks. Memory per loader process: the decoded blocks of two
    windows, e.g. 2 x 16 x 64 frames x ~83 kB (road, obs, fused at 80 x 80) = 170 MB.
    """

    interval = "occluded"

    def __init__(
        self,
        cache: str,
        batch_size: int = 128,
        num_workers: int = 0,
        shuffle_buffer_blocks: int = 16,
        in_memory: bool = False,
        seed: int = 0,
        split_policy: SplitPolicy = "official",
        conditioning: Conditioning = "fused",
        categories: list[str] | None = None,
        frames_per_block: int | None = None,
        storage_options: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            cache, batch_size, num_workers, shuffle_buffer_blocks, in_memory, seed, split_policy, storage_options
        )
        if conditioning not in ("fused", "obs", "none"):
            raise BivoError(f"unknown conditioning {conditioning!r} (choose fused, obs or none)")
        self.conditioning = conditioning
        self.categories = categories
        self.frames_per_block = frames_per_block
        self.category_names: list[str] = []
        self._geometry: tuple[GridSpec, list[str]] | None = None
        self.save_hyperparameters()

    @property
    def ego_grid(self) -> GridSpec:
        """The cache's ego grid, which a generator's start cells index (`bivo fit` links the model's
        `ego_grid` to it); read from the cache's attributes, before `setup` too."""
        return self._read_geometry()[0]

    @property
    def road_channels(self) -> list[str]:
        """The names of the cache's road raster channels (`road`'s C; `bivo fit` links the model's
        `road_channels` to their number)."""
        return self._read_geometry()[1]

    def _read_geometry(self) -> tuple[GridSpec, list[str]]:
        if self._geometry is None:
            cache = open_cache(self.cache, self.storage_options)
            self._geometry = (cache.ego_grid, list(cache.attrs["road_channels"]))
        return self._geometry

    def _make_source(self, cache: Cache) -> tuple[BlockSource, np.ndarray]:
        grids = [cache.frames["road"], cache.frames["obs_ogm"]]
        if self.conditioning == "fused":
            if cache.fused is None or "ego_ogm" not in cache.fused:
                raise BivoError(f"{self.cache}: no fused/ego_ogm for conditioning 'fused'; run bivo fuse first")
            grids.append(cache.fused["ego_ogm"])
        self.category_names = list(cache.attrs["category_names"])
        wanted = road_user_categories(self.category_names) if self.categories is None else list(self.categories)
        unknown = sorted(set(wanted) - set(self.category_names))
        if unknown:
            raise BivoError(
                f"{self.cache}: unknown categories {', '.join(unknown)} (known: {', '.join(self.category_names)})"
            )
        others = [n for n in wanted if road_user_class(n) is None]
        if others:
            raise BivoError(f"categories {', '.join(others)} are not road users a generator models "
                            f"(classes {', '.join(ROAD_USER_CLASSES)})")
        codes = np.array([self.category_names.index(n) for n in wanted], np.int64)

        occ_agent = cache.occluded["agent"][:]
        start, stop = cache.frames["occluded_start"][:], cache.frames["occluded_stop"][:]
        occ_frame = np.repeat(np.arange(len(start), dtype=np.int64), stop - start)
        category = cache.agents["category"][:][occ_agent]
        full = cache.agents["future_mask"][:][occ_agent].all(axis=1)
        state = cache.agents["state"][:][occ_agent]
        keep = full & np.isin(category, codes)
        occ_class = class_codes(self.category_names)[category]
        self.stats.update(
            occluded=len(occ_agent), partial_future=int((~full).sum()), other_category=int((full & ~keep).sum()),
            **{f"class_{c}": int((keep & (occ_class == i)).sum()) for i, c in enumerate(ROAD_USER_CLASSES)},
        )

        per_block = self.frames_per_block or _frame_chunk(grids)
        frame_starts = np.arange(0, len(start), per_block)
        bounds = np.unique(np.append(start[frame_starts], len(occ_agent))).astype(np.int64)
        source = OccludedSource(
            self.cache, occ_agent, occ_frame, category, state, bounds, self.conditioning, self.storage_options,
            occ_class=occ_class,
        )
        return source, keep
