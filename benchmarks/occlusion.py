"""Line of sight: bivo's exact traversal against a brute-force segment-square test.

Run: .venv/bin/python benchmarks/occlusion.py [--frames 50] [--agents 40]
Prints per-frame times (one core), their ratio, and the agreement of the two results.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bivo.data.geometry import rasterize_boxes
from bivo.data.grid import GridSpec, ego_grid
from bivo.data.occlusion import line_of_sight, sight_lines, visible_cells

# (width, length) of cars, pedestrians, trucks, cyclists, in metres, and how often each appears.
SIZES = np.array([[1.9, 4.6], [0.7, 0.7], [2.5, 10.0], [0.6, 1.8]])
MIX = np.array([0.6, 0.25, 0.05, 0.1])


def random_frame(rng: np.random.Generator, grid: GridSpec, n: int) -> np.ndarray:
    kinds = rng.choice(len(SIZES), size=n, p=MIX)
    centres = rng.uniform([grid.x_min, grid.y_min], [grid.x_max, grid.y_max], size=(n, 2))
    return rasterize_boxes(centres, rng.uniform(-np.pi, np.pi, n), SIZES[kinds], grid)


def brute_force(occupied: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Every segment origin -> centre against every occupied square (slab test), plus cracks."""
    h, w = grid.shape
    res = grid.resolution_m
    rows, cols = np.divmod(np.arange(h * w), w)
    x0, y1 = grid.x_min + cols * res, grid.y_max - rows * res
    d = np.stack([x0 + 0.5 * res, y1 - 0.5 * res], 1)  # origin (0, 0)

    def meets(cells: np.ndarray) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = (np.stack([x0[cells], x0[cells] + res])[:, None, :]) / d[None, :, 0, None]
            ty = (np.stack([y1[cells] - res, y1[cells]])[:, None, :]) / d[None, :, 1, None]
        t_in = np.maximum(tx.min(0), ty.min(0))
        t_out = np.minimum(tx.max(0), ty.max(0))
        return (t_in < t_out) & (t_in < 1) & (t_out > 0)

    occ = occupied.reshape(-1)
    exempt = (x0 <= 0) & (0 <= x0 + res) & (y1 - res <= 0) & (0 <= y1)
    blockers = np.flatnonzero(occ & ~exempt)
    blocked = (meets(blockers) & (np.arange(h * w)[:, None] != blockers[None, :])).any(1)
    for dc in (1, -1):  # diagonal neighbours a=(r, c), b=(r+1, c+dc): the crack at their corner
        a = np.flatnonzero(occ & (cols + dc >= 0) & (cols + dc < w) & (rows + 1 < h))
        a = a[occ[a + w + dc]]
        b = a + w + dc
        k = np.stack([x0[a] + res * (dc > 0), y1[a] - res], 1)
        cross = d[:, None, 0] * k[None, :, 1] - d[:, None, 1] * k[None, :, 0]
        dot = d @ k.T
        through = (cross == 0) & (dot > 0) & (dot < (d * d).sum(1)[:, None])
        blocked |= (through & ~meets(a) & ~meets(b)).any(1)
    return ~blocked.reshape(h, w)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--agents", type=int, default=40)
    args = ap.parse_args()
    grid = ego_grid()
    rng = np.random.default_rng(0)
    frames = [random_frame(rng, grid, args.agents) for _ in range(args.frames)]

    t = time.perf_counter()
    sight_lines.cache_clear()
    sight_lines(grid)
    t_setup = time.perf_counter() - t

    t = time.perf_counter()
    for _ in range(20):
        for lab in frames:
            line_of_sight(lab, grid, args.agents)
    t_fast = (time.perf_counter() - t) / (20 * len(frames))

    t = time.perf_counter()
    refs = [brute_force(lab >= 0, grid) for lab in frames]
    t_brute = (time.perf_counter() - t) / len(frames)

    boxes = [
        (
            rng.uniform([-20, -40], [60, 40], (50, 2)),
            rng.uniform(-np.pi, np.pi, 50),
            SIZES[rng.choice(4, 50, p=MIX)],
        )
        for _ in range(len(frames))
    ]
    t = time.perf_counter()
    for _ in range(20):
        for c, y, s in boxes:
            rasterize_boxes(c, y, s, grid)
    t_raster = (time.perf_counter() - t) / (20 * len(boxes))

    cells_differ = sum(
        int((visible_cells(lab >= 0, grid) != ref).sum()) for lab, ref in zip(frames, refs, strict=True)
    )
    occupied = np.mean([(lab >= 0).sum() for lab in frames])
    print(f"grid {grid.shape}, {args.frames} frames, {args.agents} agents ({occupied:.0f} occupied cells)")
    print(f"one-off sight-line table:     {1e3 * t_setup:8.2f} ms")
    print(f"line_of_sight per frame:      {1e3 * t_fast:8.3f} ms")
    print(f"brute force per frame:        {1e3 * t_brute:8.2f} ms")
    print(f"rasterize_boxes, 50 boxes:    {1e3 * t_raster:8.3f} ms")
    n_cells = len(frames) * grid.shape[0] * grid.shape[1]
    print(f"speed-up: {t_brute / t_fast:.0f}x; cells that differ: {cells_differ} of {n_cells}")


if __name__ == "__main__":
    main()
