"""Cubic Hermite splines in time, their kinematics, and the dynamic feasibility filter.

x(t) and y(t) are independent cubics on [0, T] that match position and velocity at both ends
(DiffStack's ``compute_interpolating_spline``). Trajectories are sampled every ``dt`` into the
cache's state vector ``[x, y, yaw, vx, vy, ax, ay]`` (ego frame at t; m, rad, m/s, m/s^2).

Kinematics (``kinematics``), DiffStack's definitions made well-posed at standstill (ours):

- speed ``v = |(vx, vy)|`` (unsigned, as DiffStack);
- heading ``yaw``: the direction of the velocity where ``v >= standstill_speed``; below it the
  heading is held from the previous state (state 0: the ego's own yaw). DiffStack holds it only
  where ``v`` is exactly 0;
- tangential acceleration ``a = acc . h`` and yaw rate ``r = (h x acc) / max(v, v_s)`` with
  ``h = (cos yaw, sin yaw)``, ``v_s = standstill_speed``. Where the car moves this is exactly
  DiffStack's ``a = acc.vel / v`` and ``r = (vel x acc) / v^2``; below ``v_s`` it stays finite.

Feasibility (``feasible``), at every state k = 0..K-1:

- ``v`` in [-10, 30) m/s, ``a`` in [-6, 4] m/s^2, ``|r v| <= 8`` m/s^2 (DiffStack);
- ``|r| <= 0.5 max(|v|, v_s)``: DiffStack's ``|r| <= 0.5 |v|`` where the car moves. At
  ``v < v_s`` the literal rule asks ``r = 0`` of a quantity that is noise over a vanishing
  speed (DiffStack divides by ``max(v, 1e-4)^2``): an ego creeping at 1 cm/s, 0.3 m off the lane
  centre, would get no feasible candidate at all. With the rule above a stopped ego may start
  with a lateral acceleration of at most ``0.5 v_s^2`` (0.125 m/s^2), i.e. it must pull away
  (nearly) along its heading, and it can still plan;
- heading continuity, ``|wrap(yaw[k+1] - yaw[k])| <= slack * 0.5 * dt * max(v_k, v_k+1, v_s)``:
  the curvature bound integrated over the step (``slack`` = 2 covers the speed varying inside
  it). It rejects the heading jumps that the analytic ``r`` cannot see, where a spline leaves
  or reaches standstill sideways or backwards (the velocity direction turns by pi/2 or pi
  while the speed passes near 0 and ``r`` stays 0).
"""

from __future__ import annotations

import torch
from torch import Tensor

from bivo.plan.config import PlannerConfig
from bivo.plan.lanes import wrap_angle


def hermite_coefficients(p0: Tensor, v0: Tensor, pf: Tensor, vf: Tensor, duration_s: float) -> Tensor:
    """Coefficients [..., 4, 2] of ``p(t) = c0 + c1 t + c2 t^2 + c3 t^3`` per axis.

    ``p0, v0, pf, vf`` [..., 2] broadcast: positions (m) and velocities (m/s) at t = 0 and
    t = ``duration_s``.
    """
    t = duration_s
    p0, v0, pf, vf = torch.broadcast_tensors(p0, v0, pf, vf)
    c2 = (3.0 * (pf - p0) / t - 2.0 * v0 - vf) / t
    c3 = (2.0 * (p0 - pf) / t + v0 + vf) / (t * t)
    return torch.stack([p0, v0, c2, c3], dim=-2)


