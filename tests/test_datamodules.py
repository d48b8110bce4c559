"""DataModules, their block datasets and the chunk sampler: contents against raw zarr, splits, order,
workers, DDP."""

from __future__ import annotations

import shutil
from collections import Counter
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
import zarr

from bivo.data.block_rows import ArraySource, BlockRows, keep_batch, read_all
from bivo.data.datamodules import (
    DriverSensorDataModule,
    GeneratorDataModule,
    split_scenes,
    vehicle_categories,
)
from bivo.data.sampler import ChunkBlockSampler, _sort_batches
from bivo.errors import BivoError

# Small blocks, so that the 6-scene cache has several blocks and shuffle windows.
SMALL = dict(batch_size=64, block_rows=256, shuffle_buffer_blocks=2)


def rows_of(loader) -> np.ndarray:
    return torch.cat([b["row"] for b in loader]).numpy()


def raw(cache_path: Path, path: str) -> np.ndarray:
    return zarr.open_group(str(cache_path), mode="r")[path][:]


@pytest.fixture(scope="module")
def drivers_dm(cache_path) -> DriverSensorDataModule:
    dm = DriverSensorDataModule(str(cache_path), **SMALL)
    dm.setup()
    return dm


# --- split policy ---------------------------------------------------------------------------


def test_split_policy_official_alternates_val_scenes():
    splits = ["train", "val", "train", "val", "val", "test", "val", "train"]
    s = split_scenes(splits, "official")
    assert s["train"].tolist() == [0, 2, 7]
    assert s["val"].tolist() == [1, 4]  # val list [1, 3, 4, 6]: even positions
    assert s["test"].tolist() == [3, 6]  # odd positions; the official "test" scene 5 is unused


def test_split_policy_holdout_and_fallback():
    splits = ["train"] * 12
    s = split_scenes(splits, "official")  # no val scenes: falls back to holdout
    assert s["train"].tolist() == [0, 1, 2, 3, 5, 6, 7, 8, 10, 11]
    assert s["val"].tolist() == [4] and s["test"].tolist() == [9]
    forced = split_scenes(["train"] * 5 + ["val"], "holdout")
    assert forced["train"].tolist() == [0, 1, 2, 3] and forced["val"].tolist() == [4]
    with pytest.raises(BivoError, match="split_policy"):
        split_scenes(splits, "random")


def test_split_rows_follow_scenes(cache_path, drivers_dm):
    frame_scene = raw(cache_path, "frames/scene")
    driver_frame = raw(cache_path, "drivers/frame")
    splits = raw(cache_path, "scenes/split")
    expected = split_scenes(splits, "official")
    all_rows = []
    for name, scenes in expected.items():
        rows = drivers_dm.split_rows[name]
        assert set(frame_scene[driver_frame[rows]]) <= set(scenes.tolist())
        assert len(rows) == np.isin(frame_scene[driver_frame], scenes).sum()
        all_rows.append(rows)
    assert len(np.concatenate(all_rows)) == len(np.unique(np.concatenate(all_rows)))  # disjoint


# --- contents -------------------------------------------------------------------------------


def test_driver_batches_equal_raw_rows(cache_path, drivers_dm):
    past, mask, gt, frame = (raw(cache_path, f"drivers/{a}") for a in ("past", "past_mask", "gt_ogm", "frame"))
    tp = past.shape[1]
    loader = drivers_dm.loader("train")
    batches = list(loader)
    assert len(batches) == len(loader)
    for b in batches:
        n = len(b["row"])
        assert b["past"].shape == (n, tp, 7) and b["past"].dtype == torch.float32
        assert b["past_mask"].shape == (n, tp) and b["past_mask"].dtype == torch.bool
        assert b["gt_ogm"].shape == (n, 20, 30) and b["gt_ogm"].dtype == torch.float32
        assert b["frame"].dtype == torch.int64 and b["row"].dtype == torch.int64
        r = b["row"].numpy()
        np.testing.assert_array_equal(b["past"].numpy(), past[r])
        np.testing.assert_array_equal(b["past_mask"].numpy(), mask[r])
        np.testing.assert_array_equal(b["gt_ogm"].numpy(), gt[r].astype(np.float32))
        np.testing.assert_array_equal(b["frame"].numpy(), frame[r])
    assert all(len(b["row"]) == 64 for b in batches[:-1])
    seen = rows_of(batches)
    np.testing.assert_array_equal(np.sort(seen), drivers_dm.split_rows["train"])


