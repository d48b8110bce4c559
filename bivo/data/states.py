"""Agent state vectors from keyframe annotations: `[x, y, yaw, vx, vy, ax, ay]`.

Velocity and acceleration come from finite differences over the real keyframe time
differences (nuScenes keyframes are only roughly 0.5 s apart), never across a gap in a track:
a backward difference where the previous keyframe is annotated (as the devkit's
`PredictHelper.get_velocity_for_agent` does), else a forward difference, else zero with
`motion_valid = False`. States are in the world frame here; `to_frame` moves them into any
pose's frame.
"""

from __future__ import annotations

import numpy as np

from bivo.data.geometry import transform_states, wrap_angle


def dense_tracks(n_inst: int, n_frames: int, frame: np.ndarray, inst: np.ndarray,
                 pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scatters annotations into [I, K, 3] world poses with a presence mask [I, K]."""
    xyyaw = np.zeros((n_inst, n_frames, 3))
    mask = np.zeros((n_inst, n_frames), bool)
    xyyaw[inst, frame] = pose
    mask[inst, frame] = True
    return xyyaw, mask


def _diff(values: np.ndarray, mask: np.ndarray, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d(values)/dt along axis 1 over [I, K, D] with presence mask [I, K]: backward, else forward."""
    out = np.zeros_like(values)
    ok = np.zeros(mask.shape, bool)
    if values.shape[1] < 2:
        return out, ok
    dt = np.diff(t_s)  # [K-1]
    step = (values[:, 1:] - values[:, :-1]) / dt[None, :, None]
    both = mask[:, 1:] & mask[:, :-1]  # step k -> k+1 usable
    # Forward difference at k (uses k+1), then overwritten by the backward one where it exists.
    out[:, :-1][both] = step[both]
    ok[:, :-1] = both
    out[:, 1:][both] = step[both]
    ok[:, 1:] |= both
    return out, ok


def world_states(xyyaw: np.ndarray, mask: np.ndarray, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-frame states [I, K, 7] and `motion_valid` [I, K] (velocity known) from poses [I, K, 3].

    Yaw is unwrapped only where it is differentiated, so headings stay in [-pi, pi).
    """
    vel, vok = _diff(xyyaw[..., :2], mask, t_s)
    acc, aok = _diff(vel, vok, t_s)
    states = np.concatenate([xyyaw[..., :2], wrap_angle(xyyaw[..., 2:3]), vel, acc], axis=-1)
    states[~mask] = 0.0
    return states, vok & mask


def windows(states: np.ndarray, mask: np.ndarray, t_s: np.ndarray, k: int, steps: int, direction: int,
            dt_s: float, tol_s: float) -> tuple[np.ndarray, np.ndarray]:
    """States at keyframes k + direction*j (j = 1..steps), [I, steps, 7] with mask [I, steps].

    Past windows (direction -1) are returned oldest first; future windows nearest first. A
    step whose keyframe lies outside the scene or more than `tol_s` from t_k + direction*j*dt
    is masked, so irregular clocks never pass for regular ones.
    """
    n_inst, n_frames = mask.shape
    out = np.zeros((n_inst, steps, states.shape[-1]), states.dtype)
    om = np.zeros((n_inst, steps), bool)
    for j in range(1, steps + 1):
        kk = k + direction * j
        if not 0 <= kk < n_frames:
            continue
        if abs((t_s[kk] - t_s[k]) - direction * j * dt_s) > tol_s:
            continue
        col = steps - j if direction < 0 else j - 1
        out[:, col] = states[:, kk]
        om[:, col] = mask[:, kk]
    out[~om] = 0.0
    return out, om


def window_index(t_s: np.ndarray, steps: int, direction: int, dt_s: float,
                 tol_s: float) -> tuple[np.ndarray, np.ndarray]:
    """For every keyframe k, the keyframes of its window: (kk int64 [K, steps], ok bool [K, steps]).

    The same steps as :func:`windows` (past oldest first, future nearest first); `ok` is false
    where the keyframe lies outside the scene or off the clock by more than `tol_s` (then kk
    is 0, a harmless index).
    """
    n_frames = len(t_s)
    j = np.arange(1, steps + 1)
    if direction < 0:
        j = j[::-1]  # oldest first
    k = np.arange(n_frames)[:, None]
    kk = k + direction * j[None, :]
    inside = (kk >= 0) & (kk < n_frames)
    kk = np.where(inside, kk, 0)
    ok = inside & (np.abs((t_s[kk] - t_s[k]) - direction * j[None, :] * dt_s) <= tol_s)
    return np.where(ok, kk, 0), ok


def gather_windows(states: np.ndarray, mask: np.ndarray, inst: np.ndarray, frame: np.ndarray, kk: np.ndarray,
                   ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Windows of many (instance, keyframe) rows at once: ([N, steps, 7], mask [N, steps]).

    `states` [I, K, 7] and `mask` [I, K] as from :func:`world_states`; `kk`/`ok` from
    :func:`window_index`. Equal, row by row, to :func:`windows` at that keyframe.
    """
    idx = kk[frame]  # [N, steps]
    m = ok[frame] & mask[inst[:, None], idx]
    out = states[inst[:, None], idx]
    out[~m] = 0.0
    return out, m


def to_frame(states: np.ndarray, mask: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World states [..., 7] -> states in the frame of `pose` (x, y, yaw); masked rows stay zero."""
    out = transform_states(states, pose).astype(np.float32)
    out[~mask] = 0.0
    return out
