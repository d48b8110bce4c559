"""Planar rigid-body geometry and box footprints (numpy, vectorised).

Frames are right-handed and planar: x forward, y left, yaw counter-clockwise from +x in radians.
A pose ``(x, y, yaw)`` places a local frame in a parent frame (usually the world, metres).
Batched arguments broadcast with numpy rules over their leading dimensions.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bivo.data.grid import GridSpec

FloatArray = NDArray[np.float64]

#: Field names of the state vector used throughout the cache.
STATE_FIELDS: tuple[str, ...] = ("x", "y", "yaw", "vx", "vy", "ax", "ay")


def wrap_angle(angle: ArrayLike) -> FloatArray:
    """Angles (rad) wrapped to [-pi, pi)."""
    a = np.asarray(angle, dtype=np.float64)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def yaw_from_quaternion(q: ArrayLike) -> FloatArray:
    """Yaw (rad, about +z) of quaternions ``q`` [..., 4] ordered [w, x, y, z] (nuScenes order).

    Need not be normalised; the result is in [-pi, pi].
    """
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def quaternion_from_yaw(yaw: ArrayLike) -> FloatArray:
    """Unit quaternions [..., 4] ([w, x, y, z]) of a pure rotation by ``yaw`` (rad) about +z."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    zeros = np.zeros_like(half)
    return np.stack([np.cos(half), zeros, zeros, np.sin(half)], axis=-1)


def se2_matrix(x: ArrayLike, y: ArrayLike, yaw: ArrayLike) -> FloatArray:
    """Homogeneous 3x3 matrices [..., 3, 3] taking local (x, y, 1) to parent (x, y, 1)."""
    x, y, yaw = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (x, y, yaw)))
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.zeros(x.shape + (3, 3))
    m[..., 0, 0], m[..., 0, 1], m[..., 0, 2] = c, -s, x
    m[..., 1, 0], m[..., 1, 1], m[..., 1, 2] = s, c, y
    m[..., 2, 2] = 1.0
    return m


def _rotate(vx: FloatArray, vy: FloatArray, c: FloatArray, s: FloatArray) -> tuple[FloatArray, FloatArray]:
    return c * vx - s * vy, s * vx + c * vy


