"""Preprocessing throughput: frames per second overall and per stage, peak memory, cache size.

    python benchmarks/preprocess.py --dataroot DIR [--version v1.0-trainval] [--workers 2]
                                    [--stage-scenes 40] [--out /tmp/bench.zarr]

Without --dataroot, a 100-scene synthetic dataset is made first (`bivo synth`); the issue's
target is measured on a trainval-sized one (`bivo synth --scenes 850`).

Stages: devkit load (tables + scene inputs), map build (rasters + lane graphs, once per map),
then per frame: agent states, occlusion (footprints + line of sight), rasters (road crop +
lanes), drivers (DriverSensor samples) — these four measured in-process on the first
`--stage-scenes` scenes — and writing (staging + assembly), the rest of the full run.
"""

from __future__ import annotations

import argparse
import resource
import shutil
import tempfile
import time
from pathlib import Path

from bivo.data import preprocess as P
from bivo.data.cache import build as build_mod
from bivo.data.cache import build_cache, open_cache
from bivo.data.config import PreprocessConfig


def _mib(kb: int) -> float:
    return kb / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataroot")
    ap.add_argument("--version", default="v1.0-trainval")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--stage-scenes", type=int, default=40)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bivo-bench-"))
    dataroot = args.dataroot
    if dataroot is None:
        from bivo.data.synth.dataset import SynthConfig, synthesize

        dataroot = tmp / "synth"
        synthesize(dataroot, SynthConfig(scenes=100), progress=False)
    out = Path(args.out) if args.out else tmp / "bench.zarr"
    if out.exists():
        shutil.rmtree(out)
    cfg = PreprocessConfig()

    times: dict[str, float] = {}
    t0 = time.perf_counter()
    jobs, attrs = P.prepare(dataroot, args.version, cfg, timings=times)
    n_frames = sum(j.n_frames for j in jobs)

    # Per-stage breakdown, in this process, on the first scenes.
    st = P.StageTimes()
    sub = jobs[: args.stage_scenes]
    ts = time.perf_counter()
    for j in sub:
        P.process_scene(j, timings=st)
    stage_wall = time.perf_counter() - ts
    sub_frames = sum(j.n_frames for j in sub)

    # The full run with the process pool; assembly timed separately.
    assemble = {"s": 0.0}
    orig = build_mod._assemble

    def timed(*a, **kw):
        t = time.perf_counter()
        try:
            return orig(*a, **kw)
        finally:
            assemble["s"] += time.perf_counter() - t

    build_mod._assemble = timed
    tb = time.perf_counter()
    build_cache(out, jobs, P.process_scene, attrs=attrs, config=cfg.to_dict(), workers=args.workers,
                overwrite=False, progress=True, start_method="fork")
    build_s = time.perf_counter() - tb
    total_s = time.perf_counter() - t0
    build_mod._assemble = orig

    c = open_cache(out)
    size = sum(p.stat().st_size for p in Path(out).rglob("*") if p.is_file())
    peak_self = _mib(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    peak_child = _mib(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)

    print(f"\npreprocess benchmark: {len(jobs)} scenes, {n_frames} frames, {args.workers} workers")
    print(f"{'stage':<28}{'seconds':>10}{'frames/s':>12}{'share':>8}")
    per_frame = {"agent states": st.states, "occlusion": st.occlusion, "rasters + lanes": st.rasters,
                 "drivers": st.drivers}
    compute = sum(per_frame.values())
    print(f"{'devkit load':<28}{times['devkit_load_s']:>10.1f}{n_frames / times['devkit_load_s']:>12.0f}{'':>8}")
    print(f"{'map build (once per map)':<28}{times['map_build_s']:>10.1f}{'':>12}{'':>8}")
    for name, s in per_frame.items():
        print(f"{name + f' ({sub_frames} fr)':<28}{s:>10.2f}{sub_frames / max(s, 1e-9):>12.0f}"
              f"{s / compute:>8.0%}")
    print(f"{'(all four, one process)':<28}{stage_wall:>10.2f}{sub_frames / stage_wall:>12.0f}")
    print(f"{'writing: assembly':<28}{assemble['s']:>10.1f}{n_frames / max(assemble['s'], 1e-9):>12.0f}")
    print(f"{'build (pool + stage + assemble)':<28}{build_s:>10.1f}{n_frames / build_s:>12.0f}")
    print(f"{'total':<28}{total_s:>10.1f}{n_frames / total_s:>12.0f}")
    print(f"peak memory: parent {peak_self:.0f} MiB, largest worker {peak_child:.0f} MiB")
    print(f"cache: {size / 2**20:.1f} MiB on disk, {size / n_frames / 1024:.1f} KiB per frame; "
          f"{c.n_agents} agents, {c.n_occluded} occluded, {c.n_drivers} driver samples")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
