"""Lane polylines in torch: projection, arc-length interpolation, nearest lane point.

Input is the cache's ``lanes`` [B, L, P, 3] = (x, y, yaw) in the ego frame at t (metres,
radians) with ``lanes_mask`` [B, L, P]. The cache writes each row's valid points as a prefix
(a row shorter than P has fewer points); here a row is its longest valid prefix, so any point
after the first masked one is ignored. A row needs two points (one segment) to be used.

The kernels run many small ops on CPU, where each op's fixed cost outweighs its arithmetic:
they read per-segment quantities from one table (`LaneRows.table`) with one gather, and the
nearest-lane search looks at the vertices a grid cell lists (`LaneSearch`) instead of all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import torch
import torch.nn.functional as F
from torch import Tensor

from bivo.plan.tensors import const

#: Cell size (m) of `nearest_lane`'s grid; a cell lists the vertices within one cell of it.
GRID_CELL_M = 3.0
#: Added (m^2) to the key of a lane vertex off the heading gate: above any squared distance in a
#: scene (lanes and plans lie within a few hundred metres of the ego), small enough that float32
#: still tells distances under it apart (to 0.06 m^2).
GATE_PENALTY = 1e6
#: Factor that puts the vertex index of a candidate that is not a minimum out of the running.
_PAST = 1e30
# Columns of `LaneRows.table`.
_AX, _AY, _DX, _DY, _LEN2, _YAW, _DYAW, _CUM, _LEN, _PEN = range(10)


def wrap_angle(a: Tensor) -> Tensor:
    """Angles (rad) wrapped to [-pi, pi)."""
    pi = const(math.pi, a)
    return torch.remainder(a + pi, const(2.0 * math.pi, a)) - pi


@dataclass(frozen=True)
class LaneRows:
    """Prepared lane rows of a batch (ego frame, metres, radians).

    ``xy`` [B, L, P, 2], ``yaw`` [B, L, P]; ``point_valid`` [B, L, P] (the prefix);
    ``seg`` [B, L, P-1, 2] segment vectors, ``seg_len`` [B, L, P-1] and ``seg_valid``
    [B, L, P-1] (properties, read from ``table``); ``cum`` [B, L, P] arc length at each point
    from the row's first point (constant after the last valid point, so rows are sorted for
    ``searchsorted``); ``n_seg`` [B, L] long;
    ``row_valid`` [B, L] (at least one segment). ``table`` [B, L, P, 10]: per point i, the
    segment from it to point i + 1 as (ax, ay, dx, dy, len2, yaw, dyaw, cum, len, pen): start,
    vector, squared length (>= 1e-12), heading at the start, wrapped heading change along it,
    arc length at the start, length, and pen 0 for a valid segment, inf otherwise (the last
    point of a row starts none).
    """

    xy: Tensor
    yaw: Tensor
    point_valid: Tensor
    cum: Tensor
    n_seg: Tensor
    row_valid: Tensor
    table: Tensor

    @staticmethod
    def build(lanes: Tensor, lanes_mask: Tensor) -> LaneRows:
        """From the cache arrays ``lanes`` [B, L, P, 3] and ``lanes_mask`` [B, L, P]."""
        if lanes.shape[2] < 2:  # no segment possible; pad so the kernels keep their shapes
            pad = 2 - lanes.shape[2]
            lanes = torch.cat([lanes, lanes.new_zeros(*lanes.shape[:2], pad, 3)], dim=2)
            lanes_mask = torch.cat([lanes_mask, lanes_mask.new_zeros(*lanes_mask.shape[:2], pad)], dim=2)
        valid = torch.cumprod(lanes_mask.to(torch.int8), dim=-1).bool()
        zero = const(0.0, lanes)
        pts = torch.where(valid[..., None], lanes, zero)
        # Per point, the step to the next one (the last point's is not a segment): dx, dy, dyaw.
        step = F.pad(pts[:, :, 1:] - pts[:, :, :-1], (0, 0, 0, 1))
        seg = step[..., :2]
        seg_valid = F.pad(valid[..., 1:], (0, 1))  # valid is a prefix: point i + 1 valid means i is too
        seg_len = torch.where(seg_valid, torch.linalg.vector_norm(seg, dim=-1), zero)
        cum = F.pad(torch.cumsum(seg_len[..., :-1], dim=-1), (1, 0))  # arc length at each point
        n_seg = seg_valid.sum(-1)
        len2 = (seg * seg).sum(-1).clamp_min_(const(1e-12, lanes))
        pen = torch.where(seg_valid, zero, const(math.inf, lanes))
        yaw = pts[..., 2]
        per_point = torch.stack([len2, yaw, wrap_angle(step[..., 2]), cum, seg_len, pen], -1)
        table = torch.cat([pts[..., :2], seg, per_point], -1)
        return LaneRows(pts[..., :2], yaw, valid, cum, n_seg, n_seg.bool(), table)

    @property
    def seg(self) -> Tensor:
        """[B, L, P-1, 2] segment vectors."""
        return self.table[:, :, :-1, _DX : _DY + 1]

    @property
    def seg_len(self) -> Tensor:
        """[B, L, P-1] segment lengths (0 where not a segment)."""
        return self.table[:, :, :-1, _LEN]

    @property
    def seg_valid(self) -> Tensor:
        """[B, L, P-1] bool: a segment between two valid points."""
        return self.table[:, :, :-1, _PEN] == 0

    @property
    def shape(self) -> tuple[int, int, int]:
        b, l_, p = self.yaw.shape
        return b, l_, p

    @cached_property
    def last_seg(self) -> Tensor:
        """[B, L, 1] long: index of each row's last valid segment (0 for a row without one)."""
        return (self.n_seg - 1).clamp_min_(0)[..., None]

    @cached_property
    def search(self) -> LaneSearch:
        """The vertex and grid tables of `nearest_lane` (see `LaneSearch`)."""
        return LaneSearch.build(self)


