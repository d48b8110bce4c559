"""`bivo preprocess`: nuScenes -> occlusion-aware Zarr cache."""

from __future__ import annotations

import os
import time

from bivo.data.cache.schema import SCHEMA_VERSION
from bivo.data.config import PreprocessConfig
from bivo.data.preprocess import preprocess

from .synth import positive_int


def add_parser(sub) -> None:
    p = sub.add_parser("preprocess", help="convert nuScenes into an occlusion-aware Zarr cache",
                       description="Read nuScenes with the official devkit and write the BiVO cache "
                                   f"(schema {SCHEMA_VERSION}; see docs/cache-format.md).")
    p.add_argument("--dataroot", required=True, help="nuScenes root (holds <version>/ and maps/)")
    p.add_argument("--version", default="v1.0-trainval", help="table folder, e.g. v1.0-trainval, v1.0-mini")
    p.add_argument("--out", required=True, help="cache to create, e.g. cache/v1.0-trainval.zarr")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--split", default=None,
                       help="only scenes of this official split (train, val, mini_train, ...; default all)")
    which.add_argument("--scenes", default=None, metavar="FILE", help="only the scene names listed in FILE")
    p.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1,
                   help="processes (default: all cores)")
    p.add_argument("--config", default=None, help="YAML of preprocessing options (see docs/preprocessing.md)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing cache")
    p.add_argument("--quiet", action="store_true", help="no progress bars, no announcement of the devkit load")
    p.set_defaults(run=run)


def run(args) -> int:
    t0 = time.perf_counter()
    cfg = PreprocessConfig.from_yaml(args.config) if args.config else PreprocessConfig()
    out = preprocess(args.dataroot, args.version, args.out, cfg=cfg, split=args.split, scenes_file=args.scenes,
                     workers=args.workers, overwrite=args.overwrite, progress=not args.quiet)
    print(f"wrote {out} in {time.perf_counter() - t0:.1f} s (inspect it with: bivo cache info {out})")
    return 0
