"""bivo.data.jsonable: the one cleaning step before json.dumps (results, configs, artifacts)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bivo.data.jsonable import jsonable


def test_by_hand():
    obj = {1: (np.int64(3), np.float32(0.5)), "a": np.array([[1, 2]]), "p": Path("x/y"),
           "bad": [math.nan, -math.inf, np.float64("nan")], "ok": [True, None, "s"]}
    out = jsonable(obj)
    assert out == {"1": [3, 0.5], "a": [[1, 2]], "p": "x/y", "bad": [None, None, None], "ok": [True, None, "s"]}
    assert type(out["1"][0]) is int and type(out["1"][1]) is float
    json.dumps(out, allow_nan=False)  # strict JSON


def test_unknown_values():
    with pytest.raises(TypeError, match="complex"):
        jsonable({"z": 1j})
    assert jsonable({"z": 1j}, unknown_as_str=True) == {"z": "1j"}
