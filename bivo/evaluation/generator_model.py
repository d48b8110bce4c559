"""An exported generator (BiVO or Trajectory CVAE artifact, loaded with torch alone) as the replay's occlusion
model, and the grids it is fed (:func:`generator_grids`, the layout of `GeneratorDataModule` batches)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from bivo.data.encoding import conditioning_grid, obs_probability, road_input
from bivo.data.grid import GridSpec
from bivo.data.trajectories import CLASS_LIMITS, ROAD_USER_CLASSES, DynamicLimits, sample
from bivo.evaluation.methods import OcclusionModel
from bivo.plan.artifacts import GENERATOR_KINDS, load_artifact


def generator_grids(frames_batch: dict[str, Tensor], conditioning: str = "fused") -> dict[str, Tensor]:
    """The grids as ``GeneratorDataModule`` batches hold them, for wrapping an exported generator.

    ``road`` float32 [B, C, H, W] in {0, 1}; ``obs`` float32 [B, H, W] (0 free, 1 occupied, 0.5
    occluded); ``cond`` float32 [B, 1, H, W]: M_ego (``"fused"``), ``obs`` (``"obs"``, the
    Trajectory CVAE's input) or zeros (``"none"``).
    """
    obs = obs_probability(frames_batch["obs_ogm"])
    cond = conditioning_grid(conditioning, obs, frames_batch.get("fused"))
    return {"road": road_input(frames_batch["road"]), "obs": obs, "cond": cond}


class GeneratorOcclusionModel(OcclusionModel):
    """Samples of an exported generator artifact; `sample(frames_batch) -> (xy, mask)`."""

    def __init__(self, artifact_dir: str | Path, grid: GridSpec, n_samples: int = 1000, seed: int = 0,
                 device: str = "cpu") -> None:
        self.artifact = load_artifact(artifact_dir, device=device, kind=GENERATOR_KINDS)
        meta = self.artifact.meta
        self.conditioning = meta.get("conditioning", "fused")
        self.needs_fused = self.conditioning == "fused"
        self.name = {"fused": "BiVO", "obs": "Trajectory CVAE"}.get(self.conditioning, meta.get("kind", "generator"))
        limits = meta.get("class_limits") or {}
        if list(meta.get("classes", ROAD_USER_CLASSES)) != list(ROAD_USER_CLASSES):
            raise ValueError(f"{artifact_dir}: classes {meta.get('classes')} differ from {list(ROAD_USER_CLASSES)}")
        self.class_limits = {c: DynamicLimits(**limits[c]) if c in limits else CLASS_LIMITS[c]
                             for c in ROAD_USER_CLASSES}
        self.limits = self.class_limits["vehicle"]  # for an artifact without a class output (vehicles)
        self.cell_to_frame = torch.tensor(grid.cell_to_frame(), dtype=torch.float32)
        self.n_samples = n_samples
        self.generator = torch.Generator().manual_seed(seed)
        self.acceptance: list[float] = []
        #: The road-user class [B, K] of the last call's samples (codes into ROAD_USER_CLASSES).
        self.last_cls: Tensor | None = None

    def sample(self, frames_batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        g = generator_grids(frames_batch, self.conditioning)
        s = sample(self.artifact, g["road"], g["cond"], g["obs"], self.cell_to_frame.to(g["road"]), self.n_samples,
                   self.limits, generator=self.generator, class_limits=self.class_limits)
        self.acceptance.append(s.rate)
        self.last_cls = s.cls
        mask = s.accepted[..., None].expand(*s.accepted.shape, s.traj.shape[2])
        return s.traj, mask

    def describe(self) -> dict[str, Any]:
        rate = sum(self.acceptance) / len(self.acceptance) if self.acceptance else None
        return {"model": "GeneratorOcclusionModel", "conditioning": self.conditioning, "n_samples": self.n_samples,
                "checkpoint": self.artifact.meta.get("checkpoint", {}).get("sha256"), "acceptance_rate": rate}
