"""Settings of the replay (:class:`ReplayConfig`), apart from the planner's own (``bivo.plan.PlannerConfig``)."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class ReplayConfig:
    """Settings of the replay (not of the planner: that is :class:`bivo.plan.PlannerConfig`)."""

    batch_size: int = 64  # open loop: frames per batch (whole scenes); closed loop: scenes per batch
    critical_tol: float = 1e-6  # |agnostic - oracle| hindsight cost above this: a critical frame
    closed_loop_keyframes: int = 30  # 15 s at 2 Hz
    closed_loop: bool = True
    figures: bool = True
    max_plot_samples: int = 100  # samples kept per method for the figure of a critical scene
    device: str = "cpu"
    dtype: str = "float64"
    seed: int = 0
    split_policy: str = "official"
    max_scenes: int | None = None  # first this many scenes of the split (None: all)
    skip_scenes: int = 0  # scenes of the split passed over before max_scenes are taken
    sample_radius_m: float = 2.0  # a sample "finds" a true occluded road user starting this close (sample_quality)

    @property
    def torch_dtype(self) -> torch.dtype:
        return getattr(torch, self.dtype)
