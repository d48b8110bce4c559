"""`bivo demo`: the whole method on a synthetic nuScenes-format dataset, stage by stage
(`bivo.demo`). The defaults fit in about ten minutes on two cores; `--scenes` and the epochs
trade time for quality."""

from __future__ import annotations

from bivo.demo import VERSION, DemoConfig, check_scenes, test_scenes  # noqa: F401 - test_scenes for callers

from .known_warnings import quiet_known_warnings
from .synth import positive_int

_D = DemoConfig()


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="run the whole pipeline on a synthetic dataset",
                       description="Synthesize a nuScenes-format dataset and run every pipeline stage on it, "
                                   "printing the tables and the paths of the figures and artifacts.")
    p.add_argument("--out", default=_D.out, help=f"folder for everything the demo makes (default {_D.out})")
    p.add_argument("--scenes", type=positive_int, default=_D.scenes, help=f"synthetic scenes (default {_D.scenes})")
    p.add_argument("--seed", type=int, default=_D.seed)
    p.add_argument("--ds-epochs", type=positive_int, default=_D.ds_epochs,
                   help=f"DriverSensor epochs (default {_D.ds_epochs})")
    p.add_argument("--gen-epochs", type=positive_int, default=_D.gen_epochs,
                   help=f"generator epochs per model and seed ({_D.gen_epochs})")
    p.add_argument("--seeds", type=int, nargs="+", default=_D.seeds, help="generator seeds for Table I")
    p.add_argument("--motion-map", nargs="+", default=_D.motion_map, choices=["observed", "full"],
                   help="the motion level's map(s) in Table I (the first is every model's; BiVO gets a row per "
                   "further one; default: both, as issue 14 reports them)")
    p.add_argument("--samples", type=positive_int, default=_D.samples,
                   help="generator samples per frame when planning")
    p.add_argument("--workers", type=positive_int, default=_D.workers,
                   help="processes for preprocessing and the Table I trainings (default 2: the two cores)")
    p.add_argument("--fresh", action="store_true", help="redo every stage instead of reusing finished ones")
    p.set_defaults(run=run)


def run(args) -> int:
    from bivo.demo import run_demo

    check_scenes(args.scenes, VERSION)  # before anything is written
    cfg = DemoConfig(out=args.out, scenes=args.scenes, seed=args.seed, ds_epochs=args.ds_epochs,
                     gen_epochs=args.gen_epochs, seeds=list(args.seeds), motion_map=list(args.motion_map),
                     samples=args.samples, workers=args.workers, fresh=args.fresh)
    with quiet_known_warnings():  # Lightning's, as in bivo fit (cli/known_warnings.py)
        run_demo(cfg)
    return 0
