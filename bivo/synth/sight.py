"""Exact 2-D sight tests between points past box footprints (world metres, radians)."""

from __future__ import annotations

import math

import numpy as np


def box_points(xy, yaw: float, size) -> np.ndarray:
    """The centre and four corners of a box (width, length) [5, 2]."""
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = size[1] / 2, size[0] / 2
    off = np.array([[0, 0], [hl, hw], [hl, -hw], [-hl, hw], [-hl, -hw]], float)
    return np.asarray(xy) + off @ np.array([[c, s], [-s, c]])


def clip_to_slab(p0: np.ndarray, p1: np.ndarray, half: np.ndarray, t0: np.ndarray,
                 t1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The segment parameters [t0, t1] of p0 -> p1 (one box axis, box frame) narrowed to |x| <= half.

    Liang-Barsky on one axis: a segment parallel to the axis keeps its interval if it lies
    inside the slab and loses it otherwise (t0 > t1 then). Arrays broadcast together.
    """
    d = p1 - p0
    with np.errstate(divide="ignore", invalid="ignore"):
        lo, hi = (-half - p0) / d, (half - p0) / d
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    par = np.abs(d) < 1e-12
    inside = np.abs(p0) <= half
    lo = np.where(par, np.where(inside, -np.inf, np.inf), lo)
    hi = np.where(par, np.where(inside, np.inf, -np.inf), hi)
    return np.maximum(t0, lo), np.minimum(t1, hi)


def segment_blocked(a, b, centres: np.ndarray, yaws: np.ndarray, sizes: np.ndarray) -> bool:
    """Whether the segment a -> b (world xy) crosses a box (centres [B, 2], yaws [B], width/length [B, 2])."""
    if not len(centres):
        return False
    c, s = np.cos(yaws), np.sin(yaws)
    t0, t1 = np.zeros(len(centres)), np.ones(len(centres))
    ax, ay = a[0] - centres[:, 0], a[1] - centres[:, 1]
    bx, by = b[0] - centres[:, 0], b[1] - centres[:, 1]
    for p0, p1, half in ((c * ax + s * ay, c * bx + s * by, sizes[:, 1] / 2),
                         (-s * ax + c * ay, -s * bx + c * by, sizes[:, 0] / 2)):
        t0, t1 = clip_to_slab(p0, p1, half, t0, t1)
    return bool(np.any(t0 < t1))
