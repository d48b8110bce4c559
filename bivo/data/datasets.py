"""Map-style torch datasets over a bivo cache: one keyframe, or one occluded trajectory, per item.

`FrameDataset(cache, split="train")[i]` is a dict of tensors for the i-th frame of the split
(ego past/future, observed and true OGMs, road raster, lanes, M_ego when fused, every annotated
agent with its visibility, the occluded-start trajectories, ids); `OccludedAgentDataset` has
one item per occluded-start trajectory with its frame's grids. `collate` pads the ragged agent
sets of a batch (with masks), and `ChunkBlockSampler` (`bivo.data.sampler`) shuffles chunk-aligned blocks of items,
then the items within them, so a shuffled epoch decodes each chunk about once (`ChunkedArray`
keeps the last decoded chunks of every array). Everything is in the cache's own frames and
units: ego frame at t (metres, radians), ego grid cells (row 0 = y_max), see
docs/cache-format.md. No Lightning here.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from bivo.data.cache import open_cache
from bivo.data.cache.reader import Cache
from bivo.data.sampler import ChunkBlockSampler
from bivo.data.splits import split_frame_rows
from bivo.errors import BivoError

#: Field groups of `FrameDataset` and the item keys each one fills.
FRAME_FIELDS: dict[str, tuple[str, ...]] = {
    "ego": ("ego_past", "ego_past_mask", "ego_future", "ego_future_mask", "ego_pose"),
    "obs_ogm": ("obs_ogm",),
    "gt_ogm": ("gt_ogm",),
    "road": ("road",),
    "lanes": ("lanes", "lanes_mask"),
    "m_ego": ("m_ego",),
    "agents": ("agents_state", "agents_past", "agents_past_mask", "agents_future", "agents_future_mask",
               "agents_size", "agents_category", "agents_instance", "agents_visible", "agents_occluded"),
    "occluded": ("occluded_agent", "occluded_state", "occluded_future", "occluded_future_mask",
                 "occluded_size", "occluded_category"),
    "ids": ("frame", "scene", "timestamp_us", "sample_token", "scene_name"),
}
#: Field groups of `OccludedAgentDataset` (its own trajectory fields are always read).
OCCLUDED_FIELDS = ("ego", "obs_ogm", "gt_ogm", "road", "lanes", "m_ego", "ids")
#: Cache arrays behind the per-frame fields.
_FRAME_ARRAYS = {
    "ego_past": "frames/ego_past", "ego_past_mask": "frames/ego_past_mask", "ego_future": "frames/ego_future",
    "ego_future_mask": "frames/ego_future_mask", "ego_pose": "frames/ego_pose", "obs_ogm": "frames/obs_ogm",
    "gt_ogm": "frames/gt_ogm", "road": "frames/road", "lanes": "frames/lanes", "lanes_mask": "frames/lanes_mask",
    "m_ego": "fused/ego_ogm", "timestamp_us": "frames/timestamp_us", "sample_token": "frames/sample_token",
}
_AGENT_ARRAYS = ("state", "past", "past_mask", "future", "future_mask", "size", "category", "instance", "visible",
                 "occluded")
_OCCLUDED_ARRAYS = ("state", "future", "future_mask", "size", "category")
#: Prefixes of the ragged keys that `collate` pads (each gets a `<prefix>_mask` [B, N]).
RAGGED = ("agents", "occluded")


__all__ = ["ChunkBlockSampler", "ChunkedArray", "FrameDataset", "OccludedAgentDataset", "collate"]


class ChunkedArray:
    """Row access to a zarr array through its chunks: each needed chunk is decoded once and
    kept (the last `keep` chunks), so reading rows in chunk order costs about one block read.
    """

    def __init__(self, array: Any, keep: int = 4) -> None:
        self.array = array
        self.rows_per_chunk = int(array.chunks[0])
        self.keep = max(1, int(keep))
        self._chunks: OrderedDict[int, np.ndarray] = OrderedDict()

    def _chunk(self, c: int) -> np.ndarray:
        hit = self._chunks.get(c)
        if hit is not None:
            self._chunks.move_to_end(c)
            return hit
        a = c * self.rows_per_chunk
        data = np.asarray(self.array[a : a + self.rows_per_chunk])
        self._chunks[c] = data
        while len(self._chunks) > self.keep:
            self._chunks.popitem(last=False)
        return data

    def span(self, start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) (may cross chunks)."""
        if stop <= start:
            return np.zeros((0, *self.array.shape[1:]), self.array.dtype if self.array.dtype != str else object)
        n = self.rows_per_chunk
        parts = []
        for c in range(start // n, (stop - 1) // n + 1):
            a, b = max(start, c * n), min(stop, (c + 1) * n)
            parts.append(self._chunk(c)[a - c * n : b - c * n])
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def row(self, i: int) -> np.ndarray:
        n = self.rows_per_chunk
        return self._chunk(i // n)[i - (i // n) * n]


def _to_tensor(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        if x.dtype == object:
            return x.tolist()
        return torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, (np.integer, np.floating, np.bool_)):
        return torch.as_tensor(x.item())
    return x


class _CacheDataset(Dataset):
    """Shared machinery: lazy per-process opening, chunked arrays, field selection."""

    groups: Sequence[str] = ()

    def __init__(self, cache: str | Cache, split: str | None, fields: Sequence[str] | None,
                 transform: Callable[[dict], Any] | None, split_policy: str, keep_chunks: int) -> None:
        c = cache if isinstance(cache, Cache) else open_cache(cache)
        self.location = c.location
        self.split = split
        self.split_policy = split_policy
        self.transform = transform
        self.keep_chunks = keep_chunks
        self.attrs: dict[str, Any] = dict(c.attrs)
        self.ego_grid = c.ego_grid
        self.road_channels: list[str] = list(self.attrs.get("road_channels", []))
        self.category_names: list[str] = list(self.attrs.get("category_names", []))
        self.has_fused = c.fused is not None
        wanted = list(self.groups) if fields is None else list(fields)
        unknown = [f for f in wanted if f not in self.groups]
        if unknown:
            raise BivoError(f"unknown field(s) {', '.join(unknown)}; choose from {', '.join(self.groups)}")
        if "m_ego" in wanted and not self.has_fused:
            if fields is not None:
                raise BivoError(f"{self.location}: field m_ego needs fused/ego_ogm; run bivo fuse on the cache")
            wanted.remove("m_ego")
        self.fields = tuple(wanted)
        self.frame_rows = split_frame_rows(c, split, split_policy)
        self._index = {k: v for k, v in c._index.items()}
        self._scene_of = c.frames["scene"][:]
        self._scene_names = c.scene_names
        #: Frames per chunk of the largest per-frame grid chunk: the unit a frame item reads.
        self.frame_block = max(int(c.root["frames/" + p].chunks[0]) for p in ("road", "obs_ogm", "gt_ogm", "lanes"))
        self._cache: Cache | None = c
        self._arrays: dict[str, ChunkedArray] = {}
        self._pid = os.getpid()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_cache"], state["_arrays"], state["_pid"] = None, {}, -1
        return state

    def _array(self, path: str) -> ChunkedArray:
        if self._cache is None or self._pid != os.getpid():
            self._cache, self._arrays, self._pid = open_cache(self.location), {}, os.getpid()
        arr = self._arrays.get(path)
        if arr is None:
            arr = self._arrays[path] = ChunkedArray(self._cache.root[path], self.keep_chunks)
        return arr

    def _frame_fields(self, f: int, groups: Sequence[str]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for g in groups:
            if g in ("agents", "occluded"):
                continue
            for key in FRAME_FIELDS[g]:
                if key in _FRAME_ARRAYS:
                    out[key] = self._array(_FRAME_ARRAYS[key]).row(f)
        if "ids" in groups:
            s = int(self._scene_of[f])
            out["frame"], out["scene"], out["scene_name"] = np.int64(f), np.int64(s), str(self._scene_names[s])
            out["sample_token"] = str(out["sample_token"])
        return out

    def _finish(self, item: dict[str, Any]) -> Any:
        item = {k: _to_tensor(v) for k, v in item.items()}
        return self.transform(item) if self.transform is not None else item


class FrameDataset(_CacheDataset):
    """One item per keyframe of `split` (bivo's train/val/test, an official split name, or None
    for all frames), in cache order.

    `ds[i]` holds, for `fields` (default: all that the cache has), keys of `FRAME_FIELDS`:
    ego states [Tp|Tf, 7] with masks and the world pose [3]; `obs_ogm` [H, W] uint8 codes (0
    free, 1 occupied, 2 occluded), `gt_ogm` [H, W] 0/1, `road` [C, H, W] (channel names in
    `ds.road_channels`), `lanes` [L, P, 3]; `m_ego` [H, W] float32 (M_ego, when fused); the
    frame's N annotated agents (`agents_*`, first dim N, `agents_visible`/`agents_occluded` from
    the line of sight, categories index `ds.category_names`); its O occluded-start trajectories
    (`occluded_*`, `occluded_agent` indexes the frame's agents); ids (`frame` row, `scene` row,
    `timestamp_us`, `sample_token`, `scene_name`). Use `collate` in a DataLoader.
    """

    groups = tuple(FRAME_FIELDS)

    def __init__(self, cache: str | Cache, split: str | None = "train", fields: Sequence[str] | None = None,
                 transform: Callable[[dict], Any] | None = None, split_policy: str = "official",
                 keep_chunks: int = 4) -> None:
        super().__init__(cache, split, fields, transform, split_policy, keep_chunks)

    def __len__(self) -> int:
        return len(self.frame_rows)

    def __getitem__(self, i: int) -> Any:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} frames")
        f = int(self.frame_rows[i])
        item = self._frame_fields(f, self.fields)
        a0, a1 = int(self._index["frames/agent_start"][f]), int(self._index["frames/agent_stop"][f])
        if "agents" in self.fields:
            for name in _AGENT_ARRAYS:
                item[f"agents_{name}"] = self._array(f"agents/{name}").span(a0, a1)
        if "occluded" in self.fields:
            o0, o1 = int(self._index["frames/occluded_start"][f]), int(self._index["frames/occluded_stop"][f])
            rows = self._array("occluded/agent").span(o0, o1).astype(np.int64)
            item["occluded_agent"] = rows - a0
            for name in _OCCLUDED_ARRAYS:
                item[f"occluded_{name}"] = self._array(f"agents/{name}").span(a0, a1)[rows - a0]
        return self._finish(item)

    def block_ids(self) -> np.ndarray:
        """The grid chunk of each frame (`frame_block` frames): the largest chunk a frame item reads."""
        return self.frame_rows // self.frame_block


class OccludedAgentDataset(_CacheDataset):
    """One item per occluded-start trajectory of the frames of `split`, with its frame's grids.

    `ds[i]`: `state` [7] (the agent at t, ego frame), `future` [Tf, 7] with `future_mask`,
    `size` [2] (width, length, m), `category` (index into `ds.category_names`), `agent` and
    `occluded` (cache rows), plus the frame fields of `fields` (default: every group of
    `OCCLUDED_FIELDS` the cache has; see `FrameDataset`). `categories` (names) keeps only
    those classes, e.g. the vehicles.
    """

    groups = OCCLUDED_FIELDS

    def __init__(self, cache: str | Cache, split: str | None = "train", fields: Sequence[str] | None = None,
                 transform: Callable[[dict], Any] | None = None, split_policy: str = "official",
                 categories: Sequence[str] | None = None, keep_chunks: int = 4) -> None:
        super().__init__(cache, split, fields, transform, split_policy, keep_chunks)
        c = self._cache
        assert c is not None
        i = self._index
        starts, stops = i["frames/occluded_start"][self.frame_rows], i["frames/occluded_stop"][self.frame_rows]
        spans = [np.arange(a, b, dtype=np.int64) for a, b in zip(starts, stops, strict=True)]
        occ = np.concatenate(spans) if spans else np.zeros(0, np.int64)
        agent = c.occluded["agent"][:][occ] if len(occ) else np.zeros(0, np.int64)
        if categories is not None:
            unknown = [n for n in categories if n not in self.category_names]
            if unknown:
                raise BivoError(f"unknown categor{'y' if len(unknown) == 1 else 'ies'} {', '.join(unknown)}")
            codes = [self.category_names.index(n) for n in categories]
            keep = np.isin(c.agents["category"][:][agent], codes) if len(agent) else np.zeros(0, bool)
            occ, agent = occ[keep], agent[keep]
        self.occluded_rows = occ
        self.agent_rows = agent
        self.item_frames = c.agents["frame"][:][agent] if len(agent) else np.zeros(0, np.int64)

    def __len__(self) -> int:
        return len(self.occluded_rows)

    def __getitem__(self, i: int) -> Any:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} occluded trajectories")
        a, f = int(self.agent_rows[i]), int(self.item_frames[i])
        item = self._frame_fields(f, self.fields)
        for name in _OCCLUDED_ARRAYS:
            item[name] = self._array(f"agents/{name}").row(a)
        item["agent"], item["occluded"] = np.int64(a), np.int64(self.occluded_rows[i])
        if "ids" not in self.fields:
            item["frame"] = np.int64(f)
        return self._finish(item)

    def block_ids(self) -> np.ndarray:
        """The frame-grid chunk of each item's frame (items are in frame order)."""
        return self.item_frames // self.frame_block


def collate(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """A batch from dataset items: fixed-size tensors stacked; the ragged agent sets (keys
    `agents_*`, `occluded_*`) zero-padded to the batch's largest set, with `agents_mask` /
    `occluded_mask` [B, N] true on real entries; strings as lists.
    """
    if not items:
        raise ValueError("collate needs at least one item")
    out: dict[str, Any] = {}
    for prefix in RAGGED:
        keys = [k for k in items[0] if k.startswith(prefix + "_")]
        if not keys:
            continue
        n = [len(it[keys[0]]) for it in items]
        width = max(n)
        out[f"{prefix}_mask"] = torch.arange(width)[None, :] < torch.tensor(n)[:, None]
        for k in keys:
            ref = items[0][k]
            buf = ref.new_zeros((len(items), width, *ref.shape[1:]))
            for j, it in enumerate(items):
                buf[j, : n[j]] = it[k]
            out[k] = buf
    for k, v in items[0].items():
        if k in out:
            continue
        vals = [it[k] for it in items]
        out[k] = torch.stack(vals) if isinstance(v, torch.Tensor) else vals
    return out
