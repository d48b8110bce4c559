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

import math
from dataclasses import dataclass, fields, replace

import torch
import torch.nn.functional as F
from torch import Tensor

from bivo.plan.config import PlannerConfig
from bivo.plan.lanes import LaneRows, nearest_lane
from bivo.plan.spline import kinematics
from bivo.plan.tensors import as_dtype, const, finite

TERMS: tuple[str, ...] = ("lane", "heading", "goal", "control", "collision")
_EXP2_FLOOR = -80.0 * math.log2(math.e)
#: Agents whose RBF exponent is below -PRUNE_EXPONENT at every candidate are left out of a step.
PRUNE_EXPONENT = 40.0
#: A chunk of the collision kernel costs about as much in op overheads as this many (candidate,
#: agent) pairs: rows of (frame, step) pairs join a chunk while padding them wastes less.
_CHUNK_OVERHEAD_PAIRS = 16384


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


def _weight(config: PlannerConfig, w: float, steps: int, like: Tensor) -> Tensor:
    """A term's weight ``w`` times the step reduction (1, or 1 / K for "mean"), as a 0-d tensor."""
    red = 1.0 / steps if config.step_reduction == "mean" else 1.0
    return const(w * red, like)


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
    return d2.view(b, j, k), (dyaw * dyaw).view(b, j, k)


def control_terms(traj: Tensor, config: PlannerConfig, kin: tuple[Tensor, Tensor, Tensor] | None = None) -> Tensor:
    """Per-state ``yaw_rate^2 + a^2`` [..., K] of DiffStack's step controls (module docstring).

    ``kin``: the `kinematics` of ``traj`` [..., K, 7], if already computed.
    """
    _, accel, yaw_rate = kin if kin is not None else kinematics(traj, config.standstill_speed_mps)
    u = torch.stack([yaw_rate, accel], -1)
    u = torch.cat([(u[..., :-1, :] + u[..., 1:, :]) * const(0.5, u), u[..., -1:, :]], dim=-2)
    return (u * u).sum(-1)


def goal_term(traj: Tensor, goal: Tensor) -> Tensor:
    """Squared distance (m^2) [B, J] from the last state to the goal position ``goal`` [B, >=2]."""
    d = traj[:, :, -1, :2] - goal[:, None, :2]
    return (d * d).sum(-1)


def goal_and_control(
    traj: Tensor, goal: Tensor, config: PlannerConfig, kin: tuple[Tensor, Tensor, Tensor] | None = None
) -> tuple[Tensor, Tensor]:
    """The weighted goal and control terms [B, J] of ``traj`` [B, J, K, 7] (``kin``: its kinematics)."""
    k = traj.shape[2]
    goal_w = _weight(config, config.w_goal * config.goal_scale, k, traj)
    ctrl = control_terms(traj, config, kin).sum(-1)
    return goal_w * goal_term(traj, as_dtype(goal, traj.dtype)), _weight(config, config.w_control, k, traj) * ctrl


def lane_and_heading(traj: Tensor, rows: LaneRows, config: PlannerConfig) -> tuple[Tensor, Tensor]:
    """The weighted lane and heading terms [B, J] of ``traj`` [B, J, K, 7] against ``rows`` (its dtype)."""
    k = traj.shape[2]
    lane2, head2 = lane_terms(traj, rows, config)
    return (_weight(config, config.w_lane, k, traj) * lane2.sum(-1),
            _weight(config, config.w_heading, k, traj) * head2.sum(-1))


@dataclass(frozen=True)
class EgoSide:
    """The candidates' side of `collision_term`, the same for every agent set.

    ``lo``, ``hi`` [B, 2, T, 1]: per (frame, step t = 1 .. K-1) the bounding box of the
    candidates' finite positions (m); ``e_aug`` [B * T, 4, J]: (x, y, |e|^2, 1) per candidate.
    """

    lo: Tensor
    hi: Tensor
    e_aug: Tensor

    @staticmethod
    def of(ego_xy: Tensor) -> EgoSide:
        """From the candidates' positions ``ego_xy`` [B, J, K, 2] (state 0 left out)."""
        b, j, k, _ = ego_xy.shape
        e = ego_xy[:, :, 1:].permute(0, 3, 2, 1)  # [B, 2, T, J]
        lo, hi = _box(e)
        e_aug = torch.cat([e, (e * e).sum(1, keepdim=True), torch.ones_like(e[:, :1])], 1)  # [B, 4, T, J]
        return EgoSide(lo, hi, e_aug.transpose(1, 2).reshape(b * (k - 1), 4, j))


def _box(e: Tensor) -> tuple[Tensor, Tensor]:
    """Per (frame, step), the box [B, 2, T, 1] of positions ``e`` [B, 2, T, J] that are finite."""
    fin = finite(e[:, :1] + e[:, 1:])  # the sum is finite iff both coordinates are
    inf = const(float("inf"), e)
    return torch.where(fin, e, inf).amin(-1, keepdim=True), torch.where(fin, e, -inf).amax(-1, keepdim=True)


