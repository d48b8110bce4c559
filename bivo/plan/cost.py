"""The planning cost ``C = C_hd + C_vd + C_ef + C_col + C_goal`` of trajectories, per term.

Trajectories are ``traj [B, J, K, 7]`` states ``[x, y, yaw, vx, vy, ax, ay]`` (ego frame at t;
K = 11 states, t .. t+T every dt). Terms, with DiffStack's ``LinearCost1`` ("corl_default"
weights, angle-wrap fix) per state k, then reduced over the states:

- lane ``C_vd``: 0.3 * squared distance (m^2) from the state's position to the nearest lane
  point, k = 0..K-1. DiffStack squares the distance to a per-frame reference point (the true
  ego future projected onto its lane); BiVO computes it "from the nearest lane at each spline
  point", so here the nearest point is sought for every state of every candidate: the exact
  foot point on the polyline, among lane points within 45 deg of the state's heading (any lane
  point if none is; see :func:`bivo.plan.lanes.nearest_lane`). No lane in the frame: 0.
- heading ``C_hd``: 0.3 * ``wrap(yaw - lane_yaw)^2`` (rad^2) at that same lane point.
- goal ``C_goal``: 0.5 * 0.1 * squared distance (m^2) from the last state to the goal
  position; 0.1 is DiffStack's factor inside the term (``PlannerConfig.goal_scale``).
- control ``C_ef``: 1.0 * ``(yaw_rate^2 + a^2)`` with DiffStack's per-step controls: the mean
  of the spline's values at states k and k+1 (the command that best tracks the spline over
  the step), the last state's own value at k = K-1. Kinematics as in :mod:`bivo.plan.spline`.
- collision ``C_col``: 20.0 * sum over agents n and states k = 1..K-1 (state 0 excluded) of
  ``w_n * exp(-d^2 / (2 sigma^2))``, sigma^2 = 2.0 m^2, d the ego-agent distance. ``w_n`` is the
  agent's weight: 1 for a visible agent's true future, ``pi_e / K`` for each of K sampled
  occluded trajectories (the paper's pi_k * phi; DiffStack instead took the RBF of a
  probability-weighted mean distance). Agents' missing states (mask False, or non-finite
  positions) contribute nothing.

Reduction over the states: the sum (DiffStack's planning cost, ``FanPlanner.get_cost_for_trajs``)
by default; ``step_reduction="mean"`` divides every term by K (DiffStack's reported hindsight
cost averages over the T+1 states). The argmin is the same either way. Terms are returned
weighted, so they add up to the total.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from bivo.plan.config import PlannerConfig
from bivo.plan.lanes import LaneRows, nearest_lane
from bivo.plan.spline import kinematics

TERMS: tuple[str, ...] = ("lane", "heading", "goal", "control", "collision")
_EXP_FLOOR = -80.0
#: Agents whose RBF exponent is below -PRUNE_EXPONENT at every candidate are left out of a step.
PRUNE_EXPONENT = 40.0


@dataclass(frozen=True)
class CostTerms:
    """Weighted cost terms, each [B, J] (or [B] for one trajectory per frame); see the module docstring."""

    lane: Tensor
    heading: Tensor
    goal: Tensor
    control: Tensor
    collision: Tensor

    @property
    def total(self) -> Tensor:
        return self.lane + self.heading + self.goal + self.control + self.collision

    def map(self, fn) -> CostTerms:
        """The same terms with ``fn`` applied to each tensor (indexing, masking, moving)."""
        return CostTerms(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    def as_dict(self) -> dict[str, Tensor]:
        """Terms and ``total`` by name (for tables)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["total"] = self.total
        return out


def lane_terms(traj: Tensor, rows: LaneRows, config: PlannerConfig) -> tuple[Tensor, Tensor]:
    """Per-state squared lane distance (m^2) and squared heading error (rad^2), each [B, J, K]."""
    b, j, k, _ = traj.shape
    d2, dyaw, _ = nearest_lane(
        rows,
        traj[..., :2].reshape(b, j * k, 2),
        traj[..., 2].reshape(b, j * k),
        config.lane_heading_gate_rad,
        config.max_chunk_elems,
    )
    return d2.reshape(b, j, k), (dyaw * dyaw).reshape(b, j, k)


