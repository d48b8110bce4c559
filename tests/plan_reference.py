"""Straightforward float64 reference of the planner's cost terms, for the planner's tests.

Written from the module docstrings of bivo.plan.cost and bivo.plan.lanes, point by point and
pair by pair in numpy, sharing no code with the kernels it checks: the nearest lane point
(heading gate, first of equals, foot point on the segments beside the nearest vertex), the
kinematics and DiffStack's step controls, the goal term and the dense RBF collision sum.
"""

from __future__ import annotations

import math

import numpy as np

GATE_RAD = math.pi / 4
W_LANE, W_HEADING, W_GOAL, GOAL_SCALE, W_CONTROL, W_COLLISION = 0.3, 0.3, 0.5, 0.1, 1.0, 20.0
SIGMA2 = 2.0
STANDSTILL = 0.5


def wrap(a):
    return np.remainder(a + math.pi, 2 * math.pi) - math.pi


def nearest_lane(
    lanes: np.ndarray, mask: np.ndarray, pts: np.ndarray, yaw: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Squared distance and ``yaw - lane_yaw`` [M] of points ``pts`` [M, 2] of one frame.

    ``lanes`` [L, P, 3], ``mask`` [L, P]; a row is its valid prefix and needs two points.
    """
    n_pts = np.cumprod(mask, axis=1).sum(1)
    verts = [(r, i) for r in range(lanes.shape[0]) if n_pts[r] >= 2 for i in range(n_pts[r])]
    d2_out, dyaw_out = np.zeros(len(pts)), np.zeros(len(pts))
    if not verts:
        return d2_out, dyaw_out
    vxy = np.array([lanes[r, i, :2] for r, i in verts])
    vyaw = np.array([lanes[r, i, 2] for r, i in verts])
    for m, (p, h) in enumerate(zip(pts, yaw)):
        d2 = ((vxy - p) ** 2).sum(1)
        gated = np.cos(vyaw) * np.cos(h) + np.sin(vyaw) * np.sin(h) >= math.cos(GATE_RAD)
        pool = np.flatnonzero(gated) if gated.any() else np.arange(len(verts))
        best = pool[np.argmin(d2[pool])]  # argmin: the first of equals, in (row, point) order
        r, i = verts[best]
        cands = []
        for s in (i - 1, i):  # the segment into the vertex, then the one out of it
            if 0 <= s and s + 1 < n_pts[r]:
                a, b = lanes[r, s, :2], lanes[r, s + 1, :2]
                d = b - a
                u = min(max(float(np.dot(p - a, d) / max(np.dot(d, d), 1e-12)), 0.0), 1.0)
                foot = a + u * d
                lane_yaw = wrap(lanes[r, s, 2] + wrap(lanes[r, s + 1, 2] - lanes[r, s, 2]) * u)
                cands.append((float(((p - foot) ** 2).sum()), lane_yaw))
        d2_best, lane_yaw = min(cands, key=lambda c: c[0])  # min keeps the first on a tie
        d2_out[m], dyaw_out[m] = d2_best, wrap(h - lane_yaw)
    return d2_out, dyaw_out


def kinematics(traj: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Speed, tangential acceleration and yaw rate [..., K] of states [..., K, 7]."""
    h = np.stack([np.cos(traj[..., 2]), np.sin(traj[..., 2])], -1)
    acc = traj[..., 5:7]
    speed = np.linalg.norm(traj[..., 3:5], axis=-1)
    along = (acc * h).sum(-1)
    yaw_rate = (h[..., 0] * acc[..., 1] - h[..., 1] * acc[..., 0]) / np.maximum(speed, STANDSTILL)
    return speed, along, yaw_rate


def frame_costs(traj, goal, lanes, mask, agents_xy, agents_mask, agents_weight) -> dict[str, np.ndarray]:
    """The weighted terms [J] of trajectories ``traj`` [J, K, 7] of one frame (steps summed)."""
    j, k, _ = traj.shape
    d2, dyaw = nearest_lane(lanes, mask, traj[..., :2].reshape(-1, 2), traj[..., 2].reshape(-1))
    _, along, yaw_rate = kinematics(traj)
    u = np.stack([yaw_rate, along], -1)
    u = np.concatenate([0.5 * (u[:, :-1] + u[:, 1:]), u[:, -1:]], 1)
    diff = traj[:, None, 1:, :2] - agents_xy[None, :, 1:]  # [J, N, K-1, 2]
    phi = np.exp(-(diff**2).sum(-1) / (2 * SIGMA2))
    ok = agents_mask[None, :, 1:] & np.isfinite(agents_xy[None, :, 1:]).all(-1)
    col = (agents_weight[None, :, None] * np.where(ok, phi, 0.0)).sum((1, 2))
    out = {
        "lane": W_LANE * d2.reshape(j, k).sum(1),
        "heading": W_HEADING * (dyaw.reshape(j, k) ** 2).sum(1),
        "goal": W_GOAL * GOAL_SCALE * ((traj[:, -1, :2] - goal[:2]) ** 2).sum(1),
        "control": W_CONTROL * (u**2).sum((1, 2)),
        "collision": W_COLLISION * col,
    }
    out["total"] = sum(out.values())
    return out