def evaluate_spline(coef: Tensor, times: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Position, velocity, acceleration [..., K, 2] of splines ``coef`` [..., 4, 2] at ``times`` [K] (s)."""
    t = times.to(coef.dtype)[:, None]  # [K, 1]
    c0, c1, c2, c3 = (coef[..., i : i + 1, :] for i in range(4))  # [..., 1, 2]
    pos = c0 + t * (c1 + t * (c2 + t * c3))
    vel = c1 + t * (2.0 * c2 + 3.0 * t * c3)
    acc = 2.0 * c2 + 6.0 * t * c3
    return pos, vel, acc


def motion_yaw(vel: Tensor, yaw0: Tensor, standstill_speed: float) -> Tensor:
    """Heading [..., K] (rad): velocity direction where moving, else held; state 0 is ``yaw0`` [...]."""
    speed = torch.linalg.vector_norm(vel, dim=-1)
    vel_yaw = torch.atan2(vel[..., 1], vel[..., 0])
    k = torch.arange(vel.shape[-2], device=vel.device)
    defined = speed >= standstill_speed
    defined[..., 0] = True
    src = torch.cat([yaw0[..., None].expand_as(vel_yaw[..., :1]).to(vel_yaw.dtype), vel_yaw[..., 1:]], dim=-1)
    last = torch.cummax(torch.where(defined, k, torch.zeros_like(k)), dim=-1).values
    return src.gather(-1, last)


def kinematics(traj: Tensor, standstill_speed: float) -> tuple[Tensor, Tensor, Tensor]:
    """Speed (m/s), tangential acceleration (m/s^2), yaw rate (rad/s), each [..., K], of states [..., K, 7]."""
    yaw, vel, acc = traj[..., 2], traj[..., 3:5], traj[..., 5:7]
    speed = torch.linalg.vector_norm(vel, dim=-1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    accel = acc[..., 0] * c + acc[..., 1] * s
    lateral = c * acc[..., 1] - s * acc[..., 0]
    yaw_rate = lateral / speed.clamp_min(standstill_speed)
    return speed, accel, yaw_rate


def feasible(traj: Tensor, config: PlannerConfig) -> Tensor:
    """Whether trajectories [..., K, 7] meet the limits at every state (module docstring): bool [...]."""
    vs = config.standstill_speed_mps
    speed, accel, yaw_rate = kinematics(traj, vs)
    lo_v, hi_v = config.speed_range_mps
    lo_a, hi_a = config.accel_range_mps2
    kappa = config.max_curvature_per_m
    ok = (speed >= lo_v) & (speed < hi_v) & (accel >= lo_a) & (accel <= hi_a)
    ok = ok & ((yaw_rate * speed).abs() <= config.max_lateral_accel_mps2)
    ok = ok & (yaw_rate.abs() <= kappa * speed.clamp_min(vs))
    dyaw = wrap_angle(traj[..., 1:, 2] - traj[..., :-1, 2]).abs()
    v_step = torch.maximum(speed[..., 1:], speed[..., :-1]).clamp_min(vs)
    jump_ok = dyaw <= config.heading_jump_slack * kappa * config.dt_s * v_step
    # Non-finite states (e.g. terminal points off a lane without extrapolation) are infeasible.
    return ok.all(-1) & jump_ok.all(-1) & torch.isfinite(traj).all(-1).all(-1)


def spline_trajectories(p0: Tensor, v0: Tensor, yaw0: Tensor, pf: Tensor, vf: Tensor, config: PlannerConfig) -> Tensor:
    """States [..., K, 7] of the splines from (``p0``, ``v0``) to (``pf``, ``vf``) over the horizon.

    ``p0, v0, pf, vf`` [..., 2] broadcast (m, m/s, ego frame at t); ``yaw0`` [...] is the ego's
    heading (rad), broadcast likewise, used while the spline is below standstill speed.
    """
    coef = hermite_coefficients(p0, v0, pf, vf, config.horizon_s)
    times = torch.arange(config.steps, device=coef.device, dtype=coef.dtype) * config.dt_s
    pos, vel, acc = evaluate_spline(coef, times)
    yaw = motion_yaw(vel, yaw0.expand(pos.shape[:-2]), config.standstill_speed_mps)
    return torch.cat([pos, yaw[..., None], vel, acc], dim=-1)
