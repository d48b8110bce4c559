"""`bivo demo`: the pipeline end to end on a synthetic dataset."""

from __future__ import annotations

import time
from pathlib import Path

from bivo.data.synth.dataset import SynthConfig, synthesize

from .synth import positive_int


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="run the pipeline on a synthetic dataset",
                       description="Synthesize a nuScenes-format dataset and run every pipeline stage on it.")
    p.add_argument("--out", default="runs/demo", help="folder for everything the demo makes (default runs/demo)")
    p.add_argument("--scenes", type=positive_int, default=24, help="synthetic scenes (default 24)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fresh", action="store_true", help="redo every stage instead of reusing finished ones")
    p.set_defaults(run=run)


def run(args) -> int:
    out = Path(args.out)
    dataroot = out / "nuscenes"
    t0 = time.perf_counter()
    print(f"[1/1] synthesize {args.scenes} scenes -> {dataroot}")
    if args.fresh or not (dataroot / "bivo_synth.json").exists():
        summary = synthesize(dataroot, SynthConfig(scenes=args.scenes, seed=args.seed), overwrite=True)
        print(f"      {summary['samples']} samples, {summary['annotations']} annotations, "
              f"{summary['critical_scenes']} critical scenes, splits {summary['splits']}")
    else:
        print("      reusing the finished dataset (pass --fresh to redo it)")
    print(f"demo finished in {time.perf_counter() - t0:.1f} s; dataset at {dataroot}")
    return 0
