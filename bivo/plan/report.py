"""Table II as text and CSV, the per-frame CSV, and a figure per critical scene.

The figure (:func:`plot_critical_frame`) shows one frame in the ego frame at t: the drivable
area (``road`` channel 0), occluded space (``obs_ogm == 2``) shaded, visible agents (blue) and
hidden agents (red, their true futures dashed), the samples of sampled methods (thin lines in
the method's colour, a dot at each start), each method's chosen plan (thick lines, legend with its hindsight cost),
the ego (black box), the goal (star) and a 10 m scale bar. matplotlib is imported when a
figure is drawn (Agg backend), not at import time.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from bivo.data.geometry import box_corners
from bivo.data.grid import GridSpec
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


def write_frames_csv(path: str | Path, open_loop: Any, methods: list[str], scene_names: Any) -> None:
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


COLOURS = ("#000000", "#888888", "#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e", "#e6ab02", "#a6761d")


def plot_critical_frame(path: str | Path, data: dict[str, Any], grid: GridSpec, title: str = "",
                        ego_size_m: tuple[float, float] = (1.73, 4.084)) -> Path:
    """Draw one frame (the data of ``OpenLoopResult.figure_frames``) to a PNG; see the module docstring."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    extent = (grid.x_min, grid.x_max, grid.y_min, grid.y_max)
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    road = np.asarray(data["road"])[0] > 0
    ax.imshow(np.where(road, 0.92, 1.0), cmap="gray", vmin=0, vmax=1, extent=extent, origin="upper",
              interpolation="nearest")
    occ = np.asarray(data["obs_ogm"]) == 2
    shade = np.zeros((*occ.shape, 4))
    shade[occ] = (0.35, 0.35, 0.45, 0.35)
    ax.imshow(shade, extent=extent, origin="upper", interpolation="nearest")
    st, size = np.asarray(data["agents_state"]), np.asarray(data["agents_size"])
    vis = np.asarray(data["agents_visible"])
    xy, mask = np.asarray(data["agents_xy"]), np.asarray(data["agents_mask"])
    for a in range(len(st)):
        corners = box_corners(st[a, :2], st[a, 2], size[a, 0], size[a, 1])
        colour = "#1f5fbf" if vis[a] else "#c0282d"
        ax.add_patch(Polygon(corners, closed=True, fc=colour, ec="none", alpha=0.8 if vis[a] else 0.6))
        m = mask[a]
        if m[1:].any():
            ax.plot(xy[a, m, 0], xy[a, m, 1], color=colour, lw=0.8, ls="-" if vis[a] else "--", alpha=0.8)
    ego = box_corners(np.zeros(2), 0.0, ego_size_m[0], ego_size_m[1])
    ax.add_patch(Polygon(ego, closed=True, fc="k", ec="none"))
    names = list(data["plans"])
    colour_of = {n: COLOURS[i % len(COLOURS)] for i, n in enumerate(names)}
    for n, (sx, sm) in data.get("samples", {}).items():
        for k in range(len(sx)):
            ok = np.asarray(sm[k])
            if ok.any():
                c = colour_of.get(n, "m")
                ax.plot(sx[k, ok, 0], sx[k, ok, 1], color=c, lw=0.5, alpha=0.4)
                ax.plot(sx[k, ok, 0][:1], sx[k, ok, 1][:1], color=c, marker=".", ms=3, alpha=0.6, ls="none")
    for i, n in enumerate(names):
        p = np.asarray(data["plans"][n])
        hs = data.get("hindsight", {}).get(n)
        label = f"{n} ({hs:.3f})" if hs is not None else n
        ax.plot(p[:, 0], p[:, 1], color=colour_of[n], lw=2.2 - 0.15 * i, label=label, marker="o", ms=2.5)
    goal = np.asarray(data["goal"])
    ax.plot(goal[0], goal[1], marker="*", color="gold", mec="k", ms=14, ls="none", label="goal (true ego at t+T)")
    ax.plot([], [], color="#1f5fbf", lw=4, label="visible agent (true future)")
    ax.plot([], [], color="#c0282d", lw=4, ls="--", label="hidden agent (truth)")
    # Scale bar: 10 m at the bottom left.
    x0, y0 = grid.x_min + 3, grid.y_min + 3
    ax.plot([x0, x0 + 10], [y0, y0], color="k", lw=3)
    ax.text(x0 + 5, y0 + 1.2, "10 m", ha="center", va="bottom", fontsize=9)
    ax.set_xlim(grid.x_min, grid.x_max)
    ax.set_ylim(grid.y_min, grid.y_max)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, ego frame)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or f"frame {data.get('frame')}", fontsize=10)
    ax.legend(loc="upper right", fontsize=7, framealpha=0.85)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
