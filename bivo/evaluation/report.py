"""Table II as text (:func:`format_table`) and CSV, the per-frame CSV, and a figure per critical scene (`bivo
render`'s single-frame figure of the frame the replay picked, with the plans and samples it computed)."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from bivo.evaluation.open_loop import OpenLoopResult
from bivo.evaluation.render import FrameView, write_frame_png
from bivo.plan.cost import TERMS

TABLE_COLUMNS = (
    "method",
    "open_loop_all",
    "open_loop_all_pct",
    "open_loop_critical",
    "open_loop_critical_pct",
    "closed_loop_all",
    "closed_loop_all_pct",
    "collisions",
    "collision_scenes",
    "min_distance_m",
    "min_distance_min_m",
    "same_plan_as_oracle",
    "fallback_frames",
    "sample_start_precision",
    "sample_start_recall",
    "sample_min_ade_m",
)


def _num(x: Any, fmt: str = "{:.4f}") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return fmt.format(x)


def _cell(value: Any, pct: Any, is_ref: bool) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if is_ref or pct is None:
        return f"{value:.4f}"
    return f"{value:.4f} ({pct:+.2f}%)"


def format_table(results: dict[str, Any]) -> str:
    """The paper's Table II (absolute, and % over the Oracle in parentheses) as plain text."""
    rows = results["table"]
    counts = results.get("counts", {})
    ref = rows[0]["method"] if rows else ""
    head = ["method", "open loop (all)", "open loop (critical)", "closed loop (all)", "collisions",
            "min dist (m)"]
    body = []
    for r in rows:
        is_ref = r["method"] == ref
        body.append([
            r["method"],
            _cell(r.get("open_loop_all"), r.get("open_loop_all_pct"), is_ref),
            _cell(r.get("open_loop_critical"), r.get("open_loop_critical_pct"), is_ref),
            _cell(r.get("closed_loop_all"), r.get("closed_loop_all_pct"), is_ref),
            _num(r.get("collisions"), "{:d}") if r.get("collisions") is not None else "-",
            _num(r.get("min_distance_m"), "{:.2f}"),
        ])
    widths = [max(len(x) for x in col) for col in zip(head, *body, strict=True)]

    def line(cells):
        return "  ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)).rstrip()

    title = (
        f"Average hindsight cost, lower is better (% over {ref}); split {results.get('split')}: "
        f"{counts.get('scenes', '?')} scenes, {counts.get('open_loop_frames', '?')} open-loop frames, "
        f"{counts.get('critical_scenes', '?')} critical scenes ({counts.get('critical_scene_frames', '?')} frames)"
    )
    if "closed_loop_windows" in counts:
        title += f", {counts['closed_loop_windows']} closed-loop windows"
    out = [title, line(head), line(["-" * w for w in widths])]
    out += [line(b) for b in body]
    ref_log = results.get("closed_loop_logged_ego")
    if ref_log:
        out.append(
            f"logged ego (reference, closed-loop mechanics): closed loop {_num(ref_log.get('closed_loop_all'))}, "
            f"collisions {ref_log.get('collisions')}, min dist {_num(ref_log.get('min_distance_m'), '{:.2f}')} m"
        )
    sampled = [r for r in rows if r.get("sample_start_precision") is not None or r.get("sample_min_ade_m") is not None]
    if sampled:
        radius = (results.get("replay") or {}).get("sample_radius_m", 2.0)
        out.append(f"samples against the true occluded road users (start within {radius:g} m; mean over frames; "
                   f"{_num(counts.get('mean_truth_agents'), '{:.2f}')} such agents per frame):")
        for r in sampled:
            prec, rec = _num(r.get("sample_start_precision"), "{:.3f}"), _num(r.get("sample_start_recall"), "{:.3f}")
            out.append(f"  {r['method']}: precision {prec}, recall {rec}, "
                       f"minADE {_num(r.get('sample_min_ade_m'), '{:.2f}')} m")
    for m in results.get("methods", []):
        if isinstance(m, dict) and (m.get("model") or {}).get("model") == "ReplayOcclusionModel":
            out.append(f"{m['name']}: not a method of the paper; its samples are the true hidden agents "
                       f"(pi_e {m.get('pi_e', float('nan')):.3f} / K, as a generator's): what a perfect model scores")
    ident = counts.get("scenes_identical_fraction")
    if ident is not None:
        out.append(f"scenes where Oracle and Occlusion agnostic plans cost the same in every frame: {100 * ident:.1f}%")
    return "\n".join(out)


