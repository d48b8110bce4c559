"""Checks of what `build_cache` is handed: the caller's root attrs, and each scene's arrays (cast to schema dtypes)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from bivo.data.grid import GridSpec
from bivo.errors import BivoError

from .assemble import GLOBAL_ARRAYS
from .schema import (
    BUILDER_ATTRS,
    BUILT_ARRAYS,
    CALLER_ATTRS,
    DIMS,
    SCHEMA_VERSION,
    STATE_FIELDS,
    ArraySpec,
    sizes_from_attrs,
)
from .verify import index_faults, value_faults


def check_attrs(attrs: Mapping) -> None:
    """The caller's attrs must hold the geometry and code tables, and nothing the builder owns."""
    missing = [k for k in CALLER_ATTRS if k not in attrs]
    if missing:
        raise ValueError(f"build_cache attrs lack {', '.join(missing)}")
    owned = [k for k in BUILDER_ATTRS if k in attrs]
    if owned:
        raise ValueError(f"build_cache attrs must not set {', '.join(owned)} (the builder writes them)")
    GridSpec.from_attrs(dict(attrs["ego_grid"]))
    GridSpec.from_attrs(dict(attrs["driver_grid"]))
    if list(attrs["state_fields"]) != list(STATE_FIELDS):
        raise ValueError(f"attrs state_fields must be {list(STATE_FIELDS)} in schema {SCHEMA_VERSION}")
    names = attrs["category_names"]
    if not (
        isinstance(names, (list, tuple)) and all(isinstance(n, str) for n in names) and len(names) <= 256
    ):
        raise ValueError("attrs category_names must be a list of at most 256 strings (uint8 codes)")
    if not all(isinstance(n, str) for n in attrs["road_channels"]):
        raise ValueError("attrs road_channels must be a list of strings")
    if not float(attrs["dt_s"]) > 0:
        raise ValueError(f"attrs dt_s must be positive, got {attrs['dt_s']}")


def scene_expectations(attrs: Mapping) -> dict[str, Any]:
    """What every scene must agree with: dim sizes fixed by schema or attrs, category count."""
    sizes = {d.name: d.size for d in DIMS.values() if d.size is not None}
    sizes.update(sizes_from_attrs(attrs))
    return {"sizes": sizes, "n_categories": len(attrs["category_names"])}


def _as_str_array(value: Any, where: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind == "U":
        return arr
    if arr.dtype.kind == "O" and all(isinstance(v, str) for v in arr.ravel()):
        return arr.astype(str) if arr.size else np.zeros(arr.shape, "<U1")
    if arr.size == 0:
        return np.zeros(arr.shape, "<U1")
    raise BivoError(f"{where}: expected strings, got dtype {arr.dtype}")


def _cast(spec: ArraySpec, value: Any, where: str) -> np.ndarray:
    """`value` as the schema dtype; only lossless integer and float-to-float casts are allowed."""
    if spec.is_str:
        return _as_str_array(value, where)
    arr = np.asarray(value)
    want = spec.np_dtype
    if arr.dtype == want:
        return arr
    if arr.size == 0 and arr.dtype.kind in "biuf":
        return arr.astype(want)
    if want.kind == "b":
        raise BivoError(f"{where}: expected a bool mask, got dtype {arr.dtype}")
    if want.kind == "f" and arr.dtype.kind in "f":
        return arr.astype(want)
    if want.kind in "iu" and arr.dtype.kind in "iub":
        out = arr.astype(want)
        if not np.array_equal(out, arr):
            raise BivoError(f"{where}: values do not fit {want} (e.g. {arr.min()}..{arr.max()})")
        return out
    raise BivoError(f"{where}: dtype {arr.dtype} cannot be stored as {want}")


def normalize_scene(
    arrays: Mapping[str, Any], key: str, expect: Mapping[str, Any]
) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """Check one scene's dict against the schema and return it in schema dtypes, plus row counts.

    Indices are local to the scene. Raises `BivoError` naming the scene and array at fault.
    """
    if not isinstance(arrays, Mapping):
        raise BivoError(
            f"scene {key!r}: process_fn returned {type(arrays).__name__}, expected a dict of arrays"
        )
    unknown = sorted(set(arrays) - {s.path for s in BUILT_ARRAYS})
    if unknown:
        raise BivoError(f"scene {key!r}: arrays not in schema {SCHEMA_VERSION}: {', '.join(unknown)}")
    unknown += sorted(p for p in GLOBAL_ARRAYS if p in arrays)
    if unknown:
        raise BivoError(f"scene {key!r}: arrays the builder writes itself: {', '.join(unknown)}")
    missing = sorted(s.path for s in BUILT_ARRAYS if not s.builder_fills and s.path not in arrays)
    if missing:
        raise BivoError(f"scene {key!r}: missing arrays {', '.join(missing)}")

    out: dict[str, np.ndarray] = {}
    counts: dict[str, int] = {}
    sizes: dict[str, int] = dict(expect["sizes"])
    for spec in BUILT_ARRAYS:
        if spec.path not in arrays:
            continue
        where = f"scene {key!r}: {spec.path}"
        arr = _cast(spec, arrays[spec.path], where)
        n = arr.shape[0] if arr.ndim else None
        trailing = tuple(sizes.get(d) for d in spec.dims[1:])
        if n == 0 and arr.ndim != len(spec.dims) and None not in trailing:
            arr = arr.reshape((0, *trailing))  # empty tables often come back as shape (0,)
        if arr.ndim != len(spec.dims):
            raise BivoError(f"{where}: shape {list(arr.shape)}, expected dims [{', '.join(spec.dims)}]")
        n = counts.setdefault(spec.group, arr.shape[0])
        if arr.shape[0] != n:
            raise BivoError(f"{where}: {arr.shape[0]} rows, other {spec.group} arrays have {n}")
        for d, size in zip(spec.dims[1:], arr.shape[1:], strict=True):
            if n == 0 and d not in sizes:
                continue  # an empty array says nothing about the sizes of its other dims
            ref = sizes.setdefault(d, size)
            if size != ref:
                raise BivoError(f"{where}: dim {d} has size {size}, expected {ref}")
        out[spec.path] = arr
    if counts["scenes"] != 1:
        raise BivoError(f"scene {key!r}: scenes arrays have {counts['scenes']} rows, expected 1")

    local = {
        "scenes/frame_start": np.zeros(1, np.int64),
        "scenes/frame_stop": np.full(1, counts["frames"], np.int64),
        "frames/scene": np.zeros(counts["frames"], np.int32),
    }
    for path, value in local.items():
        if path in out and not np.array_equal(out[path], value):
            raise BivoError(f"scene {key!r}: {path} must be local ({value.tolist()[:3]}...) or left out")
        out[path] = value
    faults = index_faults(out, expect["n_categories"])
    for spec in BUILT_ARRAYS:
        if spec.allowed is not None:
            faults += value_faults(spec, out[spec.path])
    if faults:
        raise BivoError(
            f"scene {key!r}: {faults[0]}" + (f" (and {len(faults) - 1} more)" if len(faults) > 1 else "")
        )
    return out, counts
