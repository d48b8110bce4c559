"""Read a whole cache back and check it against the schema.

`verify_cache` compares each group's and array's own metadata with the root's consolidated
copy, lists missing chunks, decodes every chunk of every array (the crc32c codec checks each
chunk on decode), then checks the index structure: CSR intervals, cross-table pointers, code
values and counts. The pure checks (`index_faults`, `value_faults`) are also what the builder runs
on each scene before staging it, so a bad scene fails early, by name.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from tqdm import tqdm

from bivo.errors import BivoError

from .integrity import metadata_faults, missing_chunks, stored_keys
from .schema import (
    ARRAYS,
    COUNT_ATTRS,
    INDEX_ARRAYS,
    LATER_GROUPS,
    SCHEMA_VERSION,
    SPECS,
    ArraySpec,
    count_attr,
    sizes_from_attrs,
)

# Chunks along dim 0 decoded per read call: one call lets zarr fetch and decode them
# concurrently; on an error the span is re-read chunk by chunk to name the bad one.
_SPAN_CHUNKS = 16
_MAX_LISTED = 5


@dataclass
class VerifyReport:
    """Outcome of `verify_cache`: `faults` is empty when the cache is sound."""

    path: str
    faults: list[str] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.faults

    def format(self) -> str:
        """Human-readable report: summary lines, then one line per fault."""
        s = self.summary
        lines = [
            f"cache {self.path}: schema {s.get('schema_version')}, {s.get('arrays', 0)} arrays, "
            f"{s.get('chunks', 0)} chunks read, {s.get('bytes_decoded', 0)} bytes decoded",
        ]
        counts = s.get("counts", {})
        if counts:
            lines.append("  " + ", ".join(f"{k} {v}" for k, v in counts.items()))
        if self.faults:
            lines.append(f"{len(self.faults)} fault(s):")
            lines += [f"  - {f}" for f in self.faults]
        else:
            lines.append("OK: no faults")
        return "\n".join(lines)


def _first(idx: np.ndarray) -> str:
    shown = ", ".join(str(int(i)) for i in idx[:_MAX_LISTED])
    return shown + (", ..." if len(idx) > _MAX_LISTED else "")


def csr_faults(name: str, start: np.ndarray, stop: np.ndarray, n_target: int) -> list[str]:
    """Faults of one CSR interval pair: `[start[i], stop[i])` must tile `[0, n_target)` in order."""
    if len(start) != len(stop):
        return [f"{name}: start and stop lengths differ ({len(start)} vs {len(stop)})"]
    if len(start) == 0:
        return [] if n_target == 0 else [f"{name}: no rows, but the target has {n_target} rows"]
    faults = []
    if start[0] != 0:
        faults.append(f"{name}: first start is {int(start[0])}, expected 0")
    if stop[-1] != n_target:
        faults.append(f"{name}: last stop is {int(stop[-1])}, expected {n_target} (target rows)")
    bad = np.flatnonzero(start > stop)
    if len(bad):
        faults.append(f"{name}: start > stop at rows {_first(bad)}")
    gap = np.flatnonzero(start[1:] != stop[:-1])
    if len(gap):
        faults.append(f"{name}: not contiguous (start[i+1] != stop[i]) at rows {_first(gap)}")
    return faults


def _owner(start: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """Row -> owning interval, for intervals already known to tile their target."""
    return np.repeat(np.arange(len(start), dtype=np.int64), (stop - start).astype(np.int64))


def _in_range(name: str, values: np.ndarray, n: int, target: str) -> list[str]:
    bad = np.flatnonzero((values < 0) | (values >= n))
    return [f"{name}: values outside [0, {n}) of {target} at rows {_first(bad)}"] if len(bad) else []


#: Group -> the array of `index_faults`' input whose length is the group's row count.
_ROW_COUNT_ARRAYS: tuple[tuple[str, str], ...] = (
    ("scenes", "scenes/frame_start"),
    ("frames", "frames/agent_start"),
    ("instances", "instances/token"),
    ("agents", "agents/frame"),
    ("occluded", "occluded/agent"),
    ("drivers", "drivers/agent"),
)

#: The CSR interval pairs: (name in faults, target group, start array, stop array).
_CSR_PAIRS: tuple[tuple[str, str, str, str], ...] = (
    ("scenes/frame_start..frame_stop", "frames", "scenes/frame_start", "scenes/frame_stop"),
    ("frames/agent_start..agent_stop", "agents", "frames/agent_start", "frames/agent_stop"),
    ("frames/occluded_start..occluded_stop", "occluded", "frames/occluded_start", "frames/occluded_stop"),
    ("frames/driver_start..driver_stop", "drivers", "frames/driver_start", "frames/driver_stop"),
)


def index_faults(arr: Mapping[str, np.ndarray], n_categories: int | None = None) -> list[str]:
    """Check the index structure of a cache (or of one scene, with local indices).

    `arr` maps "group/array" to the (small) index arrays: scenes/frame_start/stop,
    frames/scene, timestamp_us and the CSR bounds, agents/frame, instance, category and
    occluded, occluded/agent, drivers/agent and drivers/frame; `instances/token` (any array
    of the instances table) gives the instance count.
    """
    n = {g: len(arr[p]) for g, p in _ROW_COUNT_ARRAYS}
    faults: list[str] = []
    csr_ok: dict[str, bool] = {}
    for name, target, start, stop in _CSR_PAIRS:
        f = csr_faults(name, arr[start], arr[stop], n[target])
        csr_ok[target] = not f
        faults += f
    if csr_ok["frames"]:
        faults += _frame_faults(arr)
    faults += _agent_faults(arr, n, csr_ok["agents"], n_categories)
    faults += _occluded_faults(arr, n, csr_ok["occluded"])
    faults += _driver_faults(arr, n, csr_ok["drivers"])
    return faults


def _frame_faults(arr: Mapping[str, np.ndarray]) -> list[str]:
    """frames/scene against the scenes' CSR intervals (known to tile the frames); timestamps increasing per scene."""
    faults: list[str] = []
    scene_of = _owner(arr["scenes/frame_start"], arr["scenes/frame_stop"])
    bad = np.flatnonzero(arr["frames/scene"] != scene_of)
    if len(bad):
        faults.append(
            f"frames/scene: disagrees with scenes/frame_start..frame_stop at frames {_first(bad)}"
        )
    ts = np.asarray(arr["frames/timestamp_us"])
    same_scene = scene_of[1:] == scene_of[:-1]
    bad = np.flatnonzero(same_scene & (ts[1:] <= ts[:-1]))
    if len(bad):
        faults.append(f"frames/timestamp_us: not increasing within a scene after frames {_first(bad)}")
    return faults