def transform_points(xy: ArrayLike, pose: ArrayLike) -> FloatArray:
    """Points ``xy`` [..., 2] in the frame of ``pose`` [..., 3] -> the parent (world) frame.

    ``pose`` = (x, y, yaw) of the local frame in the parent frame; its leading dimensions must
    broadcast against ``xy.shape[:-1]`` (add axes for per-pose point sets, e.g. ``pose[:, None]``).
    """
    xy = np.asarray(xy, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    x, y = _rotate(xy[..., 0], xy[..., 1], c, s)
    return np.stack([x + pose[..., 0], y + pose[..., 1]], axis=-1)


def to_local(xy: ArrayLike, pose: ArrayLike) -> FloatArray:
    """Points ``xy`` [..., 2] in the parent (world) frame -> the frame of ``pose`` [..., 3].

    Inverse of :func:`transform_points`; same broadcasting rules.
    """
    xy = np.asarray(xy, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    return np.stack(_rotate(xy[..., 0] - pose[..., 0], xy[..., 1] - pose[..., 1], c, -s), axis=-1)


def poses_to_local(poses: ArrayLike, pose: ArrayLike) -> FloatArray:
    """Poses [..., 3] (x, y, yaw) in the parent frame -> the frame of ``pose`` [..., 3]; yaw wrapped."""
    poses = np.asarray(poses, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    xy = to_local(poses[..., :2], pose)
    yaw = wrap_angle(poses[..., 2] - pose[..., 2])
    return np.concatenate([xy, yaw[..., None]], axis=-1)


def transform_states(states: ArrayLike, pose: ArrayLike) -> FloatArray:
    """States [..., 7] = [x, y, yaw, vx, vy, ax, ay] in the world frame -> the frame of ``pose``.

    Positions are shifted and rotated, velocity (m/s) and acceleration (m/s^2) vectors are
    rotated only, yaw is made relative and wrapped to [-pi, pi). NaNs propagate per field, so
    unknown velocities stay unknown. ``pose`` [..., 3] broadcasts against ``states.shape[:-1]``.
    """
    states = np.asarray(states, dtype=np.float64)
    if states.shape[-1] != len(STATE_FIELDS):
        raise ValueError(f"states must have {len(STATE_FIELDS)} fields {STATE_FIELDS}, got {states.shape}")
    pose = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    x, y = _rotate(states[..., 0] - pose[..., 0], states[..., 1] - pose[..., 1], c, -s)
    yaw = wrap_angle(states[..., 2] - pose[..., 2])
    vx, vy = _rotate(states[..., 3], states[..., 4], c, -s)
    ax, ay = _rotate(states[..., 5], states[..., 6], c, -s)
    return np.stack([x, y, yaw, vx, vy, ax, ay], axis=-1)


def box_corners(center_xy: ArrayLike, yaw: ArrayLike, width: ArrayLike, length: ArrayLike) -> FloatArray:
    """Corners [..., 4, 2] of oriented boxes, counter-clockwise from front-left.

    ``length`` (m) runs along the heading ``yaw`` (rad), ``width`` (m) across it; the order is
    front-left, rear-left, rear-right, front-right.
    """
    center_xy = np.asarray(center_xy, dtype=np.float64)
    yaw, hw, hl = np.broadcast_arrays(
        np.asarray(yaw, dtype=np.float64),
        0.5 * np.asarray(width, dtype=np.float64),
        0.5 * np.asarray(length, dtype=np.float64),
    )
    lu = np.stack([hl, -hl, -hl, hl], axis=-1)  # along the heading
    lv = np.stack([hw, hw, -hw, -hw], axis=-1)  # to the left
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    x, y = _rotate(lu, lv, c, s)
    return np.stack([x + center_xy[..., 0:1], y + center_xy[..., 1:2]], axis=-1)


def box_cells(
    centers: ArrayLike,
    yaws: ArrayLike,
    sizes: ArrayLike,
    grid: GridSpec,
    min_size_m: float = 0.0,
    chunk: int = 4096,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The cells of oriented boxes on ``grid``: (box index, flat cell ``row * W + col``) pairs.

    ``centers`` [N, 2] (m), ``yaws`` [N] (rad) and ``sizes`` [N, 2] = (width, length) (m) are in
    the grid's frame. A cell belongs to a box when its centre lies inside the closed box. A box
    that covers no cell centre of the grid but whose centre is inside the grid gets the one cell
    containing its centre, so thin agents are never lost. Widths and lengths below
    ``min_size_m`` are enlarged to it. Boxes with non-finite values get no cell. Pairs come
    box by box (ascending); ``chunk`` boxes are tested at a time (bounded memory).
    """
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
    sizes = np.maximum(np.asarray(sizes, dtype=np.float64).reshape(-1, 2), min_size_m)
    n = len(centers)
    if len(yaws) != n or len(sizes) != n:
        raise ValueError(
            f"centers, yaws and sizes disagree on the number of boxes: {n}, {len(yaws)}, {len(sizes)}"
        )
    ok = np.isfinite(centers).all(axis=1) & np.isfinite(yaws) & np.isfinite(sizes).all(axis=1)
    idx = np.flatnonzero(ok)
    boxes, cells = [], []
    for lo in range(0, len(idx), chunk):
        b, c = _box_cells(centers, yaws, sizes, grid, idx[lo : lo + chunk])
        boxes.append(b)
        cells.append(c)
    if not boxes:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(boxes), np.concatenate(cells)


def _box_cells(
    centers: FloatArray, yaws: FloatArray, sizes: FloatArray, grid: GridSpec, idx: NDArray[np.int64]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    h, w = grid.shape
    cxy, yaw, size = centers[idx], yaws[idx], sizes[idx]
    res = grid.resolution_m
    c, s = np.cos(yaw), np.sin(yaw)
    hw, hl = 0.5 * size[:, 0], 0.5 * size[:, 1]
    # Axis-aligned half-extents of each box bound the window of candidate cells.
    ex = np.abs(c) * hl + np.abs(s) * hw
    ey = np.abs(s) * hl + np.abs(c) * hw
    col_lo = np.clip(np.ceil((cxy[:, 0] - ex - grid.x_min) / res - 0.5), 0, w).astype(np.int64)
    col_hi = np.clip(np.floor((cxy[:, 0] + ex - grid.x_min) / res - 0.5), -1, w - 1).astype(np.int64)
    row_lo = np.clip(np.ceil((grid.y_max - cxy[:, 1] - ey) / res - 0.5), 0, h).astype(np.int64)
    row_hi = np.clip(np.floor((grid.y_max - cxy[:, 1] + ey) / res - 0.5), -1, h - 1).astype(np.int64)
    n_cols = np.maximum(col_hi - col_lo + 1, 0)
    n_rows = np.maximum(row_hi - row_lo + 1, 0)
    wr, wc = int(n_rows.max(initial=0)), int(n_cols.max(initial=0))
    # One padded window per box: [n, wr, wc]; padding and outside cells are masked off.
    rows = row_lo[:, None, None] + np.arange(wr)[None, :, None]
    cols = col_lo[:, None, None] + np.arange(wc)[None, None, :]
    valid = (np.arange(wr)[None, :, None] < n_rows[:, None, None]) & (
        np.arange(wc)[None, None, :] < n_cols[:, None, None]
    )
    dx = grid.x_min + (cols + 0.5) * res - cxy[:, 0, None, None]
    dy = grid.y_max - (rows + 0.5) * res - cxy[:, 1, None, None]
    cb, sb = c[:, None, None], s[:, None, None]
    along = dx * cb + dy * sb
    across = dy * cb - dx * sb
    inside = valid & (np.abs(along) <= hl[:, None, None]) & (np.abs(across) <= hw[:, None, None])
    box_i, win_r, win_c = np.nonzero(inside)
    cells = rows[box_i, win_r, 0] * w + cols[box_i, 0, win_c]
    owners = idx[box_i]
    # Thin boxes that hit no centre keep the cell under their own centre.
    empty = ~inside.any(axis=(1, 2)) if len(idx) else np.zeros(0, bool)
    if empty.any():
        r, cc, ins = grid.points_to_cells(cxy[empty])
        cells = np.concatenate([cells, (r * w + cc)[ins]])
        owners = np.concatenate([owners, idx[empty][ins]])
        order = np.argsort(owners, kind="stable")
        cells, owners = cells[order], owners[order]
    return owners, cells


def rasterize_boxes(
    centers: ArrayLike,
    yaws: ArrayLike,
    sizes: ArrayLike,
    grid: GridSpec,
    min_size_m: float = 0.0,
) -> NDArray[np.int32]:
    """Label image int32 [H, W] of oriented boxes on ``grid``: -1 empty, else the box index.

    The cells of each box are those of :func:`box_cells` (arguments as there). Where boxes
    overlap the lower index wins (a box can thus lose all its cells to lower-indexed ones).
    """
    h, w = grid.shape
    owners, cells = box_cells(centers, yaws, sizes, grid, min_size_m)
    labels = np.full(h * w, -1, dtype=np.int32)
    if len(cells):
        best = np.full(h * w, np.iinfo(np.int32).max, dtype=np.int64)
        np.minimum.at(best, cells, owners)
        hit = best != np.iinfo(np.int32).max
        labels[hit] = best[hit]
    return labels.reshape(h, w)


def occupancy_many(
    grid_index: ArrayLike,
    centers: ArrayLike,
    yaws: ArrayLike,
    sizes: ArrayLike,
    grid: GridSpec,
    n_grids: int,
    min_size_m: float = 0.0,
) -> NDArray[np.bool_]:
    """Occupancy bool [n_grids, H, W] of boxes, box i drawn on grid ``grid_index[i]``.

    The boxes' cells are those of :func:`box_cells`; each box is given in the frame of its own
    grid (all grids share the spec ``grid``). Equal to ``rasterize_boxes(...) >= 0`` per grid.
    """
    gi = np.asarray(grid_index, dtype=np.int64).reshape(-1)
    h, w = grid.shape
    out = np.zeros(n_grids * h * w, bool)
    owners, cells = box_cells(centers, yaws, sizes, grid, min_size_m)
    out[gi[owners] * (h * w) + cells] = True
    return out.reshape(n_grids, h, w)
