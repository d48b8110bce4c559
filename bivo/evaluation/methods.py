"""The planners of Table II: a :class:`Method` builds the agent set of the collision term; a
:class:`SampledMethod` adds K samples of an :class:`OcclusionModel` to the visible agents (docs/planner.md)."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from bivo.data.grid import GridSpec
from bivo.data.occlusion import OCCLUDED
from bivo.data.trajectories import road_user_categories
from bivo.evaluation.frames import AgentSet, FrameBatch


def generator_categories(names: Sequence[str]) -> list[str]:
    """The generator's subjects, every road user (vehicles, cyclists, pedestrians; as ``GeneratorDataModule``):
    :func:`bivo.data.trajectories.road_user_categories`."""
    return road_user_categories(names)


class OcclusionModel(ABC):
    """Samples trajectories of possibly occluded agents for B frames.

    :meth:`sample` gets :meth:`FrameBatch.model_inputs` and returns ``(xy, mask)``: ``xy``
    [B, K, 11, 2] positions at t .. t+T in the ego frame at t, ``mask`` [B, K, 11] (False:
    no sample / state). It may return a third tensor ``mass`` [B, K] (>= 0): the share of the
    existence prior each sample carries; without it every valid sample gets ``1 / K_b``
    (the paper's ``pi_k = pi_e / K``).
    """

    name: str = "occlusion model"
    #: Whether :meth:`sample` reads ``fused`` (M_ego); the replay checks that the cache has it.
    needs_fused: bool = False

    @abstractmethod
    def sample(self, frames_batch: dict[str, Tensor]) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
        """(xy [B, K, 11, 2], mask [B, K, 11]) or (xy, mask, mass [B, K]); see the class docstring."""

    def describe(self) -> dict[str, Any]:
        """JSON-ready settings, recorded in the results."""
        return {"model": type(self).__name__}


class Method(ABC):
    """A planner setup of Table II: a name and how it builds the agent set."""

    name: str
    needs_fused: bool = False
    #: True for methods whose samples are random (the replay seeds torch once per run).
    stochastic: bool = False

    @abstractmethod
    def agent_set(self, batch: FrameBatch) -> AgentSet:
        """The agents (and weights) the planner costs collisions against."""

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "kind": type(self).__name__}


class Oracle(Method):
    """Every agent's true future, visible or not, weight 1 (the hindsight cost's own agent set)."""

    def __init__(self, name: str = "Oracle") -> None:
        self.name = name

    def agent_set(self, batch: FrameBatch) -> AgentSet:
        w = batch.agents_valid.to(batch.agents_xy.dtype)
        return AgentSet(batch.agents_xy, batch.agents_mask, w)


class OcclusionAgnostic(Method):
    """Only the visible agents' true futures (pi_k = 0 for anything occluded)."""

    def __init__(self, name: str = "Occlusion agnostic") -> None:
        self.name = name

    def agent_set(self, batch: FrameBatch) -> AgentSet:
        w = (batch.agents_valid & batch.agents_visible).to(batch.agents_xy.dtype)
        return AgentSet(batch.agents_xy, batch.visible_mask, w)


def start_in_occluded(xy0: Tensor, obs_ogm: Tensor, grid: GridSpec) -> Tensor:
    """[B, K] bool: whether positions ``xy0`` [B, K, 2] (ego frame) lie in an occluded cell of ``obs_ogm``."""
    b, h, w = obs_ogm.shape
    res = grid.resolution_m
    col = torch.floor((xy0[..., 0] - grid.x_min) / res)
    row = torch.floor((grid.y_max - xy0[..., 1]) / res)
    finite = torch.isfinite(col) & torch.isfinite(row)
    inside = finite & (row >= 0) & (row < h) & (col >= 0) & (col < w)
    r = torch.where(inside, row, torch.zeros_like(row)).long()
    c = torch.where(inside, col, torch.zeros_like(col)).long()
    flat = obs_ogm.reshape(b, h * w)
    code = flat.gather(1, (r * w + c).reshape(b, -1)).reshape(r.shape)
    return inside & (code == OCCLUDED)


