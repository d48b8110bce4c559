"""Sampling occluded trajectories from a generator's output, and dropping the impossible ones.

Shared by the generator LightningModules (`sample`) and the standalone planner (which only
has the exported `GeneratorSampler` artifact), so it depends on torch alone.

A generator gives, per context, every latent code's Gaussian over a trajectory
(mu, log_sigma [B, K, 11, 2], metres, ego frame) and the prior over codes (log_prior [B, K]).
`draw` picks codes from the prior (and optionally adds the Gaussian noise); `sample` keeps samples that
start in an ego-occluded cell and respect the dynamic limits of the class. Each sample's
probability is 1/K' among the K' accepted samples of its frame (draws are i.i.d. from the
model, so accepted ones are equally likely).
"""

from __future__ import annotations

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


def draw(mu: Tensor, log_sigma: Tensor, log_prior: Tensor, n: int, generator: torch.Generator | None = None,
         noise: bool = True) -> Tensor:
    """n samples per context: codes from the prior, then Gaussian noise. [B, n, 11, 2]."""
    k = torch.multinomial(log_prior.exp(), n, replacement=True, generator=generator)  # [B, n]
    idx = k[..., None, None].expand(-1, -1, *mu.shape[2:])
    m = mu.gather(1, idx)
    if not noise:
        return m
    # log_sigma scales the start point and each step's displacement (see GeneratorSampler).
    s = log_sigma.gather(1, idx).exp()
    eps = torch.randn(m.shape, generator=generator, dtype=m.dtype, device=m.device)
    return m + torch.cumsum(s * eps, dim=-2)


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


def sample(mu: Tensor, log_sigma: Tensor, log_prior: Tensor, obs: Tensor, cell_to_frame: Tensor, n: int,
           limits: DynamicLimits = VEHICLE_LIMITS, dt_s: float = 0.5, generator: torch.Generator | None = None,
           noise: bool = False) -> tuple[Tensor, Tensor, Tensor, float]:
    """n draws per context, filtered. Returns (traj [B, n, 11, 2], accepted [B, n], prob [B, n], rate).

    By default a draw is its code's decoded mean (`noise=False`): the decoder's Gaussian is
    independent per coordinate, so adding its noise gives jagged paths that no road user drives.

    `prob` is 1/(accepted count) for accepted samples and 0 otherwise; `rate` is the
    fraction of draws accepted over the batch.
    """
    traj = draw(mu, log_sigma, log_prior, n, generator, noise=noise)
    ok = starts_occluded(traj, obs, cell_to_frame) & feasible(traj, limits, dt_s)
    cnt = ok.sum(1, keepdim=True).clamp_min(1)
    prob = ok.float() / cnt
    return traj, ok, prob, float(ok.float().mean())
