"""DataModules and the block sampler: contents against raw zarr, splits, order, workers, DDP."""

from __future__ import annotations

import os
import shutil
from collections import Counter
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
import zarr

from bivo.data.blocks import SAMPLE_CHUNK, ArraySource, BlockDataset, EpochLoader, pack, unpack
from bivo.data.datamodules import (
    DriverSensorDataModule,
    GeneratorDataModule,
    split_scenes,
    vehicle_categories,
)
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
        loader.dataset.set_epoch(epoch)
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


def test_messages_of_several_batches_keep_order_and_contents(cache_path, monkeypatch):
    import bivo.data.blocks as blocks

    small = dict(SMALL, batch_size=32)  # enough batches for several messages per worker
    serial = DriverSensorDataModule(str(cache_path), **small)
    ds = serial.dataset("predict")
    ds.pack_batches = True
    monkeypatch.setattr(blocks, "PACK_BYTES", 3 * ds.source.row_nbytes() * small["batch_size"])
    assert ds.group_size() == 3  # workers (forked) see the same message size
    workers = DriverSensorDataModule(str(cache_path), num_workers=2, **small)
    got, want = list(workers.predict_dataloader()), list(serial.predict_dataloader())
    assert len(got) == len(want) == len(workers.predict_dataloader()) > 4 * 3  # several messages per worker
    for x, y in zip(got, want, strict=True):  # in row order, as without workers
        for k in y:
            torch.testing.assert_close(x[k], y[k], rtol=0, atol=0)
    shuffled = [b["row"] for b in workers.train_dataloader()]
    assert len(shuffled) == len(workers.train_dataloader())
    np.testing.assert_array_equal(np.sort(torch.cat(shuffled).numpy()), workers.split_rows["train"])


def test_persistent_workers_follow_the_epoch(cache_path):
    serial = DriverSensorDataModule(str(cache_path), **SMALL).train_dataloader()
    workers = DriverSensorDataModule(str(cache_path), num_workers=2, **SMALL).train_dataloader()
    assert workers.persistent_workers
    for epoch in (0, 1, 2):
        serial.dataset.set_epoch(epoch)
        workers.dataset.set_epoch(epoch)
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


