"""The public map-style datasets against plain zarr reads of the same rows, and their sampler."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import zarr
from torch.utils.data import DataLoader

from bivo.data.datasets import ChunkBlockSampler, FrameDataset, OccludedAgentDataset, collate
from bivo.data.splits import split_frame_rows, split_scenes
from bivo.errors import BivoError


@pytest.fixture(scope="module")
def root(cache_path):
    return zarr.open_group(str(cache_path), mode="r")


def test_frame_items_equal_plain_zarr_reads(cache_path, root):
    ds = FrameDataset(cache_path, split=None)
    assert len(ds) == root["frames/obs_ogm"].shape[0]
    for i in (0, 7, len(ds) // 2, len(ds) - 1):
        it = ds[i]
        for key in ("obs_ogm", "gt_ogm", "road", "lanes", "lanes_mask", "ego_past", "ego_future", "ego_pose"):
            np.testing.assert_array_equal(it[key].numpy(), root[f"frames/{key}"][i])
        a0, a1 = root["frames/agent_start"][i], root["frames/agent_stop"][i]
        for name in ("state", "future", "future_mask", "visible", "category", "size"):
            np.testing.assert_array_equal(it[f"agents_{name}"].numpy(), root[f"agents/{name}"][a0:a1])
        o0, o1 = root["frames/occluded_start"][i], root["frames/occluded_stop"][i]
        rows = root["occluded/agent"][o0:o1]
        np.testing.assert_array_equal(it["occluded_agent"].numpy(), rows - a0)
        np.testing.assert_array_equal(it["occluded_future"].numpy(), root["agents/future"].oindex[rows])
        assert it["frame"].item() == i and it["sample_token"] == root["frames/sample_token"][i]
        s = int(root["frames/scene"][i])
        assert it["scene_name"] == root["scenes/name"][s]


def test_splits_follow_the_split_rule(cache_path, root):
    scenes = split_scenes(root["scenes/split"][:])
    start, stop = root["scenes/frame_start"][:], root["scenes/frame_stop"][:]
    for split in ("train", "val", "test"):
        want = np.concatenate([np.arange(start[s], stop[s]) for s in scenes[split]] or [np.zeros(0, int)])
        ds = FrameDataset(cache_path, split=split, fields=["ids"])
        np.testing.assert_array_equal(ds.frame_rows, want)
        if len(ds):
            assert ds[0]["frame"].item() == want[0]
    with pytest.raises(BivoError, match="unknown split"):
        FrameDataset(cache_path, split="nope")


def test_fields_select_what_is_read_and_transform_applies(cache_path, stand_in_fused_path, root):
    ds = FrameDataset(cache_path, split=None, fields=["obs_ogm", "ids"], transform=lambda d: {**d, "extra": 1})
    it = ds[3]
    assert set(it) == {"obs_ogm", "frame", "scene", "timestamp_us", "sample_token", "scene_name", "extra"}
    with pytest.raises(BivoError, match="m_ego needs fused"):
        FrameDataset(cache_path, fields=["m_ego"])
    with pytest.raises(BivoError, match="unknown field"):
        FrameDataset(cache_path, fields=["agents", "wings"])
    fused = FrameDataset(stand_in_fused_path, split=None, fields=["m_ego"])
    np.testing.assert_array_equal(fused[4]["m_ego"].numpy(), zarr.open_group(str(stand_in_fused_path))[
        "fused/ego_ogm"][4])


def test_occluded_items_and_category_filter(cache_path, root):
    ds = OccludedAgentDataset(cache_path, split=None, fields=["obs_ogm"])
    assert len(ds) == root["occluded/agent"].shape[0]
    names = list(root.attrs["category_names"])
    agent = root["occluded/agent"][:]
    for i in (0, len(ds) // 3, len(ds) - 1):
        it = ds[i]
        a = agent[i]
        np.testing.assert_array_equal(it["future"].numpy(), root["agents/future"][a])
        f = int(root["agents/frame"][a])
        assert it["frame"].item() == f
        np.testing.assert_array_equal(it["obs_ogm"].numpy(), root["frames/obs_ogm"][f])
        # The start is hidden from the ego: the occluded code at the agent's cell (its own footprint).
        assert not bool(root["agents/visible"][a])
    cars = OccludedAgentDataset(cache_path, split=None, fields=["ids"], categories=["vehicle.car"])
    cat = root["agents/category"][:][agent]
    assert len(cars) == int((cat == names.index("vehicle.car")).sum())
    assert all(cars[i]["category"].item() == names.index("vehicle.car") for i in range(0, len(cars), 97))


def test_collate_pads_ragged_sets_with_masks(cache_path):
    ds = FrameDataset(cache_path, split=None, fields=["agents", "occluded", "ids"])
    items = [ds[i] for i in (0, 1, 40)]
    b = collate(items)
    n = [len(it["agents_state"]) for it in items]
    assert b["agents_state"].shape[:2] == (3, max(n))
    assert b["agents_mask"].sum(1).tolist() == n
    for j, it in enumerate(items):
        torch.testing.assert_close(b["agents_future"][j, : n[j]], it["agents_future"])
        assert not b["agents_state"][j, n[j]:].any()
    assert b["sample_token"] == [it["sample_token"] for it in items]
    loader = DataLoader(ds, batch_size=5, collate_fn=collate, num_workers=2)
    frames = torch.cat([bb["frame"] for bb in loader])
    assert frames.tolist() == list(range(len(ds)))


def test_chunk_block_sampler_epochs():
    blocks = np.repeat(np.arange(7), [5, 3, 8, 1, 4, 6, 2])
    s = ChunkBlockSampler(blocks, seed=3)
    e0 = list(s)
    assert sorted(e0) == list(range(len(blocks)))  # every item once
    # window=1: the items of one block are consecutive in the epoch.
    runs = blocks[e0]
    assert (np.diff(runs) != 0).sum() == len(np.unique(blocks)) - 1
    s.set_epoch(1)
    assert list(s) != e0
    s.set_epoch(0)
    assert list(s) == e0  # seeded by (seed, epoch)
    assert list(ChunkBlockSampler(blocks, shuffle=False)) == list(range(len(blocks)))
    # window=3: blocks mix three at a time, still every item once.
    assert sorted(ChunkBlockSampler(blocks, seed=3, window=3)) == list(range(len(blocks)))
    # Ranks: disjoint, equal shares, N // W each.
    parts = [list(ChunkBlockSampler(blocks, seed=3, num_replicas=3, rank=r)) for r in range(3)]
    assert all(len(p) == len(blocks) // 3 for p in parts)
    assert not set(parts[0]) & set(parts[1]) and not set(parts[1]) & set(parts[2])


def test_split_frame_rows_accepts_official_split_names(cache_path):
    from bivo.data.cache import open_cache

    c = open_cache(cache_path)
    rows = split_frame_rows(c, "train")
    official = split_frame_rows(c, "val")
    assert len(rows) and not set(rows) & set(official)
    np.testing.assert_array_equal(split_frame_rows(c, None), np.arange(c.n_frames))
