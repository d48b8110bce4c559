"""The open-loop replay: every frame with a complete ego future planned by every method from the logged ego
state, scored by its hindsight cost; critical frames and scenes (docs/planner.md, "Replay")."""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from bivo.evaluation.config import ReplayConfig
from bivo.evaluation.frames import collate
from bivo.evaluation.logged import LoggedScenes
from bivo.evaluation.methods import Method, OcclusionAgnostic, Oracle, generator_categories
from bivo.evaluation.sample_quality import SAMPLE_QUALITY, sample_quality
from bivo.plan.cost import TERMS
from bivo.plan.planner import Planner

ORACLE = "Oracle"
AGNOSTIC = "Occlusion agnostic"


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


#: What a critical scene's figure frame keeps of the frame's planner inputs (``LoggedScenes.frame_data``).
FIGURE_KEYS = ("frame", "road", "obs_ogm", "agents_xy", "agents_mask", "agents_state", "agents_size",
               "agents_visible", "goal", "lanes", "lanes_mask", "fused")


def plan_and_score(planner: Planner, method: Method, batch: Any) -> tuple[Any, Any, Any]:
    """One method's plans for a collated batch and their hindsight cost against the truth:
    (its agent set, the planner's result, the hindsight cost terms)."""
    aset = method.agent_set(batch)
    res = planner.plan(batch.ego_state, batch.goal, batch.lanes, batch.lanes_mask, aset.xy, aset.mask, aset.weight)
    hs = planner.hindsight_cost(res.traj, batch.goal, batch.lanes, batch.lanes_mask, batch.agents_xy,
                                batch.agents_mask)
    return aset, res, hs


def _figure_frames(per: dict[str, dict[str, Any]], items: list[dict], methods: Sequence[Method],
                   scene_of: np.ndarray, scenes: Sequence[int], config: ReplayConfig) -> dict[int, dict]:
    """The figure frame of each critical scene of one batch: where the methods' hindsight costs
    spread most. ``per``: each method's hindsight cost, planner result and agent set for the batch's
    frames ``items``, whose scene rows are ``scene_of``."""
    hs_all = torch.stack([per[m.name]["hs"] for m in methods]).double().cpu().numpy()  # [M, B]
    diff = np.abs(hs_all[1] - hs_all[0]) > config.critical_tol
    spread = hs_all.max(0) - hs_all.min(0)
    out: dict[int, dict] = {}
    for s in scenes:
        sel = np.flatnonzero(scene_of == s)
        if not diff[sel].any():
            continue
        j = int(sel[np.argmax(spread[sel])])
        it = items[j]
        data = {key: it[key] for key in FIGURE_KEYS}
        data.update({
            "scene": s,
            "plans": {m.name: per[m.name]["res"].traj[j].double().cpu().numpy() for m in methods},
            "hindsight": {m.name: float(hs_all[mi, j]) for mi, m in enumerate(methods)},
            "samples": {},
        })
        for m in methods:
            aset = per[m.name]["aset"]
            if aset.samples_xy is not None:
                sx = aset.samples_xy[j].double().cpu().numpy()
                sm = aset.samples_mask[j].cpu().numpy()
                data["samples"][m.name] = subsample_samples(sx, sm, config.max_plot_samples)
        out[s] = data
    return out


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
            aset, res, hs = plan_and_score(planner, m, batch)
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
        figure_frames.update(_figure_frames(per, items, methods, logged.frame_scene[local], scenes, config))
        if progress:
            print(f"open loop: batch {bi + 1}/{len(batches)} ({len(local)} frames), {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr, flush=True)
    local = np.concatenate(local_all) if local_all else np.zeros(0, np.int64)

    def cat(name, key):
        parts = rec[name][key]
        return np.concatenate(parts) if parts else np.zeros(0)

    names = [m.name for m in methods]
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
    """Scene rows (ascending) with at least one critical frame (:func:`critical_frames`)."""
    return np.unique(result.scenes[critical_frames(result, tol, oracle, agnostic)])
