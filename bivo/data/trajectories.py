"""Sampling occluded trajectories from a generator's output, and dropping the impossible ones.

Shared by the generator LightningModules (`sample`) and the standalone planner (which only
has the exported `GeneratorSampler` artifact), so it depends on torch alone.

A generator's sampler maps a context and uniform random numbers u [B, n, 4] to n trajectories
[B, n, 11, 2] (metres, ego frame at t), their log-probabilities and their road-user class
[B, n] (see `bivo.models.generator.GeneratorSampler`). `sample` draws the uniforms and keeps
the samples that start in an ego-occluded cell and respect the dynamic limits of their own
class (`accept`). Each sample's probability is 1/K' among the K' accepted samples of its frame
(draws are i.i.d. from the model, so accepted ones are equally likely).

The road-user classes (`ROAD_USER_CLASSES`: vehicle, cyclist, pedestrian) and which nuScenes
categories belong to each (`road_user_class`) live here, once: the DataModule, the generator,
export and the planner all read this table.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from bivo.data.encoding import OBS_PROBABILITY
from bivo.data.occlusion import OCCLUDED


@dataclass(frozen=True)
class DynamicLimits:
    """Limits of a class of road users (SI units), checked at every 0.5 s step."""

    max_speed_mps: float = 25.0
    max_accel_mps2: float = 8.0  # change of velocity vector per second
    max_yaw_rate_radps: float = 1.2  # heading change per second, where the agent moves

    def to_dict(self) -> dict:
        return asdict(self)


VEHICLE_LIMITS = DynamicLimits()
CYCLIST_LIMITS = DynamicLimits(max_speed_mps=12.0, max_accel_mps2=5.0, max_yaw_rate_radps=1.5)
PEDESTRIAN_LIMITS = DynamicLimits(max_speed_mps=3.5, max_accel_mps2=4.0, max_yaw_rate_radps=6.3)


#: The classes of road users a generator models, in the order of its class output (codes 0, 1, 2).
ROAD_USER_CLASSES = ("vehicle", "cyclist", "pedestrian")
CLASS_LIMITS = {"vehicle": VEHICLE_LIMITS, "cyclist": CYCLIST_LIMITS, "pedestrian": PEDESTRIAN_LIMITS}


def road_user_class(category: str) -> str | None:
    """The road-user class of a nuScenes category: `human.pedestrian.*` -> pedestrian,
    `vehicle.bicycle` and `vehicle.motorcycle` -> cyclist, other `vehicle.*` -> vehicle; None for
    animals and objects (not road users a generator models)."""
    if category.startswith("human.pedestrian."):
        return "pedestrian"
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cyclist"
    if category.startswith("vehicle."):
        return "vehicle"
    return None


def road_user_categories(names: Sequence[str], classes: Sequence[str] = ROAD_USER_CLASSES) -> list[str]:
    """The categories of `names` whose road-user class is in `classes` (default: every class),
    in the order of `names`: the generator's subjects."""
    return [n for n in names if road_user_class(n) in classes]


def class_codes(names: Sequence[str]) -> np.ndarray:
    """int64 [len(names)]: each category's index into `ROAD_USER_CLASSES`, -1 for none."""
    return np.array([ROAD_USER_CLASSES.index(c) if (c := road_user_class(n)) else -1 for n in names], np.int64)


def limits_for(category: str) -> DynamicLimits:
    """The dynamic limits of a nuScenes category's class (vehicle limits for non road users)."""
    return CLASS_LIMITS[road_user_class(category) or "vehicle"]


def limits_table(limits: dict[str, DynamicLimits] | None = None) -> Tensor:
    """float32 [len(ROAD_USER_CLASSES), 3]: (max speed, max accel, max yaw rate) per class code."""
    limits = CLASS_LIMITS if limits is None else limits
    return torch.tensor([[limits[c].max_speed_mps, limits[c].max_accel_mps2, limits[c].max_yaw_rate_radps]
                         for c in ROAD_USER_CLASSES], dtype=torch.float32)


def feasible(traj: Tensor, limits: DynamicLimits | Tensor, dt_s: float = 0.5) -> Tensor:
    """bool [...]: trajectories [..., T, 2] within the limits at every step.

    `limits` is one `DynamicLimits` for all, or per trajectory a tensor [..., 3] of (max speed
    m/s, max accel m/s^2, max yaw rate rad/s), e.g. `limits_table()[cls]`.
    """
    if isinstance(limits, DynamicLimits):
        vmax, amax, wmax = limits.max_speed_mps, limits.max_accel_mps2, limits.max_yaw_rate_radps
    else:
        lim = limits.to(traj.dtype)
        vmax, amax, wmax = lim[..., 0:1], lim[..., 1:2], lim[..., 2:3]
    v = torch.diff(traj, dim=-2) / dt_s  # [..., T-1, 2]
    speed = v.norm(dim=-1)
    ok = (speed <= vmax).all(-1)
    acc = torch.diff(v, dim=-2).norm(dim=-1) / dt_s
    ok &= (acc <= amax).all(-1)
    heading = torch.atan2(v[..., 1], v[..., 0])
    dh = torch.remainder(torch.diff(heading, dim=-1) + torch.pi, 2 * torch.pi) - torch.pi
    moving = (speed[..., 1:] > 1.0) & (speed[..., :-1] > 1.0)  # headings of a standing agent are noise
    ok &= ((dh.abs() / dt_s <= wmax) | ~moving).all(-1)
    return ok


