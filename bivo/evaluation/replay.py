"""Open- and closed-loop replay of a cache's scenes: the hindsight costs of Table II.

**Open loop** (:func:`run_open_loop`). Every frame of the chosen scenes whose ego future is
complete (``ego_future_mask`` all true) is planned by every method from the logged ego state;
the goal is the true ego state at t+T (``ego_future[:, -1]``). The *hindsight cost* of a
chosen plan is the planner's own cost re-evaluated with every agent's true future at weight 1
(:func:`bivo.plan.hindsight_cost`), i.e. the Oracle's cost function. Frames are batched
(whole scenes per batch, up to ``ReplayConfig.batch_size`` frames).

The ego state at t is not stored in the cache (only its past and future windows): it is
recomputed from ``frames/ego_pose`` and ``frames/timestamp_us`` with the same finite
differences that preprocessing uses (:func:`bivo.data.states.world_states`: backward
difference where a previous keyframe exists), then expressed in the ego frame at t.

**Critical scenes** (:func:`critical_scenes`): scenes with at least one open-loop frame where
the hindsight costs of the Occlusion agnostic and the Oracle plans differ by more than
``critical_tol`` (default 1e-6, absolute, in cost units). The replay computes in float64, so a
plan chosen by both has bit-identical hindsight costs (same inputs, same kernels) and two
different plans differ by far more than 1e-6 unless they tie exactly; the tolerance only keeps
float noise out. (A frame can also have different plans of exactly equal cost; that is not
"critical" under the paper's wording, which compares costs.)

**Closed loop** (:func:`run_closed_loop`). Each scene is cut to its first
``closed_loop_keyframes`` keyframes (30 = 15 s). Starting from the logged ego state at the
first keyframe, the ego plans, executes one step (the plan's state at t+dt becomes the new
ego state; its pose becomes the new ego frame), and replans at the next keyframe, with the
goal of that keyframe (the logged ego state 5 s later, moved into the new frame). A scene
stops early at a keyframe without a complete ego future. Other agents replay the log: their
logged states and futures at each keyframe, moved into the executed ego frame. For the new
ego pose:

- lanes: the logged rows moved rigidly into the new frame through the world poses
  (``frames/ego_pose``); lanes are geometry, so this is exact (the set of rows is the one
  selected around the logged pose, 30 m radius, which covers a few metres of drift);
- line of sight: recomputed from the new pose (``bivo.data.occlusion.line_of_sight`` on the
  agents' footprints rasterized in the new ego grid, as preprocessing does), giving the new
  ``obs_ogm`` and which agents the non-oracle planners see; at the logged pose it reproduces
  the cache's ``obs_ogm`` and ``agents/visible`` exactly;
- ``road``: resampled from the logged frame's grid into the new grid (nearest cell centre;
  0 where the logged grid does not reach);
- ``fused/ego_ogm`` (M_ego): not recomputed (that needs the DriverSensor); rebuilt the way
  ``bivo fuse`` combines it (:func:`fused_at_pose`): the new observation where the new pose
  sees a cell, the resampled logged M_ego (the drivers' evidence) where both poses see it as
  occluded, 0.5 elsewhere. (Resampling M_ego alone would carry the logged observation of
  visible agents, P = 1, into cells the new pose cannot see, and the DriverSensor heuristic
  would place vehicles on visible agents.);
- time: a step is ``dt_s`` = 0.5 s of the plan, while keyframes are ~0.5 s apart (nuScenes
  jitters by tens of ms); the agents are taken at the next keyframe as logged.

The closed-loop *hindsight cost of the executed trajectory*: every 11-state window of the
executed path (states at keyframes i .. i+10, expressed in the ego frame of keyframe i) is
costed with the same function as in the open loop, with the goal, lanes and every agent's true
future of keyframe i (the inputs the planner had there, plus the hidden agents); the result is
the mean over windows (a 30-keyframe scene has 20). Also per scene: collisions (the ego's box,
``ego_size_m`` of the cache config, overlapping an agent's box at a keyframe after the start;
counted once per (scene, agent instance)) and the minimum centre distance to any agent. The
ego's box is centred on ``frames/ego_pose``, as preprocessing places it. The logged ego motion
is replayed the same way as a reference (``closed_loop_logged_ego`` in the results): its
collisions are overlaps that the log itself contains (the synthetic data has some: agents
passing through the ego's box), so a planner's count is only meaningful next to it.

:func:`evaluate` runs all three and writes ``plan_results.json``, ``plan_results.csv``,
``plan_frames.csv`` (per frame and method) and a figure per critical scene
(:mod:`bivo.evaluation.report`).
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bivo.data.geometry import poses_to_local, transform_points, transform_states, wrap_angle
from bivo.data.grid import GridSpec
from bivo.data.jsonable import jsonable
from bivo.data.occlusion import FREE, OCCLUDED, OCCUPIED
from bivo.data.splits import split_scene_rows
from bivo.evaluation.estimators import DEFAULT_PI_E_DEFINITION, estimate_typical_speed, pi_e_statistics
from bivo.evaluation.frames import FrameBatch
from bivo.evaluation.methods import Method, OcclusionAgnostic, Oracle, generator_categories
from bivo.evaluation.protocol import per_scene_costs
from bivo.evaluation.sample_quality import SAMPLE_QUALITY, sample_quality
from bivo.plan.config import PlannerConfig
from bivo.plan.cost import TERMS
from bivo.plan.planner import Planner

ORACLE = "Oracle"
AGNOSTIC = "Occlusion agnostic"


@dataclass(frozen=True)
class ReplayConfig:
    """Settings of the replay (not of the planner: that is :class:`bivo.plan.PlannerConfig`)."""

    batch_size: int = 64  # open loop: frames per batch (whole scenes); closed loop: scenes per batch
    critical_tol: float = 1e-6  # |agnostic - oracle| hindsight cost above this: a critical frame
    closed_loop_keyframes: int = 30  # 15 s at 2 Hz
    closed_loop: bool = True
    figures: bool = True
    max_plot_samples: int = 100  # samples kept per method for the figure of a critical scene
    device: str = "cpu"
    dtype: str = "float64"
    seed: int = 0
    split_policy: str = "official"
    max_scenes: int | None = None  # first this many scenes of the split (None: all)
    skip_scenes: int = 0  # scenes of the split passed over before max_scenes are taken
    sample_radius_m: float = 2.0  # a sample "finds" a true occluded road user starting this close (sample_quality)

    @property
    def torch_dtype(self) -> torch.dtype:
        return getattr(torch, self.dtype)


# --------------------------------------------------------------------------------------------
# Rigid transforms (numpy, float64)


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


def boxes_overlap(center_a, yaw_a, size_a, centers_b, yaws_b, sizes_b) -> np.ndarray:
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


# --------------------------------------------------------------------------------------------
# Reading the cache


class LoggedScenes:
    """The logged data of some scenes, read once (numpy): frames, agents, grids, current ego states.

    Everything is held in memory: about 0.1 MB per frame with the default grids (road, obs,
    M_ego), so the ~3000 frames of a nuScenes evaluation split take ~0.3 GB.
    """

    def __init__(self, cache: Any, scenes: Sequence[int], read_fused: bool) -> None:
        from bivo.data.states import world_states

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
        sight is recomputed (module docstring).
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
            from bivo.data.geometry import rasterize_boxes
            from bivo.data.occlusion import line_of_sight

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


def collate(items: Sequence[dict], dtype: torch.dtype, device: str | torch.device) -> FrameBatch:
    """Frame dicts of :meth:`LoggedScenes.frame_data` -> one padded :class:`FrameBatch`."""
    b = len(items)
    n = max((len(it["agents_state"]) for it in items), default=0)
    k = items[0]["agents_xy"].shape[1] if n else 11
    for it in items:
        if len(it["agents_state"]):
            k = it["agents_xy"].shape[1]
            break
    xy = np.zeros((b, n, k, 2))
    mask = np.zeros((b, n, k), bool)
    state = np.zeros((b, n, 7))
    size = np.zeros((b, n, 2))
    cat = np.zeros((b, n), np.int64)
    vis = np.zeros((b, n), bool)
    valid = np.zeros((b, n), bool)
    inst = np.full((b, n), -1, np.int64)
    for j, it in enumerate(items):
        m = len(it["agents_state"])
        xy[j, :m] = it["agents_xy"]
        mask[j, :m] = it["agents_mask"]
        state[j, :m] = it["agents_state"]
        size[j, :m] = it["agents_size"]
        cat[j, :m] = it["agents_category"]
        vis[j, :m] = it["agents_visible"]
        valid[j, :m] = True
        inst[j, :m] = it["agents_instance"]

    def f(x):
        return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)

    def t(x, dt=None):
        return torch.as_tensor(np.asarray(x), dtype=dt, device=device)

    has_fused = all(it["fused"] is not None for it in items)
    return FrameBatch(
        ego_state=f(np.stack([it["ego_state"] for it in items])),
        goal=f(np.stack([it["goal"] for it in items])),
        lanes=f(np.stack([it["lanes"] for it in items])),
        lanes_mask=t(np.stack([it["lanes_mask"] for it in items]), torch.bool),
        agents_xy=f(xy),
        agents_mask=t(mask, torch.bool),
        agents_state=f(state),
        agents_size=f(size),
        agents_category=t(cat, torch.long),
        agents_visible=t(vis, torch.bool),
        agents_valid=t(valid, torch.bool),
        agents_instance=t(inst, torch.long),
        obs_ogm=t(np.stack([it["obs_ogm"] for it in items]), torch.uint8),
        road=t(np.stack([it["road"] for it in items]), torch.uint8),
        fused=t(np.stack([it["fused"] for it in items]), torch.float32) if has_fused else None,
        frame=t([it["frame"] for it in items], torch.long),
        scene=t([it["scene"] for it in items], torch.long),
    )


# --------------------------------------------------------------------------------------------
# Open loop


@dataclass
class OpenLoopResult:
    """Per-frame results; arrays [F] (or [F, ...]) in frame order, per method name."""

    frames: np.ndarray  # cache frame rows
    scenes: np.ndarray  # scene row of each frame
    n_agents: np.ndarray
    n_visible: np.ndarray
    n_hidden: np.ndarray  # hidden agents with at least one known future state
    hindsight: dict[str, np.ndarray]  # total
    hindsight_terms: dict[str, np.ndarray]  # [F, 5] in TERMS order
    plan_cost: dict[str, np.ndarray]
    slot: dict[str, np.ndarray]
    fallback: dict[str, np.ndarray]
    traj: dict[str, np.ndarray]  # [F, K, 7] chosen plans
    figure_frames: dict[int, dict] = field(default_factory=dict)  # scene -> data of its figure frame
    # Sampled methods: per frame, bivo.evaluation.sample_quality.sample_quality's statistics [F] by name.
    sample_quality: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)


def ordered_methods(methods: Sequence[Method]) -> list[Method]:
    """Oracle and Occlusion agnostic first (added when missing: they define critical scenes)."""
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise ValueError(f"method names must be unique, got {names}")
    out = list(methods)
    if not any(isinstance(m, OcclusionAgnostic) for m in out):
        out.insert(0, OcclusionAgnostic())
    if not any(isinstance(m, Oracle) for m in out):
        out.insert(0, Oracle())
    oracle = next(m for m in out if isinstance(m, Oracle))
    agn = next(m for m in out if isinstance(m, OcclusionAgnostic))
    rest = [m for m in out if m is not oracle and m is not agn]
    return [oracle, agn, *rest]


def _scene_batches(logged: LoggedScenes, frames_of: dict[int, np.ndarray], batch_size: int) -> list[list[int]]:
    batches, cur, n = [], [], 0
    for s in logged.scenes:
        k = len(frames_of[int(s)])
        if not k:
            continue
        if cur and n + k > batch_size:
            batches.append(cur)
            cur, n = [], 0
        cur.append(int(s))
        n += k
    if cur:
        batches.append(cur)
    return batches


def subsample_samples(xy: np.ndarray, mask: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """At most k of a frame's samples xy [K, T, 2] / mask [K, T] with any valid state, evenly spread
    over their order (for figures)."""
    alive = np.flatnonzero(mask.any(-1))
    if len(alive) > k:
        alive = alive[np.linspace(0, len(alive) - 1, k).round().astype(int)]
    return xy[alive], mask[alive]


def run_open_loop(
    logged: LoggedScenes,
    methods: Sequence[Method],
    planner: Planner,
    config: ReplayConfig,
    progress: bool = False,
) -> OpenLoopResult:
    """Plan every frame with a complete ego future of ``logged``'s scenes with every method."""
    methods = ordered_methods(methods)
    dtype, dev = config.torch_dtype, config.device
    oracle, agn = methods[0].name, methods[1].name
    full = logged.ego_future_mask.all(1)
    frames_of = {}
    for s in logged.scenes:
        a, b = logged.scene_span[int(s)]
        frames_of[int(s)] = np.arange(a, b)[full[a:b]]
    rec: dict[str, dict[str, list]] = {m.name: {k: [] for k in ("hs", "terms", "cost", "slot", "fb", "traj")}
                                       for m in methods}
    local_all, n_agents, n_vis, n_hid = [], [], [], []
    figure_frames: dict[int, dict] = {}
    names_all = list(logged.cache.attrs["category_names"])
    subject_codes = [names_all.index(n) for n in generator_categories(names_all)]
    quality: dict[str, dict[str, list]] = {}
    batches = _scene_batches(logged, frames_of, config.batch_size)
    t0 = time.perf_counter()
    for bi, scenes in enumerate(batches):
        local = np.concatenate([frames_of[s] for s in scenes])
        items = [logged.frame_data(int(i)) for i in local]
        batch = collate(items, dtype, dev)
        per: dict[str, dict[str, Any]] = {}
        for m in methods:
            aset = m.agent_set(batch)
            res = planner.plan(batch.ego_state, batch.goal, batch.lanes, batch.lanes_mask, aset.xy, aset.mask,
                               aset.weight)
            hs = planner.hindsight_cost(res.traj, batch.goal, batch.lanes, batch.lanes_mask, batch.agents_xy,
                                        batch.agents_mask)
            terms = torch.stack([getattr(hs, t) for t in TERMS], -1)
            per[m.name] = {"hs": hs.total, "res": res, "aset": aset}
            r = rec[m.name]
            r["hs"].append(hs.total.double().cpu().numpy())
            r["terms"].append(terms.double().cpu().numpy())
            r["cost"].append(res.cost.double().cpu().numpy())
            r["slot"].append(res.slot.cpu().numpy())
            r["fb"].append(res.fallback.cpu().numpy())
            r["traj"].append(res.traj.double().cpu().numpy())
            if aset.samples_xy is not None:
                sw = aset.weight[:, aset.weight.shape[1] - aset.samples_xy.shape[1]:]
                q = sample_quality(batch, aset.samples_xy, aset.samples_mask, sw, logged.grid, subject_codes,
                                   config.sample_radius_m)
                qm = quality.setdefault(m.name, {k: [] for k in SAMPLE_QUALITY})
                for k in SAMPLE_QUALITY:
                    qm[k].append(q[k].cpu().numpy())
        local_all.append(local)
        n_agents.append(batch.agents_valid.sum(1).cpu().numpy())
        n_vis.append((batch.agents_valid & batch.agents_visible).sum(1).cpu().numpy())
        n_hid.append((batch.hidden & batch.agents_mask[:, :, 1:].any(-1)).sum(1).cpu().numpy())
        # The figure frame of each critical scene in this batch: where the methods differ most.
        hs_all = torch.stack([per[m.name]["hs"] for m in methods]).double().cpu().numpy()  # [M, B]
        diff = np.abs(hs_all[1] - hs_all[0]) > config.critical_tol
        spread = hs_all.max(0) - hs_all.min(0)
        scene_of = logged.frame_scene[local]
        for s in scenes:
            sel = np.flatnonzero(scene_of == s)
            if not diff[sel].any():
                continue
            j = int(sel[np.argmax(spread[sel])])
            it = items[j]
            data = {
                "frame": it["frame"],
                "scene": s,
                "road": it["road"],
                "obs_ogm": it["obs_ogm"],
                "agents_xy": it["agents_xy"],
                "agents_mask": it["agents_mask"],
                "agents_state": it["agents_state"],
                "agents_size": it["agents_size"],
                "agents_visible": it["agents_visible"],
                "goal": it["goal"],
                "lanes": it["lanes"],
                "lanes_mask": it["lanes_mask"],
                "fused": it["fused"],
                "plans": {m.name: per[m.name]["res"].traj[j].double().cpu().numpy() for m in methods},
                "hindsight": {m.name: float(hs_all[mi, j]) for mi, m in enumerate(methods)},
                "samples": {},
            }
            for m in methods:
                aset = per[m.name]["aset"]
                if aset.samples_xy is not None:
                    sx = aset.samples_xy[j].double().cpu().numpy()
                    sm = aset.samples_mask[j].cpu().numpy()
                    data["samples"][m.name] = subsample_samples(sx, sm, config.max_plot_samples)
            figure_frames[s] = data
        if progress:
            print(f"open loop: batch {bi + 1}/{len(batches)} ({len(local)} frames), {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr, flush=True)
    local = np.concatenate(local_all) if local_all else np.zeros(0, np.int64)

    def cat(name, key):
        parts = rec[name][key]
        return np.concatenate(parts) if parts else np.zeros(0)

    names = [m.name for m in methods]
    del oracle, agn
    return OpenLoopResult(
        frames=logged.frame_rows[local] if len(local) else np.zeros(0, np.int64),
        scenes=logged.frame_scene[local] if len(local) else np.zeros(0, np.int64),
        n_agents=np.concatenate(n_agents) if n_agents else np.zeros(0, np.int64),
        n_visible=np.concatenate(n_vis) if n_vis else np.zeros(0, np.int64),
        n_hidden=np.concatenate(n_hid) if n_hid else np.zeros(0, np.int64),
        hindsight={n: cat(n, "hs") for n in names},
        hindsight_terms={n: cat(n, "terms").reshape(-1, len(TERMS)) for n in names},
        plan_cost={n: cat(n, "cost") for n in names},
        slot={n: cat(n, "slot").astype(np.int64) for n in names},
        fallback={n: cat(n, "fb").astype(bool) for n in names},
        traj={n: cat(n, "traj").reshape(-1, planner.config.steps, 7) for n in names},
        figure_frames=figure_frames,
        sample_quality={n: {k: np.concatenate(v) for k, v in q.items()} for n, q in quality.items()},
    )


def critical_frames(result: OpenLoopResult, tol: float = 1e-6, oracle: str = ORACLE,
                    agnostic: str = AGNOSTIC) -> np.ndarray:
    """bool [F]: frames where the Agnostic and Oracle plans' hindsight costs differ by more than ``tol``."""
    return np.abs(result.hindsight[agnostic] - result.hindsight[oracle]) > tol


def critical_scenes(result: OpenLoopResult, tol: float = 1e-6, oracle: str = ORACLE,
                    agnostic: str = AGNOSTIC) -> np.ndarray:
    """Scene rows (ascending) with at least one critical frame (module docstring)."""
    return np.unique(result.scenes[critical_frames(result, tol, oracle, agnostic)])


# --------------------------------------------------------------------------------------------
# Closed loop


@dataclass
class ClosedLoopResult:
    """Per scene of one method: executed path, window costs, collisions, distances."""

    method: str
    scenes: np.ndarray  # scene rows
    keyframes: np.ndarray  # executed keyframes per scene (start included)
    executed_world: list[np.ndarray]  # per scene [n, 7] executed ego states in the world frame
    window_cost: list[np.ndarray]  # per scene [n - 10] hindsight cost of each executed 11-state window
    window_terms: list[np.ndarray]  # per scene [n - 10, 5]
    collisions: list[set]  # per scene: agent instances overlapped
    min_distance_m: np.ndarray  # per scene, min centre distance to any agent (inf: none)
    fallback_steps: np.ndarray  # per scene: steps planned with the brake fallback

    @property
    def mean_window_cost(self) -> float:
        w = np.concatenate(self.window_cost) if self.window_cost else np.zeros(0)
        return float(w.mean()) if len(w) else math.nan

    @property
    def n_windows(self) -> int:
        return int(sum(len(w) for w in self.window_cost))

    @property
    def n_collisions(self) -> int:
        return int(sum(len(c) for c in self.collisions))


def scene_keyframes(logged: LoggedScenes, scene: int, max_keyframes: int) -> int:
    """Keyframes a scene runs in closed loop: at most ``max_keyframes``, stopping after the last plannable one.

    A keyframe is plannable when its ego future is complete (its goal exists); keyframe i+1
    can be reached only if keyframe i is plannable.
    """
    a, b = logged.scene_span[int(scene)]
    n = min(max_keyframes, b - a)
    full = logged.ego_future_mask[a:b].all(1)
    for i in range(n - 1):
        if not full[i]:
            return i + 1
    return n


def run_closed_loop(
    logged: LoggedScenes,
    method: Method | None,
    planner: Planner,
    config: ReplayConfig,
    policy: str = "plan",
    progress: bool = False,
) -> ClosedLoopResult:
    """Closed-loop replay of every scene of ``logged`` with ``method`` (module docstring).

    ``policy="log"`` executes the logged ego motion instead of planning (``method`` unused):
    the reference for the replay mechanics (its path is the logged one, so it has the log's
    collisions, none in synthetic data).
    """
    if policy not in ("plan", "log"):
        raise ValueError(f"policy must be 'plan' or 'log', got {policy!r}")
    dtype, dev = config.torch_dtype, config.device
    cfg = planner.config
    k_steps = cfg.steps
    ego_size = np.asarray(logged.cache.attrs["config"]["ego_size_m"], np.float64)
    scenes = [int(s) for s in logged.scenes]
    n_kf = {s: scene_keyframes(logged, s, config.closed_loop_keyframes) for s in scenes}
    executed: dict[int, list[np.ndarray]] = {}
    steps_in: dict[int, list[dict]] = {s: [] for s in scenes}
    collided: dict[int, set] = {s: set() for s in scenes}
    min_d = {s: math.inf for s in scenes}
    fb_steps = {s: 0 for s in scenes}
    name = method.name if (policy == "plan" and method is not None) else "Logged ego"
    t0 = time.perf_counter()
    for bi in range(0, len(scenes), config.batch_size):
        group = [s for s in scenes[bi : bi + config.batch_size] if n_kf[s] >= 1]
        pose, state = {}, {}
        for s in group:
            a, _ = logged.scene_span[s]
            pose[s] = logged.ego_pose[a].copy()
            state[s] = logged.ego_now[a].copy()
            executed[s] = [states_to_world(state[s], pose[s])]
        for i in range(max((n_kf[s] for s in group), default=0)):
            active = [s for s in group if i < n_kf[s]]
            items = {}
            for s in active:
                a, _ = logged.scene_span[s]
                fd = logged.frame_data(a + i, pose[s], state[s])
                items[s] = fd
                if i >= 1 and len(fd["agents_state"]):
                    st = fd["agents_state"]
                    hit = boxes_overlap((0.0, 0.0), 0.0, ego_size, st[:, :2], st[:, 2], fd["agents_size"])
                    collided[s].update(int(x) for x in fd["agents_instance"][hit])
                    min_d[s] = min(min_d[s], float(np.hypot(st[:, 0], st[:, 1]).min()))
            planning = [s for s in active if i < n_kf[s] - 1]
            if not planning:
                continue
            if policy == "plan":
                batch = collate([items[s] for s in planning], dtype, dev)
                aset = method.agent_set(batch)
                res = planner.plan(batch.ego_state, batch.goal, batch.lanes, batch.lanes_mask, aset.xy, aset.mask,
                                   aset.weight)
                nxt = res.traj[:, 1].double().cpu().numpy()
                fb = res.fallback.cpu().numpy()
            for j, s in enumerate(planning):
                steps_in[s].append(items[s])
                a, _ = logged.scene_span[s]
                if policy == "plan":
                    pose[s], state[s] = step_ego(nxt[j], pose[s])
                    fb_steps[s] += int(fb[j])
                else:
                    pose[s] = logged.ego_pose[a + i + 1].copy()
                    state[s] = logged.ego_now[a + i + 1].copy()
                executed[s].append(states_to_world(state[s], pose[s]))
        if progress:
            print(f"closed loop {name}: scenes {bi + 1}-{bi + len(group)}, {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr, flush=True)
    # Hindsight cost of every executed 11-state window, in the ego frame where it starts.
    window_cost, window_terms = [], []
    for s in scenes:
        ex = np.stack(executed[s]) if s in executed else np.zeros((0, 7))
        items, trajs = [], []
        for i in range(len(ex) - (k_steps - 1)):
            if i >= len(steps_in[s]):
                break
            start_pose = ex[i, :3]
            trajs.append(transform_states(ex[i : i + k_steps], start_pose))
            items.append(steps_in[s][i])
        if not items:
            window_cost.append(np.zeros(0))
            window_terms.append(np.zeros((0, len(TERMS))))
            continue
        costs, terms = [], []
        for c0 in range(0, len(items), max(1, config.batch_size)):
            batch = collate(items[c0 : c0 + config.batch_size], dtype, dev)
            traj = torch.as_tensor(np.stack(trajs[c0 : c0 + config.batch_size]), dtype=dtype, device=dev)
            hs = planner.hindsight_cost(traj, batch.goal, batch.lanes, batch.lanes_mask, batch.agents_xy,
                                        batch.agents_mask)
            costs.append(hs.total.double().cpu().numpy())
            terms.append(torch.stack([getattr(hs, t) for t in TERMS], -1).double().cpu().numpy())
        window_cost.append(np.concatenate(costs))
        window_terms.append(np.concatenate(terms))
    return ClosedLoopResult(
        method=name,
        scenes=np.asarray(scenes, np.int64),
        keyframes=np.array([len(executed.get(s, [])) for s in scenes], np.int64),
        executed_world=[np.stack(executed[s]) if s in executed else np.zeros((0, 7)) for s in scenes],
        window_cost=window_cost,
        window_terms=window_terms,
        collisions=[collided[s] for s in scenes],
        min_distance_m=np.array([min_d[s] for s in scenes]),
        fallback_steps=np.array([fb_steps[s] for s in scenes], np.int64),
    )


# --------------------------------------------------------------------------------------------
# Evaluation


def _pct(x: float, ref: float) -> float:
    if not (math.isfinite(x) and math.isfinite(ref)) or ref == 0:
        return math.nan
    return 100.0 * (x - ref) / ref


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if len(x) else math.nan


def summarize(
    open_loop: OpenLoopResult,
    closed: dict[str, ClosedLoopResult] | None,
    methods: Sequence[str],
    tol: float,
    scene_names: np.ndarray,
) -> dict[str, Any]:
    """Table II from the per-frame and per-scene results (absolute and % over the Oracle)."""
    crit_f = critical_frames(open_loop, tol, methods[0], methods[1])
    crit_s = np.unique(open_loop.scenes[crit_f])
    in_crit = np.isin(open_loop.scenes, crit_s)
    rows = []
    ref = {
        "open_loop_all": _mean(open_loop.hindsight[methods[0]]),
        "open_loop_critical": _mean(open_loop.hindsight[methods[0]][in_crit]),
    }
    if closed:
        ref["closed_loop_all"] = closed[methods[0]].mean_window_cost if methods[0] in closed else math.nan
    terms = {}
    for m in methods:
        hs = open_loop.hindsight[m]
        row = {
            "method": m,
            "open_loop_all": _mean(hs),
            "open_loop_critical": _mean(hs[in_crit]),
        }
        row["open_loop_all_pct"] = _pct(row["open_loop_all"], ref["open_loop_all"])
        row["open_loop_critical_pct"] = _pct(row["open_loop_critical"], ref["open_loop_critical"])
        same = open_loop.slot[m] == open_loop.slot[methods[0]]
        row["same_plan_as_oracle"] = float(np.mean(same)) if len(hs) else math.nan
        row["fallback_frames"] = int(open_loop.fallback[m].sum())
        q = open_loop.sample_quality.get(m)
        if q is not None:
            for k in SAMPLE_QUALITY[1:]:
                v = q[k][np.isfinite(q[k])]
                row[f"sample_{k}"] = float(v.mean()) if len(v) else math.nan
        t = open_loop.hindsight_terms[m]
        terms[m] = {"open_loop_all": {n: _mean(t[:, i]) for i, n in enumerate(TERMS)},
                    "open_loop_critical": {n: _mean(t[in_crit, i]) for i, n in enumerate(TERMS)}}
        if closed and m in closed:
            c = closed[m]
            row["closed_loop_all"] = c.mean_window_cost
            row["closed_loop_all_pct"] = _pct(c.mean_window_cost, ref["closed_loop_all"])
            row["collisions"] = c.n_collisions
            row["collision_scenes"] = int(sum(1 for x in c.collisions if x))
            finite = c.min_distance_m[np.isfinite(c.min_distance_m)]
            row["min_distance_m"] = _mean(finite)
            row["min_distance_min_m"] = float(finite.min()) if len(finite) else math.nan
            wt = np.concatenate(c.window_terms) if c.window_terms else np.zeros((0, len(TERMS)))
            terms[m]["closed_loop_all"] = {n: _mean(wt[:, i]) for i, n in enumerate(TERMS)}
        rows.append(row)
    scenes = np.unique(open_loop.scenes)
    return {
        "table": rows,
        "terms": terms,
        "counts": {
            "scenes": int(len(scenes)),
            "open_loop_frames": int(len(open_loop.frames)),
            "critical_scenes": int(len(crit_s)),
            "critical_frames": int(crit_f.sum()),
            "critical_scene_frames": int(in_crit.sum()),
            "scenes_identical_fraction": float(1 - len(crit_s) / len(scenes)) if len(scenes) else math.nan,
            "frames_with_hidden_agents": int((open_loop.n_hidden > 0).sum()),
            "mean_agents": _mean(open_loop.n_agents),
            "mean_visible": _mean(open_loop.n_visible),
            "mean_hidden": _mean(open_loop.n_hidden),
            **(
                {"mean_truth_agents": _mean(next(iter(open_loop.sample_quality.values()))["truth_agents"])}
                if open_loop.sample_quality
                else {}
            ),
            **(
                {
                    "closed_loop_scenes": int(len(next(iter(closed.values())).scenes)),
                    "closed_loop_windows": int(next(iter(closed.values())).n_windows),
                }
                if closed
                else {}
            ),
        },
        "critical_scenes": [int(s) for s in crit_s],
        "critical_scene_names": [str(scene_names[s]) for s in crit_s],
        "critical_tol": tol,
    }


def evaluate(
    cache_path: Any,
    methods: Sequence[Method],
    out_dir: str | Path,
    split: str = "test",
    planner_config: PlannerConfig | None = None,
    config: ReplayConfig | None = None,
    progress: bool = False,
    gap_by_class: bool = True,
    **overrides: Any,
) -> dict[str, Any]:
    """Table II on ``split`` of a cache: open loop (all, critical scenes), closed loop; files in ``out_dir``.

    ``gap_by_class``: also decompose the Agnostic-to-Oracle gap in the critical scenes by agent
    class (``results["gap_by_class"]``, :func:`bivo.evaluation.gap_by_class.gap_by_class`).

    ``methods``: :class:`Method` objects (Oracle and Occlusion agnostic are added when
    missing). ``split``: train / val / test / all (``bivo.data.datamodules``' official
    policy). ``overrides`` replace fields of ``config``. Writes ``plan_results.json`` (all
    numbers, settings, pi_e and speed statistics of the training split, per-scene cost sums
    for :mod:`bivo.evaluation.protocol`), ``plan_results.csv``
    (the table), ``plan_frames.csv`` (per frame and method), ``plan_text.txt`` (the printed
    table) and ``figures/critical_<scene>.png``. Returns the JSON dict (plus ``text``).
    """
    from bivo.data.cache import open_cache
    from bivo.data.paths import path_under, safe_name, write_text_atomic
    from bivo.data.splits import require_rows
    from bivo.evaluation import report

    config = replace(config or ReplayConfig(), **overrides)
    cache = open_cache(cache_path) if not hasattr(cache_path, "frames") else cache_path
    planner = Planner(planner_config)
    methods = ordered_methods(methods)
    names = [m.name for m in methods]
    scenes = split_scene_rows(cache.scene_splits, config.split_policy)
    if split not in scenes:
        raise ValueError(f"unknown split {split!r} (choose {', '.join(scenes)})")
    rows = scenes[split][config.skip_scenes:]
    if config.max_scenes is not None:
        rows = rows[: config.max_scenes]
    require_rows(rows, split, str(getattr(cache, "location", cache_path)))
    needs_fused = any(m.needs_fused for m in methods)
    t0 = time.perf_counter()
    torch.manual_seed(config.seed)
    logged = LoggedScenes(cache, rows, read_fused=needs_fused or (cache.fused is not None))
    t_read = time.perf_counter() - t0
    t0 = time.perf_counter()
    with torch.no_grad():
        ol = run_open_loop(logged, methods, planner, config, progress)
    t_open = time.perf_counter() - t0
    closed = None
    t0 = time.perf_counter()
    if config.closed_loop:
        closed = {}
        with torch.no_grad():
            for m in methods:
                torch.manual_seed(config.seed)
                closed[m.name] = run_closed_loop(logged, m, planner, config, "plan", progress)
    logged_ego = None
    if config.closed_loop:
        # Reference: the logged ego motion, costed and checked the same way (not a method).
        ref = run_closed_loop(logged, None, planner, config, "log")
        finite = ref.min_distance_m[np.isfinite(ref.min_distance_m)]
        logged_ego = {
            "closed_loop_all": ref.mean_window_cost,
            "collisions": ref.n_collisions,
            "collision_scenes": int(sum(1 for x in ref.collisions if x)),
            "min_distance_m": _mean(finite),
            "min_distance_min_m": float(finite.min()) if len(finite) else math.nan,
        }
    t_closed = time.perf_counter() - t0
    summary = summarize(ol, closed, names, config.critical_tol, cache.scene_names)
    summary["per_scene"] = per_scene_costs(ol, closed, np.asarray(summary["critical_scenes"], np.int64))
    if gap_by_class:
        from bivo.evaluation.gap_by_class import gap_by_class as decompose_gap

        summary["gap_by_class"] = decompose_gap(cache, summary["critical_scenes"], planner, config, progress)
    if logged_ego is not None:
        summary["closed_loop_logged_ego"] = logged_ego
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    train_stats: dict[str, Any] = {}
    try:
        train_stats["pi_e"] = pi_e_statistics(cache, "train", config.split_policy)
        train_stats["pi_e"]["default_definition"] = DEFAULT_PI_E_DEFINITION
        train_stats["typical_speed"] = estimate_typical_speed(cache, "train", policy=config.split_policy)
    except (ValueError, KeyError) as err:  # e.g. a cache without train scenes
        train_stats["error"] = str(err)
    results = {
        "cache": str(getattr(cache, "location", cache_path)),
        "config_hash": cache.attrs.get("config_hash"),
        "fused": dict(cache.fused.attrs) if cache.fused is not None else None,
        "split": split,
        "split_policy": config.split_policy,
        "scenes": [int(s) for s in rows],
        "scene_names": [str(cache.scene_names[s]) for s in rows],
        "planner": asdict(planner.config),
        "replay": asdict(config),
        "methods": [m.describe() for m in methods],
        "training_split": train_stats,
        "definitions": {
            "hindsight_cost": "the planner's cost (sum over the 11 states) of the chosen plan re-evaluated with "
            "every agent's true future at weight 1 (bivo.plan.hindsight_cost)",
            "open_loop": "mean over frames with a complete ego future; goal = true ego state at t+T",
            "critical_scene": f"a scene with a frame where |hindsight(Agnostic) - hindsight(Oracle)| > "
            f"{config.critical_tol}",
            "closed_loop": "mean over scenes' executed 11-state windows of their hindsight cost (goal, lanes and "
            "true agents of the window's first keyframe); scenes cut to "
            f"{config.closed_loop_keyframes} keyframes",
            "collisions": "distinct (scene, agent) pairs whose box overlaps the ego's box at an executed keyframe",
            "min_distance_m": "mean over scenes of the minimum ego-agent centre distance at executed keyframes",
            "sample_quality": "sampled methods, mean over frames where defined: start_precision = share of sample "
            "weight starting within sample_radius_m of a true occluded road user (generator categories, full future, "
            "occluded start), start_recall = share of those agents with such a sample, min_ade_m = mean over them "
            "of the smallest average displacement of any sample (bivo.evaluation.sample_quality.sample_quality)",
            "pi_e": "the weight K samples share (pi_k = pi_e / K); the value each method used and how it was "
            "estimated are in methods[].pi_e / pi_e_definition; see bivo.evaluation.estimators.estimate_pi_e",
            "closed_loop_logged_ego": "the logged ego motion replayed and costed the same way (a reference for the "
            "mechanics; its collisions are overlaps present in the log itself)",
        },
        **summary,
        "timing_s": {"read": t_read, "open_loop": t_open, "closed_loop": t_closed},
    }
    figures = []
    if config.figures:
        for s, data in sorted(ol.figure_frames.items()):
            path = path_under(out, "figures", safe_name(f"critical_{cache.scene_names[s]}") + ".png")
            ego_size = tuple(cache.attrs["config"].get("ego_size_m", (1.73, 4.084)))
            report.plot_critical_frame(path, data, cache, ego_size_m=ego_size)
            figures.append(str(path))
    results["figures"] = figures
    results = jsonable(results)
    text = report.format_table(results)
    write_text_atomic(out / "plan_results.json", json.dumps(results, indent=2))
    report.write_table_csv(out / "plan_results.csv", results)
    report.write_frames_csv(out / "plan_frames.csv", ol, names, cache.scene_names)
    write_text_atomic(out / "plan_text.txt", text + "\n")
    results["text"] = text
    return results