def test_predict_is_every_row_in_order(cache_path):
    n = len(raw(cache_path, "drivers/frame"))
    for workers in (0, 2):
        dm = DriverSensorDataModule(str(cache_path), num_workers=workers, min_speed_mps=1.0, **SMALL)
        np.testing.assert_array_equal(rows_of(dm.predict_dataloader()), np.arange(n))


def test_min_speed_filter(cache_path):
    dm = DriverSensorDataModule(str(cache_path), min_speed_mps=2.0, **SMALL)
    dm.setup()
    state = raw(cache_path, "agents/state")[raw(cache_path, "drivers/agent")]
    slow = np.hypot(state[:, 3], state[:, 4]) < 2.0
    assert dm.stats["slow_dropped"] == slow.sum() > 0
    assert not slow[dm.split_rows["train"]].any()


def test_generator_batches_equal_raw_rows(cache_path):
    dm = GeneratorDataModule(str(cache_path), batch_size=32, conditioning="obs", frames_per_block=16)
    dm.setup()
    names = list(zarr.open_group(str(cache_path), mode="r").attrs["category_names"])
    occ = raw(cache_path, "occluded/agent")
    cat, fmask = raw(cache_path, "agents/category"), raw(cache_path, "agents/future_mask")
    state, future, a_frame = (
        raw(cache_path, "agents/state"),
        raw(cache_path, "agents/future"),
        raw(cache_path, "agents/frame"),
    )
    road, obs = raw(cache_path, "frames/road"), raw(cache_path, "frames/obs_ogm")
    # Every road user is a subject (vehicles, cyclists, pedestrians); animals and objects are not.
    codes = [i for i, n in enumerate(names) if n.startswith(("vehicle.", "human.pedestrian."))]
    assert "vehicle.bicycle" not in vehicle_categories(names) and "vehicle.car" in vehicle_categories(names)
    usable = fmask[occ].all(1) & np.isin(cat[occ], codes)

    seen = []
    for b in dm.loader("train"):
        r = b["row"].numpy()
        a, f = occ[r], a_frame[occ[r]]
        n, tf = len(r), future.shape[1]
        assert b["traj"].shape == (n, tf + 1, 2) and b["traj"].dtype == torch.float32
        assert b["road"].shape == (n, *road.shape[1:]) and b["cond"].shape == (n, 1, *obs.shape[1:])
        assert b["category"].dtype == torch.int64 and b["frame"].dtype == torch.int64
        np.testing.assert_array_equal(b["agent"].numpy(), a)
        np.testing.assert_array_equal(b["frame"].numpy(), f)
        np.testing.assert_array_equal(b["category"].numpy(), cat[a])
        klass = [2 if names[k].startswith("human.") else 1 if names[k] in ("vehicle.bicycle", "vehicle.motorcycle")
                 else 0 for k in cat[a]]  # vehicle 0, cyclist 1, pedestrian 2
        np.testing.assert_array_equal(b["cls"].numpy(), klass)
        np.testing.assert_array_equal(b["traj"][:, 0].numpy(), state[a, :2])
        np.testing.assert_array_equal(b["traj"][:, 1:].numpy(), future[a, :, :2])
        np.testing.assert_array_equal(b["traj_state"][:, 1:].numpy(), future[a])
        np.testing.assert_array_equal(b["road"].numpy(), (road[f] != 0).astype(np.float32))
        # codes free 0, occupied 1, occluded 2 -> probabilities 0, 1, 0.5
        np.testing.assert_array_equal(b["obs"].numpy(), np.array([0.0, 1.0, 0.5], np.float32)[obs[f]])
        np.testing.assert_array_equal(b["cond"][:, 0].numpy(), b["obs"].numpy())
        assert set(np.unique(b["obs"].numpy())) <= {0.0, 0.5, 1.0}
        seen.append(r)
    seen = np.concatenate(seen)
    scenes = split_scenes(raw(cache_path, "scenes/split"))["train"]
    in_train = np.isin(raw(cache_path, "frames/scene")[a_frame[occ]], scenes)
    np.testing.assert_array_equal(np.sort(seen), np.flatnonzero(usable & in_train))

    none = GeneratorDataModule(str(cache_path), conditioning="none", categories=["vehicle.car"])
    b = next(iter(none.loader("val")))
    assert not b["cond"].any() and (b["category"] == names.index("vehicle.car")).all()


