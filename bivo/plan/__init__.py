"""The planner of the BiVO paper (DiffStack's sampling "fan" planner, 5 s horizon), batched over frames in torch.

It takes tensors in the ego frame at t (m, rad; states ``[x, y, yaw, vx, vy, ax, ay]``, dt 0.5 s, 11 states)
and exported artifacts, and imports nothing of Lightning, ``bivo.models``, the cache reader or
``bivo.evaluation`` (docs/architecture.md). Its choices and their sources: docs/planner.md.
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
