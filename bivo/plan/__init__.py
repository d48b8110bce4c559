"""Planning with sampled occluded agents: spline candidates, DiffStack's cost, hindsight cost.

The planner of the BiVO paper (DiffStack's sampling "fan" planner with a 5 s horizon), batched
over frames in torch, on CPU or GPU. Everything is in the ego frame at t (m, rad, +x ahead,
+y left); dt = 0.5 s, 11 states t .. t+5 s; states are the cache's ``[x, y, yaw, vx, vy, ax, ay]``.

- :mod:`bivo.plan.candidates`: goal lanes, terminal points, the no-lane grid, the fixed slot
  layout, the brake plan of last resort;
- :mod:`bivo.plan.spline`: cubic Hermite splines, kinematics, feasibility (and its rule at
  standstill);
- :mod:`bivo.plan.cost`: the five weighted terms and how steps are summed;
- :mod:`bivo.plan.planner`: :class:`Planner`, :func:`agent_set`, :func:`hindsight_cost`;
- :mod:`bivo.plan.lanes`: lane-row geometry in torch; :mod:`bivo.plan.config`: every knob.

Standalone by design: it imports torch and nothing of lightning or ``bivo.models`` (it plans
with the outputs of exported models, not with training code).
"""

from bivo.plan.candidates import Candidates, brake_trajectory, generate_candidates
from bivo.plan.config import PlannerConfig
from bivo.plan.cost import TERMS, CostTerms, trajectory_cost
from bivo.plan.planner import Planner, PlanResult, agent_set, hindsight_cost

__all__ = [
    "TERMS",
    "Candidates",
    "CostTerms",
    "PlanResult",
    "Planner",
    "PlannerConfig",
    "agent_set",
    "brake_trajectory",
    "generate_candidates",
    "hindsight_cost",
    "trajectory_cost",
]