def _agent_faults(
    arr: Mapping[str, np.ndarray], n: Mapping[str, int], csr_ok: bool, n_categories: int | None
) -> list[str]:
    """agents/frame in range and against the frames' CSR intervals (when `csr_ok`), instance in range,
    category codes below `n_categories` (when given)."""
    faults: list[str] = []
    agent_frame = np.asarray(arr["agents/frame"])
    faults += _in_range("agents/frame", agent_frame, n["frames"], "frames")
    if csr_ok:
        bad = np.flatnonzero(agent_frame != _owner(arr["frames/agent_start"], arr["frames/agent_stop"]))
        if len(bad):
            faults.append(
                f"agents/frame: disagrees with frames/agent_start..agent_stop at agents {_first(bad)}"
            )
    faults += _in_range("agents/instance", arr["agents/instance"], n["instances"], "instances")
    if n_categories is not None:
        bad = np.flatnonzero(arr["agents/category"] >= n_categories)
        if len(bad):
            faults.append(
                f"agents/category: codes >= {n_categories} (len of category_names) at agents {_first(bad)}"
            )
    return faults


def _occluded_faults(arr: Mapping[str, np.ndarray], n: Mapping[str, int], csr_ok: bool) -> list[str]:
    """occluded/agent in range, pointing to occluded agents of the frame whose interval holds the row
    (that last check when `csr_ok`)."""
    faults: list[str] = []
    agent_frame = np.asarray(arr["agents/frame"])
    occ = np.asarray(arr["occluded/agent"])
    f = _in_range("occluded/agent", occ, n["agents"], "agents")
    faults += f
    if not f and len(occ):
        bad = np.flatnonzero(~np.asarray(arr["agents/occluded"])[occ])
        if len(bad):
            faults.append(
                f"occluded/agent: points to agents with agents/occluded false at rows {_first(bad)}"
            )
        if csr_ok:
            own = _owner(arr["frames/occluded_start"], arr["frames/occluded_stop"])
            bad = np.flatnonzero(agent_frame[occ] != own)
            if len(bad):
                faults.append(
                    "occluded/agent: agent of another frame than frames/occluded_start..stop "
                    f"at rows {_first(bad)}"
                )
    return faults


