"""Small tensor helpers of the planner's kernels: cached constants, a cheaper isfinite.

An elementwise op given a Python number wraps it into a new tensor on every call; on CPU that
costs about twice the op itself at the planner's sizes (13 against 4.4 us for a multiply of
100 floats, torch 2.13). The kernels take their constants from :func:`const` instead.
"""

from __future__ import annotations

import torch
from torch import Tensor

_CONSTS: dict[tuple[object, torch.dtype, torch.device], Tensor] = {}


def const(value: float | tuple[float, ...], like: Tensor, dtype: torch.dtype | None = None) -> Tensor:
    """``value`` as a tensor (0-d, or 1-d for a tuple) in ``like``'s device and dtype (or ``dtype``).

    Made once per (value, dtype, device) and kept; made outside inference mode, so it may also
    enter a computation that autograd records. Treat it as read-only (it is shared).
    """
    dtype = dtype or like.dtype
    key = (value, dtype, like.device)
    t = _CONSTS.get(key)
    if t is None:
        if len(_CONSTS) > 4096:  # values that vary (grid sizes, ...) must not grow it without bound
            _CONSTS.clear()
        with torch.inference_mode(False):
            t = _CONSTS[key] = torch.tensor(value, dtype=dtype, device=like.device)
    return t


def finite(x: Tensor) -> Tensor:
    """``torch.isfinite(x)`` in two elementwise ops (x * 0 == 0 fails exactly for inf and NaN)."""
    zero = const(0.0, x)
    return torch.eq(x * zero, zero)


def as_dtype(x: Tensor, dtype: torch.dtype) -> Tensor:
    """``x`` in ``dtype``: itself when it already is (``.to`` would still cost an op)."""
    return x if x.dtype == dtype else x.to(dtype)