def test_samples_mode_and_rank_shares(cache_path, drivers_dm):
    source = ArraySource(str(cache_path), "drivers", ["frame"], block_rows=128)
    rows = drivers_dm.split_rows["train"]
    batched = BlockDataset(source, rows, batch_size=SAMPLE_CHUNK, buffer_blocks=3, seed=5)
    single = BlockDataset(source, rows, batch_size=None, buffer_blocks=3, seed=5)
    np.testing.assert_array_equal(rows_of(batched), np.array([s["row"].item() for s in single]))
    loader = torch.utils.data.DataLoader(single, batch_size=64, num_workers=2)
    assert sorted(rows_of(loader).tolist()) == rows.tolist()

    world = 4  # 1698 training rows: 2 are dropped per epoch
    for epoch in (0, 1):
        shares = []
        for r in range(world):
            ds = BlockDataset(source, rows, batch_size=50, buffer_blocks=3, seed=5, rank=r, world_size=world)
            ds.set_epoch(epoch)
            shares.append(rows_of(ds))
            assert len(ds) == len(EpochLoader(ds)) == -(-(len(rows) // world) // 50)
        assert {len(s) for s in shares} == {len(rows) // world}
        dropped = ds.dropped(epoch)
        assert len(dropped) == len(rows) % world
        seen = np.concatenate(shares + [dropped])
        np.testing.assert_array_equal(np.sort(seen), rows)  # disjoint, and nothing else missing


def test_the_next_epochs_first_window_read_ahead_changes_no_batch(cache_path, drivers_dm):
    rows = drivers_dm.split_rows["train"]

    def make(shuffle=True):
        source = ArraySource(str(cache_path), "drivers", ["frame", "past", "gt_ogm"], block_rows=128, hold=["frame"])
        return BlockDataset(source, rows, batch_size=40, buffer_blocks=3, seed=2, shuffle=shuffle)

    def batches(ds, epoch):
        ds.set_epoch(epoch)
        return list(ds)

    for shuffle in (True, False):
        ds = make(shuffle)
        batches(ds, 0)  # ends by reading the first window of epoch 1
        assert ds._ahead is not None and ds._ahead[0][0] == (1 if shuffle else None)
        first = tuple(ds._ahead[1].windows[ds._ahead[2]])
        reads, read = [], ds._read
        ds._read = lambda lay, u, reads=reads, read=read: reads.append(tuple(lay.windows[u])) or read(lay, u)
        assert batches(ds, 1)
        ds._ahead[3].result()  # epoch 2's first window, read in the background
        assert first not in reads[:-1]  # taken up, not read again
        assert len(reads) == len(ds.layout(1).windows)  # the others, then epoch 2's first one
        for epoch in (1, 4):  # 1 takes the window read ahead; 4 (not the one read ahead) drops it
            got, want = batches(ds, epoch), batches(make(shuffle), epoch)
            assert len(got) == len(want)
            for x, y in zip(got, want):
                assert x.keys() == y.keys()
                for k in x:
                    torch.testing.assert_close(x[k], y[k], rtol=0, atol=0)


def test_pack_round_trip():
    batch = {
        "a": torch.arange(6, dtype=torch.float32).view(2, 3),
        "m": torch.tensor([[True, False, True]]),
        "r": torch.tensor([7, 8, 9], dtype=torch.int64),
        "g": torch.ones((2, 1, 5), dtype=torch.uint8),
    }
    second = {k: v[:1] + 1 for k, v in batch.items()}
    packed = pack([batch, second])
    assert packed[0].dtype == torch.uint8 and packed[0].dim() == 1  # one buffer for the message
    out = unpack([packed[0], [list(e) for e in packed[1]]])  # as the DataLoader hands it back
    assert len(out) == 2
    for got, want in zip(out, (batch, second)):
        assert got.keys() == want.keys()
        for k in want:
            assert got[k].dtype == want[k].dtype
            torch.testing.assert_close(got[k], want[k], rtol=0, atol=0)


def _rank_rows(rank: int, world: int, cache: str, rows: np.ndarray, out: str) -> None:
    """One process of a gloo group: the rows a BlockDataset gives this rank, from torch.distributed."""
    torch.distributed.init_process_group("gloo", init_method=f"file://{out}/store", rank=rank, world_size=world)
    try:
        ds = BlockDataset(ArraySource(cache, "drivers", ["frame"], block_rows=128), rows, batch_size=40)
        ds.set_epoch(3)
        np.save(f"{out}/rank{rank}.npy", rows_of(ds))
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
    dropped = BlockDataset(
        ArraySource(str(cache_path), "drivers", ["frame"], block_rows=128), rows, world_size=2, rank=0
    )
    np.testing.assert_array_equal(np.sort(np.concatenate(shares + [dropped.dropped(3)])), rows)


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
        ds.set_distributed(0, 2)
        dropped = ds.dropped(epoch)
        assert len(dropped) == len(train) % 2
        seen = np.concatenate(per_rank)
        assert Counter(seen.tolist()) == Counter(np.setdiff1d(train, dropped).tolist())  # exactly once
        for r in (0, 1):  # each rank saw its share of this epoch's order (the epoch reached it)
            ds.set_distributed(r, 2)
            ds.set_epoch(epoch)
            np.testing.assert_array_equal(per_rank[r], rows_of(ds))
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
    plain, holding = (BlockDataset(ArraySource(str(cache_path), "drivers", arrays, block_rows=256, hold=h), rows,
                                   batch_size=100, buffer_blocks=2, seed=3) for h in ((), held))
    for x, y in zip(plain, holding, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            torch.testing.assert_close(x[k], y[k], rtol=0, atol=0)
    with pytest.raises(ValueError, match="hold"):
        ArraySource(str(cache_path), "drivers", ["frame"], hold=["past"])


def test_a_fork_waits_for_the_background_reads():
    # A thread inside zarr at the moment of a fork leaves its locks held in the child (a
    # DataLoader worker), which hangs: the fork hook lets tracked background reads finish first.
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from bivo.data import blocks

    release = threading.Event()
    pool = ThreadPoolExecutor(1)
    fut = blocks._submit(pool, release.wait)
    threading.Timer(0.2, release.set).start()  # lets the read end; nothing here is timed
    pid = os.fork()
    if pid == 0:
        os._exit(0)
    done_at_fork = fut.done()
    os.waitpid(pid, 0)
    pool.shutdown()
    assert done_at_fork and not blocks._in_flight
