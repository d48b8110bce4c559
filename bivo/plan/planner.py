"""The sampling planner (DiffStack's fan planner, BiVO's horizon) and the hindsight cost.

``Planner(config).plan(...)`` generates every candidate (:mod:`bivo.plan.candidates`), costs
the valid ones (:mod:`bivo.plan.cost`) and picks the argmin per frame, batched over B frames in
torch on the inputs' device. A frame with no valid candidate gets the brake plan
(:func:`bivo.plan.candidates.brake_trajectory`), flagged in ``PlanResult.fallback``.

Agents enter the collision term as positions ``[B, N, K, 2]`` with a mask ``[B, N, K]`` and a
weight ``[B, N]``; :func:`agent_set` builds them from visible agents (weight 1) and K sampled
occluded trajectories (weight ``pi_e / K`` each). The occlusion-agnostic baseline is
``pi_e = 0``; the oracle passes every agent's true future with weight 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from bivo.plan.candidates import (
    Candidates,
    StartState,
    brake_trajectory,
    candidate_splines,
    first_in_use,
    generate_candidates,
)
from bivo.plan.config import PlannerConfig
from bivo.plan.cost import (
    TERMS,
    CostTerms,
    EgoSide,
    goal_and_control,
    lane_and_heading,
    trajectory_cost,
    with_collision,
)
from bivo.plan.lanes import LaneRows
from bivo.plan.spline import feasible, kinematics
from bivo.plan.tensors import as_dtype, const, finite


@dataclass(frozen=True)
class PlanResult:
    """The plans of B frames (ego frame at t).

    ``traj`` [B, K, 7] chosen states; ``cost`` [B] its total; ``terms`` its weighted terms [B];
    ``index`` [B] long, its column in ``candidates`` / ``costs`` (-1: brake plan); ``slot`` [B]
    long, its slot in the full candidate grid (-1: brake plan), comparable across batches;
    ``fallback`` [B] bool, True where no candidate was valid and ``traj`` is the brake plan;
    ``candidates`` the evaluated set (the valid ones first when ``config.compact``); ``costs``
    [B, J] totals with inf where a candidate is invalid; ``all_terms`` the terms [B, J].
    """

    traj: Tensor
    cost: Tensor
    terms: CostTerms
    index: Tensor
    slot: Tensor
    fallback: Tensor
    candidates: Candidates
    costs: Tensor
    all_terms: CostTerms


def agent_set(
    visible_xy: Tensor,
    visible_mask: Tensor,
    sampled_xy: Tensor | None = None,
    sampled_mask: Tensor | None = None,
    pi_e: float = 1.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """Agents for the collision term: (xy [B, N+S, K, 2], mask [B, N+S, K], weight [B, N+S]).

    Visible agents ``visible_xy`` [B, N, K, 2] (true futures) get weight 1. Sampled occluded
    trajectories ``sampled_xy`` [B, S, K, 2] get ``pi_e / K_b`` each, K_b the number of samples
    of frame b with at least one valid, finite state (the paper's pi_k = pi_e / K).
    """
    vmask = visible_mask.bool()
    vw = torch.ones(visible_xy.shape[:2], dtype=visible_xy.dtype, device=visible_xy.device)
    if sampled_xy is None:
        return visible_xy, vmask, vw
    smask = (
        sampled_mask.bool()
        if sampled_mask is not None
        else torch.ones(sampled_xy.shape[:3], dtype=torch.bool, device=sampled_xy.device)
    )
    alive = (smask & torch.isfinite(sampled_xy).all(-1)).any(-1)  # [B, S]
    k = alive.sum(1, keepdim=True).clamp_min(1).to(visible_xy.dtype)
    sw = torch.where(alive, pi_e / k, torch.zeros_like(k))
    return (
        torch.cat([visible_xy, sampled_xy.to(visible_xy.dtype)], 1),
        torch.cat([vmask, smask], 1),
        torch.cat([vw, sw], 1),
    )


def _no_agents(b: int, k: int, like: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    return like.new_zeros(b, 0, k, 2), torch.zeros(b, 0, k, dtype=torch.bool, device=like.device), like.new_zeros(b, 0)


def _check(ego_state: Tensor, goal: Tensor, lanes: Tensor, lanes_mask: Tensor) -> None:
    b = ego_state.shape[0]
    if ego_state.dim() != 2 or ego_state.shape[1] != 7:
        raise ValueError(f"ego_state must be [B, 7] = [x, y, yaw, vx, vy, ax, ay], got {tuple(ego_state.shape)}")
    if goal.dim() != 2 or goal.shape[0] != b or goal.shape[1] < 3:
        raise ValueError(f"goal must be [B, 3] or [B, 7] with B = {b}, got {tuple(goal.shape)}")
    if (
        lanes.dim() != 4
        or lanes.shape[0] != b
        or lanes.shape[3] != 3
        or tuple(lanes_mask.shape) != tuple(lanes.shape[:3])
    ):
        raise ValueError(
            f"lanes must be [B, L, P, 3] with lanes_mask [B, L, P], got {tuple(lanes.shape)} and "
            f"{tuple(lanes_mask.shape)}"
        )
    # One sum per frame: finite iff all its terms are (they are far below overflow).
    bad = ~finite(ego_state[:, :5].sum(1) + goal[:, :3].sum(1))
    if bool(bad.any()):
        raise ValueError(
            f"ego_state[:, :5] and goal[:, :3] must be finite; frames {bad.nonzero().flatten().tolist()} are not"
        )


def _check_agents(xy: Tensor, mask: Tensor, weight: Tensor, b: int, k: int) -> None:
    if xy.dim() != 4 or xy.shape[0] != b or xy.shape[2] != k or xy.shape[3] != 2:
        raise ValueError(f"agents_xy must be [B, N, {k}, 2] with B = {b}, got {tuple(xy.shape)}")
    if tuple(mask.shape) != tuple(xy.shape[:3]) or tuple(weight.shape) != tuple(xy.shape[:2]):
        raise ValueError(
            f"agents_mask must be [B, N, K] and agents_weight [B, N] for agents_xy {tuple(xy.shape)}, "
            f"got {tuple(mask.shape)} and {tuple(weight.shape)}"
        )


@dataclass
class _FramePart:
    """What `Planner.plan` computes from the frames alone, kept for the next call on the same frames.

    The brake plan (the pick of frames with no valid candidate) and its terms are made on
    first need (`brake`): most batches never need them.
    """

    inputs: tuple[Tensor, ...]  # (ego_state, goal, lanes, lanes_mask), held so their ids stay theirs
    versions: tuple[int, ...]  # their version counters: an in-place change is a miss
    cand: Candidates
    terms: CostTerms  # `frame_terms` of cand.traj (collision 0), [B, J]
    rows: LaneRows
    start: StartState
    goal: Tensor  # in the candidates' dtype
    _brake: tuple[Tensor, CostTerms] | None = None
    _ego: EgoSide | None = None

    def matches(self, inputs: tuple[Tensor, ...], versions: tuple[int, ...] | None) -> bool:
        return versions == self.versions and all(a is b for a, b in zip(inputs, self.inputs))

    def ego(self) -> EgoSide:
        """The candidates' side of the collision term."""
        if self._ego is None:
            self._ego = EgoSide.of(self.cand.traj[..., :2])
        return self._ego

    def brake(self, cfg: PlannerConfig) -> tuple[Tensor, CostTerms]:
        """The brake plans [B, 1, K, 7] and their agent-independent terms [B, 1]."""
        if self._brake is None:
            traj = brake_trajectory(self.inputs[0], cfg, self.start)[:, None]
            lane, heading = lane_and_heading(traj, self.rows, cfg)
            goal_c, ctrl = goal_and_control(traj, self.goal, cfg)
            self._brake = traj, CostTerms(lane, heading, goal_c, ctrl, torch.zeros_like(lane))
        return self._brake


def _versions(tensors: tuple[Tensor, ...]) -> tuple[int, ...] | None:
    """Version counters of ``tensors``; None where one has none (an inference-mode tensor)."""
    try:
        return tuple(t._version for t in tensors)
    except RuntimeError:
        return None


def _new_frames(
    ego_state: Tensor, goal: Tensor, lanes: Tensor, lanes_mask: Tensor, cfg: PlannerConfig
) -> tuple[Candidates, CostTerms, LaneRows, StartState, Tensor]:
    """The candidates, their agent-independent terms, and what a brake plan needs later.

    The kinematics of every spline are computed once, for the feasibility filter and the
    control term; with ``cfg.compact`` the valid candidates are gathered before the lane terms
    (the costly part) are computed.
    """
    dtype = ego_state.dtype
    goal = as_dtype(goal, dtype)
    rows = LaneRows.build(as_dtype(lanes, dtype), as_dtype(lanes_mask, torch.bool))
    start = StartState.of(ego_state)
    sp = candidate_splines(ego_state, goal, rows, cfg, only_in_use=cfg.compact, start=start)
    traj = sp.traj
    kin = kinematics(traj, cfg.standstill_speed_mps)
    valid = sp.in_use & feasible(traj, cfg, kin)
    goal_c, ctrl = goal_and_control(traj, goal, cfg, kin)
    per_slot = torch.cat([sp.info, goal_c[..., None], ctrl[..., None]], -1)  # [B, J, 6]
    if cfg.compact:
        order = first_in_use(valid)
        traj = traj.gather(1, order[..., None, None].expand(-1, -1, *traj.shape[2:]))
        per_slot = per_slot.gather(1, order[..., None].expand(-1, -1, 6))
        valid = valid.gather(1, order)
    lane, heading = lane_and_heading(traj, rows, cfg)
    offset, accel, slot, lane_row, goal_c, ctrl = per_slot.unbind(-1)
    cand = Candidates(traj, valid, slot.long(), lane_row.long(), offset, accel, sp.uses_lanes)
    return cand, CostTerms(lane, heading, goal_c, ctrl, torch.zeros_like(lane)), rows, start, goal


class Planner:
    """Sampling planner over lane-based spline candidates (module docstring).

    ``plan`` keeps, for the last ``config.frame_cache`` batches of frames it saw, the candidates
    and their agent-independent cost terms: a call with the same ego_state, goal, lanes and
    lanes_mask tensors (the same objects, unchanged in place) costs only the collision term, as
    when several methods plan the same frames with different agent sets. The result's
    ``candidates`` are then shared between those calls: treat them as read-only. A change
    written into a tensor's memory behind torch's back (through the numpy array of
    ``torch.from_numpy``) is not seen: pass new tensors then, or set ``frame_cache=0``.
    """

    def __init__(self, config: PlannerConfig | None = None) -> None:
        self.config = config or PlannerConfig()
        self._frames: list[_FramePart] = []

    def _frame_part(
        self, ego_state: Tensor, goal: Tensor, lanes: Tensor, lanes_mask: Tensor, use_cache: bool = True
    ) -> _FramePart:
        """The cached or new frame-only part of a plan (class docstring)."""
        cfg = self.config
        inputs = (ego_state, goal, lanes, lanes_mask)
        versions = _versions(inputs) if use_cache else None
        for part in self._frames:
            if versions is not None and part.matches(inputs, versions):
                return part
        part = _FramePart(inputs, versions or (), *_new_frames(ego_state, goal, lanes, lanes_mask, cfg))
        if versions is not None and cfg.frame_cache > 0:
            self._frames = [part, *self._frames[: cfg.frame_cache - 1]]
        return part

    def candidates(
        self, ego_state: Tensor, goal: Tensor, lanes: Tensor, lanes_mask: Tensor, only_in_use: bool = False
    ) -> Candidates:
        """The candidate slots of each frame; see :func:`bivo.plan.candidates.generate_candidates`."""
        _check(ego_state, goal, lanes, lanes_mask)
        return generate_candidates(ego_state, goal, lanes, lanes_mask, self.config, only_in_use)

    def cost(
        self,
        traj: Tensor,
        goal: Tensor,
        lanes: Tensor,
        lanes_mask: Tensor,
        agents_xy: Tensor | None = None,
        agents_mask: Tensor | None = None,
        agents_weight: Tensor | None = None,
    ) -> CostTerms:
        """Weighted cost terms [B, J] of trajectories ``traj`` [B, J, K, 7]; see :mod:`bivo.plan.cost`."""
        b, _, k, _ = traj.shape
        if agents_xy is None:
            agents_xy, agents_mask, agents_weight = _no_agents(b, k, traj)
        _check_agents(agents_xy, agents_mask, agents_weight, b, k)
        return trajectory_cost(traj, goal, lanes, lanes_mask, agents_xy, agents_mask, agents_weight, self.config)

    def plan(
        self,
        ego_state: Tensor,
        goal: Tensor,
        lanes: Tensor,
        lanes_mask: Tensor,
        agents_xy: Tensor | None = None,
        agents_mask: Tensor | None = None,
        agents_weight: Tensor | None = None,
    ) -> PlanResult:
        """Plan B frames.

        ``ego_state`` [B, 7] ``[x, y, yaw, vx, vy, ax, ay]``; ``goal`` [B, 3 or 7] the true ego
        state at t+T; ``lanes`` [B, L, P, 3], ``lanes_mask`` [B, L, P] (the cache's arrays);
        ``agents_xy`` [B, N, K, 2], ``agents_mask`` [B, N, K], ``agents_weight`` [B, N] (see
        :func:`agent_set`; None: no agents). All in the ego frame at t; K = ``config.steps``.
        """
        tensors = (ego_state, goal, lanes, lanes_mask, agents_xy, agents_mask, agents_weight)
        if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors):
            return self._plan(ego_state, goal, lanes, lanes_mask, agents_xy, agents_mask, agents_weight, False)
        # Nothing to differentiate: inference mode skips autograd's bookkeeping (about 15 % of a
        # new frame's step); the results are inference tensors (read them, don't change them in place).
        with torch.inference_mode():
            return self._plan(ego_state, goal, lanes, lanes_mask, agents_xy, agents_mask, agents_weight, True)

    def _plan(
        self,
        ego_state: Tensor,
        goal: Tensor,
        lanes: Tensor,
        lanes_mask: Tensor,
        agents_xy: Tensor | None,
        agents_mask: Tensor | None,
        agents_weight: Tensor | None,
        use_cache: bool,
    ) -> PlanResult:
        """`plan`'s body; ``use_cache``: look up and keep the frame part (class docstring)."""
        _check(ego_state, goal, lanes, lanes_mask)
        part = self._frame_part(ego_state, goal, lanes, lanes_mask, use_cache)
        cand, traj = part.cand, part.cand.traj
        b, j, k, _ = traj.shape
        if agents_xy is None:
            agents_xy, agents_mask, agents_weight = _no_agents(b, k, traj)
        _check_agents(agents_xy, agents_mask, agents_weight, b, k)
        cfg = self.config
        terms = with_collision(part.terms, traj, agents_xy, agents_mask, agents_weight, cfg, part.ego())
        total = terms.total
        costs = torch.where(cand.valid, total, const(float("inf"), total))
        best = costs.argmin(1, keepdim=True)
        has_valid = cand.valid.any(1, keepdim=True)
        pick = best
        all_terms = terms
        if not bool(has_valid.all()):  # some frame has no valid candidate: its pick is the brake plan
            brake, brake_terms = part.brake(cfg)
            brake_terms = with_collision(brake_terms, brake, agents_xy, agents_mask, agents_weight, cfg)
            traj = torch.cat([traj, brake], 1)
            terms = CostTerms(*(torch.cat([getattr(terms, n), getattr(brake_terms, n)], 1) for n in TERMS))
            total = terms.total
            pick = torch.where(has_valid, best, j)  # column j: the brake plan
        # Every term and the total of the pick, in one gather.
        picked = torch.stack([*(getattr(terms, name) for name in TERMS), total], 1)  # [B, 6, J (+ 1)]
        picked = picked.gather(2, pick[:, None].expand(-1, picked.shape[1], -1)).view(b, picked.shape[1])
        minus = torch.where(has_valid, best, -1)
        return PlanResult(
            traj=traj.gather(1, pick[..., None, None].expand(-1, -1, *traj.shape[2:])).view(b, k, traj.shape[3]),
            cost=picked[:, -1],
            terms=CostTerms(*picked[:, :-1].unbind(1)),
            index=minus.view(b),
            slot=torch.where(has_valid, cand.slot.gather(1, best), minus).view(b),
            fallback=~has_valid.view(b),
            candidates=cand,
            costs=costs,
            all_terms=all_terms,
        )

    def hindsight_cost(
        self,
        traj: Tensor,
        goal: Tensor,
        lanes: Tensor,
        lanes_mask: Tensor,
        all_agents_xy: Tensor,
        all_agents_mask: Tensor,
    ) -> CostTerms:
        """The cost [B] of plans ``traj`` [B, K, 7] with every agent's true future, weight 1.

        ``all_agents_xy`` [B, N, K, 2], ``all_agents_mask`` [B, N, K]: visible and occluded
        agents alike (the paper's hindsight cost).
        """
        return hindsight_cost(traj, goal, lanes, lanes_mask, all_agents_xy, all_agents_mask, self.config)


def hindsight_cost(
    traj: Tensor,
    goal: Tensor,
    lanes: Tensor,
    lanes_mask: Tensor,
    all_agents_xy: Tensor,
    all_agents_mask: Tensor,
    config: PlannerConfig | None = None,
) -> CostTerms:
    """Weighted cost terms [B] of one plan per frame ``traj`` [B, K, 7], every agent weight 1.

    Same cost as the planner's (:mod:`bivo.plan.cost`), re-evaluated with all true futures
    ``all_agents_xy`` [B, N, K, 2] / ``all_agents_mask`` [B, N, K] (ego frame at t).
    """
    cfg = config or PlannerConfig()
    weight = torch.ones(all_agents_xy.shape[:2], dtype=traj.dtype, device=traj.device)
    _check_agents(all_agents_xy, all_agents_mask, weight, traj.shape[0], traj.shape[1])
    terms = trajectory_cost(traj[:, None], goal, lanes, lanes_mask, all_agents_xy, all_agents_mask, weight, cfg)
    return terms.map(lambda t: t[:, 0])
