"""Exact line of sight on an occupancy grid, from one observer point (the ego centre).

The rule (People as Sensors / BiVO, made exact). Let O be the observer and P the centre of a
target cell; "square" means the closed square of side ``resolution_m`` of an occupied cell.
The segment OP is **blocked** by the occupied cells when either

1. it meets the *interior* of the square of an occupied cell other than the target cell itself
   and other than the cells whose square contains O (the ego does not block), or
2. it passes, strictly between O and P, through a corner point shared by two occupied
   diagonal neighbours and meets the interior of neither (it slips through the crack between
   them, crossing diagonally from one of the other two cells at that corner to the next).

A target cell is **visible** iff OP is not blocked; this holds for free and occupied targets
alike, so along a ray the first occupied cell is seen and the cells behind it are not.

Boundary rule: touching a single square at a corner or sliding along an edge does not block
(shadows are open wedges), while a diagonal "crack" between two occupied cells is closed, so a
footprint that is only 8-connected (a thin agent at 45 degrees) still hides what is behind it.

How it is computed: the cells that each segment OP crosses depend only on the grid and on O, so
they are enumerated once, exactly, by a grid traversal in cell units where simultaneous crossings
of a row and a column line (a corner) are equal floats and so step diagonally; the result is
cached per (grid, origin). Per frame, every occupied cell marks the targets whose segment it
blocks (a scatter over precomputed index lists), which costs far less than a millisecond.
Ties (segments through corners) are decided exactly when the origin and the grid lines are
binary fractions in cell units (the defaults: origin (0, 0), 1 m cells, integer extents). An
origin such as (0.37, -0.21) m is not representable in floating point; a segment that would
pass exactly through a corner from the decimal origin may then be classified either way.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from bivo.data.grid import GridSpec

IntArray = NDArray[np.int64]

#: Observed OGM codes, as stored in the cache (``obs_ogm``).
FREE, OCCUPIED, OCCLUDED = 0, 1, 2


@dataclass(frozen=True)
class SightLines:
    """Static visibility structure of one (grid, origin), flat cell indices ``row * W + col``.

    ``blocker_ptr``/``blocked_target`` (CSC-like): the targets whose segment crosses the
    interior of cell ``c`` are ``blocked_target[blocker_ptr[c]:blocker_ptr[c + 1]]`` (a target's
    own cell and the observer's cell are never listed).
    ``crack_target``, ``crack_a``, ``crack_b``: the segment to ``crack_target`` passes through the
    corner shared by diagonal neighbours ``crack_a`` and ``crack_b``.
    """

    n_cells: int
    blocker_ptr: IntArray
    blocked_target: IntArray
    crack_target: IntArray
    crack_a: IntArray
    crack_b: IntArray


def _start_cell(u0: float, du: NDArray[np.float64]) -> IntArray:
    """Cell index (along one axis) that the segment enters first when leaving u0 along du."""
    base = np.floor(u0)
    on_line = base == u0
    return (base - ((du < 0) & on_line)).astype(np.int64)


@lru_cache(maxsize=16)
def sight_lines(grid: GridSpec, origin_xy: tuple[float, float] = (0.0, 0.0)) -> SightLines:
    """Enumerate, for every cell centre, the cells its segment from ``origin_xy`` crosses.

    ``origin_xy`` is in metres in the grid's frame. Cached; the arrays are read-only.
    """
    h, w = grid.shape
    res = grid.resolution_m
    # Cell units: u along columns, v along rows; cell (r, c) is [c, c+1] x [r, r+1].
    u0 = (float(origin_xy[0]) - grid.x_min) / res
    v0 = (grid.y_max - float(origin_xy[1])) / res
    rows, cols = np.divmod(np.arange(h * w, dtype=np.int64), w)
    du = cols + 0.5 - u0
    dv = rows + 0.5 - v0
    c0, r0 = _start_cell(u0, du), _start_cell(v0, dv)
    su, sv = np.sign(du).astype(np.int64), np.sign(dv).astype(np.int64)
    nu, nv = np.abs(cols - c0), np.abs(rows - r0)

    # One event per grid line crossed strictly between O and P, in traversal order per target.
    def events(n: IntArray, start: IntArray, step: IntArray, origin: float, d: NDArray[np.float64]):
        tgt = np.repeat(np.arange(h * w, dtype=np.int64), n)
        j = np.arange(int(n.sum()), dtype=np.int64) - np.repeat(np.cumsum(n) - n, n) + 1
        # Moving up the line is start + j; moving down, the j-th line is start - j + 1.
        line = start[tgt] + np.where(step[tgt] > 0, j, 1 - j)
        return tgt, (line - origin) / d[tgt]

    tu, t_u = events(nu, c0, su, u0, du)
    tv, t_v = events(nv, r0, sv, v0, dv)
    tgt = np.concatenate([tu, tv])
    t = np.concatenate([t_u, t_v])
    is_u = np.concatenate([np.ones(len(tu), bool), np.zeros(len(tv), bool)])
    order = np.lexsort((~is_u, t, tgt))  # a tie puts its u event first
    tgt, t, is_u = tgt[order], t[order], is_u[order]
    step_u = np.where(is_u, su[tgt], 0)
    step_v = np.where(is_u, 0, sv[tgt])
    # Cell reached after each event: start + cumulative steps within the target's run.
    first = np.ones(len(tgt), bool)
    first[1:] = tgt[1:] != tgt[:-1]
    run_start = np.maximum.accumulate(np.where(first, np.arange(len(tgt)), 0))
    cum_u, cum_v = np.cumsum(step_u), np.cumsum(step_v)
    cell_c = c0[tgt] + cum_u - (cum_u[run_start] - step_u[run_start])
    cell_r = r0[tgt] + cum_v - (cum_v[run_start] - step_v[run_start])
    # A u and a v event at the same t is a corner: one diagonal step, whose middle cell is never entered.
    tie_next = np.zeros(len(tgt), bool)
    tie_next[:-1] = (tgt[1:] == tgt[:-1]) & (t[1:] == t[:-1])
    last = np.ones(len(tgt), bool)
    last[:-1] = tgt[1:] != tgt[:-1]
    inside = (cell_r >= 0) & (cell_r < h) & (cell_c >= 0) & (cell_c < w)
    # Cells entered strictly before the target cell (the start cell contains O: exempt).
    keep = ~tie_next & ~last & inside
    b_cell = cell_r[keep] * w + cell_c[keep]
    b_tgt = tgt[keep]
    order = np.argsort(b_cell, kind="stable")
    ptr = np.zeros(h * w + 1, dtype=np.int64)
    np.cumsum(np.bincount(b_cell, minlength=h * w), out=ptr[1:])
    # Corner passes: the u event of a tie is followed by its v event; the side cells are the
    # cell after the u step alone (r_before, c_after) and after the v step alone (r_after, c_before).
    k = np.flatnonzero(tie_next)
    ra, ca = cell_r[k], cell_c[k]  # after the u step only
    rb, cb = cell_r[k + 1], cell_c[k + 1] - step_u[k]  # after the v step only
    ok = (ra >= 0) & (ra < h) & (ca >= 0) & (ca < w) & (rb >= 0) & (rb < h) & (cb >= 0) & (cb < w)
    lines = SightLines(
        n_cells=h * w,
        blocker_ptr=ptr,
        blocked_target=b_tgt[order],
        crack_target=tgt[k][ok],
        crack_a=(ra * w + ca)[ok],
        crack_b=(rb * w + cb)[ok],
    )
    for arr in (lines.blocker_ptr, lines.blocked_target, lines.crack_target, lines.crack_a, lines.crack_b):
        arr.setflags(write=False)
    return lines


def visible_cells(
    occupied: NDArray[np.bool_], grid: GridSpec, origin_xy: tuple[float, float] = (0.0, 0.0)
) -> NDArray[np.bool_]:
    """bool [H, W]: cells whose centre is in line of sight of ``origin_xy`` (m, grid frame).

    ``occupied`` is bool [H, W] on ``grid``. See the module docstring for the exact rule.
    """
    occupied = np.asarray(occupied, dtype=bool)
    if occupied.shape != grid.shape:
        raise ValueError(f"occupied has shape {occupied.shape}, the grid {grid.shape}")
    lines = sight_lines(grid, (float(origin_xy[0]), float(origin_xy[1])))
    occ = occupied.reshape(-1)
    blocked = np.zeros(lines.n_cells, dtype=bool)
    occ_idx = np.flatnonzero(occ)
    if len(occ_idx):
        start = lines.blocker_ptr[occ_idx]
        n = lines.blocker_ptr[occ_idx + 1] - start
        total = int(n.sum())
        if total:
            pos = np.repeat(start - (np.cumsum(n) - n), n) + np.arange(total)
            blocked[lines.blocked_target[pos]] = True
        cracked = occ[lines.crack_a] & occ[lines.crack_b]
        blocked[lines.crack_target[cracked]] = True
    return ~blocked.reshape(grid.shape)


def line_of_sight(
    labels: NDArray[np.integer],
    grid: GridSpec,
    n_agents: int,
    origin_xy: tuple[float, float] = (0.0, 0.0),
) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Observed OGM and per-agent visibility from a label image of :func:`rasterize_boxes`.

    ``labels`` int [H, W]: -1 empty, else the agent index in [0, n_agents). Occupancy is
    ``labels >= 0``. An agent is visible iff some cell of its footprint is visible
    (:func:`visible_cells`); an agent with no cell on the grid (entirely outside it, or covered
    by lower-indexed agents) is not visible. Returns ``(obs_ogm, agent_visible)``:
    ``obs_ogm`` uint8 [H, W] is 0 free (visible, unoccupied), 1 occupied (the whole footprint of
    every visible agent), 2 occluded (everything else, including the whole footprint of agents
    that are not visible); ``agent_visible`` is bool [n_agents].
    """
    labels = np.asarray(labels)
    if labels.size and labels.max(initial=-1) >= n_agents:
        raise ValueError(f"labels hold agent index {labels.max()} but n_agents is {n_agents}")
    occupied = labels >= 0
    visible = visible_cells(occupied, grid, origin_xy)
    seen = labels[visible & occupied]
    agent_visible = np.bincount(seen, minlength=n_agents)[:n_agents] > 0
    obs = np.where(visible, np.uint8(FREE), np.uint8(OCCLUDED))
    if n_agents == 0:  # an empty keyframe (e.g. nuScenes v1.0-test): everything visible is free
        return obs.astype(np.uint8), agent_visible
    footprint_seen = occupied & agent_visible[np.maximum(labels, 0)]
    obs[footprint_seen] = OCCUPIED
    obs[occupied & ~footprint_seen] = OCCLUDED
    return obs.astype(np.uint8), agent_visible
