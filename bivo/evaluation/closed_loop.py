"""The closed-loop replay: the ego executes its plans step by step from a scene's first keyframe while the
other agents replay the log; the hindsight cost of the executed path, collisions, distances (docs/planner.md)."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

from bivo.data.geometry import transform_states
from bivo.evaluation.config import ReplayConfig
from bivo.evaluation.frames import collate
from bivo.evaluation.geometry import boxes_overlap, states_to_world, step_ego
from bivo.evaluation.logged import LoggedScenes
from bivo.evaluation.methods import Method
from bivo.plan.cost import TERMS
from bivo.plan.planner import Planner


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


@dataclass
class _Rollout:
    """What a closed-loop run gathers per scene row while it drives (ego frame items, world states)."""

    executed: dict[int, list[np.ndarray]]  # [7] executed ego states in the world frame
    steps_in: dict[int, list[dict]]  # the planner's input at each executed step
    collided: dict[int, set]  # agent instances the ego's box overlapped
    min_d: dict[int, float]  # min centre distance to any agent (m)
    fb_steps: dict[int, int]  # steps planned with the brake fallback

    @classmethod
    def for_scenes(cls, scenes: list[int]) -> _Rollout:
        return cls({}, {s: [] for s in scenes}, {s: set() for s in scenes}, {s: math.inf for s in scenes},
                   {s: 0 for s in scenes})


def run_closed_loop(
    logged: LoggedScenes,
    method: Method | None,
    planner: Planner,
    config: ReplayConfig,
    policy: str = "plan",
    progress: bool = False,
) -> ClosedLoopResult:
    """Closed-loop replay of every scene of ``logged`` with ``method`` (docs/planner.md, "Replay").

    ``policy="log"`` executes the logged ego motion instead of planning (``method`` unused):
    the reference for the replay mechanics (its path is the logged one, so it has the log's
    collisions, none in synthetic data).
    """
    if policy not in ("plan", "log"):
        raise ValueError(f"policy must be 'plan' or 'log', got {policy!r}")
    scenes = [int(s) for s in logged.scenes]
    n_kf = {s: scene_keyframes(logged, s, config.closed_loop_keyframes) for s in scenes}
    roll = _Rollout.for_scenes(scenes)
    name = method.name if (policy == "plan" and method is not None) else "Logged ego"
    t0 = time.perf_counter()
    for bi in range(0, len(scenes), config.batch_size):
        group = [s for s in scenes[bi : bi + config.batch_size] if n_kf[s] >= 1]
        _drive(logged, group, n_kf, roll, method, planner, config, policy)
        if progress:
            print(f"closed loop {name}: scenes {bi + 1}-{bi + len(group)}, {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr, flush=True)
    windows = [_window_costs(roll.executed.get(s), roll.steps_in[s], planner, config) for s in scenes]
    return ClosedLoopResult(
        method=name,
        scenes=np.asarray(scenes, np.int64),
        keyframes=np.array([len(roll.executed.get(s, [])) for s in scenes], np.int64),
        executed_world=[np.stack(roll.executed[s]) if s in roll.executed else np.zeros((0, 7)) for s in scenes],
        window_cost=[w[0] for w in windows],
        window_terms=[w[1] for w in windows],
        collisions=[roll.collided[s] for s in scenes],
        min_distance_m=np.array([roll.min_d[s] for s in scenes]),
        fallback_steps=np.array([roll.fb_steps[s] for s in scenes], np.int64),
    )


def _drive(logged: LoggedScenes, group: list[int], n_kf: dict[int, int], roll: _Rollout, method: Method | None,
           planner: Planner, config: ReplayConfig, policy: str) -> None:
    """Drives the scene rows of ``group`` together, keyframe by keyframe, into ``roll``: each step's
    frame at the executed pose, collisions and distances from the second keyframe on, then the
    plan's next state (or the log's, ``policy="log"``)."""
    ego_size = np.asarray(logged.cache.attrs["config"]["ego_size_m"], np.float64)
    pose, state = {}, {}
    for s in group:
        a, _ = logged.scene_span[s]
        pose[s] = logged.ego_pose[a].copy()
        state[s] = logged.ego_now[a].copy()
        roll.executed[s] = [states_to_world(state[s], pose[s])]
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
                roll.collided[s].update(int(x) for x in fd["agents_instance"][hit])
                roll.min_d[s] = min(roll.min_d[s], float(np.hypot(st[:, 0], st[:, 1]).min()))
        planning = [s for s in active if i < n_kf[s] - 1]
        if not planning:
            continue
        if policy == "plan":
            batch = collate([items[s] for s in planning], config.torch_dtype, config.device)
            aset = method.agent_set(batch)
            res = planner.plan(batch.ego_state, batch.goal, batch.lanes, batch.lanes_mask, aset.xy, aset.mask,
                               aset.weight)
            nxt = res.traj[:, 1].double().cpu().numpy()
            fb = res.fallback.cpu().numpy()
        for j, s in enumerate(planning):
            roll.steps_in[s].append(items[s])
            a, _ = logged.scene_span[s]
            if policy == "plan":
                pose[s], state[s] = step_ego(nxt[j], pose[s])
                roll.fb_steps[s] += int(fb[j])
            else:
                pose[s] = logged.ego_pose[a + i + 1].copy()
                state[s] = logged.ego_now[a + i + 1].copy()
            roll.executed[s].append(states_to_world(state[s], pose[s]))


def _window_costs(executed: list[np.ndarray] | None, steps_in: list[dict], planner: Planner,
                  config: ReplayConfig) -> tuple[np.ndarray, np.ndarray]:
    """Hindsight cost [W] and its terms [W, 5] of every executed 11-state window of one scene, in
    the ego frame where the window starts, against that step's logged agents."""
    k_steps = planner.config.steps
    ex = np.stack(executed) if executed is not None else np.zeros((0, 7))
    items, trajs = [], []
    for i in range(len(ex) - (k_steps - 1)):
        if i >= len(steps_in):
            break
        trajs.append(transform_states(ex[i : i + k_steps], ex[i, :3]))
        items.append(steps_in[i])
    if not items:
        return np.zeros(0), np.zeros((0, len(TERMS)))
    costs, terms = [], []
    for c0 in range(0, len(items), max(1, config.batch_size)):
        batch = collate(items[c0 : c0 + config.batch_size], config.torch_dtype, config.device)
        traj = torch.as_tensor(np.stack(trajs[c0 : c0 + config.batch_size]), dtype=config.torch_dtype,
                               device=config.device)
        hs = planner.hindsight_cost(traj, batch.goal, batch.lanes, batch.lanes_mask, batch.agents_xy,
                                    batch.agents_mask)
        costs.append(hs.total.double().cpu().numpy())
        terms.append(torch.stack([getattr(hs, t) for t in TERMS], -1).double().cpu().numpy())
    return np.concatenate(costs), np.concatenate(terms)
