"""Planner settings: time grid, candidate grids, feasibility limits, cost weights.

Defaults are DiffStack's sampling ("fan") planner (Karkus et al. 2022, public code) with BiVO's
5 s horizon. Values marked (ours) are choices the references leave open; the docstrings of
:mod:`bivo.plan.candidates`, :mod:`bivo.plan.spline` and :mod:`bivo.plan.cost` say why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class PlannerConfig:
    """All knobs of :class:`bivo.plan.planner.Planner`. Units: metres, seconds, radians."""

    # Time grid: states at t, t+dt, ..., t+horizon (11 states with the defaults).
    dt_s: float = 0.5
    horizon_s: float = 5.0

    # Terminal points on goal lanes (REFERENCES section 3).
    accelerations: tuple[float, ...] = (-3.0, -2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0)
    lane_offsets_m: tuple[float, ...] = (-0.5, 0.0, 0.5)  # +: to the left of the lane
    goal_lane_range_m: float = 20.0  # lane passes within this distance of the goal
    goal_lane_max_lateral_m: float = 4.5  # strictly less than
    goal_lane_max_heading_rad: float = math.pi / 4  # strictly less than
    # Terminal points past a row's last point continue straight along its last segment
    # (the cache's rows are finite, 78 m from 10 m behind the ego) (ours).
    extrapolate_lanes: bool = True

    # No goal lane: grid around the constant-velocity point, in the ego's heading frame.
    fallback_dx_m: tuple[float, ...] = (-4.0, 0.0, 4.0)
    fallback_dy_m: tuple[float, ...] = (-4.0, -2.0, 0.0, 2.0, 4.0)
    fallback_dyaw_rad: tuple[float, ...] = (-math.pi / 12, 0.0, math.pi / 12)

    # Dynamic feasibility, checked at every state (DiffStack's SplinePlanner limits).
    speed_range_mps: tuple[float, float] = (-10.0, 30.0)  # [lo, hi)
    accel_range_mps2: tuple[float, float] = (-6.0, 4.0)  # [lo, hi]
    max_lateral_accel_mps2: float = 8.0  # |yaw_rate * v|
    max_curvature_per_m: float = 0.5  # |yaw_rate| <= 0.5 * max(|v|, standstill_speed)
    # Below this speed the heading is held, not read from the velocity (ours, see spline.py).
    standstill_speed_mps: float = 0.5
    # Heading change per step allowed, as a multiple of the curvature bound (ours).
    heading_jump_slack: float = 2.0

    # No feasible candidate: brake along the current heading at this rate (ours).
    brake_decel_mps2: float = 3.0

    # Cost weights [lane, heading, goal, control, collision] (DiffStack "corl_default").
    w_lane: float = 0.3
    w_heading: float = 0.3
    w_goal: float = 0.5
    w_control: float = 1.0
    w_collision: float = 20.0
    # DiffStack multiplies the squared goal distance by 0.1 inside the term, before w_goal.
    goal_scale: float = 0.1
    # RBF phi(d) = exp(-d^2 / (2 * sigma^2)) with sigma^2 = 2.0 m^2 (DiffStack's rbf_scale).
    rbf_sigma2_m2: float = 2.0
    # Lane points whose heading differs by more than this from the ego's are used only when
    # no lane point agrees (DiffStack's 45 deg reference-point filter) (ours: one direction).
    lane_heading_gate_rad: float = math.pi / 4
    # Steps are summed (DiffStack's planning cost); "mean" divides by the number of states
    # (DiffStack's reported hindsight-cost metric).
    step_reduction: Literal["sum", "mean"] = "sum"

    # Weight the K samples share, pi_e / K each (ours: the paper gives no value); used by
    # benchmarks/planner.py. The replay's methods (SampledMethod) carry their own, estimated on
    # the training split (bivo.evaluation.estimators.estimate_pi_e: expected occluded vehicles per frame).
    pi_e: float = 1.0

    # Drop invalid candidates before costing (same argmin, less work).
    compact: bool = True
    # Batches of frames whose candidates and agent-independent cost terms Planner.plan keeps for
    # the next call on the same input tensors (several agent sets per frame); 0: none (ours).
    frame_cache: int = 2
    # Largest intermediate (elements) of the pairwise cost kernels: 2 MB of float32 stays in
    # cache on CPU (a 64-frame batch runs 1.7x faster than with 32 MB blocks) and bounds memory.
    max_chunk_elems: int = 1 << 19

    def __post_init__(self) -> None:
        steps = self.horizon_s / self.dt_s
        if not (self.dt_s > 0 and self.horizon_s > 0 and abs(steps - round(steps)) < 1e-9):
            raise ValueError(f"horizon_s {self.horizon_s} must be a positive multiple of dt_s {self.dt_s}")
        for name in ("accelerations", "lane_offsets_m", "fallback_dx_m", "fallback_dy_m", "fallback_dyaw_rad"):
            if len(getattr(self, name)) == 0:
                raise ValueError(f"PlannerConfig.{name} must not be empty")
        if self.step_reduction not in ("sum", "mean"):
            raise ValueError(f"step_reduction must be 'sum' or 'mean', got {self.step_reduction!r}")
        if not (self.standstill_speed_mps > 0 and self.rbf_sigma2_m2 > 0 and self.brake_decel_mps2 > 0):
            raise ValueError("standstill_speed_mps, rbf_sigma2_m2 and brake_decel_mps2 must be positive")
        if self.frame_cache < 0:
            raise ValueError(f"frame_cache must be >= 0, got {self.frame_cache}")
        if self.pi_e < 0:
            raise ValueError(f"pi_e must be >= 0, got {self.pi_e}")

    @property
    def steps(self) -> int:
        """Number of states including the current one (11 with the defaults)."""
        return round(self.horizon_s / self.dt_s) + 1

    @property
    def weights(self) -> tuple[float, float, float, float, float]:
        """[lane, heading, goal, control, collision], DiffStack's theta order."""
        return (self.w_lane, self.w_heading, self.w_goal, self.w_control, self.w_collision)

    @property
    def candidates_per_lane(self) -> int:
        return len(self.lane_offsets_m) * len(self.accelerations)

    @property
    def fallback_candidates(self) -> int:
        return len(self.fallback_dx_m) * len(self.fallback_dy_m) * len(self.fallback_dyaw_rad) * len(self.accelerations)
