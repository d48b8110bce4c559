"""Candidate ego trajectories: terminal points on goal lanes (or a grid), splines, feasibility.

Everything is in the ego frame at t (m, rad, +x ahead, +y left), batched over frames B.

**Start state.** Position and heading from ``ego_state [B, 7] = [x, y, yaw, vx, vy, ax, ay]``;
speed ``v0 = max(vx cos yaw + vy sin yaw, 0)``, the signed speed along the heading with
reversing clamped to 0 (the candidate grids plan forward motion). The spline starts with
velocity ``v0 (cos yaw, sin yaw)``: DiffStack's planner takes a scalar speed, so side slip (and
finite-difference noise in the cache's velocity) is dropped here too.

**Goal lanes** (DiffStack's ``get_goal_lanes`` on the cache's rows). The goal is the true ego
state at t+T, ``goal [B, 3 or 7]`` (x, y, yaw first). Every lane row (see
:mod:`bivo.plan.lanes`) is projected onto by the goal; the row is a goal lane when

- the distance from the goal to the row's polyline is <= 20 m,
- the goal's distance to the line of the segment nearest to it is < 4.5 m (lateral), and
- ``|wrap(goal_yaw - lane_yaw)|`` < pi/4 at the goal's foot point on that segment.

DiffStack measures lateral offset in the frame of every lane point and heading at the lane's
first point; the foot point is the precise version of both. Rows of the cache that share a
stretch (branches) both qualify and then give near-identical candidates; ties in the argmin go
to the lower index.

**Lane terminal points.** For each goal lane, offset o (m, + left) and acceleration a
(m/s^2): ``vf = max(v0 + a T, 0)``, arc length ``s = s0 + (v0 + vf) / 2 * T`` from the ego's
projection ``s0`` onto that row (before the row's start ``s0`` is negative, on the extended
first segment), position = row point at ``s`` + ``o`` times the row's left normal there,
velocity ``vf`` along the row's heading there. Past the row's end the last segment is extended
(``PlannerConfig.extrapolate_lanes``; DiffStack dropped such points instead, which at speed
leaves only braking plans on the cache's 68 m of lane ahead).

**No goal lane.** Frames with no goal lane use DiffStack's grid around the constant-velocity
point: in the ego's heading frame, ``(dx + (v0 + vf) / 2 * T, dy)`` with heading ``yaw + dyaw``
and speed ``vf``. (ours: the same stop clamp as for lanes, so braking plans stop rather than
reverse; DiffStack's grid code also adds the start state twice, which is not reproduced.)

**Fixed size.** Slot j of the J = L * |offsets| * |accels| + |dx| |dy| |dyaw| |accels|
candidates always means the same thing: ``j = (l * n_off + i_off) * n_acc + i_acc`` for lane
row l, then the grid as ``((i_dx * n_dy + i_dy) * n_acc + i_acc) * n_dyaw + i_dyaw``
(DiffStack's order). ``valid`` is True where the slot's family is in use for the frame (lane
slots of goal lanes, or the grid when a frame has no goal lane) and the spline is dynamically
feasible (:func:`bivo.plan.spline.feasible`). :meth:`Candidates.compact` drops invalid slots;
``generate_candidates(..., only_in_use=True)`` skips the slots of the family not in use.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from bivo.plan.config import PlannerConfig
from bivo.plan.lanes import LaneRows, RowProjection, interpolate_rows, project_onto_rows, wrap_angle
from bivo.plan.spline import feasible, spline_trajectories
from bivo.plan.tensors import as_dtype, const


@dataclass(frozen=True)
class Candidates:
    """Candidate trajectories of B frames (ego frame at t).

    ``traj`` [B, J, K, 7] states ``[x, y, yaw, vx, vy, ax, ay]`` at t, t+dt, ..., t+T;
    ``valid`` [B, J]; ``slot`` [B, J] long, the slot in the full grid (module docstring);
    ``lane`` [B, J] long, the lane row (-1 on the grid); ``offset_m`` [B, J] lateral offset
    (grid: dy); ``accel_mps2`` [B, J] the grid acceleration; ``uses_lanes`` [B] whether the
    frame had a goal lane (else the grid is in use).
    """

    traj: Tensor
    valid: Tensor
    slot: Tensor
    lane: Tensor
    offset_m: Tensor
    accel_mps2: Tensor
    uses_lanes: Tensor

    @property
    def num(self) -> int:
        """J, the number of slots per frame."""
        return self.traj.shape[1]

    def compact(self) -> Candidates:
        """The valid candidates first (in slot order), J cut to the largest valid count (>= 1)."""
        order = first_in_use(self.valid)
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "uses_lanes":
                out[f.name] = v
            elif v.dim() == 2:
                out[f.name] = v.gather(1, order)
            else:
                idx = order.reshape(*order.shape, *([1] * (v.dim() - 2))).expand(-1, -1, *v.shape[2:])
                out[f.name] = v.gather(1, idx)
        return replace(self, **out)


@dataclass(frozen=True)
class CandidateSplines:
    """Candidate splines before the feasibility filter (what `Candidates` holds but ``valid``).

    ``traj`` [B, J, K, 7]; ``in_use`` [B, J]: the slot's family is in use for the frame;
    ``info`` [B, J, 4] float: (offset_m, accel_mps2, slot, lane) per slot (slot and lane are
    whole numbers, exact in float); ``uses_lanes`` [B].
    """

    traj: Tensor
    in_use: Tensor
    info: Tensor
    uses_lanes: Tensor

    def candidates(self, valid: Tensor) -> Candidates:
        """These splines as `Candidates` with validity ``valid`` [B, J]."""
        info = self.info
        return Candidates(self.traj, valid, info[..., 2].long(), info[..., 3].long(), info[..., 0], info[..., 1],
                          self.uses_lanes)


@dataclass(frozen=True)
class StartState:
    """The ego at t as the candidates start from it (ego frame at t).

    ``xy`` [B, 2] position (m), ``yaw`` [B] heading (rad) and ``head`` [B, 2] its (cos, sin),
    ``v0`` [B] the speed along the heading with reversing clamped to 0 (m/s; module docstring).
    """

    xy: Tensor
    yaw: Tensor
    head: Tensor
    v0: Tensor

    @staticmethod
    def of(ego_state: Tensor) -> StartState:
        """From ``ego_state`` [B, 7] ``[x, y, yaw, vx, vy, ax, ay]``."""
        yaw = ego_state[:, 2]
        head = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
        v0 = (ego_state[:, 3:5] * head).sum(-1)
        return StartState(ego_state[:, :2], yaw, head, v0.clamp_min(const(0.0, v0)))


def start_speed(ego_state: Tensor) -> Tensor:
    """``v0`` [B] (m/s): speed along the heading, reversing clamped to 0 (module docstring)."""
    return StartState.of(ego_state).v0


def goal_lanes(rows: LaneRows, goal: Tensor, config: PlannerConfig) -> Tensor:
    """Which rows are goal lanes, bool [B, L] (module docstring); ``goal`` [B, >=3]."""
    return _goal_lanes_of(rows, project_onto_rows(rows, goal[:, None, :2]), goal, config)


def _goal_lanes_of(rows: LaneRows, proj: RowProjection, goal: Tensor, config: PlannerConfig) -> Tensor:
    """`goal_lanes` from the goal's projection ``proj`` (its first point) onto the rows."""
    c = lambda v: const(v, goal)  # noqa: E731
    dyaw = wrap_angle(goal[:, None, 2] - proj.yaw[..., 0])
    ok = (
        (proj.dist[..., 0] <= c(config.goal_lane_range_m))
        & (proj.lateral[..., 0] < c(config.goal_lane_max_lateral_m))
        & (dyaw.abs() < c(config.goal_lane_max_heading_rad))
    )
    return ok & rows.row_valid


