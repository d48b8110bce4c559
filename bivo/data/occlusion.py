"""Line of sight on an occupancy grid from one observer point (the ego centre): two rules.

**"rays"** (the default; the paper's rule, as People as Sensors draw it). Rays leave the
observer O at the angles ``k * step`` (k = 0, 1, ...; ``step`` = 0.01 rad: 629 rays) and run to
the grid's edge; a ray stops at the first occupied cell whose interior it meets, which it still
reaches. A cell is **visible** iff some ray meets its interior before stopping. Exact for the
angular step: each ray's cells are enumerated by an exact grid traversal, not by sampling points.
Details: the cells whose square contains O never stop a ray (the ego does not block); a ray
lying on a grid line (the ray at angle 0 from the ego, which sits on a cell corner) meets no
interior and reaches nothing (its neighbours at +-step cover its cells); at a float tie (the ray
through a cell corner) the traversal steps across the column line first, so a ray never slips
between two occupied diagonal neighbours. With 1 m cells a cell 72 m away spans more than
0.01 rad, so every cell of the default ego grid is met by some ray: free space has no holes.

**"centres"** (stricter; bivo's earlier rule). Let P be the centre of a target cell; "square"
means the closed square of side ``resolution_m`` of an occupied cell. The segment OP is
**blocked** when either

1. it meets the *interior* of the square of an occupied cell other than the target cell itself
   and other than the cells whose square contains O (the ego does not block), or
2. it passes, strictly between O and P, through a corner point shared by two occupied
   diagonal neighbours and meets the interior of neither (the crack between them is closed).

A target cell is visible iff OP is not blocked. This is stricter than the rays: a cell half
hidden behind a car's corner is seen by the rays that pass the corner but not along its centre
line (docs/preprocessing.md measures how often the two differ).

Object rule (both): an agent is visible when any cell of its footprint is visible; then its
whole footprint is occupied, otherwise its whole footprint is occluded.

How it is computed: which cells each ray (or each centre segment) crosses depends only on the
grid and on O, so it is enumerated once, exactly, and cached per (grid, origin[, step]). Per
frame, "rays" gathers the occupancy along every ray and keeps the cells before each ray's first
occupied one (a cumulative sum); "centres" lets every occupied cell mark the targets whose
segment it blocks (a scatter). Both take well under a millisecond per 80 x 80 frame.
Ties are decided exactly when the origin and the grid lines are binary fractions in cell units
(the defaults: origin (0, 0), 1 m cells, integer extents).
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


@dataclass(frozen=True)
class RayTable:
    """The cells of every ray of one (grid, origin, step), in traversal order, flat ``row * W + col``.

    Ray ``k`` (angle ``k * step``) crosses ``cells[ptr[k]:ptr[k + 1]]``, starting with the cell
    that contains the origin. ``first[e]`` is the position of the first entry of entry e's ray.
    """

    n_cells: int
    n_rays: int
    ptr: IntArray
    cells: IntArray
    first: IntArray


def ray_angles(step_rad: float) -> NDArray[np.float64]:
    """The ray angles ``k * step_rad`` in [0, 2 pi) (629 rays for 0.01 rad)."""
    return np.arange(int(np.ceil(2 * np.pi / step_rad)), dtype=np.float64) * step_rad


@lru_cache(maxsize=16)
def ray_table(grid: GridSpec, origin_xy: tuple[float, float] = (0.0, 0.0), step_rad: float = 0.01) -> RayTable:
    """Enumerate, for every ray from ``origin_xy`` (m, grid frame), the cells it crosses to the edge.

    The origin must lie in the grid (its closed extent). Cached; the arrays are read-only.
    """
    h, w = grid.shape
    res = grid.resolution_m
    u0 = (float(origin_xy[0]) - grid.x_min) / res  # cell units: u along columns, v along rows
    v0 = (grid.y_max - float(origin_xy[1])) / res
    if not (0 <= u0 <= w and 0 <= v0 <= h):
        raise ValueError(f"the ray rule needs the observer {origin_xy} inside the grid")
    theta = ray_angles(step_rad)
    du, dv = np.cos(theta), -np.sin(theta)
    with np.errstate(divide="ignore", invalid="ignore"):
        tu = np.where(du > 0, (w - u0) / du, np.where(du < 0, -u0 / du, np.inf))
        tv = np.where(dv > 0, (h - v0) / dv, np.where(dv < 0, -v0 / dv, np.inf))
    t_exit = np.minimum(tu, tv)
    # A ray along a grid line meets no cell interior; one that leaves at once, no cell at all.
    live = (t_exit > 0) & ~((du == 0) & (u0 == np.floor(u0))) & ~((dv == 0) & (v0 == np.floor(v0)))
    rays = np.flatnonzero(live)

    def events(lines: NDArray[np.float64], start: float, d: NDArray[np.float64]):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (lines[None, :] - start) / d[rays, None]  # [R, n_lines]
        ok = (t > 0) & (t < t_exit[rays, None]) & (d[rays, None] != 0)
        r, _ = np.nonzero(ok)
        return rays[r], t[ok]

    ru, t_u = events(np.arange(1, w, dtype=np.float64), u0, du)
    rv, t_v = events(np.arange(1, h, dtype=np.float64), v0, dv)
    ray = np.concatenate([ru, rv])
    t = np.concatenate([t_u, t_v])
    is_u = np.concatenate([np.ones(len(ru), bool), np.zeros(len(rv), bool)])
    order = np.lexsort((~is_u, t, ray))  # along each ray; at a tie the column line first
    ray, is_u = ray[order], is_u[order]
    step_u = np.where(is_u, np.sign(du[ray]), 0).astype(np.int64)
    step_v = np.where(is_u, 0, np.sign(dv[ray])).astype(np.int64)
    # Entries: each live ray's start cell, then the cell after each of its events.
    c0 = _start_cell(u0, du[rays])
    r0 = _start_cell(v0, dv[rays])
    n_ev = np.bincount(np.searchsorted(rays, ray), minlength=len(rays))
    n_ent = n_ev + 1
    ptr_live = np.concatenate([[0], np.cumsum(n_ent)])
    total = int(ptr_live[-1])
    du_ent = np.zeros(total, np.int64)
    dv_ent = np.zeros(total, np.int64)
    is_start = np.zeros(total, bool)
    is_start[ptr_live[:-1]] = True
    ev_pos = np.flatnonzero(~is_start)  # events fill the non-start slots, in order
    du_ent[ev_pos], dv_ent[ev_pos] = step_u, step_v
    du_ent[ptr_live[:-1]] = c0
    dv_ent[ptr_live[:-1]] = r0
    # Cumulative sums restarted at each ray: subtract the running total before the ray's start.
    cu, cv = np.cumsum(du_ent), np.cumsum(dv_ent)
    first_live = np.repeat(ptr_live[:-1], n_ent)
    col = cu - (cu[first_live] - du_ent[first_live])
    row = cv - (cv[first_live] - dv_ent[first_live])
    if not ((col >= 0) & (col < w) & (row >= 0) & (row < h)).all():  # pragma: no cover - a bug guard
        raise AssertionError("ray traversal left the grid")
    ptr = np.zeros(len(theta) + 1, np.int64)
    counts = np.zeros(len(theta), np.int64)
    counts[rays] = n_ent
    np.cumsum(counts, out=ptr[1:])
    table = RayTable(n_cells=h * w, n_rays=len(theta), ptr=ptr, cells=(row * w + col).astype(np.int64),
                     first=first_live.astype(np.int64))
    for arr in (table.ptr, table.cells, table.first):
        arr.setflags(write=False)
    return table


def ray_visible_cells(
    occupied: NDArray[np.bool_], grid: GridSpec, origin_xy: tuple[float, float] = (0.0, 0.0),
    step_rad: float = 0.01,
) -> NDArray[np.bool_]:
    """bool [..., H, W]: cells some ray from ``origin_xy`` reaches (the "rays" rule of the module doc).

    ``occupied`` is bool [..., H, W] on ``grid``: one frame, or a stack of frames seen from the
    same origin (the work is then one pass over all of them).
    """
    occupied = np.asarray(occupied, dtype=bool)
    if occupied.shape[-2:] != grid.shape:
        raise ValueError(f"occupied has shape {occupied.shape}, the grid {grid.shape}")
    table = ray_table(grid, (float(origin_xy[0]), float(origin_xy[1])), float(step_rad))
    flat = occupied.reshape(-1, table.n_cells)
    n = len(flat)
    along = flat[:, table.cells]  # [F, E]: occupancy along every ray, in traversal order
    along[:, table.first] = False  # the cell holding the observer never stops a ray
    # Occupied cells met so far in the frame (a count below 2**16 when the table is that short).
    count = np.uint16 if len(table.cells) < 1 << 16 else np.int64
    before = np.cumsum(along.view(np.uint8), axis=1, dtype=count)
    before -= along
    reached = before == before[:, table.first]  # no occupied cell earlier on the same ray
    target = table.cells[None] if n == 1 else (np.arange(n) * table.n_cells)[:, None] + table.cells
    visible = np.zeros(flat.size, bool)
    visible[target[reached]] = True
    return visible.reshape(occupied.shape)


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
    rule: str = "rays",
    ray_step_rad: float = 0.01,
) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Observed OGM and per-agent visibility from a label image of :func:`rasterize_boxes`.

    ``labels`` int [H, W] (or a stack [F, H, W] of frames seen from the same origin, whose
    agents are numbered across the stack): -1 empty, else the agent index in [0, n_agents).
    Occupancy is ``labels >= 0``. ``rule`` is "rays" (:func:`ray_visible_cells`, every
    ``ray_step_rad``) or "centres" (:func:`visible_cells`). An agent is visible iff some cell of
    its footprint is visible; an agent with no cell on the grid (entirely outside it, or covered
    by lower-indexed agents) is not visible. Returns ``(obs_ogm, agent_visible)``: ``obs_ogm``
    uint8 like ``labels`` is 0 free (visible, unoccupied), 1 occupied (the whole footprint of
    every visible agent), 2 occluded (everything else, including the whole footprint of agents
    that are not visible); ``agent_visible`` is bool [n_agents].
    """
    labels = np.asarray(labels)
    if labels.size and labels.max(initial=-1) >= n_agents:
        raise ValueError(f"labels hold agent index {labels.max()} but n_agents is {n_agents}")
    occupied = labels >= 0
    if rule == "rays":
        visible = ray_visible_cells(occupied, grid, origin_xy, ray_step_rad)
    elif rule == "centres":
        frames = occupied.reshape(-1, *grid.shape)
        visible = np.stack([visible_cells(f, grid, origin_xy) for f in frames]).reshape(occupied.shape)
    else:
        raise ValueError(f"rule must be rays or centres, got {rule!r}")
    seen = labels[visible & occupied]
    agent_visible = np.bincount(seen, minlength=n_agents)[:n_agents] > 0
    obs = np.where(visible, np.uint8(FREE), np.uint8(OCCLUDED))
    if n_agents == 0:  # an empty keyframe (e.g. nuScenes v1.0-test): everything visible is free
        return obs, agent_visible
    footprint_seen = occupied & agent_visible[np.maximum(labels, 0)]
    obs[footprint_seen] = OCCUPIED
    obs[occupied & ~footprint_seen] = OCCLUDED
    return obs, agent_visible