def _near_agents(ego: Tensor, ag: Tensor, ok: Tensor, reach2: float) -> Tensor:
    """bool [B, T, N]: agent n may come within ``sqrt(reach2)`` m of some candidate at step t.

    ``ego`` [B, J, T, 2], ``ag`` [B, N, T, 2], ``ok`` [B, N, T]. The bound is the distance from
    the agent to the bounding box of all candidates' positions at that step, a lower bound of
    its distance to each of them; False is exact (no candidate is within reach there). Candidates
    with non-finite positions (unused slots) do not widen the box.
    """
    lo, hi = _box(ego.permute(0, 3, 2, 1))
    return _near_agents_t(lo, hi, ag.permute(0, 3, 2, 1), ok.transpose(1, 2), reach2)


def _near_agents_t(lo: Tensor, hi: Tensor, ag_t: Tensor, ok_t: Tensor, reach2: float) -> Tensor:
    """`_near_agents` for boxes ``lo``, ``hi`` [B, 2, T, 1] and agents ``ag_t`` [B, 2, T, N], ``ok_t`` [B, T, N]."""
    gap = torch.maximum(lo - ag_t, ag_t - hi).clamp_min_(const(0.0, lo))  # [B, 2, T, N]
    gap = gap * gap
    gx, gy = gap.unbind(1)
    return ((gx + gy) < const(reach2, lo)) & ok_t