def _slot_info(config: PlannerConfig, n_rows: int, like: Tensor) -> tuple[Tensor, Tensor]:
    """(offset_m, accel_mps2, slot, lane) [n, 4] of the lane slots and of the grid slots (module docstring)."""
    return _slot_info_of(config, n_rows, like.dtype, like.device)


@functools.lru_cache(maxsize=64)
def _slot_info_of(
    config: PlannerConfig, n_rows: int, dtype: torch.dtype, device: torch.device
) -> tuple[Tensor, Tensor]:
    lane = [(off, acc, float(r)) for r in range(n_rows) for off in config.lane_offsets_m
            for acc in config.accelerations]
    grid = [(dy, acc, -1.0) for _ in config.fallback_dx_m for dy in config.fallback_dy_m
            for acc in config.accelerations for _ in config.fallback_dyaw_rad]
    rows = [(o, a, float(i), r) for i, (o, a, r) in enumerate(lane + grid)]
    with torch.inference_mode(False):
        info = torch.tensor(rows, dtype=dtype, device=device).reshape(-1, 4)
    return info[: len(lane)], info[len(lane) :]


def lane_terminals(
    rows: LaneRows, ego_state: Tensor, v0: Tensor, config: PlannerConfig, s0: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Terminal position and velocity [B, L*O*A, 2], offset and acceleration [B, L*O*A] per lane slot.

    ``s0`` [B, L, 1]: the ego's arc length on each row, if already projected.
    """
    pos, vel = _lane_ends(rows, ego_state, v0, config, s0)
    info = _slot_info(config, rows.shape[1], ego_state)[0].expand(pos.shape[0], -1, -1)
    return pos, vel, info[..., 0], info[..., 1]


def _lane_ends(
    rows: LaneRows, ego_state: Tensor, v0: Tensor, config: PlannerConfig, s0: Tensor | None
) -> tuple[Tensor, Tensor]:
    """Terminal position and velocity [B, L*O*A, 2] of the lane slots (`lane_terminals`)."""
    ends = _lane_end_states(rows, ego_state, v0, config, s0)
    return ends[..., :2], ends[..., 2:]


def _lane_end_states(
    rows: LaneRows, ego_state: Tensor, v0: Tensor, config: PlannerConfig, s0: Tensor | None
) -> Tensor:
    """Terminal (x, y, vx, vy) [B, L*O*A, 4] of the lane slots (`lane_terminals`)."""
    b, l_, _ = rows.shape
    # vf = max(v0 + a T, 0); the arc length travelled is (v0 + vf) / 2 * T.
    vf = (v0[:, None] + const(tuple(a * config.horizon_s for a in config.accelerations), v0)).clamp_min_(
        const(0.0, v0))  # [B, A]
    if s0 is None:
        s0 = project_onto_rows(rows, ego_state[:, None, :2]).s  # [B, L, 1]
    s = s0 + ((v0[:, None] + vf) * const(0.5 * config.horizon_s, v0))[:, None, :]  # [B, L, A]
    xy, yaw, _ = interpolate_rows(rows, s, extrapolate=config.extrapolate_lanes, inside=False)
    head = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)  # [B, L, A, 2]
    normal = head.flip(-1) * const((-1.0, 1.0), head)  # left of the lane: (-sin, cos)
    off = const(config.lane_offsets_m, v0)[:, None, None]  # [O, 1, 1]
    pos = xy[:, :, None] + off * normal[:, :, None]  # [B, L, O, A, 2]
    vel = (vf[:, None, :, None] * head)[:, :, None].expand_as(pos)
    return torch.cat([pos, vel], -1).view(b, -1, 4)


def grid_terminals(ego_state: Tensor, v0: Tensor, config: PlannerConfig) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Terminal position and velocity [B, G, 2], dy and acceleration [B, G] of the no-lane grid."""
    dtype, dev = ego_state.dtype, ego_state.device
    t = config.horizon_s
    axes = (config.fallback_dx_m, config.fallback_dy_m, config.accelerations, config.fallback_dyaw_rad)
    dx, dy, acc, dyaw = torch.meshgrid(*(torch.tensor(v, dtype=dtype, device=dev) for v in axes), indexing="ij")
    dx, dy, acc, dyaw = (v.reshape(-1) for v in (dx, dy, acc, dyaw))  # [G], DiffStack's order
    vf = (v0[:, None] + acc * t).clamp_min(0.0)  # [B, G]
    lon = dx + (v0[:, None] + vf) * 0.5 * t
    yaw0 = ego_state[:, 2:3]
    c, s = torch.cos(yaw0), torch.sin(yaw0)
    pos = torch.stack([ego_state[:, 0:1] + c * lon - s * dy, ego_state[:, 1:2] + s * lon + c * dy], -1)
    heading = yaw0 + dyaw
    vel = vf[..., None] * torch.stack([torch.cos(heading), torch.sin(heading)], -1)
    return pos, vel, dy.expand_as(vf), acc.expand_as(vf)


def first_in_use(mask: Tensor) -> Tensor:
    """Column order [B, J'] that puts the True entries of ``mask`` [B, J] first, in order; J' = max count (>= 1)."""
    if mask.shape[0] == 1 and mask.shape[1]:  # one frame: the True columns themselves (fewer ops)
        idx = mask[0].nonzero()
        return idx.view(1, -1) if idx.shape[0] else idx.new_zeros(1, 1)
    keep = max(int(mask.sum(1).max()), 1) if mask.numel() else 1
    return torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[:, :keep]


def candidate_splines(
    ego_state: Tensor,
    goal: Tensor,
    rows: LaneRows,
    config: PlannerConfig,
    only_in_use: bool = False,
    start: StartState | None = None,
) -> CandidateSplines:
    """The candidate slots of each frame before the feasibility filter (see `generate_candidates`).

    ``rows``: the frames' lanes as ``LaneRows.build`` prepares them in ego_state's dtype;
    ``start``: ``StartState.of(ego_state)``, if already made.
    """
    b = ego_state.shape[0]
    start = start or StartState.of(ego_state)
    v0 = start.v0
    goal = as_dtype(goal, ego_state.dtype)
    # The goal and the ego projected onto the rows at once (point 0: goal, 1: ego).
    proj = project_onto_rows(rows, torch.stack([goal[:, :2], ego_state[:, :2]], 1))
    sel = _goal_lanes_of(rows, proj, goal, config)  # [B, L]
    uses_lanes = sel.any(1)
    lane_info, grid_info = _slot_info(config, rows.shape[1], ego_state)
    # With only_in_use, a family no frame uses is never among the slots returned (the lane
    # slots come first and number at least the grid's in use), so it is not computed.
    any_lanes, all_lanes = torch.stack([uses_lanes.any(), uses_lanes.all()]).tolist()
    need_lanes = not only_in_use or any_lanes
    need_grid = not only_in_use or not all_lanes
    ends, in_use, info = [], [], []
    if need_lanes:
        ends.append(_lane_end_states(rows, ego_state, v0, config, proj.s[..., 1:2]))
        in_use.append(sel.repeat_interleave(config.candidates_per_lane, dim=1))
        info.append(lane_info)
    if need_grid:
        gp, gv, _, _ = grid_terminals(ego_state, v0, config)
        ends.append(torch.cat([gp, gv], -1))
        in_use.append((~uses_lanes)[:, None].expand(b, grid_info.shape[0]))
        info.append(grid_info)
    ends, in_use = torch.cat(ends, 1), torch.cat(in_use, 1)  # [B, n, 4] (pf, vf), [B, n]
    info = torch.cat(info).expand(b, -1, -1)
    if only_in_use:
        order = first_in_use(in_use)
        packed = torch.cat([ends, info], -1).gather(1, order[..., None].expand(-1, -1, 8))
        ends, info, in_use = packed[..., :4], packed[..., 4:], in_use.gather(1, order)
    start_v = v0[:, None] * start.head
    traj = spline_trajectories(start.xy[:, None], start_v[:, None], start.yaw[:, None], ends[..., :2], ends[..., 2:],
                               config)
    return CandidateSplines(traj, in_use, info, uses_lanes)


def generate_candidates(
    ego_state: Tensor,
    goal: Tensor,
    lanes: Tensor,
    lanes_mask: Tensor,
    config: PlannerConfig,
    only_in_use: bool = False,
    rows: LaneRows | None = None,
) -> Candidates:
    """The candidate slots of each frame (module docstring).

    ``ego_state`` [B, 7], ``goal`` [B, 3 or 7] (x, y, yaw, ...), ``lanes`` [B, L, P, 3],
    ``lanes_mask`` [B, L, P]; ego frame at t (m, rad, m/s). Returns :class:`Candidates` with all
    J = L * |offsets| * |accels| + |grid| slots, or with ``only_in_use`` just the slots of the
    family in use per frame (goal-lane slots, or the grid), in slot order, padded to the
    largest count in the batch (padding invalid). Splines and feasibility are computed only for
    the slots returned, so ``only_in_use`` saves most of the work. ``rows``: the lanes as
    ``LaneRows.build`` prepares them in ego_state's dtype, if already built.
    """
    if rows is None:
        rows = LaneRows.build(as_dtype(lanes, ego_state.dtype), as_dtype(lanes_mask, torch.bool))
    sp = candidate_splines(ego_state, goal, rows, config, only_in_use)
    return sp.candidates(sp.in_use & feasible(sp.traj, config))


def brake_trajectory(ego_state: Tensor, config: PlannerConfig, start: StartState | None = None) -> Tensor:
    """States [B, K, 7]: brake at ``brake_decel_mps2`` along the current heading until stopped.

    The plan of last resort when a frame has no valid candidate (always defined, needs no lane).
    ``start``: ``StartState.of(ego_state)``, if already made.
    """
    c = lambda v: const(v, ego_state)  # noqa: E731
    start = start or StartState.of(ego_state)
    v0 = start.v0[:, None]
    dec = config.brake_decel_mps2
    t = c(tuple(k * config.dt_s for k in range(config.steps)))
    tt = torch.minimum(t, v0 / c(dec))  # [B, K]: time spent braking
    s = v0 * tt - c(0.5 * dec) * tt * tt
    v = (v0 - c(dec) * tt).clamp_min(c(0.0))
    a = torch.where(v > c(1e-6), c(-dec), c(0.0))  # 0 from the stop on
    sva = torch.stack([s, v, a], -1)[..., None] * start.head[:, None, None]  # [B, K, 3, 2]: along the heading
    pos, vel, acc = sva.unbind(2)
    return torch.cat([start.xy[:, None] + pos, start.yaw[:, None, None].expand(-1, config.steps, 1), vel, acc], -1)