def _driver_faults(arr: Mapping[str, np.ndarray], n: Mapping[str, int], csr_ok: bool) -> list[str]:
    """drivers/agent and drivers/frame in range and of one length, the agent of the sample's frame,
    drivers/frame against the frames' CSR intervals (when `csr_ok`)."""
    faults: list[str] = []
    agent_frame = np.asarray(arr["agents/frame"])
    drv_agent, drv_frame = np.asarray(arr["drivers/agent"]), np.asarray(arr["drivers/frame"])
    f = _in_range("drivers/agent", drv_agent, n["agents"], "agents")
    f += _in_range("drivers/frame", drv_frame, n["frames"], "frames")
    faults += f
    if len(drv_frame) != len(drv_agent):
        faults.append(f"drivers/frame: {len(drv_frame)} rows, drivers/agent has {len(drv_agent)}")
    elif not f and len(drv_agent):
        bad = np.flatnonzero(agent_frame[drv_agent] != drv_frame)
        if len(bad):
            faults.append(f"drivers/agent: agent of another frame than drivers/frame at rows {_first(bad)}")
        if csr_ok:
            bad = np.flatnonzero(drv_frame != _owner(arr["frames/driver_start"], arr["frames/driver_stop"]))
            if len(bad):
                faults.append(
                    f"drivers/frame: disagrees with frames/driver_start..driver_stop at rows {_first(bad)}"
                )
    return faults


def value_faults(spec: ArraySpec, block: np.ndarray, where: str = "") -> list[str]:
    """Faults of the values in `block` of array `spec` (dtype, legal codes)."""
    if not spec.is_str and block.dtype != spec.np_dtype:
        return [f"{spec.path}{where}: dtype {block.dtype}, expected {spec.np_dtype}"]
    if spec.allowed is not None and block.size:
        allowed = np.asarray(spec.allowed)
        if spec.allowed == tuple(range(len(spec.allowed))):
            bad = block > allowed[-1]  # unsigned codes 0..k: one comparison, no set lookup
        else:
            bad = ~np.isin(block, allowed)
        if bad.any():
            values = np.unique(block[bad])
            return [f"{spec.path}{where}: codes {_first(values)} not in {sorted(spec.allowed)}"]
    return []


def _open_raw(path: str | Path, storage_options: dict | None) -> zarr.Group:
    from .reader import open_root  # local import: reader imports this module's checks

    return open_root(path, storage_options)


def _chunk_regions(arr: zarr.Array, first: int, last: int):
    """Chunk coordinates and slices for chunks first..last-1 along dim 0."""
    grids = [range(first, last)] + [range(n) for n in arr.cdata_shape[1:]]
    for coords in itertools.product(*grids):
        bounds = zip(coords, arr.chunks, arr.shape, strict=True)
        yield coords, tuple(slice(c * k, min((c + 1) * k, s)) for c, k, s in bounds)


def _read_all(
    path: str, arr: zarr.Array, spec: ArraySpec | None, report: VerifyReport, keep: bool, bar: Any = None
) -> np.ndarray | None:
    """Decode every chunk of `arr`, checking values; return the whole array if `keep`.

    `bar`: a tqdm bar in bytes, advanced by each span's decoded size (readable or not).
    """
    faults_before = len(report.faults)
    parts: list[np.ndarray] = []
    if arr.ndim == 0:  # not in the schema; only a foreign scalar array could be 0-d
        try:
            arr[()]
        except Exception as err:  # noqa: BLE001 - any decode error is a fault to report
            report.faults.append(f"{path}: unreadable ({type(err).__name__}: {err})")
        return None
    n0 = arr.cdata_shape[0]
    for first in range(0, n0, _SPAN_CHUNKS):
        last = min(first + _SPAN_CHUNKS, n0)
        rows = slice(first * arr.chunks[0], min(last * arr.chunks[0], arr.shape[0]))
        try:
            block = arr[rows]
        except Exception:  # noqa: BLE001 - localize below
            block = None
            for coords, region in _chunk_regions(arr, first, last):
                try:
                    arr[region]
                except Exception as err:  # noqa: BLE001
                    report.faults.append(
                        f"{path}: chunk {coords} (rows {region[0].start}..{region[0].stop - 1}) "
                        f"unreadable: {type(err).__name__}: {err}"
                    )
        report.summary["chunks"] += (last - first) * int(np.prod(arr.cdata_shape[1:], dtype=np.int64))
        if bar is not None:
            bar.update((rows.stop - rows.start) * _row_bytes(arr))
        if block is None:
            continue
        report.summary["bytes_decoded"] += int(block.nbytes)
        if spec is not None:
            report.faults += value_faults(spec, block, f" rows {rows.start}..{rows.stop - 1}")
        if keep:
            parts.append(block)
    if not keep or len(report.faults) > faults_before:
        return None
    return np.concatenate(parts) if parts else np.zeros((0, *arr.shape[1:]), arr.dtype)


