"""`bivo evaluate driver-sensor`: evaluation tables and figures."""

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


def run_driver_sensor(args) -> int:
    from bivo.models.eval_driver_sensor import evaluate_driver_sensor, format_table

    res = evaluate_driver_sensor(args.cache, args.out, split=args.split, split_policy=args.split_policy)
    print(format_table(res))
    print("wrote " + ", ".join(res["files"]))
    return 0
