"""Sampling occluded trajectories from a generator's output, and dropping the impossible ones.

Shared by the generator LightningModules (`sample`) and the standalone planner (which only
has the exported `GeneratorSampler` artifact), so it depends on torch alone.

A generator's sampler maps a context and uniform random numbers u [B, n, 4] to n trajectories
[B, n, 11, 2] (metres, ego frame at t; see `bivo.models.generator.GeneratorSampler`). `sample`
draws the uniforms and keeps the samples that start in an ego-occluded cell and respect the
dynamic limits of the class (`accept`). Each sample's probability is 1/K' among the K' accepted
samples of its frame (draws are i.i.d. from the model, so accepted ones are equally likely).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch
from torch import Tensor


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


def limits_for(category: str) -> DynamicLimits:
    if category.startswith("human.pedestrian."):
        return PEDESTRIAN_LIMITS
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return CYCLIST_LIMITS
    return VEHICLE_LIMITS


def feasible(traj: Tensor, limits: DynamicLimits, dt_s: float = 0.5) -> Tensor:
    """bool [...]: trajectories [..., T, 2] within the limits at every step."""
    v = torch.diff(traj, dim=-2) / dt_s  # [..., T-1, 2]
    speed = v.norm(dim=-1)
    ok = (speed <= limits.max_speed_mps).all(-1)
    acc = torch.diff(v, dim=-2).norm(dim=-1) / dt_s
    ok &= (acc <= limits.max_accel_mps2).all(-1)
    heading = torch.atan2(v[..., 1], v[..., 0])
    dh = torch.remainder(torch.diff(heading, dim=-1) + torch.pi, 2 * torch.pi) - torch.pi
    moving = (speed[..., 1:] > 1.0) & (speed[..., :-1] > 1.0)  # headings of a standing agent are noise
    ok &= ((dh.abs() / dt_s <= limits.max_yaw_rate_radps) | ~moving).all(-1)
    return ok


def starts_occluded(traj: Tensor, obs: Tensor, cell_to_frame: Tensor) -> Tensor:
    """bool [B, n]: the sample's first point lies in an ego-occluded cell (obs code 2 or prob 0.5).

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
    occluded = (val == 2) | (val == 0.5)
    return inside & occluded


def uniforms(b: int, n: int, generator: torch.Generator | None = None, device: str | torch.device = "cpu",
             dtype: torch.dtype = torch.float32) -> Tensor:
    """The random numbers of n samples per context, [b, n, 4] in [0, 1) (see `GeneratorSampler`).

    Drawn on the CPU (where `generator` lives) and moved to `device`, so a seed gives the same
    samples on any device.
    """
    return torch.rand(b, n, 4, generator=generator, dtype=dtype).to(device)


def accept(traj: Tensor, obs: Tensor, cell_to_frame: Tensor, limits: DynamicLimits = VEHICLE_LIMITS,
           dt_s: float = 0.5) -> tuple[Tensor, Tensor, float]:
    """Which samples traj [B, n, 11, 2] are possible: (accepted [B, n], prob [B, n], rate).

    A sample is kept when it starts in an ego-occluded cell and respects `limits` at every step.
    `prob` is 1/(accepted count) for accepted samples and 0 otherwise (draws are i.i.d. from the
    model, so the accepted ones are equally likely); `rate` is the accepted fraction of the batch.
    """
    ok = starts_occluded(traj, obs, cell_to_frame) & feasible(traj, limits, dt_s)
    cnt = ok.sum(1, keepdim=True).clamp_min(1)
    return ok, ok.to(traj.dtype) / cnt, float(ok.float().mean()) if ok.numel() else 0.0


def sample(sampler: Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor]], road: Tensor, cond: Tensor,
           obs: Tensor, cell_to_frame: Tensor, n: int, limits: DynamicLimits = VEHICLE_LIMITS, dt_s: float = 0.5,
           generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor, float]:
    """n draws per context from a generator's sampler, filtered by `accept`.

    `sampler(road, cond, u) -> (traj [B, n, 11, 2], log_prob [B, n])` is a `GeneratorSampler` or
    its exported artifact; u are `uniforms` drawn from `generator`. Returns (traj, accepted [B, n],
    prob [B, n], rate) as `accept` does.
    """
    u = uniforms(road.shape[0], n, generator, road.device, road.dtype)
    traj, _ = sampler(road, cond, u)
    ok, prob, rate = accept(traj, obs, cell_to_frame, limits, dt_s)
    return traj, ok, prob, rate
