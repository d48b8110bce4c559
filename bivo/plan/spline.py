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
from bivo.plan.tensors import const, finite

_BASES: dict[tuple[float, int, torch.dtype, torch.device], Tensor] = {}


def hermite_basis(duration_s: float, steps: int, like: Tensor) -> Tensor:
    """[3, K, 4]: position, velocity and acceleration at ``steps`` times 0 .. ``duration_s`` as
    weights of (p0, v0, pf, vf): the cubic Hermite basis (the spline is linear in its ends).

    Made in float64, cast to ``like``'s dtype and device, and kept.
    """
    key = (duration_s, steps, like.dtype, like.device)
    basis = _BASES.get(key)
    if basis is None:
        t_ = duration_s
        u = torch.linspace(0.0, 1.0, steps, dtype=torch.float64)[:, None]
        one, zero = torch.ones_like(u), torch.zeros_like(u)
        pos = [2 * u**3 - 3 * u**2 + 1, (u**3 - 2 * u**2 + u) * t_, -2 * u**3 + 3 * u**2, (u**3 - u**2) * t_]
        vel = [(6 * u**2 - 6 * u) / t_, 3 * u**2 - 4 * u + one, (6 * u - 6 * u**2) / t_, 3 * u**2 - 2 * u + zero]
        acc = [(12 * u - 6) / t_**2, (6 * u - 4) / t_, (6 - 12 * u) / t_**2, (6 * u - 2) / t_]
        with torch.inference_mode(False):
            basis = torch.stack([torch.cat(rows, 1) for rows in (pos, vel, acc)]).to(like.device, like.dtype)
        _BASES[key] = basis
    return basis


def motion_yaw(vel: Tensor, yaw0: Tensor, standstill_speed: float, speed: Tensor | None = None) -> Tensor:
    """Heading [..., K] (rad): velocity direction where moving, else held; state 0 is ``yaw0`` [...].

    ``vel`` [..., K, 2]; ``speed`` [..., K]: ``|vel|``, if already computed.
    """
    if speed is None:
        speed = torch.linalg.vector_norm(vel, dim=-1)
    return _held_yaw(vel.movedim(-2, 0), yaw0, standstill_speed, speed.movedim(-1, 0)).movedim(0, -1)


def _held_yaw(vel: Tensor, yaw0: Tensor, standstill_speed: float, speed: Tensor) -> Tensor:
    """`motion_yaw` with the states first: ``vel`` [K, ..., 2], ``speed`` [K, ...]; returns [K, ...]."""
    src = torch.atan2(vel[..., 1], vel[..., 0])
    src[0] = yaw0
    k = const(tuple(range(vel.shape[0])), speed, torch.long).view(-1, *([1] * (speed.dim() - 1)))
    # Index of the last state at or before k where the heading is defined (state 0 always is).
    last = torch.cummax(k * (speed >= const(standstill_speed, speed)), dim=0).values
    return src.gather(0, last)


def kinematics(traj: Tensor, standstill_speed: float) -> tuple[Tensor, Tensor, Tensor]:
    """Speed (m/s), tangential acceleration (m/s^2), yaw rate (rad/s), each [..., K], of states [..., K, 7]."""
    yaw, vel = traj[..., 2], traj[..., 3:5]
    speed = torch.linalg.vector_norm(vel, dim=-1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    ax, ay = traj[..., 5], traj[..., 6]
    accel = ax * c + ay * s
    yaw_rate = (c * ay - s * ax) / speed.clamp_min(const(standstill_speed, speed))
    return speed, accel, yaw_rate


def feasible(
    traj: Tensor, config: PlannerConfig, kin: tuple[Tensor, Tensor, Tensor] | None = None
) -> Tensor:
    """Whether trajectories [..., K, 7] meet the limits at every state (module docstring): bool [...].

    ``kin``: their `kinematics`, if already computed.
    """
    vs = config.standstill_speed_mps
    speed, accel, yaw_rate = kin if kin is not None else kinematics(traj, vs)
    c = lambda v: const(v, speed)  # noqa: E731
    lo_v, hi_v = config.speed_range_mps
    lo_a, hi_a = config.accel_range_mps2
    kappa = config.max_curvature_per_m
    v_floor = speed.clamp_min(c(vs))
    ok = (speed >= c(lo_v)) & (speed < c(hi_v)) & (accel >= c(lo_a)) & (accel <= c(hi_a))
    ok &= (yaw_rate * speed).abs() <= c(config.max_lateral_accel_mps2)
    ok &= yaw_rate.abs() <= c(kappa) * v_floor
    yaw = traj[..., 2]
    dyaw = wrap_angle(yaw[..., 1:] - yaw[..., :-1]).abs()
    step = c(config.heading_jump_slack * kappa * config.dt_s)
    jump_ok = dyaw <= step * torch.maximum(v_floor[..., 1:], v_floor[..., :-1])
    # Non-finite states (e.g. terminal points off a lane without extrapolation) are infeasible
    # (the sum of a trajectory's states is finite iff all are: they are far below overflow).
    return ok.all(-1) & jump_ok.all(-1) & finite(traj.sum((-1, -2)))


def spline_trajectories(p0: Tensor, v0: Tensor, yaw0: Tensor, pf: Tensor, vf: Tensor, config: PlannerConfig) -> Tensor:
    """States [..., K, 7] of the splines from (``p0``, ``v0``) to (``pf``, ``vf``) over the horizon.

    ``p0, v0, pf, vf`` [..., 2] broadcast (m, m/s, ego frame at t); ``yaw0`` [...] is the ego's
    heading (rad), broadcast likewise, used while the spline is below standstill speed. One
    matrix product of the Hermite basis with the four ends gives every position, velocity and
    acceleration.
    """
    p0, v0, pf, vf = torch.broadcast_tensors(p0, v0, pf, vf)
    shape = p0.shape[:-1]
    k = config.steps
    basis = hermite_basis(config.horizon_s, k, p0)
    ends = torch.stack([p0, v0, pf, vf]).view(4, -1)  # [4, N * 2]
    pos, vel, acc = (basis.view(3 * k, 4) @ ends).view(3, k, *shape, 2).unbind(0)  # each [K, ..., 2]
    speed = torch.linalg.vector_norm(vel, dim=-1)
    yaw = _held_yaw(vel, yaw0.expand(shape), config.standstill_speed_mps, speed)
    return torch.cat([pos, yaw[..., None], vel, acc], dim=-1).movedim(0, -2)
