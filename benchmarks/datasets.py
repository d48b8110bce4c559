"""The public map-style datasets: a shuffled epoch against plain zarr reads of the same arrays.

Run: .venv/bin/python benchmarks/datasets.py CACHE [--rounds 3] [--fields obs_ogm gt_ogm road]

In one run, over the training frames of CACHE, for the frame fields given (grids by default):

(a) raw: plain zarr `array[start:stop]` over every chunk-aligned block of the training
    frames, one block after another (the block rate: each chunk decoded once);
(b) `FrameDataset` items in the shuffled order of `ChunkBlockSampler` (blocks shuffled,
    frames shuffled within each block), through a torch DataLoader with `collate`, batch 32;
(c) the same items in a uniformly shuffled order (torch's `RandomSampler`): what a map-style
    dataset costs without chunk-aware sampling (every item may decode a new chunk).

Rounds are interleaved (a, b, c, a, b, c, ...) and the median epoch is reported, with each
rate as frames/s and as a ratio to (a), measured in the same run.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import zarr
from torch.utils.data import DataLoader, RandomSampler

from bivo.data.datasets import FRAME_FIELDS, ChunkBlockSampler, FrameDataset, collate


def raw_epoch(root: zarr.Group, arrays: list[str], frames: np.ndarray, block: int) -> None:
    for b in np.unique(frames // block):
        rows = frames[(frames // block) == b]
        for a in arrays:
            root[a][int(rows[0]) : int(rows[-1]) + 1]


def loader_epoch(ds: FrameDataset, sampler, epoch: int) -> int:
    if hasattr(sampler, "set_epoch"):
        sampler.set_epoch(epoch)
    n = 0
    for batch in DataLoader(ds, batch_size=32, sampler=sampler, collate_fn=collate):
        n += len(batch[next(iter(batch))])
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--fields", nargs="+", default=["obs_ogm", "gt_ogm", "road"])
    args = ap.parse_args()
    ds = FrameDataset(args.cache, split="train", fields=args.fields)
    arrays = ["frames/" + k for g in args.fields for k in FRAME_FIELDS[g] if g not in ("agents", "occluded", "ids")]
    root = zarr.open_group(args.cache, mode="r")
    n = len(ds)
    runs = {
        "(a) raw zarr, block by block": lambda e: raw_epoch(root, arrays, ds.frame_rows, ds.frame_block),
        "(b) FrameDataset + ChunkBlockSampler": lambda e: loader_epoch(ds, ChunkBlockSampler(ds.block_ids()), e),
        "(c) FrameDataset + RandomSampler": lambda e: loader_epoch(ds, RandomSampler(ds), e),
    }
    times: dict[str, list[float]] = {k: [] for k in runs}
    for r in range(args.rounds + 1):  # round 0 warms the page cache and is not counted
        for name, fn in runs.items():
            t = time.perf_counter()
            fn(r)
            if r:
                times[name].append(time.perf_counter() - t)
    base = statistics.median(times["(a) raw zarr, block by block"])
    print(f"{n} training frames of {args.cache}, fields {args.fields}; median of {args.rounds} interleaved epochs")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"{name:40s} {n / med:9.0f} frames/s   {base / med:6.2f} x raw")


if __name__ == "__main__":
    main()
