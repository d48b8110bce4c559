"""The logged data of a cache's scenes, read once (:class:`LoggedScenes`), and each frame's planner inputs at
the logged ego pose or at another one."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from bivo.data.geometry import poses_to_local, rasterize_boxes, transform_states
from bivo.data.grid import GridSpec
from bivo.data.occlusion import line_of_sight
from bivo.data.states import world_states
from bivo.evaluation.geometry import fused_at_pose, relative_pose, resample_grid


class LoggedScenes:
    """The logged data of some scenes, read once (numpy): frames, agents, grids, current ego states.

    Everything is held in memory: about 0.1 MB per frame with the default grids (road, obs,
    M_ego), so the ~3000 frames of a nuScenes evaluation split take ~0.3 GB.
    """

    def __init__(self, cache: Any, scenes: Sequence[int], read_fused: bool) -> None:
        self.cache = cache
        self.grid: GridSpec = cache.ego_grid
        self.scenes = np.asarray(scenes, np.int64)
        fs_all, fe_all = cache.scenes["frame_start"][:], cache.scenes["frame_stop"][:]
        spans = [(int(fs_all[s]), int(fe_all[s])) for s in self.scenes]
        self.frame_rows = (
            np.concatenate([np.arange(a, b, dtype=np.int64) for a, b in spans]) if spans else np.zeros(0, np.int64)
        )
        fr = self.frame_rows
        # Local position of each frame row in the arrays below.
        self.scene_span = {int(s): (0, 0) for s in self.scenes}
        pos = 0
        for s, (a, b) in zip(self.scenes, spans, strict=True):
            self.scene_span[int(s)] = (pos, pos + b - a)
            pos += b - a
        F = cache.frames

        def frames_arr(name: str, arr=None) -> np.ndarray:
            arr = F[name] if arr is None else arr
            out = [arr[a:b] for a, b in spans]
            return np.concatenate(out) if out else np.zeros((0, *arr.shape[1:]), arr.dtype)

        self.ego_pose = frames_arr("ego_pose").astype(np.float64)
        self.timestamp_us = frames_arr("timestamp_us")
        self.ego_future = frames_arr("ego_future")
        self.ego_future_mask = frames_arr("ego_future_mask")
        self.lanes = frames_arr("lanes")
        self.lanes_mask = frames_arr("lanes_mask")
        self.obs_ogm = frames_arr("obs_ogm")
        self.road = frames_arr("road")
        self.fused = None
        if read_fused:
            if cache.fused is None or "ego_ogm" not in cache.fused:
                raise ValueError(f"{cache.location}: a method needs fused/ego_ogm (M_ego); run bivo fuse first")
            self.fused = frames_arr("", cache.fused["ego_ogm"]).astype(np.float32)
        self.frame_scene = np.concatenate(
            [np.full(b - a, s, np.int64) for s, (a, b) in zip(self.scenes, spans, strict=True)]
        ) if spans else np.zeros(0, np.int64)
        # Current ego state at t in its own frame: preprocessing's finite differences on the poses.
        self.ego_now = np.zeros((len(fr), 7), np.float64)
        for s in self.scenes:
            a, b = self.scene_span[int(s)]
            if b <= a:
                continue
            t_s = (self.timestamp_us[a:b] - self.timestamp_us[a]) / 1e6
            st, _ = world_states(self.ego_pose[None, a:b], np.ones((1, b - a), bool), t_s)
            self.ego_now[a:b] = transform_states(st[0], self.ego_pose[a:b])
        self.ego_now[:, :3] = 0.0
        # Agents of these frames (contiguous rows per scene).
        a_start, a_stop = F["agent_start"][:], F["agent_stop"][:]
        A = cache.agents
        arows = [(int(a_start[a]), int(a_stop[b - 1])) for a, b in spans if b > a]

        def agents_arr(name: str) -> np.ndarray:
            arr = A[name]
            out = [arr[a:b] for a, b in arows]
            return np.concatenate(out) if out else np.zeros((0, *arr.shape[1:]), arr.dtype)

        self.a_state = agents_arr("state")
        self.a_future = agents_arr("future")
        self.a_future_mask = agents_arr("future_mask")
        self.a_size = agents_arr("size")
        self.a_category = agents_arr("category")
        self.a_visible = agents_arr("visible")
        self.a_instance = agents_arr("instance")
        counts = a_stop[fr] - a_start[fr]
        self.a_ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def local(self, frame_row: int) -> int:
        """Index of a cache frame row in these arrays."""
        hit = np.flatnonzero(self.frame_rows == int(frame_row))
        if not len(hit):
            raise KeyError(f"frame {frame_row} is not in these scenes")
        return int(hit[0])

    def agents(self, i: int) -> slice:
        return slice(int(self.a_ptr[i]), int(self.a_ptr[i + 1]))

    def frame_data(self, i: int, pose_world: np.ndarray | None = None, ego_state: np.ndarray | None = None) -> dict:
        """The planner's inputs for local frame ``i`` with the ego at ``pose_world`` (None: the logged pose).

        At the logged pose the cache's own arrays are returned (``obs_ogm`` and visibility as
        stored); at any other pose everything is moved into the new ego frame and the line of
        sight is recomputed (docs/planner.md, "Replay").
        """
        sl = self.agents(i)
        st = self.a_state[sl].astype(np.float64)
        fut = self.a_future[sl].astype(np.float64)
        fmask = self.a_future_mask[sl]
        size = self.a_size[sl]
        goal = self.ego_future[i, -1].astype(np.float64)
        lanes = self.lanes[i].astype(np.float64)
        lmask = self.lanes_mask[i]
        road = self.road[i]
        fused = self.fused[i] if self.fused is not None else None
        if pose_world is None:
            obs = self.obs_ogm[i]
            visible = self.a_visible[sl]
            ego = self.ego_now[i] if ego_state is None else ego_state
        else:
            rel = relative_pose(pose_world, self.ego_pose[i])
            st = transform_states(st, rel)
            fut = transform_states(fut, rel)
            goal = transform_states(goal, rel)
            lanes = poses_to_local(lanes, rel)
            labels = rasterize_boxes(st[:, :2], st[:, 2], size, self.grid)
            obs, visible = line_of_sight(labels, self.grid, len(st))
            road = resample_grid(road, rel, self.grid, 0)
            if fused is not None:
                fused = fused_at_pose(fused, self.obs_ogm[i], obs, rel, self.grid)
            ego = ego_state if ego_state is not None else np.zeros(7)
        xy = np.concatenate([st[:, None, :2], fut[..., :2]], 1)
        mask = np.concatenate([np.ones((len(st), 1), bool), fmask], 1)
        return {
            "ego_state": np.asarray(ego, np.float64),
            "goal": goal,
            "lanes": lanes,
            "lanes_mask": lmask,
            "agents_xy": xy,
            "agents_mask": mask,
            "agents_state": st,
            "agents_size": size.astype(np.float64),
            "agents_category": self.a_category[sl].astype(np.int64),
            "agents_visible": np.asarray(visible, bool),
            "agents_instance": self.a_instance[sl].astype(np.int64),
            "obs_ogm": obs,
            "road": road,
            "fused": fused,
            "frame": int(self.frame_rows[i]),
            "scene": int(self.frame_scene[i]),
        }