@pytest.mark.filterwarnings("ignore:Consolidated metadata")
def test_generator_fused_conditioning(cache_path, tmp_path):
    with pytest.raises(BivoError, match="run bivo fuse first"):
        GeneratorDataModule(str(cache_path)).setup()
    copy = tmp_path / "fused.zarr"
    shutil.copytree(cache_path, copy)
    root = zarr.open_group(str(copy), mode="r+")
    n, h, w = root["frames/obs_ogm"].shape
    ego = np.random.default_rng(0).random((n, h, w), dtype=np.float32)
    fused = root.create_group("fused", attributes={"complete": True})  # as bivo fuse marks a finished group
    fused.create_array("ego_ogm", shape=ego.shape, dtype="float32", chunks=(32, h, w))[:] = ego
    zarr.consolidate_metadata(str(copy))
    dm = GeneratorDataModule(str(copy), batch_size=50)
    for b in dm.loader("val"):
        np.testing.assert_array_equal(b["cond"][:, 0].numpy(), ego[b["frame"].numpy()])


def test_trainer_loaders_send_compact_batches_finished_after_transfer(cache_path):
    """What the Trainer's loaders send (stored dtypes; generator grids once per frame), finished
    by `on_after_batch_transfer`, equals the final batches of `loader()`, value for value."""
    for dm in (
        DriverSensorDataModule(str(cache_path), **SMALL),
        GeneratorDataModule(str(cache_path), batch_size=32, conditioning="obs", frames_per_block=16),
    ):
        compact_bytes = final_bytes = 0
        for split in ("train", "val"):
            for x, y in zip(getattr(dm, f"{split}_dataloader")(), dm.loader(split), strict=True):
                compact_bytes += sum(t.numel() * t.element_size() for t in x.values())
                x = dm.on_after_batch_transfer(x, 0)
                final_bytes += sum(t.numel() * t.element_size() for t in y.values())
                assert x.keys() == y.keys()
                for k in y:
                    assert x[k].dtype == y[k].dtype
                    torch.testing.assert_close(x[k], y[k], rtol=0, atol=0)
        assert compact_bytes < final_bytes / 2  # uint8 grids; the generator's once per frame
    b = next(iter(dm.train_dataloader()))  # the generator's: fewer grids than rows, indexed per row
    assert b["road_grids"].dtype == torch.uint8 and len(b["road_grids"]) < len(b["row"])
    assert int(b["grid_index"].max()) < len(b["road_grids"])


def test_unknown_category_is_a_clear_error(cache_path):
    with pytest.raises(BivoError, match="unknown categories vehicle.spaceship"):
        GeneratorDataModule(str(cache_path), conditioning="obs", categories=["vehicle.spaceship"]).setup()


# --- order, workers, memory -----------------------------------------------------------------


def test_deterministic_per_seed_and_epoch(cache_path):
    def order(seed: int, epoch: int) -> np.ndarray:
        loader = DriverSensorDataModule(str(cache_path), seed=seed, **SMALL).train_dataloader()
        loader.sampler.set_epoch(epoch)
        return rows_of(loader)

    e0 = order(0, 0)
    np.testing.assert_array_equal(e0, order(0, 0))
    for other in (order(0, 1), order(1, 0)):
        assert not np.array_equal(e0, other)
        np.testing.assert_array_equal(np.sort(e0), np.sort(other))
    assert not np.array_equal(e0, np.sort(e0))  # shuffled at all


def batch_sets(loader) -> list[tuple[int, ...]]:
    return sorted(tuple(sorted(b["row"].tolist())) for b in loader)


def test_workers_see_the_same_rows(cache_path):
    for make in (
        lambda w: DriverSensorDataModule(str(cache_path), num_workers=w, **SMALL),
        lambda w: GeneratorDataModule(str(cache_path), num_workers=w, conditioning="obs", frames_per_block=16),
    ):
        one, two = make(0), make(2)
        a, b = rows_of(one.train_dataloader()), rows_of(two.train_dataloader())
        assert Counter(a.tolist()) == Counter(b.tolist()) and len(a) == len(set(a.tolist()))
        # evaluation batches do not depend on the workers, order included; they arrive packed
        for x, y in zip(one.val_dataloader(), two.val_dataloader(), strict=True):
            assert x.keys() == y.keys()
            for k in x:
                torch.testing.assert_close(x[k], y[k], rtol=0, atol=0)


