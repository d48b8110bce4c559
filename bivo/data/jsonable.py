"""Plain JSON values from results and configs: the one cleaning step before `json.dumps`.

`jsonable(obj)` maps mappings (keys as str), lists and tuples, numpy arrays and scalars and
paths to JSON types, and non-finite floats (NaN, inf) to None, so the text is strict JSON.
Anything else raises TypeError, or becomes `str(obj)` with `unknown_as_str=True`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import PurePath
from typing import Any

import numpy as np


def jsonable(obj: Any, unknown_as_str: bool = False) -> Any:
    """`obj` as plain JSON types (module docstring)."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v, unknown_as_str) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v, unknown_as_str) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist(), unknown_as_str)
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, PurePath):
        return str(obj)
    if unknown_as_str:
        return str(obj)
    raise TypeError(f"value {obj!r} of type {type(obj).__name__} is not JSON-serializable")
