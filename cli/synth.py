"""`bivo synth`: write a synthetic dataset in the nuScenes on-disk format."""

from __future__ import annotations

import argparse
import json
import time

from bivo.synth.scales import DEFAULT_MAP_SCALE, MAP_SCALES


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def add_parser(sub) -> None:
    p = sub.add_parser("synth", help="write a synthetic nuScenes-format dataset",
                       description="Write a synthetic dataset in the exact nuScenes on-disk format "
                                   "(tables, map expansion, prediction split) that the devkit loads.")
    p.add_argument("--out", required=True, help="dataset root to create (the devkit's dataroot)")
    p.add_argument("--scenes", type=positive_int, default=10,
                   help="number of scenes (1-850 for v1.0-trainval, 1-10 for v1.0-mini; default 10)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--version", default="v1.0-trainval",
                   help="v1.0-trainval (default), v1.0-mini or v1.0-test: which official scene names to use")
    p.add_argument("--map-scale", choices=MAP_SCALES, default=DEFAULT_MAP_SCALE,
                   help=f"small: one arterial with six sites per map (default: {DEFAULT_MAP_SCALE}); "
                        "real: a street grid of the real map's size and about its layer counts "
                        "(boston-seaport ~3 x 2 km, ~1,200 lanes), scenes at six sites on it")
    p.add_argument("--scenario", action="append", default=[], metavar="NAME=VALUE",
                   help="override a ScenarioConfig field (repeatable; tuples as LO,HI), e.g. "
                        "--scenario hazard_fraction=0.5; the fields are listed in docs/synthetic-data.md")
    p.add_argument("--workers", type=positive_int, default=None, help="processes (default: all cores)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing non-empty --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args) -> int:
    # Imported here: `bivo --help` and the other commands need no devkit.
    from bivo.synth.dataset import SynthConfig, synthesize
    from bivo.synth.scenarios import scenario_config

    t0 = time.perf_counter()
    scenario = scenario_config(args.scenario)  # before anything is written
    cfg = SynthConfig(scenes=args.scenes, seed=args.seed, version=args.version, map_scale=args.map_scale,
                      scenario=scenario)
    summary = synthesize(args.out, cfg, overwrite=args.overwrite, workers=args.workers, progress=not args.quiet)
    shown = {k: v for k, v in summary.items() if k != "config"}
    print(json.dumps(shown, indent=2))
    print(f"wrote {args.out} ({summary['scenes']} scenes, {summary['samples']} samples, "
          f"{summary['annotations']} annotations) in {time.perf_counter() - t0:.1f} s")
    return 0
