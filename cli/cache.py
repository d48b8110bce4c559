"""`bivo cache info PATH` and `bivo cache verify PATH`: inspect and check a cache."""

from __future__ import annotations

import argparse
import json
from collections import Counter

from bivo.data.cache import open_cache, verify_cache
from bivo.data.cache.schema import GROUP_DIMS


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("cache", help="inspect or verify a preprocessed cache")
    sub = parser.add_subparsers(dest="cache_command", metavar="ACTION", required=True)
    info = sub.add_parser("info", help="counts, splits, sizes on disk, grids and config of a cache")
    info.add_argument("path", metavar="PATH", help="cache folder or fsspec URL")
    verify = sub.add_parser(
        "verify", help="read every chunk and check the index structure (exit 1 on faults)"
    )
    verify.add_argument("path", metavar="PATH", help="cache folder or fsspec URL")
    verify.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(run=run)


def human_bytes(n: float) -> str:
    """1536 -> '1.5 KiB'."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


def _grid_line(attrs: dict) -> str:
    h, w = attrs["shape"]
    line = f"{h} x {w} cells of {attrs['resolution_m']} m"
    ext = attrs.get("extent")
    if ext:
        line += f", x [{ext['x_min']}, {ext['x_max']}) m, y [{ext['y_min']}, {ext['y_max']}) m"
    return line


def _info(path: str) -> int:
    cache = open_cache(path)
    a = cache.attrs
    splits = Counter(cache.scene_splits.tolist())
    split_text = ", ".join(f"{s} {n}" for s, n in sorted(splits.items()))
    rows = [
        ("cache", f"{cache.location} (schema {a['schema_version']}, bivo {a.get('bivo_version')})"),
        ("scenes", f"{cache.n_scenes} ({split_text})"),
        ("frames", str(cache.n_frames)),
        ("agents", str(cache.n_agents)),
        ("instances", str(cache.n_instances)),
        ("occluded trajectories", str(cache.n_occluded)),
        ("driver samples", str(cache.n_drivers)),
    ]
    width = max(len(k) for k, _ in rows) + 2
    lines = [f"{k:<{width}}{v}" for k, v in rows]

    lines.append("size on disk (stored / raw):")
    groups = [*GROUP_DIMS, *(["fused"] if cache.fused is not None else [])]
    total = 0
    for g in groups:
        arrays = list(cache.root[g].arrays())
        stored = sum(arr.nbytes_stored() for _, arr in arrays)
        raw = sum(arr.nbytes for _, arr in arrays)
        total += stored
        lines.append(f"  {g:<{width - 2}}{stored} bytes ({human_bytes(stored)}) / {human_bytes(raw)}")
    per_frame = total / max(cache.n_frames, 1)
    lines.append(
        f"  {'total':<{width - 2}}{total} bytes ({human_bytes(total)}), {human_bytes(per_frame)} per frame"
    )

    lines += [
        f"{'ego grid':<{width}}{_grid_line(a['ego_grid'])}",
        f"{'driver grid':<{width}}{_grid_line(a['driver_grid'])}",
        f"{'road channels':<{width}}{', '.join(a['road_channels'])}",
        f"{'state fields':<{width}}{', '.join(a['state_fields'])}",
        f"{'time':<{width}}dt {a['dt_s']} s, {a['past_steps']} past steps, {a['future_steps']} future steps",
        f"{'categories':<{width}}{', '.join(a['category_names'])}",
        f"{'source':<{width}}{json.dumps(a.get('source'), sort_keys=True)}",
        f"{'config hash':<{width}}{a['config_hash']}",
        "config:",
        json.dumps(a["config"], indent=2, sort_keys=True),
    ]
    print("\n".join(lines))
    return 0


def _verify(path: str, progress: bool = True) -> int:
    report = verify_cache(path, progress=progress)
    print(report.format())
    return 0 if report.ok else 1


def run(args: argparse.Namespace) -> int:
    if args.cache_command == "info":
        return _info(args.path)
    return _verify(args.path, progress=not args.quiet)
