"""Geometry of replaying a frame from another ego pose: rigid transforms of states and poses, grids
resampled into the new frame, M_ego at the new pose, and the box overlap test of the collision count."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from bivo.data.geometry import poses_to_local, transform_points, transform_states, wrap_angle
from bivo.data.grid import GridSpec
from bivo.data.occlusion import FREE, OCCLUDED, OCCUPIED


def states_to_world(states: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """States [..., 7] in the frame of ``pose`` (x, y, yaw in the world) -> the world frame.

    Inverse of :func:`bivo.data.geometry.transform_states`.
    """
    states = np.asarray(states, np.float64)
    pose = np.asarray(pose, np.float64)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])

    def rot(x, y):
        return c * x - s * y, s * x + c * y

    x, y = rot(states[..., 0], states[..., 1])
    vx, vy = rot(states[..., 3], states[..., 4])
    ax, ay = rot(states[..., 5], states[..., 6])
    return np.stack(
        [x + pose[..., 0], y + pose[..., 1], wrap_angle(states[..., 2] + pose[..., 2]), vx, vy, ax, ay], -1
    )


def relative_pose(new_pose_world: np.ndarray, frame_pose_world: np.ndarray) -> np.ndarray:
    """The pose [..., 3] of ``new_pose_world`` expressed in the frame of ``frame_pose_world``.

    ``transform_states(s, relative_pose(Q, P))`` moves states from the ego frame at P into the
    ego frame at Q; ``transform_points(xy, relative_pose(Q, P))`` moves points the other way.
    """
    return poses_to_local(np.asarray(new_pose_world, np.float64), np.asarray(frame_pose_world, np.float64))


def step_ego(plan_state: np.ndarray, pose_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Execute one step: the plan's state at t+dt ``plan_state`` [7] (ego frame at ``pose_world``).

    Returns (the new pose in the world [3], the new ego state in its own frame [7]: x = y =
    yaw = 0, velocity and acceleration rotated into the new heading).
    """
    w = states_to_world(plan_state, pose_world)
    new_pose = w[:3].copy()
    local = transform_states(w, new_pose)
    local[:3] = 0.0
    return new_pose, local


def boxes_overlap(center_a: ArrayLike, yaw_a: float, size_a: ArrayLike, centers_b: ArrayLike, yaws_b: ArrayLike,
                  sizes_b: ArrayLike) -> np.ndarray:
    """Whether the oriented box A overlaps each box B (closed boxes; separating-axis test): bool [N].

    ``size`` = (width, length), length along the yaw. A at ``center_a`` [2], ``yaw_a``,
    ``size_a`` [2]; B ``centers_b`` [N, 2], ``yaws_b`` [N], ``sizes_b`` [N, 2].
    """
    centers_b = np.asarray(centers_b, np.float64).reshape(-1, 2)
    n = len(centers_b)
    if n == 0:
        return np.zeros(0, bool)
    yaws_b = np.asarray(yaws_b, np.float64).reshape(n)
    sizes_b = np.asarray(sizes_b, np.float64).reshape(n, 2)
    ca = np.asarray(center_a, np.float64)
    ua = np.array([math.cos(yaw_a), math.sin(yaw_a)])
    va = np.array([-ua[1], ua[0]])
    ub = np.stack([np.cos(yaws_b), np.sin(yaws_b)], -1)
    vb = np.stack([-ub[:, 1], ub[:, 0]], -1)
    hla, hwa = 0.5 * size_a[1], 0.5 * size_a[0]
    hlb, hwb = 0.5 * sizes_b[:, 1], 0.5 * sizes_b[:, 0]
    d = centers_b - ca
    sep = np.zeros(n, bool)
    for axis in (ua[None].repeat(n, 0), va[None].repeat(n, 0), ub, vb):
        ra = hla * np.abs(axis @ ua) + hwa * np.abs(axis @ va)
        rb = hlb * np.abs((axis * ub).sum(1)) + hwb * np.abs((axis * vb).sum(1))
        sep |= np.abs((d * axis).sum(1)) > ra + rb
    return ~sep


def resample_grid(values: np.ndarray, rel: np.ndarray, grid: GridSpec, fill: float) -> np.ndarray:
    """A grid of the logged frame resampled into the frame of pose ``rel`` (given in the logged frame).

    ``values`` [..., H, W]; each new cell takes the logged cell containing its centre (nearest
    neighbour), ``fill`` outside the logged grid. Identity when ``rel`` is (0, 0, 0).
    """
    h, w = grid.shape
    pts = transform_points(grid.cell_centers().reshape(-1, 2), rel)
    r, c, inside = grid.points_to_cells(pts)
    flat = values.reshape(*values.shape[:-2], h * w)
    idx = np.where(inside, r * w + c, 0)
    out = np.where(inside, flat[..., idx], np.asarray(fill, dtype=values.dtype))
    return out.reshape(values.shape).astype(values.dtype)


def fused_at_pose(fused: np.ndarray, obs_logged: np.ndarray, obs_new: np.ndarray, rel: np.ndarray,
                  grid: GridSpec) -> np.ndarray:
    """M_ego for the ego at pose ``rel`` (in the logged frame), from the logged M_ego and both observations.

    As ``bivo fuse`` builds M_ego: cells the new pose observes hold the observation (free 0,
    occupied 1); cells it sees as occluded hold the logged M_ego where the logged pose saw them
    as occluded too (the DriverSensor evidence, resampled), else 0.5 (ignorance: the logged
    observation of that cell was made from another pose). At the logged pose this is the logged
    M_ego itself.
    """
    m = resample_grid(np.asarray(fused, np.float32), rel, grid, 0.5)
    was_occluded = resample_grid(np.asarray(obs_logged), rel, grid, OCCLUDED) == OCCLUDED
    out = np.where(was_occluded, m, np.float32(0.5))
    out = np.where(obs_new == FREE, np.float32(0.0), np.where(obs_new == OCCUPIED, np.float32(1.0), out))
    return out.astype(np.float32)
