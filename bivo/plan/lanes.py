"""Lane polylines in torch: projection, arc-length interpolation, nearest lane point.

Input is the cache's ``lanes`` [B, L, P, 3] = (x, y, yaw) in the ego frame at t (metres,
radians) with ``lanes_mask`` [B, L, P]. The cache writes each row's valid points as a prefix
(a row shorter than P has fewer points); here a row is its longest valid prefix, so any point
after the first masked one is ignored. A row needs two points (one segment) to be used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


def wrap_angle(a: Tensor) -> Tensor:
    """Angles (rad) wrapped to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class LaneRows:
    """Prepared lane rows of a batch (ego frame, metres, radians).

    ``xy`` [B, L, P, 2], ``yaw`` [B, L, P]; ``point_valid`` [B, L, P] (the prefix);
    ``seg`` [B, L, P-1, 2] segment vectors; ``seg_len`` [B, L, P-1]; ``seg_valid`` [B, L, P-1];
    ``cum`` [B, L, P] arc length at each point from the row's first point (constant after the
    last valid point, so rows are sorted for ``searchsorted``); ``n_seg`` [B, L] long;
    ``row_valid`` [B, L] (at least one segment).
    """

    xy: Tensor
    yaw: Tensor
    point_valid: Tensor
    seg: Tensor
    seg_len: Tensor
    seg_valid: Tensor
    cum: Tensor
    n_seg: Tensor
    row_valid: Tensor

    @staticmethod
    def build(lanes: Tensor, lanes_mask: Tensor) -> LaneRows:
        """From the cache arrays ``lanes`` [B, L, P, 3] and ``lanes_mask`` [B, L, P]."""
        if lanes.shape[2] < 2:  # no segment possible; pad so the kernels keep their shapes
            pad = 2 - lanes.shape[2]
            lanes = torch.cat([lanes, lanes.new_zeros(*lanes.shape[:2], pad, 3)], dim=2)
            lanes_mask = torch.cat([lanes_mask, lanes_mask.new_zeros(*lanes_mask.shape[:2], pad)], dim=2)
        valid = torch.cumprod(lanes_mask.to(torch.int8), dim=-1).bool()
        xy = torch.where(valid[..., None], lanes[..., :2], torch.zeros((), dtype=lanes.dtype, device=lanes.device))
        yaw = torch.where(valid, lanes[..., 2], torch.zeros((), dtype=lanes.dtype, device=lanes.device))
        seg = xy[:, :, 1:] - xy[:, :, :-1]
        seg_valid = valid[:, :, 1:] & valid[:, :, :-1]
        seg_len = torch.where(seg_valid, torch.linalg.vector_norm(seg, dim=-1), torch.zeros_like(seg[..., 0]))
        cum = torch.cat([torch.zeros_like(seg_len[:, :, :1]), torch.cumsum(seg_len, dim=-1)], dim=-1)
        n_seg = seg_valid.sum(-1)
        return LaneRows(xy, yaw, valid, seg, seg_len, seg_valid, cum, n_seg, n_seg > 0)

    @property
    def shape(self) -> tuple[int, int, int]:
        b, l_, p = self.yaw.shape
        return b, l_, p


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


def _interp_yaw(yaw_a: Tensor, yaw_b: Tensor, u: Tensor) -> Tensor:
    return wrap_angle(yaw_a + wrap_angle(yaw_b - yaw_a) * u.clamp(0.0, 1.0))