def write_table_csv(path: str | Path, results: dict[str, Any]) -> None:
    """``plan_results.csv``: one row per method, :data:`TABLE_COLUMNS` (empty where not computed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TABLE_COLUMNS)
        for r in results["table"]:
            w.writerow(["" if r.get(c) is None else r.get(c) for c in TABLE_COLUMNS])


def write_frames_csv(path: str | Path, open_loop: OpenLoopResult, methods: list[str], scene_names: Any) -> None:
    """``plan_frames.csv``: per open-loop frame and method, the hindsight cost and its terms, the plan."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ol = open_loop
    crit = np.abs(ol.hindsight[methods[1]] - ol.hindsight[methods[0]]) if len(methods) > 1 else None
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scene", "scene_name", "frame", "method", "hindsight", *TERMS, "plan_cost", "slot", "fallback",
                    "n_agents", "n_visible", "n_hidden", "agnostic_minus_oracle"])
        for i in range(len(ol.frames)):
            s = int(ol.scenes[i])
            for m in methods:
                w.writerow([
                    s, scene_names[s], int(ol.frames[i]), m, repr(float(ol.hindsight[m][i])),
                    *(repr(float(x)) for x in ol.hindsight_terms[m][i]), repr(float(ol.plan_cost[m][i])),
                    int(ol.slot[m][i]), bool(ol.fallback[m][i]), int(ol.n_agents[i]), int(ol.n_visible[i]),
                    int(ol.n_hidden[i]), repr(float(crit[i])) if crit is not None else "",
                ])


def critical_frame_view(data: dict[str, Any], cache: Any) -> FrameView:
    """The :class:`bivo.evaluation.render.FrameView` of one ``OpenLoopResult.figure_frames`` entry of ``cache``."""
    frame, scene = int(data["frame"]), int(data["scene"])
    span = cache.scene_frames(scene)
    ts = cache.frames["timestamp_us"]
    lanes = data.get("lanes")
    return FrameView(
        frame=frame, scene=scene, scene_name=str(cache.scene_names[scene]), frame_in_scene=frame - span.start,
        scene_frames=len(span), time_s=float((int(ts[frame]) - int(ts[span.start])) / 1e6),
        road=np.asarray(data["road"]), road_channels=list(cache.attrs.get("road_channels", [])),
        obs_ogm=np.asarray(data["obs_ogm"]), fused=None if data.get("fused") is None else np.asarray(data["fused"]),
        agents_state=np.asarray(data["agents_state"]), agents_size=np.asarray(data["agents_size"]),
        agents_visible=np.asarray(data["agents_visible"], bool), agents_xy=np.asarray(data["agents_xy"]),
        agents_mask=np.asarray(data["agents_mask"], bool),
        lanes=np.zeros((0, 2, 3)) if lanes is None else np.asarray(lanes),
        lanes_mask=np.zeros((0, 2), bool) if lanes is None else np.asarray(data["lanes_mask"], bool),
        goal=np.asarray(data["goal"]), plans={n: np.asarray(p) for n, p in data["plans"].items()},
        hindsight=dict(data.get("hindsight", {})), samples=dict(data.get("samples", {})),
        sample_token=str(cache.frames["sample_token"][frame]),
    )


def plot_critical_frame(path: str | Path, data: dict[str, Any], cache: Any,
                        ego_size_m: tuple[float, float] = (1.73, 4.084), dpi: int = 100) -> Path:
    """Draw one frame (the data of ``OpenLoopResult.figure_frames``) of ``cache`` to a PNG, atomically.

    The figure is :func:`bivo.evaluation.render.write_frame_png`'s: titled with the frame's id, the
    legend with each plan's hindsight cost.
    """
    return write_frame_png(path, critical_frame_view(data, cache), cache.ego_grid, dpi, ego_size_m)