def starts_occluded(traj: Tensor, obs: Tensor, cell_to_frame: Tensor) -> Tensor:
    """bool [B, n]: the sample's first point lies in an ego-occluded cell (obs code `OCCLUDED`, or
    its probability in `OBS_PROBABILITY`).

    `obs` [B, H, W] holds codes {0, 1, 2} or probabilities {0, 1, 0.5}; `cell_to_frame` is the
    ego grid's 3x3 affine (row, col, 1) -> (x, y, 1).
    """
    inv = torch.linalg.inv(cell_to_frame.to(traj.dtype))
    p = traj[..., 0, :]  # [B, n, 2]
    rc = p @ inv[:2, :2].T + inv[:2, 2]
    r = torch.round(rc[..., 0]).long()
    c = torch.round(rc[..., 1]).long()
    H, W = obs.shape[-2:]
    inside = (r >= 0) & (r < H) & (c >= 0) & (c < W)
    rr, cc = r.clamp(0, H - 1), c.clamp(0, W - 1)
    val = obs.flatten(1).gather(1, rr * W + cc).float()
    occluded = (val == OCCLUDED) | (val == float(OBS_PROBABILITY[OCCLUDED]))
    return inside & occluded


def uniforms(b: int, n: int, generator: torch.Generator | None = None, device: str | torch.device = "cpu",
             dtype: torch.dtype = torch.float32) -> Tensor:
    """The random numbers of n samples per context, [b, n, 4] in [0, 1) (see `GeneratorSampler`).

    Drawn on the CPU (where `generator` lives) and moved to `device`, so a seed gives the same
    samples on any device.
    """
    return torch.rand(b, n, 4, generator=generator, dtype=dtype).to(device)


def accept(traj: Tensor, obs: Tensor, cell_to_frame: Tensor, limits: DynamicLimits = VEHICLE_LIMITS,
           dt_s: float = 0.5, cls: Tensor | None = None,
           class_limits: dict[str, DynamicLimits] | None = None) -> tuple[Tensor, Tensor, float]:
    """Which samples traj [B, n, 11, 2] are possible: (accepted [B, n], prob [B, n], rate).

    A sample is kept when it starts in an ego-occluded cell and respects its limits at every
    step: those of its class when `cls` [B, n] (codes into `ROAD_USER_CLASSES`) is given
    (`class_limits`, default `CLASS_LIMITS`), else `limits` for all. `prob` is 1/(accepted
    count) for accepted samples and 0 otherwise (draws are i.i.d. from the model, so the
    accepted ones are equally likely); `rate` is the accepted fraction of the batch.
    """
    lim = limits if cls is None else limits_table(class_limits).to(traj.device)[cls]
    ok = starts_occluded(traj, obs, cell_to_frame) & feasible(traj, lim, dt_s)
    cnt = ok.sum(1, keepdim=True).clamp_min(1)
    return ok, ok.to(traj.dtype) / cnt, float(ok.float().mean()) if ok.numel() else 0.0


class Samples(NamedTuple):
    """What `sample` returns: trajectories [B, n, 11, 2] (m, ego frame at t), accepted [B, n],
    prob [B, n] (1/K' over a frame's K' accepted samples), the accepted fraction, and each
    sample's road-user class [B, n] (codes into `ROAD_USER_CLASSES`)."""

    traj: Tensor
    accepted: Tensor
    prob: Tensor
    rate: float
    cls: Tensor


def sample(sampler: Callable[..., tuple[Tensor, ...]], road: Tensor, cond: Tensor,
           obs: Tensor, cell_to_frame: Tensor, n: int, limits: DynamicLimits | None = None, dt_s: float = 0.5,
           generator: torch.Generator | None = None, class_limits: dict[str, DynamicLimits] | None = None) -> Samples:
    """n draws per context from a generator's sampler, filtered by `accept`.

    `sampler(road, cond, u) -> (traj [B, n, 11, 2], log_prob [B, n], cls [B, n])` is a
    `GeneratorSampler` or its exported artifact; u are `uniforms` drawn from `generator`. Each
    sample is held to its class's limits (`class_limits`, default `CLASS_LIMITS`); a sampler of
    two outputs (an artifact of a vehicle-only generator) makes vehicles, held to `limits`
    (default `VEHICLE_LIMITS`).
    """
    u = uniforms(road.shape[0], n, generator, road.device, road.dtype)
    out = sampler(road, cond, u)
    traj = out[0]
    if len(out) > 2:
        cls = out[2]
        ok, prob, rate = accept(traj, obs, cell_to_frame, dt_s=dt_s, cls=cls, class_limits=class_limits)
    else:
        cls = torch.zeros(traj.shape[:2], dtype=torch.long, device=traj.device)
        ok, prob, rate = accept(traj, obs, cell_to_frame, limits or VEHICLE_LIMITS, dt_s)
    return Samples(traj, ok, prob, rate, cls)
