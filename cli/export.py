"""`bivo export`: a checkpoint as a self-contained artifact that `bivo.plan` loads with torch alone."""

from __future__ import annotations

import json
import sys


def add_parser(sub) -> None:
    p = sub.add_parser("export", help="write a checkpoint as a torch.export artifact (model.pt2 + model.json)",
                       description="Trace a trained model's inference network with torch.export (dynamic batch) "
                                   "and write it with a JSON of its inputs, outputs and cache geometry, so that "
                                   "bivo.plan can load it without Lightning.")
    p.add_argument("--checkpoint", required=True, help="a Lightning checkpoint (.ckpt) from bivo fit")
    p.add_argument("--out", required=True, help="artifact folder to write, e.g. artifacts/driver-sensor")
    p.add_argument("--cache", default=None,
                   help="the cache whose geometry to record (default: the cache the checkpoint was trained on, "
                        "if it still opens)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing artifact folder")
    p.set_defaults(run=run)


def run(args) -> int:
    from bivo.models.export import META_FILE, PROGRAM_FILE, export_checkpoint

    out = export_checkpoint(args.checkpoint, args.out, cache=args.cache, overwrite=args.overwrite)
    meta = json.loads((out / META_FILE).read_text())
    if meta["cache"] is None:
        print(f"bivo export: note: no cache found, {out / META_FILE} records no grid geometry; pass --cache",
              file=sys.stderr)
    print(json.dumps({
        "out": str(out),
        "files": {name: (out / name).stat().st_size for name in (PROGRAM_FILE, META_FILE)},
        "kind": meta["kind"],
        "checkpoint_sha256": meta["checkpoint"]["sha256"],
        "cache": None if meta["cache"] is None else meta["cache"]["location"],
        "inputs": {i["name"]: i["shape"] for i in meta["inputs"]},
        "outputs": {o["name"]: o["shape"] for o in meta["outputs"]},
    }))
    return 0
