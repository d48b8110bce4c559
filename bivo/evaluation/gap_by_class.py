"""Where Table II's Agnostic-to-Oracle gap comes from: perfect samples of one agent class at a time
(docs/planner.md, "The gap by agent class")."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from bivo.data.trajectories import ROAD_USER_CLASSES, road_user_class
from bivo.evaluation.logged import LoggedScenes
from bivo.evaluation.methods import SampledMethod
from bivo.evaluation.open_loop import ordered_methods, run_open_loop
from bivo.evaluation.truth_replay import ReplayOcclusionModel

#: The classes of the decomposition: (road-user class, motion) each (docs/planner.md).
CLASSES: dict[str, tuple[str, str]] = {
    "pedestrians": ("pedestrian", "any"),
    "cyclists": ("cyclist", "any"),
    "moving vehicles": ("vehicle", "moving"),
    "stationary vehicles": ("vehicle", "stationary"),
}
#: The union measured as one method: every class whose agents move.
MOVING_UNION = "agents that move"
MOVING_CLASSES = ("pedestrians", "cyclists", "moving vehicles")


def class_codes(category_names: Sequence[str], kind: str) -> list[int]:
    """Category codes of the road-user class ``kind`` (``bivo.data.trajectories.road_user_class``:
    pedestrian, cyclist, vehicle) in a cache's ``category_names``."""
    if kind not in ROAD_USER_CLASSES:
        raise ValueError(f"unknown class kind {kind!r}")
    return [i for i, n in enumerate(category_names) if road_user_class(n) == kind]


class ClassReplayModel(ReplayOcclusionModel):
    """The hidden agents' true futures (weight 1 each) limited to categories and, optionally, motion.

    ``motion``: ``"any"``, ``"moving"`` (speed at t >= ``moving_mps`` or a displacement >=
    ``moving_m`` over the known future) or ``"stationary"`` (the rest); speeds m/s from
    ``visible_state``, which holds every agent's state at t, displacements m over ``truth_xy``.
    """

    def __init__(self, categories: Sequence[int], motion: str = "any", moving_mps: float = 0.5,
                 moving_m: float = 1.0) -> None:
        if motion not in ("any", "moving", "stationary"):
            raise ValueError(f"motion must be any, moving or stationary, got {motion!r}")
        super().__init__(mass="agent", categories=categories, full_future=False)
        self.motion = motion
        self.moving_mps = float(moving_mps)
        self.moving_m = float(moving_m)

    def sample(self, frames_batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        xy, mask, mass = super().sample(frames_batch)
        if self.motion == "any":
            return xy, mask, mass
        st = frames_batch["visible_state"]
        speed = torch.hypot(st[..., 3], st[..., 4])
        known = frames_batch["truth_mask"]
        disp = torch.where(known, (xy - xy[:, :, :1]).norm(dim=-1), torch.zeros_like(xy[..., 0])).amax(-1)
        moving = (speed >= self.moving_mps) | (disp >= self.moving_m)
        keep = moving if self.motion == "moving" else ~moving
        return xy, mask & keep[..., None], mass * keep.to(mass.dtype)

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "motion": self.motion, "moving_mps": self.moving_mps, "moving_m": self.moving_m}


def class_methods(category_names: Sequence[str]) -> list[SampledMethod]:
    """One perfect-sample method per class of :data:`CLASSES`, plus the union of the moving classes."""
    out = []
    for name, (kind, motion) in CLASSES.items():
        model = ClassReplayModel(class_codes(category_names, kind), motion)
        out.append(SampledMethod(f"perfect {name}", model, pi_e=1.0, start_filter=False))
    union = _UnionModel([m.model for m in out if m.name.removeprefix("perfect ") in MOVING_CLASSES])
    out.append(SampledMethod(f"perfect {MOVING_UNION}", union, pi_e=1.0, start_filter=False))
    return out


class _UnionModel(ClassReplayModel):
    """Hidden agents that any of ``parts`` keeps (each agent once)."""

    def __init__(self, parts: Sequence[ClassReplayModel]) -> None:
        super().__init__(categories=[], motion="any")
        self.parts = list(parts)

    def sample(self, frames_batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        outs = [p.sample(frames_batch) for p in self.parts]
        xy = outs[0][0]
        mass = torch.stack([o[2] for o in outs]).amax(0)
        mask = torch.stack([o[1] for o in outs]).any(0)
        return xy, mask, mass

    def describe(self) -> dict[str, Any]:
        return {"model": "union", "parts": [p.describe() for p in self.parts]}


def decompose(hindsight: dict[str, np.ndarray], oracle: str, agnostic: str) -> dict[str, Any]:
    """Shares of the gap from per-frame hindsight costs [F] of the critical scenes' frames, by method name."""
    h_or, h_ag = float(np.mean(hindsight[oracle])), float(np.mean(hindsight[agnostic]))
    gap = h_ag - h_or
    rows = {}
    for name in [*CLASSES, MOVING_UNION]:
        h = float(np.mean(hindsight[f"perfect {name}"]))
        rows[name] = {"hindsight": h, "gap_closed": h_ag - h, "share": (h_ag - h) / gap if gap > 0 else math.nan}
    singles = sum(rows[c]["share"] for c in CLASSES)
    return {"frames": int(len(hindsight[oracle])), "oracle": h_or, "agnostic": h_ag, "gap": gap,
            "gap_pct_over_oracle": 100.0 * gap / h_or if h_or else math.nan,
            "classes": rows, "sum_of_class_shares": singles,
            "moving_share": rows[MOVING_UNION]["share"]}


def gap_by_class(cache: Any, scenes: Sequence[int], planner: Any, config: Any, progress: bool = False) -> dict:
    """The decomposition over ``scenes`` (the critical scenes of a replay) of ``cache``.

    Runs :func:`bivo.evaluation.open_loop.run_open_loop` with the Oracle, Occlusion agnostic and
    :func:`class_methods` on those scenes (``config``: its ``ReplayConfig``) and returns
    :func:`decompose`'s dict with the definitions and the scene count.
    """
    out: dict[str, Any] = {
        "definition": "share of the Agnostic-to-Oracle hindsight-cost gap in critical scenes closed by adding the "
        "true futures (weight 1) of the hidden agents of one class only (bivo.evaluation.gap_by_class)",
        "scenes": int(len(scenes)),
    }
    if not len(scenes):
        return {**out, "frames": 0}
    methods = ordered_methods(class_methods(list(cache.attrs["category_names"])))
    logged = LoggedScenes(cache, np.asarray(scenes, np.int64), read_fused=False)
    with torch.no_grad():
        ol = run_open_loop(logged, methods, planner, config, progress)
    return {**out, **decompose(ol.hindsight, methods[0].name, methods[1].name)}
