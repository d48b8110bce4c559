"""Road rasters: MapRaster.crop vs the devkit's get_map_mask per frame; build time and memory.

Run: .venv/bin/python benchmarks/raster.py [--dataroot DIR] [--frames 200] [--resolution 0.25]
Without --dataroot a small synthetic dataset is made in a temporary folder. Prints, per map,
the build time and memory of the raster, the per-frame time of ``crop`` (one core) and of the
devkit's ``get_map_mask`` for the same 8 layers and patch, and their ratio; then the time of
the other per-frame map query of ``bivo preprocess``, ``LaneGraph.nearby``.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
from nuscenes.map_expansion.map_api import NuScenesMap

from bivo.data.grid import ego_grid
from bivo.data.lanes import LaneGraph
from bivo.data.raster import ROAD_LAYERS, MapRaster, devkit_patch
from bivo.synth.dataset import SynthConfig, synthesize
from bivo.synth.mapjson import MAP_NAMES

# The devkit's own map sizes (m), from NuScenesMapExplorer.get_map_mask.
REAL_MAP_DIMS = {"singapore-onenorth": (1585.6, 2025.0), "singapore-hollandvillage": (2808.3, 2922.9),
                 "singapore-queenstown": (3228.6, 3687.1), "boston-seaport": (2979.5, 2118.1)}


def poses_on(nusc_map: NuScenesMap, n: int, rng: np.random.Generator) -> np.ndarray:
    pts = np.concatenate([np.asarray(p) for p in nusc_map.discretize_centerlines(2.0)])
    pick = pts[rng.integers(len(pts), size=n)]
    return np.column_stack([pick[:, :2] + rng.normal(0, 1.0, (n, 2)), pick[:, 2] + rng.normal(0, 0.2, n)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataroot", type=Path, default=None, help="nuScenes root (default: a synthetic one)")
    ap.add_argument("--frames", type=int, default=200, help="poses per map for crop / lanes timing")
    ap.add_argument("--devkit-frames", type=int, default=30, help="poses per map for get_map_mask timing")
    ap.add_argument("--resolution", type=float, default=0.25, help="raster resolution (m)")
    args = ap.parse_args()
    tmp = None
    root = args.dataroot
    if root is None:
        tmp = tempfile.TemporaryDirectory()
        root = Path(tmp.name) / "nuscenes"
        synthesize(root, SynthConfig(scenes=2, seed=0), workers=1, progress=False)
    grid = ego_grid()
    rng = np.random.default_rng(0)
    print(f"grid {grid.shape} at {grid.resolution_m} m, {len(ROAD_LAYERS)} layers, raster at {args.resolution} m")
    for name in MAP_NAMES:
        if not (root / "maps" / "expansion" / f"{name}.json").exists():
            continue
        nmap = NuScenesMap(dataroot=str(root), map_name=name)
        tracemalloc.start()
        t0 = time.perf_counter()
        raster = MapRaster.from_nusc_map(nmap, resolution_m=args.resolution)
        build_s = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        poses = poses_on(nmap, args.frames, rng)
        raster.crop(poses[0], grid)  # warm-up
        t0 = time.perf_counter()
        for p in poses:
            raster.crop(p, grid)
        crop_s = (time.perf_counter() - t0) / len(poses)
        t0 = time.perf_counter()
        raster.crop_many(poses, grid)
        many_s = (time.perf_counter() - t0) / len(poses)
        dk_poses = poses[: args.devkit_frames]
        failures = 0
        t0 = time.perf_counter()
        for p in dk_poses:
            box, angle, canvas = devkit_patch(p, grid)
            try:
                nmap.explorer.get_map_mask(box, angle, list(ROAD_LAYERS), canvas)
            except (AttributeError, TypeError):
                failures += 1
        dk_s = (time.perf_counter() - t0) / len(dk_poses)
        w, h = REAL_MAP_DIMS[name]
        real_mb = math.ceil(w / args.resolution) * math.ceil(h / args.resolution) / 1e6
        print(f"{name}: {raster}")
        print(f"  build {build_s:.2f} s, peak {peak / 2**20:.1f} MiB traced; at the real map's size "
              f"({w:.0f} x {h:.0f} m) the raster would hold {real_mb:.0f} MB")
        print(f"  crop {crop_s * 1e6:.0f} us/frame, crop_many {many_s * 1e6:.0f} us/frame; "
              f"devkit get_map_mask {dk_s * 1e3:.1f} ms/frame ({failures} of {len(dk_poses)} raised); "
              f"ratio devkit / crop = {dk_s / crop_s:.0f}x")
        t0 = time.perf_counter()
        graph = LaneGraph.from_nusc_map(nmap)
        lanes_build_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        rows = 0
        for p in poses:
            rows += int(graph.nearby(p)[1].any(axis=1).sum())
        lanes_s = (time.perf_counter() - t0) / len(poses)
        print(f"  lanes: {graph} built in {lanes_build_s:.2f} s; nearby {lanes_s * 1e3:.2f} ms/frame "
              f"({rows / len(poses):.1f} rows/frame)")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