def _chunks(counts: list[int], j: int, max_elems: int) -> list[tuple[int, int, int]]:
    """(start, stop, width) over rows sorted by ``counts`` (descending): padding a row to its
    chunk's width wastes less than a chunk's overheads, and a chunk stays within ``max_elems``."""
    slack = max(1, _CHUNK_OVERHEAD_PAIRS // max(1, j))
    out, start = [], 0
    for i in range(1, len(counts) + 1):
        width = counts[start]
        if i == len(counts) or width - counts[i] > slack or (i + 1 - start) * width * j > max_elems:
            out.append((start, i, width))
            start = i
    return out


def collision_term(
    ego_xy: Tensor,
    agents_xy: Tensor,
    agents_mask: Tensor,
    agents_weight: Tensor,
    config: PlannerConfig,
    ego: EgoSide | None = None,
) -> Tensor:
    """``sum_n sum_{k>=1} w_n exp(-d_nk^2 / (2 sigma^2))`` [B, J] (unweighted by ``w_collision``).

    ``ego_xy`` [B, J, K, 2], ``agents_xy`` [B, N, K, 2] (m, ego frame), ``agents_mask`` [B, N, K],
    ``agents_weight`` [B, N]. Per (frame, step), only the agents that can come within reach of a
    candidate enter (``_near_agents``; reach: exp(-d^2 / (2 sigma^2)) = exp(-PRUNE_EXPONENT), so
    the pairs left out add at most ``sum_n w_n (K - 1) e^-40`` to any candidate's term, below
    float32 rounding of any cost). The (frame, step) rows are sorted by how many agents they
    keep and cut into chunks of similar counts; per chunk, one batched matmul gives the
    exponents ``-(|e|^2 + |a|^2 - 2 e.a) / (2 sigma^2)`` laid out [agents, candidates] and a
    second one their weighted sum, a (1 x n) (n x J) product (a matrix times one column, the
    other way round, is 9x slower on CPU). No loop runs over candidates or agents. ``ego``:
    ``EgoSide.of(ego_xy)``, if already made.
    """
    b, j, k, _ = ego_xy.shape
    n = agents_xy.shape[1]
    if n == 0 or k < 2 or j == 0:
        return ego_xy.new_zeros(b, j)
    t = k - 1
    dtype = ego_xy.dtype
    ego = ego or EgoSide.of(ego_xy)
    ag = as_dtype(agents_xy[:, :, 1:], dtype).permute(0, 3, 2, 1)  # [B, 2, T, N]
    w = as_dtype(agents_weight, dtype)
    # A state counts if it is in the mask, finite (x + y is finite iff both are) and weighted.
    ok = as_dtype(agents_mask[:, :, 1:], torch.bool).transpose(1, 2) & finite(ag[:, 0] + ag[:, 1])
    ok &= (w != const(0.0, w))[:, None]
    near = _near_agents_t(ego.lo, ego.hi, ag, ok, 2.0 * config.rbf_sigma2_m2 * PRUNE_EXPONENT).reshape(b * t, n)
    row, agent = near.nonzero(as_tuple=True)  # the (frame-step, agent) pairs in reach, row-major
    if row.shape[0] == 0:
        return ego_xy.new_zeros(b, j)
    dev = ego_xy.device
    counts = torch.bincount(row, minlength=b * t)
    counts_l = counts.tolist()
    # Rows with an agent in reach, most agents first: chunks of similar widths (`_chunks`).
    order = sorted((r for r in range(b * t) if counts_l[r]), key=lambda r: -counts_l[r])
    keep = counts_l[order[0]]
    perm = torch.tensor(order, device=dev)
    # Per row, the agents in reach (in agent order), padded with agent n (weight 0); then the
    # rows in `order`. Indices into the (frame-step, agent) table below.
    pos = torch.arange(row.shape[0], device=dev) - (torch.cumsum(counts, 0) - counts)[row]
    slots = torch.full((b * t, keep), n, dtype=torch.long, device=dev)
    slots[row, pos] = agent
    slots = slots.index_select(0, perm).add_(perm[:, None] * (n + 1))
    # In base 2 (exp2 runs twice as fast as exp on CPU): phi = 2^(scale d^2), scale = -log2(e) / (2 sigma^2);
    # scale d^2 = [-2 scale a, scale, scale |a|^2] . [e, |e|^2, 1]: one matmul gives the exponents.
    # Per (frame-step, agent): those four factors and the weight; agent n: all 0.
    scale = -0.5 / config.rbf_sigma2_m2 * math.log2(math.e)
    ax, ay = ag.unbind(1)  # [B, T, N]
    sc = const(scale, ax)
    a2 = (ax * ax).add_(ay * ay).mul_(sc)
    factors = torch.stack([ax * const(-2.0 * scale, ax), ay * const(-2.0 * scale, ax), sc.expand_as(ax), a2,
                           w[:, None, :].expand(b, t, n)])
    factors = F.pad(factors, (0, 1)).view(5, -1).index_select(1, slots.view(-1)).view(5, len(order), keep)
    a_aug = factors[:4].permute(1, 2, 0)  # [R, n', 4]
    wt = factors[4, :, None]  # [R, 1, n']
    e_aug = ego.e_aug.index_select(0, perm)  # [R, 4, J]
    parts = []
    chunks = _chunks([counts_l[r] for r in order], j, config.max_chunk_elems)
    for s0, s1, width in chunks:
        a_c, e_c, w_c = a_aug, e_aug, wt
        if len(chunks) > 1:
            a_c, e_c, w_c = a_aug[s0:s1, :width], e_aug[s0:s1], wt[s0:s1, :, :width]
        # The exponent is floored at -80 / ln 2 (phi >= 2e-35, nothing next to any real term):
        # exp of lower values runs a slow underflow path, 20-50x slower on CPU. Rounding can make
        # d^2 slightly negative (phi a hair above 1); harmless, so no upper clamp.
        phi = torch.bmm(a_c, e_c).clamp_min_(_EXP2_FLOOR).exp2_()
        parts.append(torch.bmm(w_c, phi))
    col = (torch.cat(parts) if len(parts) > 1 else parts[0]).view(len(order), j)
    if b == 1:
        return col.sum(0, keepdim=True)
    frame = torch.tensor([r // t for r in order], device=dev)
    return ego_xy.new_zeros(b, j).index_add_(0, frame, col)


def frame_terms(
    traj: Tensor, goal: Tensor, lanes: Tensor, lanes_mask: Tensor, config: PlannerConfig, rows: LaneRows | None = None
) -> CostTerms:
    """The weighted terms of ``traj`` [B, J, K, 7] that do not depend on the agents (collision 0).

    ``goal`` [B, >=2] (x, y first), ``lanes`` [B, L, P, 3] with ``lanes_mask`` [B, L, P]; ego frame
    at t (``rows``: them as ``LaneRows.build`` prepares them in traj's dtype, if already built). A
    planner that costs one frame's candidates against several agent sets computes these once.
    """
    if rows is None:
        rows = LaneRows.build(as_dtype(lanes, traj.dtype), as_dtype(lanes_mask, torch.bool))
    lane, heading = lane_and_heading(traj, rows, config)
    goal_c, ctrl = goal_and_control(traj, goal, config)
    return CostTerms(lane=lane, heading=heading, goal=goal_c, control=ctrl, collision=traj.new_zeros(traj.shape[:2]))


def with_collision(
    terms: CostTerms,
    traj: Tensor,
    agents_xy: Tensor,
    agents_mask: Tensor,
    agents_weight: Tensor,
    config: PlannerConfig,
    ego: EgoSide | None = None,
) -> CostTerms:
    """``terms`` (from `frame_terms`) with the weighted collision term of ``traj`` against the agents.

    ``ego``: ``EgoSide.of(traj[..., :2])``, if already made.
    """
    col = collision_term(traj[..., :2], agents_xy, agents_mask, agents_weight, config, ego)
    return replace(terms, collision=_weight(config, config.w_collision, traj.shape[2], col) * col)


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