class SampledMethod(Method):
    """Visible agents' true futures + K samples of ``model``, each weighted ``pi_e * mass_k``.

    ``mass_k`` is ``1 / K_b`` (K_b the frame's valid samples; the paper's ``pi_k = pi_e / K``)
    unless the model returns its own. With ``start_filter`` (the paper: "generated trajectories
    that ... begin on a non-occluded area are filtered out") samples whose position at t is not
    in an occluded cell of ``obs_ogm`` are dropped before K_b is counted; it needs ``grid``.
    ``max_samples`` keeps the first that many samples (None: all). ``pi_e_definition``: how
    ``pi_e`` was estimated (:func:`estimate_pi_e`), only recorded.
    """

    stochastic = True

    def __init__(
        self,
        name: str,
        model: OcclusionModel,
        pi_e: float,
        start_filter: bool = True,
        grid: GridSpec | None = None,
        max_samples: int | None = None,
        pi_e_definition: str | None = None,
    ) -> None:
        if not (pi_e >= 0 and math.isfinite(pi_e)):
            raise ValueError(f"pi_e must be a finite number >= 0, got {pi_e}")
        if start_filter and grid is None:
            raise ValueError("start_filter needs the ego grid (grid=cache.ego_grid)")
        self.name = name
        self.model = model
        self.pi_e = float(pi_e)
        self.start_filter = start_filter
        self.grid = grid
        self.max_samples = max_samples
        self.pi_e_definition = pi_e_definition
        self.needs_fused = bool(getattr(model, "needs_fused", False))

    def samples(self, batch: FrameBatch) -> tuple[Tensor, Tensor, Tensor | None]:
        """The model's samples after filtering: xy [B, K, T, 2], mask [B, K, T], mass [B, K] or None."""
        out = self.model.sample(batch.model_inputs())
        if len(out) == 3:
            xy, mask, mass = out
        else:
            (xy, mask), mass = out, None
        dtype, dev = batch.agents_xy.dtype, batch.agents_xy.device
        xy = xy.to(device=dev, dtype=dtype)
        mask = mask.to(dev).bool()
        b, t = batch.size, batch.agents_xy.shape[2]
        if xy.dim() != 4 or xy.shape[0] != b or xy.shape[2] != t or xy.shape[3] != 2:
            raise ValueError(f"{self.name}: model samples must be [B={b}, K, {t}, 2], got {tuple(xy.shape)}")
        if tuple(mask.shape) != tuple(xy.shape[:3]):
            raise ValueError(f"{self.name}: sample mask must be {tuple(xy.shape[:3])}, got {tuple(mask.shape)}")
        if self.max_samples is not None:
            xy, mask = xy[:, : self.max_samples], mask[:, : self.max_samples]
            mass = mass[:, : self.max_samples] if mass is not None else None
        mask = mask & torch.isfinite(xy).all(-1)
        if self.start_filter:
            ok = start_in_occluded(xy[:, :, 0], batch.obs_ogm.to(dev), self.grid) & mask[:, :, 0]
            mask = mask & ok[..., None]
        if mass is not None:
            mass = mass.to(device=dev, dtype=dtype)
        return xy, mask, mass

    def agent_set(self, batch: FrameBatch) -> AgentSet:
        xy, mask, mass = self.samples(batch)
        alive = mask.any(-1)  # [B, K]
        if mass is None:
            k = alive.sum(1, keepdim=True).clamp_min(1).to(xy.dtype)
            sw = torch.where(alive, self.pi_e / k, torch.zeros_like(xy[..., 0, 0]))
        else:
            sw = torch.where(alive, self.pi_e * mass, torch.zeros_like(mass))
        vw = (batch.agents_valid & batch.agents_visible).to(xy.dtype)
        return AgentSet(
            torch.cat([batch.agents_xy, xy], 1),
            torch.cat([batch.visible_mask, mask], 1),
            torch.cat([vw, sw], 1),
            samples_xy=xy,
            samples_mask=mask,
        )

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "kind": type(self).__name__,
            "pi_e": self.pi_e,
            "pi_e_definition": self.pi_e_definition,
            "start_filter": self.start_filter,
            "max_samples": self.max_samples,
            "model": self.model.describe(),
        }
