"""Table II on a split of a cache: the open- and closed-loop replays of every method, the summary, and the
files (``plan_results.json`` / ``.csv``, ``plan_frames.csv``, ``plan_text.txt``, a figure per critical scene)."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bivo.data.cache import open_cache
from bivo.data.jsonable import jsonable
from bivo.data.paths import path_under, safe_name, write_text_atomic
from bivo.data.splits import require_rows, split_scene_rows
from bivo.evaluation import report
from bivo.evaluation.closed_loop import run_closed_loop
from bivo.evaluation.config import ReplayConfig
from bivo.evaluation.estimators import DEFAULT_PI_E_DEFINITION, estimate_typical_speed, pi_e_statistics
from bivo.evaluation.gap_by_class import gap_by_class as decompose_gap
from bivo.evaluation.logged import LoggedScenes
from bivo.evaluation.methods import Method
from bivo.evaluation.open_loop import ordered_methods, run_open_loop
from bivo.evaluation.protocol import per_scene_costs
from bivo.evaluation.summary import mean_or_nan, summarize
from bivo.plan.config import PlannerConfig
from bivo.plan.planner import Planner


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
    config = replace(config or ReplayConfig(), **overrides)
    cache = open_cache(cache_path) if not hasattr(cache_path, "frames") else cache_path
    planner = Planner(planner_config)
    methods = ordered_methods(methods)
    names = [m.name for m in methods]
    rows = _scene_rows(cache, split, config, str(getattr(cache, "location", cache_path)))
    needs_fused = any(m.needs_fused for m in methods)
    t0 = time.perf_counter()
    torch.manual_seed(config.seed)
    logged = LoggedScenes(cache, rows, read_fused=needs_fused or (cache.fused is not None))
    t_read = time.perf_counter() - t0
    t0 = time.perf_counter()
    with torch.no_grad():
        ol = run_open_loop(logged, methods, planner, config, progress)
    t_open = time.perf_counter() - t0
    t0 = time.perf_counter()
    closed, logged_ego = _closed_loops(logged, methods, planner, config, progress) if config.closed_loop \
        else (None, None)
    t_closed = time.perf_counter() - t0
    summary = summarize(ol, closed, names, config.critical_tol, cache.scene_names)
    summary["per_scene"] = per_scene_costs(ol, closed, np.asarray(summary["critical_scenes"], np.int64))
    if gap_by_class:
        summary["gap_by_class"] = decompose_gap(cache, summary["critical_scenes"], planner, config, progress)
    if logged_ego is not None:
        summary["closed_loop_logged_ego"] = logged_ego
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    train_stats = _training_split_statistics(cache, config)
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
        "definitions": definitions(config),
        **summary,
        "timing_s": {"read": t_read, "open_loop": t_open, "closed_loop": t_closed},
    }
    results["figures"] = _critical_figures(out, ol, cache) if config.figures else []
    return _write_results(out, jsonable(results), ol, names, cache)


def _scene_rows(cache: Any, split: str, config: ReplayConfig, where: str) -> np.ndarray:
    """The scene rows of ``split`` (``config.split_policy``), less ``skip_scenes``, at most
    ``max_scenes``; BivoError when none is left."""
    scenes = split_scene_rows(cache.scene_splits, config.split_policy)
    if split not in scenes:
        raise ValueError(f"unknown split {split!r} (choose {', '.join(scenes)})")
    rows = scenes[split][config.skip_scenes:]
    if config.max_scenes is not None:
        rows = rows[: config.max_scenes]
    require_rows(rows, split, where)
    return rows


def _critical_figures(out: Path, ol: Any, cache: Any) -> list[str]:
    """``figures/critical_<scene>.png`` for each scene's figure frame of the open loop; their paths."""
    figures = []
    ego_size = tuple(cache.attrs["config"].get("ego_size_m", (1.73, 4.084)))
    for s, data in sorted(ol.figure_frames.items()):
        path = path_under(out, "figures", safe_name(f"critical_{cache.scene_names[s]}") + ".png")
        report.plot_critical_frame(path, data, cache, ego_size_m=ego_size)
        figures.append(str(path))
    return figures


def _write_results(out: Path, results: dict[str, Any], ol: Any, names: list[str], cache: Any) -> dict[str, Any]:
    """plan_results.json / .csv, plan_frames.csv and plan_text.txt in ``out``; the results plus ``text``."""
    text = report.format_table(results)
    write_text_atomic(out / "plan_results.json", json.dumps(results, indent=2))
    report.write_table_csv(out / "plan_results.csv", results)
    report.write_frames_csv(out / "plan_frames.csv", ol, names, cache.scene_names)
    write_text_atomic(out / "plan_text.txt", text + "\n")
    results["text"] = text
    return results


def definitions(config: ReplayConfig) -> dict[str, str]:
    """What each of Table II's numbers means, written into plan_results.json."""
    return {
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
    }


def _closed_loops(logged: LoggedScenes, methods: Sequence[Method], planner: Planner, config: ReplayConfig,
                  progress: bool) -> tuple[dict[str, Any], dict[str, Any]]:
    """Every method's closed-loop replay, and the logged ego motion replayed the same way (a reference)."""
    closed = {}
    with torch.no_grad():
        for m in methods:
            torch.manual_seed(config.seed)
            closed[m.name] = run_closed_loop(logged, m, planner, config, "plan", progress)
    # Reference: the logged ego motion, costed and checked the same way (not a method).
    ref = run_closed_loop(logged, None, planner, config, "log")
    finite = ref.min_distance_m[np.isfinite(ref.min_distance_m)]
    logged_ego = {
        "closed_loop_all": ref.mean_window_cost,
        "collisions": ref.n_collisions,
        "collision_scenes": int(sum(1 for x in ref.collisions if x)),
        "min_distance_m": mean_or_nan(finite),
        "min_distance_min_m": float(finite.min()) if len(finite) else math.nan,
    }
    return closed, logged_ego


def _training_split_statistics(cache: Any, config: ReplayConfig) -> dict[str, Any]:
    """pi_e and the typical speed estimated on the training split (an error line where it has none)."""
    out: dict[str, Any] = {}
    try:
        out["pi_e"] = pi_e_statistics(cache, "train", config.split_policy)
        out["pi_e"]["default_definition"] = DEFAULT_PI_E_DEFINITION
        out["typical_speed"] = estimate_typical_speed(cache, "train", policy=config.split_policy)
    except (ValueError, KeyError) as err:  # e.g. a cache without train scenes
        out["error"] = str(err)
    return out
