"""`bivo fuse`: DriverSensor outputs fused into M_ego for every frame of a cache."""

from __future__ import annotations

import json


def add_parser(sub) -> None:
    p = sub.add_parser("fuse", help="write fused/ego_ogm (M_ego) into a cache from a DriverSensor checkpoint",
                       description="Predict every driver sample's occupancy with a DriverSensor checkpoint and "
                                   "fuse them per frame (Dempster-Shafer) into fused/ego_ogm.")
    p.add_argument("--cache", required=True, help="a local cache made by bivo preprocess")
    p.add_argument("--checkpoint", required=True, help="a DriverSensor checkpoint (.ckpt) from bivo fit")
    p.add_argument("--evidence", type=float, default=None,
                   help="mass a driver's prediction carries (default: FusionConfig.evidence, 0.95; the rest is "
                        "ignorance)")
    p.add_argument("--driver-rate", type=float, default=None,
                   help="the DriverSensor's mean P(occupied) r (default: estimated on the training split; set it "
                        "to reuse another cache's fusion, e.g. the one the generators were trained on)")
    p.add_argument("--cell-rate", type=float, default=None,
                   help="prior P(occupied) of an ego-occluded cell inside a driver grid (default: the training "
                        "split's rate)")
    p.add_argument("--overwrite", action="store_true", help="replace fused/ from another checkpoint")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)


def run(args) -> int:
    from bivo.errors import BivoError

    # Checked before torch loads (2 s): a bad value fails at once.
    if args.evidence is not None and not 0.0 < args.evidence <= 1.0:
        raise BivoError(f"--evidence must be in (0, 1], got {args.evidence}")
    for flag, v in (("--driver-rate", args.driver_rate), ("--cell-rate", args.cell_rate)):
        if v is not None and not 0.0 < v < 1.0:
            raise BivoError(f"{flag} must be in (0, 1), got {v}")
    from bivo.models.fused_cache import fuse_cache
    from bivo.models.fusion import FusionConfig

    if args.evidence is None:
        args.evidence = FusionConfig().evidence
    cfg = FusionConfig(evidence=args.evidence, driver_rate=args.driver_rate, cell_rate=args.cell_rate)
    attrs = fuse_cache(args.cache, args.checkpoint, cfg, overwrite=args.overwrite, progress=not args.quiet)
    print(json.dumps({k: attrs[k] for k in ("checkpoint_name", "checkpoint_sha256", "fusion", "complete")}))
    return 0
