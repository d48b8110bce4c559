"""`bivo evaluate driver-sensor | elbo | plan`: evaluation tables and figures."""

from __future__ import annotations

from .synth import positive_int


def add_parser(sub) -> None:
    p = sub.add_parser("evaluate", help="evaluation tables and figures",
                       description="Evaluate a stage of the pipeline; each writes JSON, CSV and PNG files.")
    ev = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    ds = ev.add_parser("driver-sensor", help="fused M_ego vs base rate and raw observation on occluded cells")
    ds.add_argument("--cache", required=True, help="a cache with fused/ego_ogm (bivo fuse)")
    ds.add_argument("--out", default="runs/evaluate", help="folder for driver_sensor.{json,csv,png}")
    ds.add_argument("--split", default="test", choices=["train", "val", "test"])
    ds.add_argument("--split-policy", default="official", choices=["official", "holdout"])
    ds.set_defaults(run=run_driver_sensor)
    el = ev.add_parser("elbo", help="Table I: train/test -ELBO of BiVO, Trajectory CVAE and Simple CVAE over seeds")
    el.add_argument("--cache", required=True, help="a cache with fused/ego_ogm (bivo fuse)")
    el.add_argument("--out", default="runs/evaluate", help="folder for elbo.{json,csv,png} and the checkpoints")
    el.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2],
                    help="independent trainings per model (default 0 1 2), trained together as one ensemble")
    el.add_argument("--epochs", type=int, default=5, help="training epochs per model and seed (paper: 5)")
    el.add_argument("--lr", type=float, default=None,
                    help="Adam learning rate (default 1e-3, bivo.evaluation.elbo.DEFAULT_LR; the paper's 3e-4 "
                    "needs about 3x the epochs)")
    el.add_argument("--lr-schedule", default="constant", choices=["constant", "cosine"],
                    help="constant (the paper's Adam) or cosine (annealed to 0 over the training, per step)")
    el.add_argument("--motion-map", nargs="+", default=None, choices=["observed", "full"],
                    help="what of the map the motion level reads: observed (the ego's own observation in it) or "
                    "full (the whole map, as the start does); default bivo.evaluation.elbo.DEFAULT_MOTION_MAP. "
                    "With two, every model uses the first and BiVO gets a row for the second too")
    el.add_argument("--split", default="test", choices=["val", "test"], help="split of the test column")
    el.add_argument("--workers", type=positive_int, default=1,
                    help="train the (model, seed) pairs in this many processes, one torch thread each "
                    "(default 1: one process, the seeds of a model as one ensemble; 2 on a 2-core machine is "
                    "faster, with numbers equal to the last digits, docs/models.md)")
    el.add_argument("--quiet", action="store_true")
    el.set_defaults(run=run_elbo)
    pl = ev.add_parser("plan", help="Table II: hindsight cost of the planners in open and closed loop")
    pl.add_argument("--cache", required=True, help="the cache (with fused/ego_ogm for the DriverSensor baseline)")
    pl.add_argument("--artifacts", required=True,
                    help="folder with generator/ and traj-cvae/ from bivo export (one training), or with one such "
                    "set per training in seed<S>/ subfolders (each seed's BiVO and Trajectory CVAE plan as rows of "
                    "their own, then a summary over seeds with paired 95 %% intervals)")
    pl.add_argument("--out", default="runs/evaluate/plan", help="folder for plan_results.{json,csv} and figures")
    pl.add_argument("--split", default="test", choices=["train", "val", "test", "all"])
    pl.add_argument("--samples", type=int, default=1000, help="generator samples per frame (paper: up to 1000)")
    pl.add_argument("--pi-e", nargs="+", default=None, choices=["count", "generator", "any"],
                    help="how pi_e (the weight the samples share) is estimated on the training split: count "
                    "(expected occluded road users per frame), generator (the probability that a frame hides one: "
                    "the paper's existence prior) or any; the first is every sampled method's, each further one "
                    "adds BiVO rows with it (default: bivo.evaluation.estimators.DEFAULT_PI_E_DEFINITION)")
    pl.add_argument("--no-upper-bound", action="store_true",
                    help="leave out the extra row planning with the true occluded road users as samples")
    pl.add_argument("--no-gap-by-class", action="store_true",
                    help="skip the decomposition of the Agnostic-to-Oracle gap in critical scenes by agent class")
    pl.add_argument("--quiet", action="store_true", help="no progress lines (on stderr)")
    pl.set_defaults(run=run_plan)


def run_driver_sensor(args) -> int:
    from bivo.evaluation.driver_sensor import evaluate_driver_sensor, format_table

    res = evaluate_driver_sensor(args.cache, args.out, split=args.split, split_policy=args.split_policy)
    print(format_table(res))
    print("wrote " + ", ".join(res["files"]))
    return 0


def run_elbo(args) -> int:
    from bivo.evaluation.elbo import DEFAULT_LR, DEFAULT_MOTION_MAP, evaluate_elbo, format_table

    res = evaluate_elbo(args.cache, args.out, seeds=tuple(args.seeds), max_epochs=args.epochs,
                        progress=not args.quiet, eval_split=args.split,
                        lr=DEFAULT_LR if args.lr is None else args.lr, lr_schedule=args.lr_schedule,
                        motion_maps=tuple(args.motion_map or (DEFAULT_MOTION_MAP,)), workers=args.workers)
    print(format_table(res))
    print("wrote " + ", ".join(res["files"]))
    return 0


def run_plan(args) -> int:
    import json
    from pathlib import Path

    from bivo.data.jsonable import jsonable
    from bivo.data.paths import write_text_atomic
    from bivo.evaluation.method_set import plan_methods
    from bivo.evaluation.protocol import format_seed_summary, seed_summary
    from bivo.evaluation.report import format_table
    from bivo.evaluation.table2 import evaluate

    methods = plan_methods(args.cache, args.artifacts, args.samples, args.pi_e, not args.no_upper_bound)
    res = evaluate(args.cache, methods, args.out, split=args.split, progress=not args.quiet,
                   gap_by_class=not args.no_gap_by_class)
    print(format_table(res))
    summary = seed_summary(res)
    write_text_atomic(Path(args.out) / "plan_seeds.json", json.dumps(jsonable(summary), indent=2))
    print()
    print(format_seed_summary(summary))
    gap = res.get("gap_by_class") or {}
    if gap.get("classes"):
        print("gap to the Oracle in critical scenes closed by perfect samples of: " + ", ".join(
            f"{name} {100 * (row['share'] or 0):.0f}%" for name, row in gap["classes"].items()))
    print(f"wrote {args.out}/plan_results.json, plan_results.csv, plan_seeds.json and figures/")
    return 0