def test_each_worker_fetches_a_contiguous_share_of_the_batches(drivers_dm):
    """DataLoader hands batch i to worker i mod n: the sampler interleaves the workers' contiguous
    shares of the serial batch order, so a worker decodes only the blocks of its share."""
    ds = drivers_dm.dataset("train")
    bs = 50
    serial = ChunkBlockSampler(ds.block_ids(), seed=4, window=2, batch_size=bs).indices()
    batches = [serial[i : i + bs] for i in range(0, len(serial), bs)]
    uneven = [n for n in (2, 3, 4, 5, 6, 7) if len(batches) % n][:2]  # shares of different lengths
    assert uneven
    for n in uneven:
        got = ChunkBlockSampler(ds.block_ids(), seed=4, window=2, batch_size=bs, num_workers=n).indices()
        got = [got[i : i + bs] for i in range(0, len(got), bs)]
        assert len(got) == len(batches) and len(got[-1]) == len(batches[-1])  # the short batch stays last
        shares = [batches[w * len(batches) // n : (w + 1) * len(batches) // n] for w in range(n)]
        merged = [sh[k] for k in range(max(map(len, shares))) for sh in shares if k < len(sh)]  # round robin
        assert all(np.array_equal(x, y) for x, y in zip(got, merged, strict=True))
        for i in range(n * min(map(len, shares))):  # while every share lasts, worker i mod n gets its own
            assert np.array_equal(got[i], shares[i % n][i // n])
    # without shuffling, row order whatever the workers
    plain = ChunkBlockSampler(ds.block_ids(), shuffle=False, batch_size=bs, num_workers=2).indices()
    np.testing.assert_array_equal(plain, np.arange(len(ds)))


def test_persistent_workers_follow_the_epoch(cache_path):
    serial = DriverSensorDataModule(str(cache_path), **SMALL).train_dataloader()
    workers = DriverSensorDataModule(str(cache_path), num_workers=2, **SMALL).train_dataloader()
    assert workers.persistent_workers
    for epoch in (0, 1, 2):
        serial.sampler.set_epoch(epoch)
        workers.sampler.set_epoch(epoch)
        # the same batches, whatever the workers (they only change the order batches come in)
        assert batch_sets(serial) == batch_sets(workers)


def test_in_memory_equals_streaming(cache_path):
    for make in (
        lambda m: DriverSensorDataModule(str(cache_path), in_memory=m, **SMALL),
        lambda m: GeneratorDataModule(str(cache_path), in_memory=m, conditioning="obs", frames_per_block=16),
    ):
        streamed, held = make(False), make(True)
        held.setup()
        assert held.source.memory is not None and streamed.source is None
        for split in ("train", "val"):
            for x, y in zip(streamed.loader(split), held.loader(split), strict=True):
                assert x.keys() == y.keys()
                for k in x:
                    torch.testing.assert_close(x[k], y[k], rtol=0, atol=0)


def loader_of(source, rows, batch_size, window=3, seed=5, **sampler_kwargs) -> torch.utils.data.DataLoader:
    ds = BlockRows(source, rows, keep_blocks=2 * window)
    sampler = ChunkBlockSampler(ds.block_ids(), seed=seed, window=window, batch_size=batch_size, **sampler_kwargs)
    return torch.utils.data.DataLoader(ds, batch_size=batch_size, sampler=sampler, collate_fn=keep_batch)


def test_items_batches_and_rank_shares(cache_path, drivers_dm):
    source = ArraySource(str(cache_path), "drivers", ["frame", "past"], block_rows=128, hold=["frame"])
    rows = drivers_dm.split_rows["train"]
    ds = BlockRows(source, rows, keep_blocks=2)
    past = raw(cache_path, "drivers/past")
    # single items, and a batch in any order (here: not block by block), equal the raw rows
    assert len(ds) == len(rows) and int(ds[3]["row"]) == rows[3] and ds[3]["past"].shape == past.shape[1:]
    np.testing.assert_array_equal(ds[-1]["past"].numpy(), past[rows[-1]])
    idx = np.random.default_rng(0).permutation(len(rows))[:300]
    batch = ds.__getitems__(idx.tolist())
    np.testing.assert_array_equal(batch["row"].numpy(), rows[idx])
    np.testing.assert_array_equal(batch["past"].numpy(), past[rows[idx]])
    assert len(ds._decoded) == len(np.unique(ds.block_ids()[idx]))  # kept only while a batch needs them
    ds.__getitems__([0])
    assert len(ds._decoded) == 2  # keep_blocks
    with pytest.raises(IndexError):
        ds[len(rows)]

    world = 4  # 1698 training rows: 2 are dropped per epoch
    for epoch in (0, 1):
        shares = []
        for r in range(world):
            loader = loader_of(source, rows, 50, num_replicas=world, rank=r)
            loader.sampler.set_epoch(epoch)
            shares.append(rows_of(loader))
            assert len(loader) == -(-(len(rows) // world) // 50)
        assert {len(s) for s in shares} == {len(rows) // world}
        dropped = rows[loader.sampler.dropped()]
        assert len(dropped) == len(rows) % world
        seen = np.concatenate(shares + [dropped])
        np.testing.assert_array_equal(np.sort(seen), rows)  # disjoint, and nothing else missing


def _rank_rows(rank: int, world: int, cache: str, rows: np.ndarray, out: str) -> None:
    """One process of a gloo group: the rows a ChunkBlockSampler gives this rank, from torch.distributed."""
    torch.distributed.init_process_group("gloo", init_method=f"file://{out}/store", rank=rank, world_size=world)
    try:
        loader = loader_of(ArraySource(cache, "drivers", ["frame"], block_rows=128), rows, 40)
        loader.sampler.set_epoch(3)
        np.save(f"{out}/rank{rank}.npy", rows_of(loader))
    finally:
        torch.distributed.destroy_process_group()


def test_rank_from_torch_distributed(cache_path, drivers_dm, tmp_path):
    rows = drivers_dm.split_rows["train"][:-1]  # an odd count: one row is dropped
    # forked, not spawned: the children need not import the test module again (seconds)
    torch.multiprocessing.start_processes(
        _rank_rows, args=(2, str(cache_path), rows, str(tmp_path)), nprocs=2, start_method="fork"
    )
    shares = [np.load(tmp_path / f"rank{r}.npy") for r in (0, 1)]
    assert len(shares[0]) == len(shares[1]) == len(rows) // 2
    dropped = loader_of(ArraySource(str(cache_path), "drivers", ["frame"], block_rows=128), rows, 40,
                        num_replicas=2, rank=0).sampler
    dropped.set_epoch(3)
    np.testing.assert_array_equal(np.sort(np.concatenate(shares + [rows[dropped.dropped()]])), rows)


# --- DDP ------------------------------------------------------------------------------------


class RowRecorder(L.LightningModule):
    """Trivial model that writes the drivers rows this rank trained on, per epoch."""

    def __init__(self, out_dir: str) -> None:
        super().__init__()
        self.out_dir = out_dir
        self.lin = torch.nn.Linear(7, 1)
        self.seen: list[torch.Tensor] = []

    def training_step(self, batch, batch_idx):
        self.seen.append(batch["row"].cpu())
        return self.lin(batch["past"]).pow(2).mean()

    def on_train_epoch_end(self) -> None:
        name = f"rank{self.global_rank}_epoch{self.current_epoch}.npy"
        np.save(Path(self.out_dir) / name, torch.cat(self.seen).numpy())
        self.seen = []

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)


def test_ddp_fit_sees_every_training_sample_once_per_epoch(cache_path, tmp_path):
    dm = DriverSensorDataModule(str(cache_path), **SMALL)
    trainer = L.Trainer(
        accelerator="cpu",
        devices=2,
        strategy="ddp_spawn",
        max_epochs=2,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
    )
    trainer.fit(RowRecorder(str(tmp_path)), datamodule=dm)

    dm.setup()
    train = dm.split_rows["train"]
    orders = []
    for epoch in (0, 1):
        per_rank = [np.load(tmp_path / f"rank{r}_epoch{epoch}.npy") for r in (0, 1)]
        assert len(per_rank[0]) == len(per_rank[1]) == len(train) // 2
        ds = dm.dataset("train")
        samplers = [ChunkBlockSampler(ds.block_ids(), seed=dm.seed, window=dm.shuffle_buffer_blocks, num_replicas=2,
                                      rank=r, batch_size=dm.batch_size) for r in (0, 1)]
        for s in samplers:
            s.set_epoch(epoch)
        dropped = ds.rows[samplers[0].dropped()]
        assert len(dropped) == len(train) % 2
        seen = np.concatenate(per_rank)
        assert Counter(seen.tolist()) == Counter(np.setdiff1d(train, dropped).tolist())  # exactly once
        for r in (0, 1):  # each rank saw its share of this epoch's order (Lightning set the epoch and kept our sampler)
            np.testing.assert_array_equal(per_rank[r], ds.rows[samplers[r].indices()])
        orders.append(seen)
    assert not np.array_equal(orders[0], orders[1])


def test_held_arrays_give_the_same_batches_and_blocks_of_the_streamed_chunks(cache_path):
    arrays, held = DriverSensorDataModule.ARRAYS, DriverSensorDataModule.HELD
    group = zarr.open_group(str(cache_path), mode="r")["drivers"]
    streamed = [a for a in arrays if a not in held]
    assert ArraySource(str(cache_path), "drivers", arrays, hold=held).block_rows == max(
        group[a].chunks[0] for a in streamed)
    assert ArraySource(str(cache_path), "drivers", arrays).block_rows == max(group[a].chunks[0] for a in arrays)
    rows = np.arange(group["frame"].shape[0])
    plain, holding = (loader_of(ArraySource(str(cache_path), "drivers", arrays, block_rows=256, hold=h), rows, 100,
                                window=2, seed=3) for h in ((), held))
    for x, y in zip(plain, holding, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            torch.testing.assert_close(x[k], y[k], rtol=0, atol=0)
    with pytest.raises(ValueError, match="hold"):
        ArraySource(str(cache_path), "drivers", ["frame"], hold=["past"])


@pytest.mark.parametrize("pipe_bytes", [1 << 20, 0])  # small batches in the message, large ones in one buffer
def test_a_workers_batch_arrives_as_the_same_batch(monkeypatch, pipe_bytes):
    import pickle
    from multiprocessing.reduction import ForkingPickler

    import bivo.data.block_rows as block_rows

    batch = {"past": torch.randn(5, 3, 7), "gt_ogm": torch.randint(0, 2, (5, 20, 30), dtype=torch.uint8),
             "mask": torch.tensor([True, False, True, True, False]), "row": torch.arange(5)}
    monkeypatch.setattr(block_rows, "get_worker_info", lambda: object())  # as inside a loader worker
    monkeypatch.setattr(block_rows, "PIPE_BYTES", pipe_bytes)
    sent = keep_batch(batch)
    assert type(sent) is (block_rows._InPipe if pipe_bytes else block_rows._OneBuffer)
    got = pickle.loads(ForkingPickler.dumps(sent))  # what the DataLoader's result queue does
    assert isinstance(got, dict) and got.keys() == batch.keys()
    for k in batch:
        assert got[k].dtype == batch[k].dtype
        torch.testing.assert_close(got[k], batch[k], rtol=0, atol=0)


def test_read_all_equals_plain_reads(tmp_path):
    # Numbers decode straight into their outputs (one gathered read), strings and
    # non-contiguous outputs go through plain reads; each output must equal array[start:stop].
    root = zarr.open_group(str(tmp_path / "g.zarr"), mode="w")
    rng = np.random.default_rng(5)
    grid = root.create_array("grid", shape=(50, 3, 4), chunks=(7, 3, 4), dtype="uint8")
    grid[:] = rng.integers(0, 255, (50, 3, 4), dtype=np.uint8)
    pose = root.create_array("pose", shape=(50, 2), chunks=(16, 2), dtype="float32")
    pose[:] = rng.normal(size=(50, 2)).astype(np.float32)
    names = root.create_array("name", shape=(50,), chunks=(8,), dtype=str)
    names[:] = np.array([f"token{i}" for i in range(50)])
    spans = [(0, 7), (9, 23), (40, 50), (3, 4)]
    jobs = [(grid, s, e, np.empty((e - s, 3, 4), np.uint8)) for s, e in spans]
    jobs += [(pose, s, e, np.empty((e - s, 2), np.float32)) for s, e in spans]
    jobs += [(names, s, e, np.empty(e - s, object)) for s, e in spans]
    strided = np.empty((14, 4), np.float32)[:, ::2]  # not C-contiguous
    jobs.append((pose, 9, 23, strided))
    read_all(jobs)
    for array, s, e, out in jobs:
        np.testing.assert_array_equal(out, array[s:e])


def test_sort_batches_orders_each_batch_by_key_then_item():
    # Against a sort per batch in Python, on the packed-int path and the lexsort path (keys so
    # large that key * n + item would overflow int64).
    rng = np.random.default_rng(2)
    items = rng.permutation(1000)
    for key in (rng.integers(0, 9, 1000), rng.integers(0, 9, 1000) * 2**60):
        got = _sort_batches(items.copy(), key, 64)
        want = np.concatenate([sorted(items[s:s + 64], key=lambda i: (key[i], i)) for s in range(0, 1000, 64)])
        np.testing.assert_array_equal(got, want)
