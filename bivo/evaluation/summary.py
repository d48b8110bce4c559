"""Table II from the replay's per-frame and per-scene results: each method's row, absolute and in % over the
Oracle, and the counts behind it."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from bivo.evaluation.closed_loop import ClosedLoopResult
from bivo.evaluation.open_loop import OpenLoopResult, critical_frames
from bivo.evaluation.sample_quality import SAMPLE_QUALITY
from bivo.plan.cost import TERMS


def _pct(x: float, ref: float) -> float:
    if not (math.isfinite(x) and math.isfinite(ref)) or ref == 0:
        return math.nan
    return 100.0 * (x - ref) / ref


def mean_or_nan(x: np.ndarray) -> float:
    """The mean of ``x``, nan when it is empty."""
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
        "open_loop_all": mean_or_nan(open_loop.hindsight[methods[0]]),
        "open_loop_critical": mean_or_nan(open_loop.hindsight[methods[0]][in_crit]),
    }
    if closed:
        ref["closed_loop_all"] = closed[methods[0]].mean_window_cost if methods[0] in closed else math.nan
    terms = {}
    for m in methods:
        hs = open_loop.hindsight[m]
        row = {
            "method": m,
            "open_loop_all": mean_or_nan(hs),
            "open_loop_critical": mean_or_nan(hs[in_crit]),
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
        terms[m] = {"open_loop_all": {n: mean_or_nan(t[:, i]) for i, n in enumerate(TERMS)},
                    "open_loop_critical": {n: mean_or_nan(t[in_crit, i]) for i, n in enumerate(TERMS)}}
        if closed and m in closed:
            row.update(_closed_loop_cells(closed[m], ref["closed_loop_all"]))
            wt = np.concatenate(closed[m].window_terms) if closed[m].window_terms else np.zeros((0, len(TERMS)))
            terms[m]["closed_loop_all"] = {n: mean_or_nan(wt[:, i]) for i, n in enumerate(TERMS)}
        rows.append(row)
    return {
        "table": rows,
        "terms": terms,
        "counts": _counts(open_loop, closed, crit_f, crit_s, in_crit),
        "critical_scenes": [int(s) for s in crit_s],
        "critical_scene_names": [str(scene_names[s]) for s in crit_s],
        "critical_tol": tol,
    }


def _closed_loop_cells(c: ClosedLoopResult, oracle_cost: float) -> dict[str, Any]:
    """One method's closed-loop cells of Table II: mean window cost (and % over the Oracle's),
    collisions, distances (m)."""
    finite = c.min_distance_m[np.isfinite(c.min_distance_m)]
    return {
        "closed_loop_all": c.mean_window_cost,
        "closed_loop_all_pct": _pct(c.mean_window_cost, oracle_cost),
        "collisions": c.n_collisions,
        "collision_scenes": int(sum(1 for x in c.collisions if x)),
        "min_distance_m": mean_or_nan(finite),
        "min_distance_min_m": float(finite.min()) if len(finite) else math.nan,
    }


def _counts(open_loop: OpenLoopResult, closed: dict[str, ClosedLoopResult] | None, crit_f: np.ndarray,
            crit_s: np.ndarray, in_crit: np.ndarray) -> dict[str, Any]:
    """Scene, frame and agent counts of the run (Table II's ``counts``)."""
    scenes = np.unique(open_loop.scenes)
    return {
        "scenes": int(len(scenes)),
        "open_loop_frames": int(len(open_loop.frames)),
        "critical_scenes": int(len(crit_s)),
        "critical_frames": int(crit_f.sum()),
        "critical_scene_frames": int(in_crit.sum()),
        "scenes_identical_fraction": float(1 - len(crit_s) / len(scenes)) if len(scenes) else math.nan,
        "frames_with_hidden_agents": int((open_loop.n_hidden > 0).sum()),
        "mean_agents": mean_or_nan(open_loop.n_agents),
        "mean_visible": mean_or_nan(open_loop.n_visible),
        "mean_hidden": mean_or_nan(open_loop.n_hidden),
        **(
            {"mean_truth_agents": mean_or_nan(next(iter(open_loop.sample_quality.values()))["truth_agents"])}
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
    }
