"""Line of sight: the two rules (rays, centres) against brute force, and against each other on a cache.

Run: .venv/bin/python benchmarks/occlusion.py [--frames 50] [--agents 40] [--cache cache/x.zarr]

Random frames: per-frame times (one core) of the "rays" rule (the paper's, bivo's default) and
the "centres" rule, each against a brute-force test of the same rule (every ray or segment
against every occupied square), with their ratios and agreement. With --cache: both rules on
every frame of a cache (footprints redrawn from `agents/state` and `agents/size`): how many
agents and cells they classify differently.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bivo.data.geometry import rasterize_boxes
from bivo.data.grid import GridSpec, ego_grid
from bivo.data.occlusion import (
    OCCLUDED,
    line_of_sight,
    ray_angles,
    ray_table,
    ray_visible_cells,
    sight_lines,
    visible_cells,
)

# (width, length) of cars, pedestrians, trucks, cyclists, in metres, and how often each appears.
SIZES = np.array([[1.9, 4.6], [0.7, 0.7], [2.5, 10.0], [0.6, 1.8]])
MIX = np.array([0.6, 0.25, 0.05, 0.1])


def random_frame(rng: np.random.Generator, grid: GridSpec, n: int) -> np.ndarray:
    kinds = rng.choice(len(SIZES), size=n, p=MIX)
    centres = rng.uniform([grid.x_min, grid.y_min], [grid.x_max, grid.y_max], size=(n, 2))
    return rasterize_boxes(centres, rng.uniform(-np.pi, np.pi, n), SIZES[kinds], grid)


def _slabs(d: np.ndarray, grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """Entry/exit parameters [n, H*W] of lines from the origin along d [n, 2] through every cell."""
    h, w = grid.shape
    res = grid.resolution_m
    rows, cols = np.divmod(np.arange(h * w), w)
    x0, y1 = grid.x_min + cols * res, grid.y_max - rows * res
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.stack([x0, x0 + res])[:, None, :] / d[None, :, 0, None]
        ty = np.stack([y1 - res, y1])[:, None, :] / d[None, :, 1, None]
    return np.maximum(tx.min(0), ty.min(0)), np.minimum(tx.max(0), ty.max(0))


def brute_centres(occupied: np.ndarray, grid: GridSpec) -> np.ndarray:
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


def brute_rays(occupied: np.ndarray, grid: GridSpec, step: float = 0.01) -> np.ndarray:
    """Every ray from the origin against every cell (slab test): cells met before the first occupied one."""
    h, w = grid.shape
    res = grid.resolution_m
    th = ray_angles(step)
    t_in, t_out = _slabs(np.stack([np.cos(th), np.sin(th)], 1), grid)
    meets = (t_in < t_out) & (t_out > 0)
    rows, cols = np.divmod(np.arange(h * w), w)
    x0, y1 = grid.x_min + cols * res, grid.y_max - rows * res
    exempt = (x0 <= 0) & (0 <= x0 + res) & (y1 - res <= 0) & (0 <= y1)
    stop = np.where(meets & (occupied.reshape(-1) & ~exempt)[None], t_in, np.inf).min(1, keepdims=True)
    return (meets & (np.maximum(t_in, 0) <= stop)).any(0).reshape(h, w)


def per_frame(fn, frames, rounds: int = 5) -> float:
    t = time.perf_counter()
    for _ in range(rounds):
        fn(frames)
    return (time.perf_counter() - t) / (rounds * len(frames))


def random_frames(args: argparse.Namespace) -> None:
    grid = ego_grid()
    rng = np.random.default_rng(0)
    frames = [random_frame(rng, grid, args.agents) for _ in range(args.frames)]
    occ = np.stack([lab >= 0 for lab in frames])

    t = time.perf_counter()
    sight_lines.cache_clear()
    sight_lines(grid)
    setup_centres = time.perf_counter() - t
    t = time.perf_counter()
    ray_table.cache_clear()
    ray_table(grid)
    setup_rays = time.perf_counter() - t

    rays_stack = per_frame(lambda f: ray_visible_cells(np.stack([x >= 0 for x in f]), grid), frames)
    rays_one = per_frame(lambda f: [line_of_sight(x, grid, args.agents, rule="rays") for x in f], frames)
    centres = per_frame(lambda f: [line_of_sight(x, grid, args.agents, rule="centres") for x in f], frames)
    t = time.perf_counter()
    ref_c = [brute_centres(o, grid) for o in occ]
    brute_c = (time.perf_counter() - t) / len(frames)
    t = time.perf_counter()
    ref_r = [brute_rays(o, grid) for o in occ]
    brute_r = (time.perf_counter() - t) / len(frames)
    diff_c = sum(int((visible_cells(o, grid) != r).sum()) for o, r in zip(occ, ref_c, strict=True))
    diff_r = int((ray_visible_cells(occ, grid) != np.stack(ref_r)).sum())
    n_cells = occ.size
    print(f"grid {grid.shape}, {args.frames} random frames of {args.agents} agents "
          f"({occ.sum((1, 2)).mean():.0f} occupied cells)")
    print(f"one-off tables: rays {1e3 * setup_rays:.1f} ms, centres {1e3 * setup_centres:.1f} ms")
    print(f"per frame, rays (a stack of {args.frames}): {1e3 * rays_stack:7.3f} ms")
    print(f"per frame, rays (line_of_sight, one by one): {1e3 * rays_one:7.3f} ms")
    print(f"per frame, centres (line_of_sight):          {1e3 * centres:7.3f} ms "
          f"({centres / rays_one:.2f}x the rays)")
    print(f"brute force per frame: rays {1e3 * brute_r:.1f} ms ({brute_r / rays_stack:.0f}x the stack), "
          f"centres {1e3 * brute_c:.1f} ms ({brute_c / centres:.0f}x)")
    print(f"cells that differ from brute force: rays {diff_r} of {n_cells}, centres {diff_c} of {n_cells}")


def compare_on_cache(path: str) -> None:
    from bivo.data.cache import open_cache

    c = open_cache(path)
    grid = c.ego_grid
    st, size = c.agents["state"][:], c.agents["size"][:]
    start, stop = c.frames["agent_start"][:], c.frames["agent_stop"][:]
    stats = dict(agents=0, vis_rays_only=0, vis_centres_only=0, occ_start_rays=0, occ_start_centres=0, cells=0,
                 cells_differ=0, seen_rays_only=0, seen_centres_only=0, frames_differ=0)
    t_r = t_c = 0.0
    for f in range(c.n_frames):
        a, b = int(start[f]), int(stop[f])
        lab = rasterize_boxes(st[a:b, :2], st[a:b, 2], size[a:b], grid)
        t = time.perf_counter()
        obs_r, vis_r = line_of_sight(lab, grid, b - a, rule="rays")
        t_r += time.perf_counter() - t
        t = time.perf_counter()
        obs_c, vis_c = line_of_sight(lab, grid, b - a, rule="centres")
        t_c += time.perf_counter() - t
        r, col, inside = grid.points_to_cells(st[a:b, :2].astype(np.float64))
        for obs, vis, key in ((obs_r, vis_r, "occ_start_rays"), (obs_c, vis_c, "occ_start_centres")):
            hidden = np.zeros(b - a, bool)
            hidden[inside] = obs[r[inside], col[inside]] == OCCLUDED
            stats[key] += int((hidden & ~vis).sum())
        stats["agents"] += b - a
        stats["vis_rays_only"] += int((vis_r & ~vis_c).sum())
        stats["vis_centres_only"] += int((vis_c & ~vis_r).sum())
        stats["cells"] += obs_r.size
        stats["cells_differ"] += int((obs_r != obs_c).sum())
        stats["seen_rays_only"] += int(((obs_r != OCCLUDED) & (obs_c == OCCLUDED)).sum())
        stats["seen_centres_only"] += int(((obs_c != OCCLUDED) & (obs_r == OCCLUDED)).sum())
        stats["frames_differ"] += int((vis_r != vis_c).any())
    s = stats
    print(f"\n{path}: {c.n_scenes} scenes, {c.n_frames} frames, {s['agents']} agents")
    print(f"agents visible by rays only: {s['vis_rays_only']} ({s['vis_rays_only'] / s['agents']:.2%}), "
          f"by centres only: {s['vis_centres_only']}; frames where some agent differs: {s['frames_differ']} "
          f"({s['frames_differ'] / c.n_frames:.1%})")
    print(f"occluded-start agents: rays {s['occ_start_rays']}, centres {s['occ_start_centres']} "
          f"({s['occ_start_rays'] / max(s['occ_start_centres'], 1) - 1:+.1%})")
    print(f"cells whose code differs: {s['cells_differ']} of {s['cells']} ({s['cells_differ'] / s['cells']:.2%}); "
          f"seen by rays only {s['seen_rays_only']}, by centres only {s['seen_centres_only']}")
    print(f"time per frame: rays {1e3 * t_r / c.n_frames:.3f} ms, centres {1e3 * t_c / c.n_frames:.3f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--agents", type=int, default=40)
    ap.add_argument("--cache", help="also compare the two rules on every frame of this cache")
    args = ap.parse_args()
    random_frames(args)
    if args.cache:
        compare_on_cache(args.cache)


if __name__ == "__main__":
    main()
