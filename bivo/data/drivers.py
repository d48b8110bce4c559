"""DriverSensor samples of one scene: who is a driver in traffic, and what it is given and must predict.

A sample is a visible agent of a driver category (cars, trucks, buses, ...) at a keyframe t,
unless it is **parked**: its track never leaves a disc of `parked_max_motion_m` around its first
annotated position and none of its annotated centres lies on the map's `lane` layer (queued
cars stand in a lane; parked cars stand at the curb or in a car park). The rule reads the whole
track, as nuScenes' `vehicle.parked` attribute does: it selects data, it is no online detector.

Input: the states x_{t-T:t}, `driver_past_steps` keyframes before t and the state at t (all
annotated), in the driver's own frame at t (centre of its box, heading along +x).
Target: the true occupancy of the driver grid, whose frame has its origin at the centre of the
driver's front bumper: every other agent's footprint (the same drawn footprints as the ego's
truth) and the ego's box. Everything is computed for all samples of the scene at once.
"""

from __future__ import annotations

import numpy as np

from bivo.data.config import PreprocessConfig
from bivo.data.geometry import occupancy_many, to_local, transform_states
from bivo.data.states import gather_windows, to_frame, window_index


def parked_instances(poses: np.ndarray, present: np.ndarray, lane_layer, max_motion_m: float | None) -> np.ndarray:
    """bool [I]: instances that never move more than `max_motion_m` (m) and never stand on a lane.

    `poses` [I, K, 3] world poses, `present` [I, K]; `lane_layer` is a MapRaster with the `lane`
    layer. `max_motion_m` None: no instance is parked.
    """
    n_inst = len(present)
    if max_motion_m is None or n_inst == 0:
        return np.zeros(n_inst, bool)
    first = present.argmax(axis=1)
    start = poses[np.arange(n_inst), first, :2]
    dist = np.hypot(*(poses[..., :2] - start[:, None]).transpose(2, 0, 1))
    still = ~((dist > max_motion_m) & present).any(axis=1)
    inst, frame = np.nonzero(present)
    on_lane = np.zeros(n_inst, bool)
    hit = lane_layer.layer_at(poses[inst, frame, :2], "lane")
    on_lane[inst[hit]] = True
    return still & ~on_lane & present.any(axis=1)


def driver_samples(cfg: PreprocessConfig, ego_pose: np.ndarray, poses: np.ndarray, present: np.ndarray,
                   states_w: np.ndarray, t_s: np.ndarray, drawn: np.ndarray, size: np.ndarray, a_inst: np.ndarray,
                   a_frame: np.ndarray, agent_start: np.ndarray, agent_stop: np.ndarray,
                   candidate: np.ndarray) -> dict[str, np.ndarray]:
    """The `drivers/*` arrays of one scene (rows local to it), one per candidate agent row with a full past.

    `ego_pose` [K, 3] and `poses` [I, K, 3] are world poses, `states_w` [I, K, 7] world states;
    `drawn`/`size` [I, 2] are the drawn and annotated (width, length); `a_inst`, `a_frame` [A]
    the scene's agent rows, `agent_start/stop` [K] their CSR bounds per frame; `candidate` [A]
    marks the visible drivers in traffic.
    """
    td = cfg.driver_steps
    rows = np.flatnonzero(candidate)
    ix = window_index(t_s, cfg.driver_past_steps, -1, cfg.dt_s, cfg.time_tolerance_s)
    before, before_m = gather_windows(states_w, present, a_inst[rows], a_frame[rows], *ix)
    full = before_m.all(axis=1)
    rows = rows[full]
    inst, frame = a_inst[rows], a_frame[rows]
    n = len(rows)
    d_pose = poses[inst, frame]  # [D, 3] world pose of the box centre
    past = np.concatenate([before[full], states_w[inst, frame][:, None]], axis=1)  # x_{t-T:t}
    mask = np.ones((n, td), bool)
    half_len = size[inst, 1].astype(np.float64) / 2
    bumper = d_pose.copy()
    bumper[:, 0] += half_len * np.cos(d_pose[:, 2])
    bumper[:, 1] += half_len * np.sin(d_pose[:, 2])
    pose_in_ego = transform_states(np.concatenate([bumper, np.zeros((n, 4))], axis=1), ego_pose[frame])[:, :3]
    return {
        "drivers/agent": rows.astype(np.int64), "drivers/frame": frame.astype(np.int64),
        "drivers/pose_in_ego": pose_in_ego.astype(np.float32),
        "drivers/past": to_frame(past, mask, d_pose[:, None]), "drivers/past_mask": mask,
        "drivers/gt_ogm": _targets(cfg, ego_pose, poses, drawn, a_inst, a_frame, agent_start, agent_stop,
                                   rows, bumper).astype(np.uint8),
    }


def _targets(cfg: PreprocessConfig, ego_pose: np.ndarray, poses: np.ndarray, drawn: np.ndarray, a_inst: np.ndarray,
             a_frame: np.ndarray, agent_start: np.ndarray, agent_stop: np.ndarray, rows: np.ndarray,
             bumper: np.ndarray) -> np.ndarray:
    """bool [D, H, W]: every other agent of the sample's frame, and the ego, on each driver grid."""
    dg = cfg.driver_grid
    n = len(rows)
    frame = a_frame[rows]
    per = (agent_stop - agent_start)[frame]
    total = int(per.sum())
    pair_d = np.repeat(np.arange(n), per)
    pair_row = np.repeat(agent_start[frame], per) + np.arange(total) - np.repeat(np.cumsum(per) - per, per)
    keep = pair_row != rows[pair_d]  # a driver does not see itself
    pair_d, pair_row = pair_d[keep], pair_row[keep]
    world = poses[a_inst[pair_row], a_frame[pair_row]]
    ego_size = np.asarray(cfg.ego_size_m, np.float64)
    box_d = np.concatenate([pair_d, np.arange(n)])
    box_w = np.concatenate([world, ego_pose[frame]])
    box_size = np.concatenate([drawn[a_inst[pair_row]].astype(np.float64), np.broadcast_to(ego_size, (n, 2))])
    centre = to_local(box_w[:, :2], bumper[box_d])
    yaw = box_w[:, 2] - bumper[box_d, 2]
    # Boxes whose bounding circle misses the grid cover none of its cells: skip them early.
    reach = 0.5 * np.hypot(box_size[:, 0], box_size[:, 1])
    near = ((centre[:, 0] >= dg.x_min - reach) & (centre[:, 0] <= dg.x_max + reach)
            & (centre[:, 1] >= dg.y_min - reach) & (centre[:, 1] <= dg.y_max + reach))
    return occupancy_many(box_d[near], centre[near], yaw[near], box_size[near], dg, n)