def project_onto_rows(rows: LaneRows, pts: Tensor) -> RowProjection:
    """Project points ``pts`` [B, M, 2] onto every row of ``rows``; see :class:`RowProjection`.

    Cost is O(B * L * P * M); meant for a few points per frame (the ego, the goal).
    """
    b, l_, p = rows.shape
    inf = torch.tensor(math.inf, dtype=pts.dtype, device=pts.device)
    a = rows.xy[:, :, None, :-1]  # [B, L, 1, S, 2]
    d = rows.seg[:, :, None]
    q = pts[:, None, :, None, :]  # [B, 1, M, 1, 2]
    len2 = (d * d).sum(-1).clamp_min(1e-12)
    u = ((q - a) * d).sum(-1) / len2  # [B, L, M, S]
    foot = a + u.clamp(0.0, 1.0)[..., None] * d
    dist2 = ((q - foot) ** 2).sum(-1)
    dist2 = torch.where(rows.seg_valid[:, :, None], dist2, inf)
    k = dist2.argmin(-1, keepdim=True)  # [B, L, M, 1]: nearest segment
    last = (rows.n_seg - 1).clamp_min(0)[:, :, None, None]
    u_k = u.gather(-1, k)
    # Extend the first segment backwards and the last one forwards (u unclamped there).
    u_ext = torch.where(k == 0, u_k.clamp(max=1.0), u_k.clamp(0.0, 1.0))
    u_ext = torch.where(k == last, torch.where(k == 0, u_k, u_k.clamp_min(0.0)), u_ext)
    seg_len = rows.seg_len[:, :, None].expand(-1, -1, pts.shape[1], -1).gather(-1, k)
    cum = rows.cum[:, :, None, :-1].expand(-1, -1, pts.shape[1], -1).gather(-1, k)
    s = (cum + u_ext * seg_len).squeeze(-1)
    dk = d.expand(-1, -1, pts.shape[1], -1, -1).gather(-2, k[..., None].expand(-1, -1, -1, -1, 2)).squeeze(-2)
    ak = a.expand(-1, -1, pts.shape[1], -1, -1).gather(-2, k[..., None].expand(-1, -1, -1, -1, 2)).squeeze(-2)
    rel = pts[:, None] - ak
    lateral = (dk[..., 0] * rel[..., 1] - dk[..., 1] * rel[..., 0]).abs() / torch.linalg.vector_norm(
        dk, dim=-1
    ).clamp_min(1e-6)
    yaw_a = rows.yaw[:, :, None, :-1].expand(-1, -1, pts.shape[1], -1).gather(-1, k).squeeze(-1)
    yaw_b = rows.yaw[:, :, None, 1:].expand(-1, -1, pts.shape[1], -1).gather(-1, k).squeeze(-1)
    yaw = _interp_yaw(yaw_a, yaw_b, u_k.squeeze(-1))
    ok = rows.row_valid[:, :, None]
    return RowProjection(
        s=torch.where(ok, s, inf),
        dist=torch.where(ok, dist2.gather(-1, k).squeeze(-1).sqrt(), inf),
        lateral=torch.where(ok, lateral, inf),
        yaw=torch.where(ok, yaw, torch.zeros_like(yaw)),
    )