@dataclass(frozen=True)
class LaneSearch:
    """A batch's lane vertices laid out for `nearest_lane` (built once per `LaneRows`).

    Vertices are flattened, v = l * P + i. ``vert`` [4, B, V]: x, y, cos yaw, sin yaw of each;
    a vertex no valid segment touches sits at x = y = inf with heading (0, 0). The grid: cells
    of ``GRID_CELL_M`` from ``origin`` [2] (x0, y0), ``dims`` (nx, ny) cells, cell c = ix * ny +
    iy, frame f's cells numbered f * (nx * ny + 1) + c; each frame's cell nx * ny lies past its
    grid and holds one padding vertex (inf), so reading past the end of a frame's last run finds
    that padding, never another frame's vertex. ``by_cell`` [4, N + B]: the usable vertices and
    the paddings sorted by (frame, cell, vertex); ``vid`` [N + B] long their vertex index in the
    frame (V for a padding); ``start`` [B * (nx * ny + 1) + 1] long where each cell's run
    begins. The cells (x, y - 1 .. y + 1) are one run, so a point's 3 x 3 cells are three runs
    of at most ``width`` vertices. ``seg`` [10, B, V + 2]: ``LaneRows.table``
    column-major and flattened, with one invalid segment before and after, so v + 1 is the
    segment from vertex v and v the one into it. ``has_lane`` [B].
    """

    vert: Tensor
    origin: Tensor
    dims: tuple[int, int]
    by_cell: Tensor
    vid: Tensor
    start: Tensor
    width: int
    seg: Tensor
    has_lane: Tensor

    @staticmethod
    def build(rows: LaneRows) -> LaneSearch:
        b, l_, p = rows.shape
        v = l_ * p
        usable = (rows.point_valid & rows.row_valid[..., None]).view(1, b, v)
        vert = torch.stack([rows.xy[..., 0], rows.xy[..., 1], torch.cos(rows.yaw), torch.sin(rows.yaw)]).view(4, b, v)
        # Unusable vertices (and the padding vertex) at inf, heading (0, 0): off every gate.
        pad = const((math.inf, math.inf, 0.0, 0.0), vert)[:, None]  # [4, 1]
        vert = torch.where(usable, vert, pad[..., None])
        edge = const((0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, math.inf), rows.table)  # not a segment
        edge = edge[:, None, None].expand(10, b, 1)
        seg = torch.cat([edge, rows.table.view(b, v, 10).permute(2, 0, 1), edge], 2)
        has_lane = rows.row_valid.any(-1)
        dev = vert.device
        if v:
            xy = vert[:2]
            lo = xy.amin((1, 2))
            hi = torch.where(usable, xy, const(-math.inf, xy)).amax((1, 2))
            x_lo, y_lo, x_hi, y_hi, n_use = torch.cat([lo, hi, usable.sum().to(lo.dtype)[None]]).tolist()
        if not v or n_use == 0:  # no lane anywhere in the batch: nothing to search
            return LaneSearch(vert, vert.new_zeros(2), (1, 1), pad, torch.full((1,), v, device=dev),
                              torch.zeros(2, dtype=torch.long, device=dev), 1, seg, has_lane)
        cell = GRID_CELL_M
        # Two empty cells of margin below, three above: every vertex's 3 x 3 cells lie inside,
        # whatever the rounding.
        origin = lo - const(2.0 * cell, lo)
        nx, ny = int((x_hi - x_lo) // cell) + 6, int((y_hi - y_lo) // cell) + 6
        n_cells = nx * ny
        stride = n_cells + 1  # a frame's cells, then its padding's
        key = _cell_of(xy, origin, (nx, ny))  # [B, V]; inside the grid (unusable ones: any value)
        key = torch.cat([key, key.new_full((b, 1), n_cells)], 1)  # [B, V + 1]: then the frame's padding
        if b > 1:
            key += torch.arange(0, b * stride, stride, device=dev)[:, None]
        key[:, :-1].masked_fill_(~usable[0], b * stride)  # unusable: after every frame, cut below
        key = key.view(-1)
        order = key.sort(stable=True).indices[: int(n_use) + b]  # by frame, cell, then vertex
        vert1 = torch.cat([vert, pad[..., None].expand(4, b, 1)], 2)  # [4, B, V + 1]
        by_cell = vert1.reshape(4, b * (v + 1)).index_select(1, order)
        vid = order % (v + 1)
        start = F.pad(torch.cumsum(torch.bincount(key, minlength=b * stride + 1)[: b * stride], 0), (1, 0))
        width = int((start[3:] - start[:-3]).max())
        return LaneSearch(vert, origin, (nx, ny), by_cell, vid, start, width, seg, has_lane)


def _cell_of(xy: Tensor, origin: Tensor, dims: tuple[int, int], margin: int | None = None) -> Tensor:
    """Grid cell ``ix * ny + iy`` [...] long of points ``xy`` [2, ...], clamped to ``margin`` cells inside.

    Clamped after the conversion to integers, so any point (inf, NaN) gets a cell of the grid;
    ``margin`` None: not clamped (points known to lie inside).
    """
    shape = (2,) + (1,) * (xy.dim() - 1)
    ij = torch.div(xy - origin.view(shape), const(GRID_CELL_M, xy), rounding_mode="floor").long()
    if margin is not None:
        top = torch.tensor([dims[0] - 1 - margin, dims[1] - 1 - margin], device=xy.device).view(shape)
        ij = ij.clamp_(const(margin, ij), top)
    ix, iy = ij.unbind(0)
    return ix.mul_(dims[1]).add_(iy)


@dataclass(frozen=True)
class RowProjection:
    """Points projected onto every row, all [B, L, M] (metres, radians).

    ``s``: arc length of the foot point, with the first and last segments extended as lines
    (negative before the row's start, beyond its length after its end); ``dist``: distance to
    the row's polyline itself (not extended); ``lateral``: distance to the line of the
    segment that holds the foot point (unsigned); ``yaw``: the row's heading at the foot point
    (interpolated between points, held beyond the ends). Rows without a segment give inf.
    """

    s: Tensor
    dist: Tensor
    lateral: Tensor
    yaw: Tensor


def _interp_yaw(yaw_a: Tensor, dyaw: Tensor, u: Tensor) -> Tensor:
    """Heading at fraction ``u`` (clamped to [0, 1]) of a segment from ``yaw_a`` turning by ``dyaw``."""
    return wrap_angle(yaw_a + dyaw * u.clamp(const(0.0, u), const(1.0, u)))


def project_onto_rows(rows: LaneRows, pts: Tensor) -> RowProjection:
    """Project points ``pts`` [B, M, 2] onto every row of ``rows``; see :class:`RowProjection`.

    Cost is O(B * L * P * M); meant for a few points per frame (the ego, the goal).
    """
    m = pts.shape[1]
    inf = const(math.inf, pts)
    tab = rows.table[:, :, None, :-1]  # [B, L, 1, S, 10]: the segments
    a, d = tab[..., _AX : _AY + 1], tab[..., _DX : _DY + 1]
    q = pts[:, None, :, None, :]  # [B, 1, M, 1, 2]
    rel = q - a
    u = (rel * d).sum(-1) / tab[..., _LEN2]  # [B, L, M, S]
    diff = q - (a + u.clamp(const(0.0, u), const(1.0, u))[..., None] * d)
    dist2, k = ((diff * diff).sum(-1) + tab[..., _PEN]).min(-1, keepdim=True)  # nearest segment (first of equals)
    u_k = u.gather(-1, k)
    g = tab.expand(-1, -1, m, -1, -1).gather(-2, k[..., None].expand(-1, -1, -1, -1, 10))[..., 0, :]  # [B, L, M, 10]
    # Extend the first segment backwards and the last one forwards (u unclamped there).
    lo = torch.where(k.bool(), const(0.0, u), -inf)
    hi = torch.where(k == rows.last_seg[..., None], inf, const(1.0, u))
    s = g[..., _CUM : _CUM + 1] + u_k.clamp(lo, hi) * g[..., _LEN : _LEN + 1]
    # |d x (p - a)| / |d|, the cross product as a dot with the normal (-dy, dx).
    rel_k = pts[:, None] - g[..., _AX : _AY + 1]
    cross = rel_k[..., 1] * g[..., _DX] - rel_k[..., 0] * g[..., _DY]
    lateral = cross.abs() / g[..., _LEN].clamp_min(const(1e-6, u))
    yaw = _interp_yaw(g[..., _YAW], g[..., _DYAW], u_k[..., 0])
    out = torch.stack([s[..., 0], dist2[..., 0].sqrt(), lateral, yaw], -1)
    out = torch.where(rows.row_valid[:, :, None, None], out, const((math.inf, math.inf, math.inf, 0.0), out))
    return RowProjection(*out.unbind(-1))


def interpolate_rows(
    rows: LaneRows, s: Tensor, extrapolate: bool = True, inside: bool = True
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Points at arc lengths ``s`` [B, L, M] along each row: xy [B, L, M, 2], yaw [B, L, M], inside [B, L, M].

    Linear between the row's points. Outside [0, length] the first/last segment is extended as
    a straight line when ``extrapolate`` (yaw held at the end point); otherwise those points are
    NaN. ``inside`` says whether ``s`` lay on the row (None if not asked for with ``inside``).
    Rows without a segment give NaN.
    """
    k = torch.searchsorted(rows.cum, s.contiguous(), right=True).sub_(1)
    k = torch.minimum(k.clamp_min_(0), rows.last_seg)
    g = rows.table.gather(2, k[..., None].expand(-1, -1, -1, 10))  # [B, L, M, 10]
    u = (s - g[..., _CUM]) / g[..., _LEN].clamp_min(const(1e-9, s))
    xy = g[..., _AX : _AY + 1] + u[..., None] * g[..., _DX : _DY + 1]
    yaw = _interp_yaw(g[..., _YAW], g[..., _DYAW], u)
    on_row = (s >= const(0.0, s)) & (s <= rows.cum[:, :, -1:]) if inside or not extrapolate else None
    keep = rows.row_valid[:, :, None]
    if not extrapolate:
        keep = keep & on_row
    nan = const(math.nan, xy)
    return torch.where(keep[..., None], xy, nan), torch.where(keep, yaw, nan), on_row if inside else None


def nearest_lane(
    rows: LaneRows, pts: Tensor, yaw: Tensor, heading_gate_rad: float, max_chunk_elems: int
) -> tuple[Tensor, Tensor, Tensor]:
    """The nearest lane point to each of ``pts`` [B, M, 2] with heading ``yaw`` [B, M].

    Returns (dist2 [B, M] squared distance in m^2, dyaw [B, M] wrapped heading difference
    ``yaw - lane_yaw`` in rad, has_lane [B] whether the frame has any lane segment).

    "Nearest" is among lane points whose heading is within ``heading_gate_rad`` of ``yaw``
    (so a lane of the opposite direction, or a crossing connector, does not capture an ego that
    drives along its own lane); if no point of the frame passes the gate, among all points. The
    nearest vertex is found first (the first of equals in row, point order), then the distance
    is refined on its two adjacent segments (exact foot point; the heading is interpolated
    there). With no lane, both are 0.

    Search (exact): each point looks at the vertices of the 3 x 3 grid cells around its own
    (`LaneSearch`); where the nearest gated one there is closer than a cell size, no vertex
    outside them can be as close, and that is the answer. The other points (none passes the gate nearby, or they
    lie far from every lane) are searched over all vertices of their frame,
    ``max_chunk_elems`` elements at a time.
    """
    b, m = pts.shape[:2]
    S = rows.search
    if m == 0 or S.dims == (1, 1):  # no usable vertex in the batch
        z = torch.zeros(b, m, dtype=pts.dtype, device=pts.device)
        return z, z, S.has_lane
    gate_cos = math.cos(heading_gate_rad)
    p = pts.permute(2, 0, 1)  # [2, B, M]
    head = torch.stack([torch.cos(yaw), torch.sin(yaw)])  # [2, B, M]
    # The point's 3 x 3 cells as three runs (columns ix - 1 .. ix + 1, rows iy - 1 .. iy + 1);
    # clamped one cell inside the grid, which keeps them exact (the margin cells are empty).
    nx, ny = S.dims
    base = _cell_of(p, S.origin, S.dims, 1) - 1
    if b > 1:
        base += torch.arange(0, b * (nx * ny + 1), nx * ny + 1, device=base.device)[:, None]
    base = (base[:, None] + torch.tensor([-ny, 0, ny], device=base.device)[:, None]).reshape(-1)  # [B * 3 * M]
    first = S.start.index_select(0, base).view(b, 3, 1, m)
    stop = S.start.index_select(0, base + 3).view(b, 3, 1, m)
    # Entries past a run's end repeat the entry after it: a vertex of the same frame (an extra
    # candidate with its own key and index, which changes no certified minimum) or the frame's
    # padding (inf).
    width = S.width
    idx = torch.minimum(first + const(tuple(range(width)), first)[:, None], stop).view(-1)  # [B * 3 * W * M]
    cand = S.by_cell.index_select(1, idx).view(4, b, 3 * width, m)
    key = _gated_key(p[:, :, None], head[:, :, None], cand, gate_cos)  # [B, 3W, M]
    best = key.amin(1, keepdim=True)  # [B, 1, M]
    # The first of equal keys in vertex order: the smallest vertex index among the minima
    # (key - best is 0 there and positive, times 1e30, elsewhere).
    vid = S.vid.index_select(0, idx).view(b, 3 * width, m).to(pts.dtype)
    vidx = vid.add_((key - best).mul_(const(_PAST, key))).amin(1).long().clamp_(0, S.vert.shape[2] - 1)
    best = best[:, 0]
    # Not certain (no gated vertex within a cell size): search all vertices of the frame.
    redo = (best >= const((0.99 * GRID_CELL_M) ** 2, best)) & S.has_lane[:, None]
    if bool(redo.any()):
        vidx = vidx.index_put(redo.nonzero(as_tuple=True), _nearest_everywhere(S, p, head, redo, gate_cos,
                                                                              max_chunk_elems))
    d2, dyaw = _refine(S, pts, yaw, vidx)
    zero = const(0.0, d2)
    lane = S.has_lane[:, None]
    return torch.where(lane, d2, zero), torch.where(lane, dyaw, zero), S.has_lane


def _gated_key(p: Tensor, head: Tensor, vert: Tensor, gate_cos: float) -> Tensor:
    """Squared distance (m^2) from points ``p`` [2, ...] with heading ``head`` [2, ...] (cos, sin)
    to vertices ``vert`` [4, ...] (x, y, cos, sin), broadcast, + ``GATE_PENALTY`` off the gate.

    The penalty ranks every vertex off the gate after all on it (and among themselves by
    distance). Arithmetic, not ``torch.where``: a boolean select runs 20-50x slower per element
    on CPU.
    """
    d = p - vert[:2]
    d = d * d
    key = d[0] + d[1]
    h = head * vert[2:]
    return key.add_(h[0].add_(h[1]).lt_(gate_cos), alpha=GATE_PENALTY)


def _nearest_everywhere(
    S: LaneSearch, p: Tensor, head: Tensor, redo: Tensor, gate_cos: float, max_chunk_elems: int
) -> Tensor:
    """Flat index of the nearest vertex by `_gated_key` of the points where ``redo`` [B, M]."""
    bi, mi = redo.nonzero(as_tuple=True)
    pr, hr = p[:, bi, mi, None], head[:, bi, mi, None]  # [2, n, 1]
    out = torch.empty(bi.shape[0], dtype=torch.long, device=p.device)
    step = max(1, max_chunk_elems // S.vert.shape[2])
    for s0 in range(0, bi.shape[0], step):
        sl = slice(s0, s0 + step)
        out[sl] = _gated_key(pr[:, sl], hr[:, sl], S.vert[:, bi[sl]], gate_cos).min(-1).indices  # first minimum
    return out


def _refine(S: LaneSearch, pts: Tensor, yaw: Tensor, vidx: Tensor) -> tuple[Tensor, Tensor]:
    """Squared distance and wrapped heading difference at the foot point on the segments beside ``vidx``.

    Of the segment into vertex ``vidx`` and the one out of it, the nearer valid one (the first
    on a tie).
    """
    b, m = vidx.shape
    g = S.seg.gather(2, torch.cat([vidx, vidx + 1], 1).expand(10, b, 2 * m)).view(10, b, 2, m)  # into, out of
    _, _, _, _, len2, yaw_a, dyaw, _, _, pen = g.unbind(0)
    a, d = g[_AX : _AY + 1], g[_DX : _DY + 1]
    q = pts.permute(2, 0, 1)[:, :, None]  # [2, B, 1, M]
    u = ((q - a) * d).sum(0).div_(len2).clamp_(const(0.0, pts), const(1.0, pts))
    diff = q - (a + u * d)
    d2 = (diff * diff).sum(0).add_(pen)  # [B, 2, M], inf where not a segment
    lane_yaw = wrap_angle(yaw_a + dyaw * u)
    d2_in, d2_out = d2.unbind(1)
    after = d2_out < d2_in
    yaw_in, yaw_out = lane_yaw.unbind(1)
    return torch.where(after, d2_out, d2_in), wrap_angle(yaw - torch.where(after, yaw_out, yaw_in))
