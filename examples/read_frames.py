"""Read a bivo cache's frames into a torch DataLoader and draw one (no training, no bivo CLI).

    python examples/read_frames.py CACHE.zarr [--out frame.png]
"""

from __future__ import annotations

import argparse

from torch.utils.data import DataLoader

from bivo.data.datasets import ChunkBlockSampler, FrameDataset, collate
from bivo.plot import item_figure


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache")
    ap.add_argument("--out", default="frame.png")
    args = ap.parse_args()

    ds = FrameDataset(args.cache, split="train", fields=["obs_ogm", "road", "agents", "ids"])
    loader = DataLoader(ds, batch_size=16, sampler=ChunkBlockSampler(ds.block_ids(), seed=0), collate_fn=collate)
    batch = next(iter(loader))
    hidden = (batch["obs_ogm"] == 2).float().mean().item()
    n_agents = batch["agents_mask"].sum(1).float().mean().item()
    print(f"{len(ds)} training frames; first batch: {hidden:.1%} of cells hidden, {n_agents:.1f} agents per frame")
    fig = item_figure(ds[0], ds.ego_grid, ds.road_channels)
    fig.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
