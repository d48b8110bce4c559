"""What a driver is doing at the frame's time t: braking, standing or cruising (:class:`DriverStateRule`, the
one rule), and the state covering each ego cell."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from bivo.data.cache import Cache
from bivo.models.fusion import driver_coverage

#: State names, in priority order for cells covered by drivers in different states.
STATES: tuple[str, ...] = ("braking", "standing", "cruising")


@dataclass(frozen=True)
class DriverStateRule:
    """Thresholds of the driver states. Units: m/s, m/s^2.

    A driver's state is read from its agent row (``drivers/agent`` -> ``agents/state``, the
    ``[x, y, yaw, vx, vy, ax, ay]`` at t in the ego frame), which does not depend on how the
    DriverSensor's past window is laid out. With speed ``v = |(vx, vy)|`` and longitudinal
    acceleration ``a = ax cos(yaw) + ay sin(yaw)`` (the cache's backward finite difference):
    **standing** if ``v < standing_speed_mps``; **braking** if moving and
    ``a <= braking_accel_mps2`` (the threshold of the synthetic data's cue statistic,
    docs/synthetic-data.md); **cruising** otherwise. An ego cell covered by several drivers'
    grids takes the first state in ``STATES`` order among them (braking, standing, cruising).
    """

    standing_speed_mps: float = 0.5
    braking_accel_mps2: float = -1.0

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


#: The default rule (the thresholds above).
DEFAULT_RULE = DriverStateRule()


def classify(states: np.ndarray, rule: DriverStateRule = DEFAULT_RULE) -> np.ndarray:
    """State codes [D] int8 (index into ``STATES``) of states ``[D, 7]`` = [x, y, yaw, vx, vy, ax, ay]."""
    s = np.asarray(states, dtype=np.float64)
    speed = np.hypot(s[:, 3], s[:, 4])
    accel = s[:, 5] * np.cos(s[:, 2]) + s[:, 6] * np.sin(s[:, 2])
    code = np.full(len(s), STATES.index("cruising"), np.int8)
    code[accel <= rule.braking_accel_mps2] = STATES.index("braking")
    code[speed < rule.standing_speed_mps] = STATES.index("standing")
    return code


def driver_states(cache: Cache, rows: np.ndarray, rule: DriverStateRule = DEFAULT_RULE) -> np.ndarray:
    """State codes [D] of the drivers rows ``rows`` (ascending) of ``cache``."""
    if len(rows) == 0:
        return np.zeros(0, np.int8)
    agent = cache.drivers["agent"].get_orthogonal_selection((np.asarray(rows),)).astype(np.int64)
    order = np.argsort(agent, kind="stable")
    st = np.empty((len(agent), cache.agents["state"].shape[1]), np.float32)
    st[order] = cache.agents["state"].get_orthogonal_selection((agent[order], slice(None)))
    return classify(st, rule)


def coverage_by_state(cache: Cache, frames: np.ndarray, rule: DriverStateRule = DEFAULT_RULE,
                      block: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """For the frame rows ``frames`` (ascending): (covered bool [F, H, W], state int8 [F, H, W]).

    ``covered``: ego cells inside at least one driver grid of the frame (`fusion.driver_coverage`,
    the cells fusion lets drivers inform); ``state``: the code (index into ``STATES``) of the
    covering drivers' state by the priority rule of :class:`DriverStateRule`, -1 where uncovered.
    """
    shape = (len(frames), *cache.ego_grid.shape)
    covered = np.zeros(shape, bool)
    state = np.full(shape, -1, np.int8)
    for s in range(0, len(frames), block):
        fr = np.asarray(frames[s:s + block])
        r0 = int(cache.frames["driver_start"][int(fr[0])])
        r1 = int(cache.frames["driver_stop"][int(fr[-1])])
        dframe = cache.drivers["frame"][r0:r1].astype(np.int64)
        pos = np.searchsorted(fr, dframe)
        keep = (pos < len(fr)) & (fr[np.minimum(pos, len(fr) - 1)] == dframe)
        rows = np.arange(r0, r1)[keep]
        poses = torch.from_numpy(cache.drivers["pose_in_ego"][r0:r1][keep].astype(np.float32))
        codes = driver_states(cache, rows, rule)
        sl = state[s:s + len(fr)]
        for code in range(len(STATES) - 1, -1, -1):  # lowest priority first, overwritten by higher
            sel = codes == code
            cov = driver_coverage(poses[sel], torch.from_numpy(pos[keep][sel]), len(fr), cache.ego_grid,
                                  cache.driver_grid).numpy()
            sl[cov] = code
        covered[s:s + len(fr)] = sl >= 0
    return covered, state