def control_terms(traj: Tensor, config: PlannerConfig) -> Tensor:
    """Per-state ``yaw_rate^2 + a^2`` [B, J, K] of DiffStack's step controls (module docstring)."""
    _, accel, yaw_rate = kinematics(traj, config.standstill_speed_mps)
    u = torch.stack([yaw_rate, accel], -1)
    u = torch.cat([0.5 * (u[..., :-1, :] + u[..., 1:, :]), u[..., -1:, :]], dim=-2)
    return (u * u).sum(-1)


def goal_term(traj: Tensor, goal: Tensor) -> Tensor:
    """Squared distance (m^2) [B, J] from the last state to the goal position ``goal`` [B, >=2]."""
    return ((traj[:, :, -1, :2] - goal[:, None, :2]) ** 2).sum(-1)


def _near_agents(ego: Tensor, ag: Tensor, ok: Tensor, reach2: float) -> Tensor:
    """bool [B, T, N]: agent n may come within ``sqrt(reach2)`` m of some candidate at step t.

    ``ego`` [B, J, T, 2], ``ag`` [B, N, T, 2], ``ok`` [B, N, T]. The bound is the distance from
    the agent to the bounding box of all candidates' positions at that step, a lower bound of
    its distance to each of them; False is exact (no candidate is within reach there). Candidates
    with non-finite positions (unused slots) do not widen the box.
    """
    fin = torch.isfinite(ego).all(-1, keepdim=True)
    inf = torch.tensor(float("inf"), dtype=ego.dtype, device=ego.device)
    lo = torch.where(fin, ego, inf).amin(1)[:, None]  # [B, 1, T, 2]
    hi = torch.where(fin, ego, -inf).amax(1)[:, None]
    gap = (lo - ag).clamp_min(0.0) + (ag - hi).clamp_min(0.0)
    return (((gap * gap).sum(-1) < reach2) & ok).transpose(1, 2)


