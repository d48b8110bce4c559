"""Cache codes -> model inputs: the one encoding that training and planning both read through.

`GeneratorDataModule` (training, Table I) and `bivo.evaluation.generator_model.generator_grids` (the planner's
exported generators, Table II) call these functions, so a model is planned with the inputs it
was trained on. Grids are in the ego frame at t (cells, row 0 = y_max).

- `obs_probability(codes)`: `frames/obs_ogm` codes (`bivo.data.occlusion`: free 0, occupied 1,
  occluded 2) -> occupancy probability float32: 0, 1, 0.5;
- `road_input(road)`: `frames/road` codes (0 absent, > 0 present) -> float32 in {0, 1};
- `conditioning_grid(conditioning, obs, fused)`: the generator's conditioning occupancy
  [B, 1, H, W]: M_ego (`"fused"`), the observed probabilities (`"obs"`) or zeros (`"none"`).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from bivo.data.occlusion import FREE, OCCLUDED, OCCUPIED

Conditioning = Literal["fused", "obs", "none"]
CONDITIONINGS: tuple[str, ...] = ("fused", "obs", "none")

#: `frames/obs_ogm` code -> occupancy probability (index = code).
OBS_PROBABILITY = np.zeros(3, np.float32)
OBS_PROBABILITY[[FREE, OCCUPIED, OCCLUDED]] = [0.0, 1.0, 0.5]


def obs_probability(codes: torch.Tensor) -> torch.Tensor:
    """float32 occupancy probabilities of `obs_ogm` codes (any shape, any integer dtype)."""
    table = torch.as_tensor(OBS_PROBABILITY, device=codes.device)
    return table[codes.long()]


def road_input(road: torch.Tensor) -> torch.Tensor:
    """float32 {0, 1} map layers of `frames/road` codes (0 absent, > 0 present)."""
    return road.clamp(max=1).to(torch.float32)


def conditioning_grid(conditioning: str, obs: torch.Tensor, fused: torch.Tensor | None = None) -> torch.Tensor:
    """The conditioning occupancy [B, 1, H, W] float32 of `obs` probabilities [B, H, W].

    `fused`: M_ego [B, H, W] (probabilities), required for `"fused"`.
    """
    if conditioning == "fused":
        if fused is None:
            raise ValueError("conditioning 'fused' needs fused/ego_ogm (run bivo fuse on the cache)")
        return fused.to(torch.float32)[:, None]
    if conditioning == "obs":
        return obs[:, None].clone()
    if conditioning == "none":
        return torch.zeros((obs.shape[0], 1, *obs.shape[1:]), dtype=torch.float32, device=obs.device)
    raise ValueError(f"unknown conditioning {conditioning!r} (choose {', '.join(CONDITIONINGS)})")
