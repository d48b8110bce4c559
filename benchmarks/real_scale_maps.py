"""Real-scale synthetic maps against the small ones: map build, its memory, the per-frame lane
lookup and the whole `bivo preprocess`, side by side in one run.

    python benchmarks/real_scale_maps.py [--scenes 10] [--seed 0] [--workers 2] [--repeat 3]
        [--data DIR]

Makes two synthetic datasets with the same scenes and seed, `bivo synth --map-scale small` and
`--map-scale real` (under `--data DIR` when given, and kept there: a rerun with the same
scenes and seed skips the synthesis), then, `--repeat` times, the two scales alternating:

- in a fresh process per scale: the map build `bivo preprocess` does for every map its scenes
  use (the devkit's `NuScenesMap` load, `MapRaster` over the scenes' `map_region`, `LaneGraph`
  of the lanes their ego positions reach: `preprocess.map_context`), timed; its memory, from a
  second build under tracemalloc (the peak, and what stays: the raster and the lane graph that
  the forked workers share); and per frame, over every keyframe: the lane lookup
  (`LaneGraph.nearby` with the preprocess config's radius, rows and points), the road crop
  (`MapRaster.crop_many`) and `process_scene` (every per-frame stage, one core);
- the whole `bivo preprocess --workers N` as its own process: wall time per frame (this
  includes the one-off devkit and map loads, so on a small dataset it mostly measures them)
  and the peak RSS of its largest process.

Prints each figure for both scales (times: the best of the repeats, as the machine may be
loaded; the load average is printed before and after) and the ratio real / small. Per-frame
figures are checked against the target: at most 1.5 times the small maps'.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGET = 1.5
VERSION = "v1.0-trainval"


def load() -> str:
    a, b, c = os.getloadavg()
    return f"{a:.2f} {b:.2f} {c:.2f}"


def used_maps(root: Path) -> list[str]:
    """Map names of the logs the dataset's scenes belong to."""
    logs = {r["token"]: r["location"] for r in json.loads((root / VERSION / "log.json").read_text())}
    return sorted({logs[s["log_token"]] for s in json.loads((root / VERSION / "scene.json").read_text())})


def measure(root: Path) -> dict:
    """Map build, its memory and the per-frame costs, in this (fresh) process."""
    import tracemalloc

    import numpy as np

    from bivo.data import preprocess as P
    from bivo.data.config import PreprocessConfig
    from bivo.data.nusc import load_map

    cfg = PreprocessConfig()
    names = used_maps(root)
    out: dict = {"maps": names, "load_s": 0.0, "raster_s": 0.0, "lanes_s": 0.0, "lanes": 0, "map_lanes": 0,
                 "lane_points": 0,
                 "raster_mib": 0.0, "canvas_mib": 0.0, "json_mb": 0.0}
    jobs = P.load_scenes(root, VERSION, cfg)  # the scenes first: the rasters cover what they read

    def build(name: str, timed: bool):
        t0 = time.perf_counter()
        m = load_map(root, name)
        t1 = time.perf_counter()
        tm: dict = {}
        ctx = P.map_context(m, cfg, P.map_region([j for j in jobs if j.map_name == name], cfg), tm)
        if timed:
            out["load_s"] += t1 - t0
            out["raster_s"] += tm["raster_s"]
            out["lanes_s"] += tm["lanes_s"]
            out["lanes"] += len(ctx.lanes)
            out["map_lanes"] += len(m.lane) + len(m.lane_connector)
            out["lane_points"] += len(ctx.lanes._points)
            out["raster_mib"] += ctx.raster.nbytes / 2**20
            out["canvas_mib"] += math.prod(ctx.raster.map_canvas.shape) / 2**20
            out["json_mb"] += (root / "maps" / "expansion" / f"{name}.json").stat().st_size / 1e6
        return ctx

    contexts = {P._map_key(name, cfg): build(name, True) for name in names}
    out["build_s"] = out["load_s"] + out["raster_s"] + out["lanes_s"]
    tracemalloc.start()
    kept = [build(name, False) for name in names]
    gc.collect()  # the devkit's NuScenesMap is a reference cycle; bivo's prepare() collects it too
    current, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    del kept
    out["build_peak_mib"], out["build_kept_mib"] = peak / 2**20, current / 2**20

    P._MAPS.update(contexts)
    P.build_maps(root, jobs, cfg)  # finds the maps built (they hold the scenes' regions)
    frames = sum(j.n_frames for j in jobs)
    out["frames"] = frames
    poses = [(P._MAPS[P._map_key(j.map_name, cfg)], j.ego_pose) for j in jobs]
    best = {"lookup_ms": np.inf, "crop_ms": np.inf, "process_ms": np.inf}
    for _ in range(3):
        t0 = time.perf_counter()
        for ctx, ego in poses:
            for p in ego:
                ctx.lanes.nearby(p, radius_m=cfg.lanes_radius_m, n_lanes=cfg.lanes_max, n_points=cfg.lane_points,
                                 spacing_m=cfg.lane_spacing_m)
        best["lookup_ms"] = min(best["lookup_ms"], 1e3 * (time.perf_counter() - t0) / frames)
        t0 = time.perf_counter()
        for ctx, ego in poses:
            ctx.raster.crop_many(ego, cfg.ego_grid)
        best["crop_ms"] = min(best["crop_ms"], 1e3 * (time.perf_counter() - t0) / frames)
    for _ in range(2):
        t0 = time.perf_counter()
        for j in jobs:
            P.process_scene(j)
        best["process_ms"] = min(best["process_ms"], 1e3 * (time.perf_counter() - t0) / frames)
    out.update(best)
    return out