def collision_term(
    ego_xy: Tensor, agents_xy: Tensor, agents_mask: Tensor, agents_weight: Tensor, config: PlannerConfig
) -> Tensor:
    """``sum_n sum_{k>=1} w_n exp(-d_nk^2 / (2 sigma^2))`` [B, J] (unweighted by ``w_collision``).

    ``ego_xy`` [B, J, K, 2], ``agents_xy`` [B, N, K, 2] (m, ego frame), ``agents_mask`` [B, N, K],
    ``agents_weight`` [B, N]. Per (frame, step), only the agents that can come within reach of a
    candidate enter (``_near_agents``; reach: exp(-d^2 / (2 sigma^2)) = exp(-PRUNE_EXPONENT), so
    the pairs left out add at most ``sum_n w_n (K - 1) e^-40`` to any candidate's term, below
    float32 rounding of any cost). Per chunk of (frame, step) pairs, one batched matmul gives the
    exponents ``-(|e|^2 + |a|^2 - 2 e.a) / (2 sigma^2)`` and a second one the weighted sum over
    agents, so no loop runs over candidates or agents and the [J, N] block is touched 3 times.
    """
    b, j, k, _ = ego_xy.shape
    n = agents_xy.shape[1]
    if n == 0 or k < 2 or j == 0:
        return ego_xy.new_zeros(b, j)
    ego = ego_xy[:, :, 1:]
    ag = agents_xy[:, :, 1:].to(ego.dtype)
    zero = torch.zeros((), dtype=ego.dtype, device=ego.device)
    ok = agents_mask[:, :, 1:].bool() & torch.isfinite(ag).all(-1) & (agents_weight[:, :, None] != 0)
    ag = torch.where(ok[..., None], ag, zero)
    t = k - 1
    near = _near_agents(ego, ag, ok, 2.0 * config.rbf_sigma2_m2 * PRUNE_EXPONENT).reshape(b * t, n)
    keep = int(near.sum(1).max())
    if keep == 0:
        return ego_xy.new_zeros(b, j)
    # The agents in reach first, per (frame, step); the rest of the kept width has weight 0.
    order = torch.argsort((~near).to(torch.int8), dim=1, stable=True)[:, :keep]  # [BT, n']
    a = ag.permute(0, 2, 1, 3).reshape(b * t, n, 2).gather(1, order[..., None].expand(-1, -1, 2))
    w = agents_weight.to(ego.dtype)[:, None, :].expand(b, t, n).reshape(b * t, n).gather(1, order)
    wt = torch.where(near.gather(1, order), w, zero)[:, None, :]  # [BT, 1, n']
    scale = -0.5 / config.rbf_sigma2_m2
    e = ego.permute(0, 2, 1, 3).reshape(b * t, j, 2)
    # scale * d^2 = scale * [-2 a, 1, |a|^2] . [e, |e|^2, 1]: one matmul gives the exponents, laid
    # out [n', J] so that the weighted sum over agents is a (1 x n') (n' x J) product (a matrix
    # times one column, the other way round, is 9x slower on CPU).
    a_aug = scale * torch.cat([-2.0 * a, torch.ones_like(a[..., :1]), (a * a).sum(-1, keepdim=True)], -1)  # [BT, n', 4]
    e_aug = torch.cat([e, (e * e).sum(-1, keepdim=True), torch.ones_like(e[..., :1])], -1).transpose(1, 2)
    e_aug = e_aug.contiguous()  # [BT, 4, J]
    out = torch.empty(b * t, 1, j, dtype=ego.dtype, device=ego.device)
    step = max(1, config.max_chunk_elems // max(1, j * keep))
    for s in range(0, b * t, step):
        sl = slice(s, s + step)
        # The exponent is floored at -80 (phi >= 2e-35, nothing next to any real term): exp of
        # lower values runs a slow underflow path, 20-50x slower on CPU. Rounding can make d^2
        # slightly negative (phi a hair above 1); harmless, so no upper clamp.
        out[sl] = torch.bmm(wt[sl], torch.bmm(a_aug[sl], e_aug[sl]).clamp_min_(_EXP_FLOOR).exp_())
    return out.reshape(b, t, j).sum(1)


def frame_terms(
    traj: Tensor, goal: Tensor, lanes: Tensor, lanes_mask: Tensor, config: PlannerConfig, rows: LaneRows | None = None
) -> CostTerms:
    """The weighted terms of ``traj`` [B, J, K, 7] that do not depend on the agents (collision 0).

    ``goal`` [B, >=2] (x, y first), ``lanes`` [B, L, P, 3] with ``lanes_mask`` [B, L, P]; ego frame
    at t (``rows``: them as ``LaneRows.build`` prepares them in traj's dtype, if already built). A
    planner that costs one frame's candidates against several agent sets computes these once.
    """
    dtype = traj.dtype
    if rows is None:
        rows = LaneRows.build(lanes.to(dtype), lanes_mask.bool())
    lane2, head2 = lane_terms(traj, rows, config)
    ctrl = control_terms(traj, config)
    red = 1.0 / traj.shape[2] if config.step_reduction == "mean" else 1.0
    return CostTerms(
        lane=config.w_lane * red * lane2.sum(-1),
        heading=config.w_heading * red * head2.sum(-1),
        goal=config.w_goal * config.goal_scale * red * goal_term(traj, goal.to(dtype)),
        control=config.w_control * red * ctrl.sum(-1),
        collision=traj.new_zeros(traj.shape[:2]),
    )


def with_collision(
    terms: CostTerms,
    traj: Tensor,
    agents_xy: Tensor,
    agents_mask: Tensor,
    agents_weight: Tensor,
    config: PlannerConfig,
) -> CostTerms:
    """``terms`` (from `frame_terms`) with the weighted collision term of ``traj`` against the agents."""
    red = 1.0 / traj.shape[2] if config.step_reduction == "mean" else 1.0
    col = collision_term(traj[..., :2], agents_xy, agents_mask, agents_weight, config)
    return replace(terms, collision=config.w_collision * red * col)


def trajectory_cost(
    traj: Tensor,
    goal: Tensor,
    lanes: Tensor,
    lanes_mask: Tensor,
    agents_xy: Tensor,
    agents_mask: Tensor,
    agents_weight: Tensor,
    config: PlannerConfig,
) -> CostTerms:
    """Weighted cost terms [B, J] of ``traj`` [B, J, K, 7] (module docstring).

    ``goal`` [B, >=2] (x, y first), ``lanes`` [B, L, P, 3] with ``lanes_mask`` [B, L, P],
    agents as for :func:`collision_term`; all in the ego frame at t.
    """
    terms = frame_terms(traj, goal, lanes, lanes_mask, config)
    return with_collision(terms, traj, agents_xy, agents_mask, agents_weight, config)