def interpolate_rows(rows: LaneRows, s: Tensor, extrapolate: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """Points at arc lengths ``s`` [B, L, M] along each row: xy [B, L, M, 2], yaw [B, L, M], inside [B, L, M].

    Linear between the row's points. Outside [0, length] the first/last segment is extended as
    a straight line when ``extrapolate`` (yaw held at the end point); otherwise those points are
    NaN. ``inside`` says whether ``s`` lay on the row. Rows without a segment give NaN.
    """
    n_seg = rows.n_seg[:, :, None]
    k = torch.searchsorted(rows.cum.contiguous(), s.contiguous(), right=True) - 1
    k = torch.minimum(k.clamp_min(0), (n_seg - 1).clamp_min(0))
    seg_len = rows.seg_len.gather(-1, k)
    u = (s - rows.cum.gather(-1, k)) / seg_len.clamp_min(1e-9)
    kk = k[..., None].expand(-1, -1, -1, 2)
    xy = rows.xy.gather(-2, kk) + u[..., None] * rows.seg.gather(-2, kk)
    yaw = _interp_yaw(rows.yaw.gather(-1, k), rows.yaw.gather(-1, k + 1), u)
    length = rows.cum.gather(-1, n_seg.clamp_min(0))
    inside = (s >= 0) & (s <= length)
    keep = n_seg > 0
    if not extrapolate:
        keep = keep & inside
    nan = torch.tensor(math.nan, dtype=xy.dtype, device=xy.device)
    return torch.where(keep[..., None], xy, nan), torch.where(keep, yaw, nan), inside


def nearest_lane(
    rows: LaneRows, pts: Tensor, yaw: Tensor, heading_gate_rad: float, max_chunk_elems: int
) -> tuple[Tensor, Tensor, Tensor]:
    """The nearest lane point to each of ``pts`` [B, M, 2] with heading ``yaw`` [B, M].

    Returns (dist2 [B, M] squared distance in m^2, dyaw [B, M] wrapped heading difference
    ``yaw - lane_yaw`` in rad, has_lane [B] whether the frame has any lane segment).

    "Nearest" is among lane points whose heading is within ``heading_gate_rad`` of ``yaw``
    (so a lane of the opposite direction, or a crossing connector, does not capture an ego that
    drives along its own lane); if no point of the frame passes the gate, among all points. The
    nearest vertex is found first, then the distance is refined on its two adjacent segments
    (exact foot point; the heading is interpolated there). With no lane, both are 0.
    """
    b, l_, p = rows.shape
    m = pts.shape[1]
    dtype, dev = pts.dtype, pts.device
    if l_ * p == 0 or m == 0:
        z = torch.zeros(b, m, dtype=dtype, device=dev)
        return z, z, torch.zeros(b, dtype=torch.bool, device=dev)
    q = rows.xy.reshape(b, l_ * p, 2)
    qc = torch.stack([torch.cos(rows.yaw), torch.sin(rows.yaw)], -1).reshape(b, l_ * p, 2)
    # A vertex counts if a valid segment touches it (lone points have no direction).
    seg_v = rows.seg_valid
    touched = torch.zeros_like(rows.point_valid)
    touched[:, :, :-1] |= seg_v
    touched[:, :, 1:] |= seg_v
    touched = touched.reshape(b, l_ * p)
    # Penalties in m^2: above any squared distance in a scene (lanes and plans lie within a few
    # hundred metres of the ego), small enough that float32 still resolves distances under them.
    gate_pen, unusable_pen = 1e6, 4e6
    # key = |q|^2 - 2 p.q (+ penalty for unusable vertices) = d2 - |p|^2, as one batched matmul.
    q_aug = torch.cat([-2.0 * q, ((q * q).sum(-1) + (~touched).to(dtype) * unusable_pen)[..., None]], -1)
    gate_cos = math.cos(heading_gate_rad)
    idx = torch.empty(b, m, dtype=torch.long, device=dev)
    step = max(1, max_chunk_elems // max(1, b * l_ * p))
    for s0 in range(0, m, step):
        pc = pts[:, s0 : s0 + step]
        key = torch.bmm(torch.cat([pc, torch.ones_like(pc[..., :1])], -1), q_aug.transpose(1, 2))  # [B, m', LP]
        yc = yaw[:, s0 : s0 + step]
        cos_d = torch.bmm(torch.stack([torch.cos(yc), torch.sin(yc)], -1), qc.transpose(1, 2))
        # Vertices off the heading gate rank after all that pass it; if none passes, every
        # vertex gets the same penalty and the nearest of all wins. In place: no allocation.
        key.add_(cos_d.lt_(gate_cos), alpha=gate_pen)
        idx[:, s0 : s0 + step] = key.min(-1).indices  # (first minimum; faster than argmin on CPU)
    lane_i = idx // p
    pt_i = idx % p
    xy = rows.xy.reshape(b, l_ * p, 2)
    yw = rows.yaw.reshape(b, l_ * p)
    best_d2 = torch.full((b, m), math.inf, dtype=dtype, device=dev)
    best_dyaw = torch.zeros(b, m, dtype=dtype, device=dev)
    seg_valid = torch.cat([rows.seg_valid, torch.zeros_like(rows.seg_valid[:, :, :1])], -1).reshape(b, l_ * p)
    for start in (pt_i - 1, pt_i):  # the segments before and after the nearest vertex
        ok = (start >= 0) & (start < p - 1)
        gi = (lane_i * p + start.clamp(0, p - 2)).clamp(0, l_ * p - 2)
        ok = ok & seg_valid.gather(1, gi)
        a = xy.gather(1, gi[..., None].expand(-1, -1, 2))
        e = xy.gather(1, (gi + 1)[..., None].expand(-1, -1, 2))
        d = e - a
        u = (((pts - a) * d).sum(-1) / (d * d).sum(-1).clamp_min(1e-12)).clamp(0.0, 1.0)
        foot = a + u[..., None] * d
        d2 = ((pts - foot) ** 2).sum(-1)
        ly = _interp_yaw(yw.gather(1, gi), yw.gather(1, gi + 1), u)
        better = ok & (d2 < best_d2)
        best_d2 = torch.where(better, d2, best_d2)
        best_dyaw = torch.where(better, wrap_angle(yaw - ly), best_dyaw)
    has_lane = rows.row_valid.any(-1)
    best_d2 = torch.where(has_lane[:, None], best_d2, torch.zeros_like(best_d2))
    return best_d2, best_dyaw, has_lane
