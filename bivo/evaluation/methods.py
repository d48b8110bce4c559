"""The planners of Table II: how each builds the agent set of the collision term.

Every method turns a :class:`FrameBatch` (B frames, ego frame at t, everything the replay read
from the cache or recomputed for a replayed ego pose) into an :class:`AgentSet` for
:meth:`bivo.plan.Planner.plan`:

- :class:`Oracle` ("nuScenes Oracle"): every agent's true future, visible or not, weight 1;
- :class:`OcclusionAgnostic`: the visible agents' true futures only (the paper's pi_k = 0);
- :class:`SampledMethod`: the visible agents' true futures (weight 1) plus K trajectories
  sampled from an :class:`OcclusionModel`, weighted ``pi_e / K`` each (the paper's
  ``pi_k = pi_e / K``). BiVO and the Trajectory CVAE are instances with exported generator
  artifacts; the DriverSensor heuristic is one with :class:`DriverSensorHeuristic`, and
  :class:`ReplayOcclusionModel` is a test double that "samples" the hidden agents' truth.

An :class:`OcclusionModel` sees a dict of tensors (:meth:`FrameBatch.model_inputs`): the grids
``obs_ogm`` (codes 0 free, 1 occupied, 2 occluded), ``road``, ``fused`` (``fused/ego_ogm``, M_ego)
where the cache has it, ``lanes``/``lanes_mask``, the ego state and the visible agents. Keys
starting with ``truth_`` hold the hidden agents too; only test doubles may read them.
:func:`generator_grids` converts the grids to the float layout of ``GeneratorDataModule``
batches (``road``, ``obs``, ``cond``), for wrapping an exported generator.

Also here: :func:`estimate_pi_e` (the weight the K samples share: by default the expected
number of occluded road users per frame), :func:`estimate_typical_speed` (the DriverSensor
heuristic's speed) and :func:`estimate_heuristic_threshold` (its M_ego threshold), all from
the training split of a cache. This module imports torch, numpy and ``bivo.plan``; the cache reader is
imported inside the functions that read a cache (``bivo.plan`` must stay importable without
it, see ``tests/test_plan_planner.py``).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from bivo.data.encoding import conditioning_grid, obs_probability, road_input
from bivo.data.grid import GridSpec
from bivo.data.occlusion import OCCLUDED
from bivo.data.splits import split_frame_rows
from bivo.data.trajectories import ROAD_USER_CLASSES, class_codes, road_user_categories
from bivo.plan.lanes import LaneRows, interpolate_rows, project_onto_rows


def generator_categories(names: Sequence[str]) -> list[str]:
    """The generator's subjects, every road user (vehicles, cyclists, pedestrians; as ``GeneratorDataModule``):
    :func:`bivo.data.trajectories.road_user_categories`."""
    return road_user_categories(names)


# --------------------------------------------------------------------------------------------
# Frames and agent sets


@dataclass
class FrameBatch:
    """B frames as the planner and the occlusion models see them (ego frame at t; m, rad).

    ``ego_state`` [B, 7] (x = y = yaw = 0 at the ego's own pose), ``goal`` [B, 7] the true ego
    state at t+T, ``lanes`` [B, L, P, 3] / ``lanes_mask`` [B, L, P]. Agents, padded to N:
    ``agents_xy`` [B, N, K, 2] positions at t, t+dt, ..., t+T (K = 11) with ``agents_mask``
    [B, N, K] (False for padding and unknown states), ``agents_state`` [B, N, 7] at t,
    ``agents_size`` [B, N, 2] (width, length), ``agents_category`` [B, N] long,
    ``agents_visible`` [B, N] bool (line of sight from the ego), ``agents_valid`` [B, N] (False:
    padding), ``agents_instance`` [B, N] long (instance rows, -1 padding). Grids on the ego grid:
    ``obs_ogm`` [B, H, W] uint8 codes, ``road`` [B, C, H, W] uint8, ``fused`` [B, H, W] float
    (M_ego) or None. ``frame`` [B] and ``scene`` [B] long are the cache rows of the logged frames.
    """

    ego_state: Tensor
    goal: Tensor
    lanes: Tensor
    lanes_mask: Tensor
    agents_xy: Tensor
    agents_mask: Tensor
    agents_state: Tensor
    agents_size: Tensor
    agents_category: Tensor
    agents_visible: Tensor
    agents_valid: Tensor
    agents_instance: Tensor
    obs_ogm: Tensor
    road: Tensor
    fused: Tensor | None
    frame: Tensor
    scene: Tensor
    extra: dict[str, Tensor] = field(default_factory=dict)

    @property
    def size(self) -> int:
        return int(self.ego_state.shape[0])

    @property
    def visible_mask(self) -> Tensor:
        """[B, N, K]: the states of visible agents (what a non-oracle planner may use)."""
        return self.agents_mask & self.agents_visible[..., None]

    @property
    def hidden(self) -> Tensor:
        """[B, N] bool: real agents that are not visible."""
        return self.agents_valid & ~self.agents_visible

    @property
    def hidden_mask(self) -> Tensor:
        """[B, N, K]: the states of hidden agents."""
        return self.agents_mask & self.hidden[..., None]

    def model_inputs(self) -> dict[str, Tensor]:
        """The dict an :class:`OcclusionModel` samples from (module docstring)."""
        out = {
            "obs_ogm": self.obs_ogm,
            "road": self.road,
            "lanes": self.lanes,
            "lanes_mask": self.lanes_mask,
            "ego_state": self.ego_state,
            "visible_xy": self.agents_xy,
            "visible_mask": self.visible_mask,
            "visible_state": self.agents_state,
            "visible_size": self.agents_size,
            "visible_category": self.agents_category,
            "visible_valid": self.agents_valid & self.agents_visible,
            "frame": self.frame,
            # Test doubles only: the truth, hidden agents included.
            "truth_xy": self.agents_xy,
            "truth_mask": self.agents_mask,
            "truth_visible": self.agents_visible,
            "truth_valid": self.agents_valid,
            "truth_category": self.agents_category,
        }
        if self.fused is not None:
            out["fused"] = self.fused
        out.update(self.extra)
        return out


@dataclass
class AgentSet:
    """Agents of the collision term: ``xy`` [B, M, K, 2], ``mask`` [B, M, K], ``weight`` [B, M].

    ``samples_xy`` [B, S, K, 2] / ``samples_mask`` [B, S, K]: the sampled occluded trajectories
    among them (for figures), or None.
    """

    xy: Tensor
    mask: Tensor
    weight: Tensor
    samples_xy: Tensor | None = None
    samples_mask: Tensor | None = None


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


def generator_grids(frames_batch: dict[str, Tensor], conditioning: str = "fused") -> dict[str, Tensor]:
    """The grids as ``GeneratorDataModule`` batches hold them, for wrapping an exported generator.

    ``road`` float32 [B, C, H, W] in {0, 1}; ``obs`` float32 [B, H, W] (0 free, 1 occupied, 0.5
    occluded); ``cond`` float32 [B, 1, H, W]: M_ego (``"fused"``), ``obs`` (``"obs"``, the
    Trajectory CVAE's input) or zeros (``"none"``).
    """
    obs = obs_probability(frames_batch["obs_ogm"])
    cond = conditioning_grid(conditioning, obs, frames_batch.get("fused"))
    return {"road": road_input(frames_batch["road"]), "obs": obs, "cond": cond}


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


#: Names of :func:`sample_quality`'s per-frame statistics.
SAMPLE_QUALITY = ("truth_agents", "start_precision", "start_recall", "min_ade_m")


def sample_quality(
    batch: FrameBatch,
    samples_xy: Tensor,
    samples_mask: Tensor,
    samples_weight: Tensor,
    grid: GridSpec,
    category_codes: Sequence[int],
    radius_m: float = 2.0,
) -> dict[str, Tensor]:
    """How well a method's samples match the frame's true occluded road users, per frame [B] (float64).

    Truth: the hidden agents a generator is trained on (``category_codes``, full 11-state
    future, start in an occluded cell of ``obs_ogm``). Samples: ``samples_xy`` [B, S, 11, 2]
    with ``samples_mask`` [B, S, 11] and ``samples_weight`` [B, S] (those of weight 0 or
    without a valid start are left out). Returns

    - ``truth_agents``: the number of truth agents;
    - ``start_precision``: the share of the sample weight whose start (t) lies within
      ``radius_m`` of a truth agent's start (nan: no samples);
    - ``start_recall``: the share of truth agents with a sample start within ``radius_m``
      (nan: no truth agent, or no samples);
    - ``min_ade_m``: the mean over truth agents of the smallest average displacement (m,
      over the 11 states, sample states unknown skipped) of any sample (nan as for recall).
    """
    dt = torch.float64
    xy = batch.agents_xy.to(dt)
    codes = torch.as_tensor(list(category_codes), dtype=batch.agents_category.dtype, device=xy.device)
    truth = batch.hidden & (batch.agents_category[..., None] == codes).any(-1) & batch.agents_mask.all(-1)
    truth = truth & start_in_occluded(xy[:, :, 0], batch.obs_ogm.to(xy.device), grid)
    sx = samples_xy.to(device=xy.device, dtype=dt)
    sm = samples_mask.to(xy.device).bool() & torch.isfinite(sx).all(-1)
    sw = samples_weight.to(device=xy.device, dtype=dt)
    alive = sm[:, :, 0] & (sw > 0)
    nan = torch.full((batch.size,), math.nan, dtype=dt, device=xy.device)
    n_truth = truth.sum(1).to(dt)
    if sx.shape[1] == 0:
        return {"truth_agents": n_truth, "start_precision": nan, "start_recall": nan.clone(),
                "min_ade_m": nan.clone()}
    s0 = torch.where(alive[..., None], sx[:, :, 0], torch.zeros((), dtype=dt, device=xy.device))
    close = (torch.cdist(s0, xy[:, :, 0]) <= radius_m) & alive[:, :, None] & truth[:, None, :]  # [B, S, N]
    w = torch.where(alive, sw, torch.zeros_like(sw))
    wsum = w.sum(1)
    prec = torch.where(wsum > 0, (w * close.any(2).to(dt)).sum(1) / wsum.clamp_min(1e-300), nan)
    has = (n_truth > 0) & alive.any(1)
    rec = torch.where(has, (close.any(1) & truth).sum(1).to(dt) / n_truth.clamp_min(1), nan)
    ade = nan.clone()
    for b in torch.nonzero(has).flatten().tolist():  # one frame at a time: [S, N_truth, 11] stays small
        a, t = sx[b, alive[b]], xy[b, truth[b]]
        am = sm[b, alive[b]]
        dist = (a[:, None] - t[None]).norm(dim=-1)  # [S, N, 11]; truth states are all known
        per = torch.where(am[:, None], dist, torch.zeros_like(dist)).sum(-1) / am.sum(-1, keepdim=True).clamp_min(1)
        ade[b] = per.min(0).values.mean()
    return {"truth_agents": n_truth, "start_precision": prec, "start_recall": rec, "min_ade_m": ade}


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


# --------------------------------------------------------------------------------------------
# Occlusion models without learning


class ReplayOcclusionModel(OcclusionModel):
    """Test double and upper bound: the "samples" are the true futures of the hidden agents (``truth_*`` inputs).

    With ``mass="agent"`` (default) each sample carries mass 1, so ``SampledMethod(..., pi_e=1,
    start_filter=False)`` costs exactly the Oracle's agent set (visible + hidden, weight 1) and
    picks its plans. ``mass="uniform"`` gives the paper's ``pi_e / K`` instead (equal to the
    Oracle where a frame hides one agent): what a perfect generator's K samples would cost,
    since drawing them from the true distribution of "an occluded agent's trajectory" in the
    frame gives each hidden agent a share ``1 / K_b`` of the samples.

    ``categories`` (category codes; None: all) and ``full_future`` (only agents whose 11
    states are all known) restrict the samples to what a generator is trained on
    (:func:`generator_categories`: every road user; full 5 s futures): :meth:`generator_subject` builds that
    model for a cache's category names. With ``SampledMethod``'s start filter the samples
    are also limited to agents that start in an occluded cell, as generated samples are.
    """

    name = "replay"

    def __init__(self, mass: str = "agent", categories: Sequence[int] | None = None, full_future: bool = False) -> None:
        if mass not in ("agent", "uniform"):
            raise ValueError(f"mass must be 'agent' or 'uniform', got {mass!r}")
        self.mass = mass
        self.categories = None if categories is None else tuple(int(c) for c in categories)
        self.full_future = bool(full_future)

    @classmethod
    def generator_subject(cls, category_names: Sequence[str], mass: str = "uniform") -> ReplayOcclusionModel:
        """Only hidden agents of the generator's categories with a full future (a perfect generator's samples)."""
        names = list(category_names)
        codes = [names.index(n) for n in generator_categories(names)]
        return cls(mass=mass, categories=codes, full_future=True)

    def sample(self, frames_batch: dict[str, Tensor]):
        hidden = frames_batch["truth_valid"] & ~frames_batch["truth_visible"]
        xy = frames_batch["truth_xy"]
        if self.categories is not None:
            cat = frames_batch["truth_category"]
            codes = torch.as_tensor(self.categories, dtype=cat.dtype, device=cat.device)
            hidden = hidden & (cat[..., None] == codes).any(-1)
        if self.full_future:
            hidden = hidden & frames_batch["truth_mask"].all(-1)
        mask = frames_batch["truth_mask"] & hidden[..., None]
        if self.mass == "uniform":
            return xy, mask
        return xy, mask, hidden.to(xy.dtype)

    def describe(self) -> dict[str, Any]:
        return {
            "model": type(self).__name__,
            "mass": self.mass,
            "categories": None if self.categories is None else list(self.categories),
            "full_future": self.full_future,
        }


@dataclass(frozen=True)
class HeuristicConfig:
    """Settings of :class:`DriverSensorHeuristic` (metres, seconds, m/s, probabilities).

    ``threshold``: the M_ego value a cell needs to get a vehicle. :meth:`DriverSensorHeuristic.from_cache`
    (what ``bivo evaluate plan`` uses) estimates it on the training split
    (:func:`estimate_heuristic_threshold`) unless one is given; the default here, 0.6, is
    People as Sensors' "occupied" level, used only by heuristics built directly. It never
    fires on the synthetic caches: their fused M_ego stays below 0.5 in every occluded cell
    (the DriverSensor predicts p < 0.5 everywhere, and one driver's p gives 0.95 p + 0.025).
    ``lift``: the estimated threshold is the lowest M_ego whose cells (and all higher ones)
    are occupied at least ``lift`` times as often as an average occluded cell of the split.
    ``evidence_tol``: cells with ``|M_ego - 0.5| <= evidence_tol`` carry no DriverSensor
    evidence (no driver sees them: the fusion's ignorance value) and never get a vehicle.
    """

    speed_mps: float = 5.0
    max_agents: int = 5  # top-n local maxima (greedy non-maximum suppression)
    threshold: float = 0.6
    lift: float = 5.0
    evidence_tol: float = 1e-3
    car_size_m: tuple[float, float] = (1.95, 4.6)  # width, length of the placed vehicle (a car)
    lane_snap_m: float = 5.0  # farther than this from every lane: the vehicle stands still
    dt_s: float = 0.5
    steps: int = 11  # states t .. t+T

    def __post_init__(self) -> None:
        if self.max_agents < 1 or self.lift <= 0 or self.evidence_tol < 0:
            raise ValueError("max_agents must be >= 1, lift > 0 and evidence_tol >= 0")


class DriverSensorHeuristic(OcclusionModel):
    """The paper's DriverSensor baseline: vehicles at the most likely occupied occluded cells of M_ego.

    Per frame, the candidate cells are those the ego sees as occluded (``obs_ogm == 2``) that
    carry DriverSensor evidence (``|M_ego - 0.5| > evidence_tol``) with ``M_ego >= threshold``.
    The highest is taken, a car footprint (``car_size_m``, along the nearest lane's heading
    there) around it is suppressed, and so on, ``max_agents`` times (greedy non-maximum
    suppression: the top-n local maxima). Each placed vehicle drives along its nearest lane
    row (the cache's ``lanes``, nearest by distance to the polyline) at ``speed_mps`` for the
    horizon, keeping its offset from the lane's centre line: ``p(t) = c + lane(s0 + v t) -
    lane(s0)`` with ``s0`` the cell's foot point (past the row's end the last segment is
    extended). A cell farther than ``lane_snap_m`` from every lane (car parks, kerbs) gets a
    vehicle standing still. The planner weights the placed vehicles ``pi_e / K``.
    :meth:`from_cache` sets ``speed_mps`` (:func:`estimate_typical_speed`) and ``threshold``
    (:func:`estimate_heuristic_threshold`) from the training split and keeps their statistics
    in :attr:`statistics` (recorded by :meth:`describe`).
    """

    name = "driver-sensor heuristic"
    needs_fused = True

    def __init__(self, grid: GridSpec, config: HeuristicConfig | None = None, **kw: Any) -> None:
        if config is not None and kw:
            raise ValueError("pass either config or keyword settings, not both")
        self.grid = grid
        self.config = config or HeuristicConfig(**kw)
        centres = grid.cell_centers().reshape(-1, 2)
        self._centres = torch.as_tensor(centres)
        self.statistics: dict[str, Any] = {}

    @classmethod
    def from_cache(cls, cache: Any, split: str = "train", policy: str = "official", **kw: Any) -> DriverSensorHeuristic:
        """With ``speed_mps`` and ``threshold`` estimated on ``split`` of ``cache`` (unless given; HeuristicConfig)."""
        stats: dict[str, Any] = {}
        if "config" not in kw:
            if "speed_mps" not in kw:
                stats["typical_speed"] = estimate_typical_speed(cache, split, policy=policy)
                kw["speed_mps"] = stats["typical_speed"]["speed_mps"]
            if "threshold" not in kw:
                lift = kw.get("lift", HeuristicConfig.lift)
                tol = kw.get("evidence_tol", HeuristicConfig.evidence_tol)
                stats["threshold"] = estimate_heuristic_threshold(cache, split, lift, tol, policy=policy)
                kw["threshold"] = stats["threshold"]["threshold"]
        model = cls(cache.ego_grid, **kw)
        model.statistics = stats
        return model

    def describe(self) -> dict[str, Any]:
        c = self.config
        return {
            "model": type(self).__name__,
            "speed_mps": c.speed_mps,
            "max_agents": c.max_agents,
            "threshold": c.threshold,
            "lift": c.lift,
            "evidence_tol": c.evidence_tol,
            "car_size_m": list(c.car_size_m),
            "lane_snap_m": c.lane_snap_m,
            "statistics": self.statistics,
        }

    def _nearest_row(self, rows: LaneRows, xy: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Nearest row to points ``xy`` [B, M, 2]: (row [B, M] long, s0, dist, yaw [B, M])."""
        proj = project_onto_rows(rows, xy)  # [B, L, M]
        dist, row = proj.dist.min(1)
        s0 = proj.s.gather(1, row[:, None]).squeeze(1)
        yaw = proj.yaw.gather(1, row[:, None]).squeeze(1)
        return row, s0, dist, yaw

    def sample(self, frames_batch: dict[str, Tensor]):
        if "fused" not in frames_batch:
            raise ValueError("the DriverSensor heuristic needs fused/ego_ogm (run bivo fuse on the cache)")
        cfg = self.config
        fused = frames_batch["fused"]
        obs = frames_batch["obs_ogm"]
        lanes = frames_batch["lanes"]
        dtype, dev = lanes.dtype, lanes.device
        b, h, w = fused.shape
        centres = self._centres.to(device=dev, dtype=dtype)  # [HW, 2]
        p = fused.to(device=dev, dtype=dtype).reshape(b, h * w)
        evidence = (p - 0.5).abs() > cfg.evidence_tol
        cand = (obs.to(dev).reshape(b, h * w) == OCCLUDED) & evidence & (p >= cfg.threshold)
        score = torch.where(cand, p, -1.0)
        rows = LaneRows.build(lanes.to(dtype), frames_batch["lanes_mask"].to(dev).bool())
        has_lane = rows.row_valid.any(1)  # [B]
        hw_, hl_ = 0.5 * cfg.car_size_m[0], 0.5 * cfg.car_size_m[1]
        picks, oks, rows_i, s0s, movings = [], [], [], [], []
        for _ in range(cfg.max_agents):
            best, idx = score.max(1)
            ok = best >= 0  # a candidate cell is left (suppressed and other cells score -1)
            xy = centres[idx]  # [B, 2]
            if rows.shape[1]:
                row, s0, dist, yaw = self._nearest_row(rows, xy[:, None])
                row, s0, dist, yaw = row[:, 0], s0[:, 0], dist[:, 0], yaw[:, 0]
            else:
                row = torch.zeros(b, dtype=torch.long, device=dev)
                s0 = dist = torch.full((b,), math.inf, dtype=dtype, device=dev)
                yaw = torch.zeros(b, dtype=dtype, device=dev)
            moving = ok & has_lane & (dist <= cfg.lane_snap_m)
            yaw = torch.where(moving, yaw, torch.zeros_like(yaw))
            # Suppress the car footprint around the pick (and the pick itself).
            d = centres[None] - xy[:, None]  # [B, HW, 2]
            c, s = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
            along = d[..., 0] * c + d[..., 1] * s
            across = d[..., 1] * c - d[..., 0] * s
            inside = (along.abs() <= hl_) & (across.abs() <= hw_)
            inside[torch.arange(b, device=dev), idx] = True
            score = torch.where(inside & ok[:, None], torch.full_like(score, -1.0), score)
            picks.append(xy)
            oks.append(ok)
            rows_i.append(row)
            s0s.append(torch.where(moving, s0, torch.zeros_like(s0)))
            movings.append(moving)
        xy0 = torch.stack(picks, 1)  # [B, n, 2]
        ok = torch.stack(oks, 1)
        moving = torch.stack(movings, 1)
        t = torch.arange(cfg.steps, dtype=dtype, device=dev) * cfg.dt_s
        traj = xy0[:, :, None].expand(-1, -1, cfg.steps, -1).clone()
        if rows.shape[1] and bool(moving.any()):
            row = torch.stack(rows_i, 1)  # [B, n]
            s0 = torch.stack(s0s, 1)
            s = s0[..., None] + cfg.speed_mps * t  # [B, n, T]
            n = s.shape[1]
            # interpolate_rows wants [B, L, M]: put every (agent, time) on every row, pick its row.
            s_all = s.reshape(b, 1, n * cfg.steps).expand(-1, rows.shape[1], -1)
            pts, _, _ = interpolate_rows(rows, s_all, extrapolate=True)  # [B, L, n*T, 2]
            sel = row[:, None, :, None].expand(-1, 1, -1, cfg.steps).reshape(b, 1, n * cfg.steps)
            pts = pts.gather(1, sel[..., None].expand(-1, -1, -1, 2)).reshape(b, n, cfg.steps, 2)
            shift = pts - pts[:, :, :1]
            shift = torch.nan_to_num(shift, nan=0.0)
            traj = torch.where(moving[..., None, None], xy0[:, :, None] + shift, traj)
        mask = ok[..., None].expand(-1, -1, cfg.steps)
        return traj, mask


# --------------------------------------------------------------------------------------------
# Statistics of the training split


def _cache(cache_or_path: Any):
    if isinstance(cache_or_path, (str, bytes)) or hasattr(cache_or_path, "__fspath__"):
        from bivo.data.cache import open_cache

        return open_cache(cache_or_path)
    return cache_or_path


PI_E_DEFINITIONS = ("count", "generator", "any")
#: The definition :func:`estimate_pi_e` uses unless told (and ``bivo evaluate plan``).
DEFAULT_PI_E_DEFINITION = "count"


def pi_e_statistics(cache_or_path: Any, split: str = "train", policy: str = "official") -> dict[str, Any]:
    """The counts behind :func:`estimate_pi_e`, for every definition (recorded in the results).

    ``count_given_any`` is the mean number of generator subjects in the frames that have one;
    ``count_by_class`` the mean number per frame of each road-user class (they sum to ``count``).
    """
    cache = _cache(cache_or_path)
    frames = split_frame_rows(cache, split, policy)
    full_ego = cache.frames["ego_future_mask"][:][frames].all(1)
    frames = frames[full_ego]
    names = list(cache.attrs["category_names"])
    codes = np.array([names.index(n) for n in generator_categories(names)], np.int64)
    occ_agent = cache.occluded["agent"][:]
    start, stop = cache.frames["occluded_start"][:], cache.frames["occluded_stop"][:]
    occ_frame = np.repeat(np.arange(len(start), dtype=np.int64), stop - start)
    cat = cache.agents["category"][:][occ_agent]
    full = cache.agents["future_mask"][:][occ_agent].all(1)
    subject = full & np.isin(cat, codes)
    cls = class_codes(names)[cat]
    n = max(len(frames), 1)
    has_gen = np.isin(frames, occ_frame[subject])
    has_any = np.isin(frames, occ_frame)
    per_frame = np.bincount(occ_frame[subject], minlength=len(start))[frames]
    by_class = {c: float(np.bincount(occ_frame[subject & (cls == i)], minlength=len(start))[frames].sum() / n)
                for i, c in enumerate(ROAD_USER_CLASSES)}
    return {
        "split": split,
        "frames": int(len(frames)),
        "frames_with_generator_subject": int(has_gen.sum()),
        "frames_with_any_occluded": int(has_any.sum()),
        "generator_subjects": int(per_frame.sum()),
        "generator": float(has_gen.sum() / n),
        "any": float(has_any.sum() / n),
        "count": float(per_frame.sum() / n),
        "count_given_any": float(per_frame.sum() / max(int(has_gen.sum()), 1)),
        "count_by_class": by_class,
        "generator_categories": generator_categories(names),
    }


def estimate_pi_e(
    cache_or_path: Any,
    split: str = "train",
    definition: str | None = None,
    policy: str = "official",
) -> float:
    """The weight ``pi_e`` that K samples of an occlusion model share (``pi_k = pi_e / K``), from a cache's split.

    Counted on the ``split`` scenes' frames with a full ego future (the frames a planner is
    evaluated on), over *generator subjects*: occluded-start agents (rows of the cache's
    ``occluded`` group: centre in an occluded cell, not in line of sight) of the generator's
    categories (every road user: vehicles, cyclists, pedestrians; one ``pi_e`` over all
    classes, as one generator's K samples are draws over all of them) with a full 5 s future.
    Definitions:

    - ``"count"`` (default, :data:`DEFAULT_PI_E_DEFINITION`): the mean number of generator
      subjects per frame. Why: the generator is trained on one subject per example, so its K
      samples are draws of "an occluded agent's trajectory", and the expected collision cost
      of the frame's hidden agents is ``E[N] * E[phi(one agent)]``; ``sum_k (pi_e / K) phi_k``
      estimates exactly that when ``pi_e = E[N]``. With the true hidden vehicles as samples
      (:class:`ReplayOcclusionModel`, uniform mass) this weighting closes 2.0 of the 7.6
      points between Occlusion agnostic and the Oracle in critical scenes on a 100-scene
      synthetic cache, the existence probability only 0.8 (``docs/planner.md``).
    - ``"generator"``: the fraction of those frames that hold at least one generator subject:
      the paper's wording, "the prior for the existence of any occluded agent", read as a
      probability. It under-weights the samples by ``E[N | N >= 1]`` (about 4.5 on the
      synthetic data, where 93% of frames hide a vehicle).
    - ``"any"``: the fraction of frames with at least one occluded-start agent of any
      category, any future.
    """
    definition = DEFAULT_PI_E_DEFINITION if definition is None else definition
    if definition not in PI_E_DEFINITIONS:
        raise ValueError(f"unknown pi_e definition {definition!r} (choose {', '.join(PI_E_DEFINITIONS)})")
    return float(pi_e_statistics(cache_or_path, split, policy)[definition])


def estimate_typical_speed(
    cache_or_path: Any, split: str = "train", min_speed_mps: float = 1.0, policy: str = "official"
) -> dict[str, Any]:
    """The DriverSensor heuristic's speed: median speed (m/s) at t of the split's moving occluded vehicles.

    Occluded vehicles are rows of the ``occluded`` group of the road-user class "vehicle"
    (``vehicle.*`` but bicycles and motorcycles: the heuristic places cars); "moving" is speed
    >= ``min_speed_mps``. Most
    occluded vehicles are parked (the median of all is 0 m/s on nuScenes-like data), and a
    heuristic of parked vehicles would never model one that emerges, so the moving ones set
    the speed. Returns ``speed_mps`` and the statistics behind it (recorded in the results).
    """
    cache = _cache(cache_or_path)
    frames = split_frame_rows(cache, split, policy)
    names = list(cache.attrs["category_names"])
    codes = np.array([names.index(n) for n in road_user_categories(names, ("vehicle",))], np.int64)
    occ_agent = cache.occluded["agent"][:]
    start, stop = cache.frames["occluded_start"][:], cache.frames["occluded_stop"][:]
    occ_frame = np.repeat(np.arange(len(start), dtype=np.int64), stop - start)
    keep = np.isin(occ_frame, frames) & np.isin(cache.agents["category"][:][occ_agent], codes)
    rows = occ_agent[keep]
    st = cache.agents["state"].oindex[(rows, slice(None))] if len(rows) else np.zeros((0, 7), np.float32)
    speed = np.hypot(st[:, 3], st[:, 4]).astype(np.float64)
    moving = speed >= min_speed_mps
    med_moving = float(np.median(speed[moving])) if moving.any() else 0.0
    return {
        "speed_mps": med_moving,
        "split": split,
        "occluded_vehicles": int(len(speed)),
        "moving": int(moving.sum()),
        "min_speed_mps": float(min_speed_mps),
        "median_all_mps": float(np.median(speed)) if len(speed) else 0.0,
        "median_moving_mps": med_moving,
    }


def lift_threshold(values: np.ndarray, occupied: np.ndarray, target: float) -> tuple[float, float, int]:
    """The lowest value ``t`` such that the cells with ``values >= t`` are occupied at rate >= ``target``.

    ``values`` [M] scores, ``occupied`` [M] bool truth. Cells are ranked by value (ties kept
    together); the cumulative occupancy rate of the top ranks is computed and the largest top
    set whose rate is still >= ``target`` gives ``t`` (its lowest value). Returns (``t``, the
    rate of that set, its size); (inf, nan, 0) when no top set reaches ``target``.
    """
    v = np.asarray(values, np.float64).ravel()
    g = np.asarray(occupied, bool).ravel()
    if len(v) == 0:
        return math.inf, math.nan, 0
    order = np.argsort(-v, kind="stable")
    v, g = v[order], g[order]
    # Only positions where the value changes (or the end) are admissible cut points: ties stay together.
    last = np.r_[v[1:] != v[:-1], True]
    n = np.arange(1, len(v) + 1)
    rate = np.cumsum(g) / n
    ok = last & (rate >= target)
    if not ok.any():
        return math.inf, math.nan, 0
    i = int(np.flatnonzero(ok)[-1])
    return float(v[i]), float(rate[i]), int(i + 1)


def estimate_heuristic_threshold(
    cache_or_path: Any,
    split: str = "train",
    lift: float = 5.0,
    evidence_tol: float = 1e-3,
    max_frames: int = 2000,
    policy: str = "official",
) -> dict[str, Any]:
    """The DriverSensor heuristic's M_ego threshold from the ``split`` scenes of a fused cache.

    On up to ``max_frames`` frames of the split (every n-th frame, in order): ``base_rate`` is
    the fraction of occluded cells (``obs_ogm == 2``) that are occupied in ``gt_ogm``; among
    occluded cells with DriverSensor evidence (``|M_ego - 0.5| > evidence_tol``) the threshold
    is the lowest M_ego whose cells at or above it are occupied at rate ``>= lift * base_rate``
    (:func:`lift_threshold`). Returns ``threshold`` and the statistics behind it (recorded in
    the results). A ``threshold`` of inf means no M_ego value reaches the lift (the heuristic
    then places nothing, like the Occlusion agnostic planner).
    """
    cache = _cache(cache_or_path)
    if cache.fused is None or "ego_ogm" not in cache.fused:
        raise ValueError(f"{getattr(cache, 'location', cache)}: the heuristic's threshold needs fused/ego_ogm")
    frames = split_frame_rows(cache, split, policy)
    stride = max(1, math.ceil(len(frames) / max(1, max_frames)))
    frames = frames[::stride]
    occupied, values, n_occ, n_occ_hit = [], [], 0, 0
    obs_a, gt_a, m_a = cache.frames["obs_ogm"], cache.frames["gt_ogm"], cache.fused["ego_ogm"]
    # Read contiguous runs of frame rows (one per scene) and keep every stride-th row.
    for run in np.split(frames, np.flatnonzero(np.diff(frames) != stride) + 1) if len(frames) else []:
        a, b = int(run[0]), int(run[-1]) + 1
        obs, gt, m = obs_a[a:b:stride], gt_a[a:b:stride], m_a[a:b:stride]
        occ = obs == OCCLUDED
        n_occ += int(occ.sum())
        n_occ_hit += int((occ & (gt > 0)).sum())
        ev = occ & (np.abs(m - 0.5) > evidence_tol)
        values.append(m[ev].astype(np.float64))
        occupied.append(gt[ev] > 0)
    v = np.concatenate(values) if values else np.zeros(0)
    g = np.concatenate(occupied) if occupied else np.zeros(0, bool)
    base = n_occ_hit / n_occ if n_occ else math.nan
    thr, rate, count = lift_threshold(v, g, lift * base) if n_occ else (math.inf, math.nan, 0)
    return {
        "threshold": thr,
        "split": split,
        "frames": int(len(frames)),
        "frame_stride": int(stride),
        "lift": float(lift),
        "evidence_tol": float(evidence_tol),
        "base_rate": float(base),
        "occluded_cells": int(n_occ),
        "evidence_cells": int(len(v)),
        "evidence_rate": float(g.mean()) if len(g) else math.nan,
        "cells_at_threshold": int(count),
        "precision_at_threshold": rate,
        "max_evidence_value": float(v.max()) if len(v) else math.nan,
    }