def _structure_faults(root: zarr.Group, attrs: Mapping) -> list[str]:
    """Schema-level faults: missing arrays, dims, dtypes, lengths, size dims vs attrs.

    A later group (`fused`) is optional: its arrays are checked when the group is there.
    """
    faults: list[str] = []
    try:
        expected = sizes_from_attrs(attrs)
    except (KeyError, TypeError, IndexError) as err:
        faults.append(f"root attrs: missing or malformed geometry attribute ({err})")
        expected = {}
    seen: dict[str, int] = {}
    for spec in ARRAYS:
        if spec.group in LATER_GROUPS and spec.group not in root:
            continue
        if spec.path not in root:
            faults.append(f"{spec.path}: missing")
            continue
        arr = root[spec.path]
        dims = tuple(arr.metadata.dimension_names or ())
        if dims != spec.dims:
            faults.append(f"{spec.path}: dimension_names {list(dims)}, expected {list(spec.dims)}")
            continue
        dtype = arr.metadata.to_dict()["data_type"]
        if spec.is_str and dtype != "string":
            faults.append(f"{spec.path}: data_type {dtype}, expected string")
        elif not spec.is_str and arr.dtype != spec.np_dtype:
            faults.append(f"{spec.path}: dtype {arr.dtype}, expected {spec.np_dtype}")
        count = attrs.get(count_attr(spec.group))
        if arr.shape[0] != count:
            faults.append(f"{spec.path}: {arr.shape[0]} rows, attrs {count_attr(spec.group)} is {count}")
        for d, size in zip(spec.dims[1:], arr.shape[1:], strict=True):
            ref = expected.get(d, seen.get(d))
            if ref is not None and ref != size:
                faults.append(f"{spec.path}: dim {d} has size {size}, expected {ref}")
            seen.setdefault(d, size)
    return faults


def _row_bytes(arr: zarr.Array) -> int:
    return int(np.prod(arr.shape[1:], dtype=np.int64)) * arr.dtype.itemsize


def verify_cache(path: str | Path, storage_options: dict | None = None, progress: bool = False) -> VerifyReport:
    """Read every chunk of the cache at `path` and check it; never raises for faults found.

    Raises `BivoError` only when `path` is not a bivo cache of a known schema version.
    `progress`: a tqdm bar (on stderr) over the bytes decoded, array by array.
    """
    root = _open_raw(path, storage_options)
    attrs = dict(root.attrs)
    version = attrs.get("schema_version")
    if version != SCHEMA_VERSION:
        raise BivoError(
            f"{path}: cache schema version {version!r} is not known to this bivo (knows {SCHEMA_VERSION})"
        )
    report = VerifyReport(str(path))
    report.summary.update(
        schema_version=version,
        arrays=0,
        chunks=0,
        bytes_decoded=0,
        counts={k: attrs.get(v) for k, v in COUNT_ATTRS.items()},
        config_hash=attrs.get("config_hash"),
    )
    if attrs.get("complete") is not True:
        report.faults.append("root attrs: complete is not true (interrupted build); rerun bivo preprocess")
    keys = stored_keys(root)
    # Each node's own metadata, not only the consolidated copy the arrays below are opened from.
    report.faults += metadata_faults(root, keys)
    report.faults += _structure_faults(root, attrs)

    keep = set(INDEX_ARRAYS)
    index: dict[str, np.ndarray] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        members = sorted((p, a) for p, a in root.members(max_depth=None) if isinstance(a, zarr.Array))
    total = sum(arr.nbytes for _, arr in members if arr.ndim)
    with tqdm(total=total, desc="verify", unit="B", unit_scale=True, unit_divisor=1024,
              disable=not progress) as bar:
        for p, arr in members:
            bar.set_postfix_str(p, refresh=False)
            report.summary["arrays"] += 1
            n_missing, first = missing_chunks(arr, p, keys)
            if n_missing:
                report.faults.append(
                    f"{p}: {n_missing} of {arr.nchunks} chunks missing (first: chunk {list(first)}; "
                    "would read as fill value)"
                )
            got = _read_all(p, arr, SPECS.get(p), report, keep=p in keep, bar=bar)
            if got is not None:
                index[p] = got

    missing = keep - index.keys()
    if missing:
        report.faults.append(f"index checks skipped: unreadable or missing {', '.join(sorted(missing))}")
    else:
        names = attrs.get("category_names")
        report.faults += index_faults(index, len(names) if isinstance(names, list) else None)
    _check_fused(root, attrs, report)
    return report


def _check_fused(root: zarr.Group, attrs: Mapping, report: VerifyReport) -> None:
    """The optional `fused` group (written by `bivo fuse`) must be complete, with one row per frame.

    Its schema arrays are checked with the others (`_structure_faults`); this checks the rows of any other.
    """
    if "fused" not in root:
        return
    if root["fused"].attrs.get("complete") is not True:
        report.faults.append("fused: complete is not true (an unfinished bivo fuse); run bivo fuse again")
    for name, arr in root["fused"].arrays():
        if f"fused/{name}" not in SPECS and arr.ndim and arr.shape[0] != attrs.get("n_frames"):
            report.faults.append(
                f"fused/{name}: {arr.shape[0]} rows, attrs n_frames is {attrs.get('n_frames')}"
            )


__all__ = ["VerifyReport", "verify_cache", "index_faults", "value_faults", "csr_faults"]