def run_child(root: Path) -> dict:
    r = subprocess.run([sys.executable, __file__, "--measure", str(root)], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"measuring {root} failed:\n{r.stderr[-3000:]}")
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def run_whole(root: Path, workers: int, out: Path) -> tuple[float, float]:
    """(wall s, peak RSS MiB) of `bivo preprocess` as its own process."""
    shutil.rmtree(out, ignore_errors=True)
    exe = str(Path(sys.executable).with_name("bivo"))
    t0 = time.perf_counter()
    p = subprocess.Popen([exe, "preprocess", "--dataroot", str(root), "--version", VERSION, "--out", str(out),
                          "--workers", str(workers), "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    err = p.stderr.read().decode() if p.stderr else ""
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"bivo preprocess of {root} failed:\n{err[-3000:]}")
    shutil.rmtree(out, ignore_errors=True)
    return wall, usage.ru_maxrss / 1024  # KiB on Linux


def dataset(base: Path, scale: str, scenes: int, seed: int, workers: int) -> Path:
    from bivo.synth.dataset import SynthConfig, synthesize

    root = base / scale
    cfg = SynthConfig(scenes=scenes, seed=seed, map_scale=scale)
    summary = root / "bivo_synth.json"
    # Compared as JSON (the file's lists against the config's tuples: never equal as Python).
    if summary.exists() and json.loads(summary.read_text())["config"] == json.loads(json.dumps(cfg.summary_config())):
        return root
    t0 = time.perf_counter()
    synthesize(root, cfg, overwrite=True, workers=workers, progress=False)
    print(f"bivo synth --map-scale {scale}: {scenes} scenes in {time.perf_counter() - t0:.1f} s -> {root}", flush=True)
    return root


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2, help="bivo synth and bivo preprocess processes")
    ap.add_argument("--repeat", type=int, default=3, help="measurements per scale, alternating (the best counts)")
    ap.add_argument("--data", type=Path, default=None, help="folder for the two datasets (kept; default: temporary)")
    ap.add_argument("--measure", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.measure is not None:
        print("RESULT " + json.dumps(measure(args.measure)))
        return
    tmp = Path(tempfile.mkdtemp(prefix="bivo-bench-maps-"))
    try:
        base = args.data or tmp
        roots = {s: dataset(base, s, args.scenes, args.seed, args.workers) for s in ("small", "real")}
        print(f"real-scale maps vs small maps: {args.scenes} scenes (seed {args.seed}), {args.workers} workers, "
              f"{os.cpu_count()} cores, {args.repeat} alternating runs; load average before: {load()}", flush=True)
        res: dict[str, list[dict]] = {"small": [], "real": []}
        for rep in range(args.repeat):
            for scale in (("small", "real") if rep % 2 == 0 else ("real", "small")):
                r = run_child(roots[scale])
                r["whole_s"], r["whole_rss_mib"] = run_whole(roots[scale], args.workers, tmp / "cache.zarr")
                r["whole_ms"] = 1e3 * r["whole_s"] / r["frames"]
                res[scale].append(r)
                print(f"  run {rep + 1} {scale}: map build {r['build_s']:.2f} s, lookup {r['lookup_ms']:.3f} "
                      f"ms/frame, process_scene {r['process_ms']:.2f} ms/frame, whole preprocess {r['whole_s']:.1f} s",
                      flush=True)
        print(f"load average after: {load()}")
        small, real = res["small"][-1], res["real"][-1]
        print(f"maps: {', '.join(real['maps'])}; frames: {real['frames']}")

        def best(scale: str, key: str) -> float:
            return min(r[key] for r in res[scale])

        rows = [  # (label, key, unit, how, per frame)
            ("map expansion JSON", "json_mb", "MB", "last", False),
            ("lanes + connectors in the maps", "map_lanes", "", "last", False),
            ("lanes + connectors in the graphs", "lanes", "", "last", False),
            ("lane points in the graphs (0.5 m)", "lane_points", "", "last", False),
            ("road raster (the scenes' part)", "raster_mib", "MiB", "last", False),
            ("road raster if whole (map canvas)", "canvas_mib", "MiB", "last", False),
            ("map build: devkit NuScenesMap", "load_s", "s", "best", False),
            ("map build: MapRaster", "raster_s", "s", "best", False),
            ("map build: LaneGraph", "lanes_s", "s", "best", False),
            ("map build: total", "build_s", "s", "best", False),
            ("map build memory: peak (tracemalloc)", "build_peak_mib", "MiB", "last", False),
            ("map build memory: kept (raster + lanes)", "build_kept_mib", "MiB", "last", False),
            ("per frame: lane lookup", "lookup_ms", "ms", "best", True),
            ("per frame: road crop", "crop_ms", "ms", "best", True),
            ("per frame: process_scene (all stages)", "process_ms", "ms", "best", True),
            ("whole bivo preprocess", "whole_s", "s", "best", False),
            ("whole bivo preprocess per frame", "whole_ms", "ms", "best", True),
            ("whole bivo preprocess: peak RSS", "whole_rss_mib", "MiB", "last", False),
        ]
        print(f"\n{'figure':<42}{'small':>12}{'real':>12}{'real/small':>12}")
        for label, key, unit, how, per_frame in rows:
            a, b = (best(s, key) for s in ("small", "real")) if how == "best" else (small[key], real[key])
            ratio = b / a if a else float("inf")
            fmt = (lambda v: f"{v:,.0f}") if unit == "" else (lambda v: f"{v:.3f}" if v < 10 else f"{v:.1f}")
            flag = (" ok" if ratio <= TARGET else f" over {TARGET}x") if per_frame else ""
            print(f"{label:<42}{fmt(a) + ' ' + unit:>12}{fmt(b) + ' ' + unit:>12}{ratio:>11.2f}x{flag}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
