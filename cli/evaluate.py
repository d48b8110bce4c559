"""`bivo evaluate driver-sensor | elbo`: evaluation tables and figures."""

from __future__ import annotations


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
    el.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    el.add_argument("--epochs", type=int, default=5, help="training epochs per model and seed (paper: 5)")
    el.add_argument("--split", default="test", choices=["val", "test"], help="split of the test column")
    el.add_argument("--quiet", action="store_true")
    el.set_defaults(run=run_elbo)


def run_driver_sensor(args) -> int:
    from bivo.models.eval_driver_sensor import evaluate_driver_sensor, format_table

    res = evaluate_driver_sensor(args.cache, args.out, split=args.split, split_policy=args.split_policy)
    print(format_table(res))
    print("wrote " + ", ".join(res["files"]))
    return 0


def run_elbo(args) -> int:
    from bivo.models.eval_elbo import evaluate_elbo, format_table

    res = evaluate_elbo(args.cache, args.out, seeds=tuple(args.seeds), max_epochs=args.epochs,
                        progress=not args.quiet, eval_split=args.split)
    print(format_table(res))
    print("wrote " + ", ".join(res["files"]))
    return 0
