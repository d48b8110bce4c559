"""Figures of single frames in the style of the paper: data layers, hidden agents, samples, plans.

A figure shows one keyframe in the **ego frame at t** (metres; +x along the ego heading, +y to
the left; the ego grid's extent, 80 m x 80 m by default). Layers, bottom to top:

- road, from the frame's ``frames/road`` raster channels (by name, ``road_channels``):
  drivable area, lanes, car parks, walkways, pedestrian crossings, dividers, stop lines; the
  lane centrelines of ``frames/lanes`` as thin dotted lines;
- hidden space: the cells with ``obs_ogm == 2`` (not in line of sight from the ego), shaded;
- M_ego (``fused/ego_ogm``), where the cache has it, over the hidden cells only: P(occupied)
  on a blue (free) - red (occupied) scale whose opacity grows with the distance from 0.5
  (0.5 is "no evidence" and stays transparent);
- agents (truth, their boxes at t and their true futures): visible agents filled blue, hidden
  ones (not visible from the ego) with a red dashed outline and a dashed future;
- the occlusion model's samples (BiVO's when present): thin lines from t to t+T, a dot at t;
- each method's chosen plan (thick lines, t .. t+T), the goal (true ego state at t+T), the
  ego's box (black) and a 10 m scale bar.

:func:`frame_views` reads the frames from a cache and plans them with the replay's methods
(:mod:`bivo.plan.methods`, planned as :func:`bivo.plan.replay.run_open_loop` does: logged ego
state, goal = true ego state at t+T, hindsight cost with every agent's true future). Frames
without a complete ego future (the last 5 s of a scene) have no goal and are drawn without
plans. :func:`write_frame_png`, :func:`write_strip_png` and :func:`write_gif` draw them; each
writes a temporary file next to its output and renames it into place, so a failed call
leaves no partial figure. Figures have a fixed size in pixels (inches x ``dpi``; no tight
bounding box), so :func:`frame_size_px` and :func:`strip_size_px` say what a file will be.

matplotlib is imported when a figure is drawn (Agg backend), not at import time; this module
imports neither Lightning nor ``bivo.models``.
"""

from __future__ import annotations

import csv
import math
import os
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bivo.data.geometry import box_corners
from bivo.data.grid import GridSpec
from bivo.plan.config import PlannerConfig
from bivo.plan.methods import Method, SampledMethod
from bivo.plan.planner import Planner
from bivo.plan.replay import LoggedScenes, collate, ordered_methods, subsample_samples

#: Road channels drawn, in painting order, with their fill colours (others are not drawn).
ROAD_STYLE: dict[str, tuple[str, str]] = {
    "drivable_area": ("#e2e2e2", "drivable area"),
    "carpark_area": ("#e6e4ee", "car park"),
    "walkway": ("#f1ede4", "walkway"),
    "lane": ("#d5d5d5", "lane"),
    "ped_crossing": ("#f4e7b0", "pedestrian crossing"),
    "lane_divider": ("#bcbcbc", "lane / road divider"),
    "road_divider": ("#bcbcbc", "lane / road divider"),
    "stop_line": ("#d3a5a5", "stop line"),
}
HIDDEN_RGBA = (0.22, 0.25, 0.36, 0.45)  # shade of obs_ogm == 2 cells
HIDDEN_EDGE = "#2b2f45"  # their outline
VISIBLE_COLOUR = "#1f5fbf"
HIDDEN_COLOUR = "#d0202a"
HIDDEN_FILL = (0.82, 0.13, 0.16, 0.22)  # inside a hidden agent's dashed outline
EGO_COLOUR = "#000000"
SAMPLE_METHOD = "BiVO"
#: Plan colours and line styles by method name (other methods cycle through EXTRA_COLOURS).
PLAN_STYLE: dict[str, tuple[str, str]] = {
    "Oracle": ("#000000", "-"),
    "Occlusion agnostic": ("#8a8a8a", "--"),
    "BiVO": ("#1b9e77", "-"),
    "Trajectory CVAE": ("#d95f02", "-."),
    "DriverSensor": ("#a6761d", ":"),
}
EXTRA_COLOURS = ("#e7298a", "#66a61e", "#e6ab02", "#7570b3")
SAMPLE_COLOUR = "#1b9e77"
FUSED_CMAP = "Purples"
#: Single-frame figure: inches (width, height); the map is a square on the left.
FRAME_FIGSIZE_IN = (11.4, 8.0)
#: Strip figure: inches per panel, inches for the legend column, height.
STRIP_PANEL_IN, STRIP_LEGEND_IN, STRIP_HEIGHT_IN = 4.4, 3.2, 5.0


@dataclass
class FrameView:
    """Everything one figure panel draws, in the ego frame at t of cache frame row ``frame`` (m, rad).

    ``road`` [C, H, W] uint8 with ``road_channels`` names; ``obs_ogm`` [H, W] codes (0 free, 1
    occupied, 2 occluded); ``fused`` [H, W] M_ego or None. Agents (truth): ``agents_state``
    [N, 7], ``agents_size`` [N, 2] (width, length), ``agents_visible`` [N], ``agents_xy``
    [N, 11, 2] positions at t .. t+T with ``agents_mask`` [N, 11]. ``lanes`` [L, P, 3] /
    ``lanes_mask`` [L, P] centrelines. ``goal`` [7] the true ego state at t+T (None: the ego
    future is incomplete, no plans). ``plans``: method name -> chosen states [11, 7];
    ``hindsight``: its hindsight cost; ``samples``: method name -> (xy [S, 11, 2], mask [S, 11])
    after the start filter, at most ``max_plot_samples`` of ``samples_total[name]``.
    """

    frame: int
    scene: int
    scene_name: str
    frame_in_scene: int
    scene_frames: int
    time_s: float
    road: np.ndarray
    road_channels: list[str]
    obs_ogm: np.ndarray
    fused: np.ndarray | None
    agents_state: np.ndarray
    agents_size: np.ndarray
    agents_visible: np.ndarray
    agents_xy: np.ndarray
    agents_mask: np.ndarray
    lanes: np.ndarray
    lanes_mask: np.ndarray
    goal: np.ndarray | None
    plans: dict[str, np.ndarray] = field(default_factory=dict)
    hindsight: dict[str, float] = field(default_factory=dict)
    samples: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    samples_total: dict[str, int] = field(default_factory=dict)

    @property
    def title(self) -> str:
        """'scene-0014, frame 765 (keyframe 6/40, 2.5 s into the scene)'."""
        return (f"{self.scene_name}, frame {self.frame} (keyframe {self.frame_in_scene + 1}/{self.scene_frames}, "
                f"{self.time_s:.1f} s into the scene)")

    @property
    def n_hidden(self) -> int:
        """Agents not visible from the ego."""
        return int((~np.asarray(self.agents_visible, bool)).sum())


# --------------------------------------------------------------------------------------------
# Data: frames of a cache, planned


def frame_views(
    cache: Any,
    frames: Sequence[int],
    methods: Sequence[Method] = (),
    planner_config: PlannerConfig | None = None,
    seed: int = 0,
    max_plot_samples: int = 100,
    batch_size: int = 8,
    device: str = "cpu",
) -> list[FrameView]:
    """The :class:`FrameView` of each cache frame row in ``frames`` (in that order), planned by ``methods``.

    Oracle and Occlusion agnostic are added when missing (:func:`bivo.plan.replay.ordered_methods`).
    Frames with a complete ego future are planned in batches of ``batch_size`` frames (float64)
    after ``torch.manual_seed(seed)``; the others get no plans. Samples of sampled methods are
    kept for the figure (evenly spaced, at most ``max_plot_samples`` per frame and method).
    Raises ``ValueError`` when a frame row is out of range or a method needs ``fused/ego_ogm``
    and the cache has none.
    """
    frames = [int(f) for f in frames]
    n = int(cache.attrs["n_frames"])
    bad = [f for f in frames if not 0 <= f < n]
    if bad:
        raise ValueError(f"frame {bad[0]} out of range: the cache has frame rows 0 to {n - 1}")
    methods = ordered_methods(methods)
    needs_fused = any(m.needs_fused for m in methods)
    if needs_fused and cache.fused is None:
        names = ", ".join(m.name for m in methods if m.needs_fused)
        raise ValueError(f"{cache.location}: {names} need fused/ego_ogm (M_ego); run bivo fuse on the cache first")
    planner = Planner(planner_config)
    frame_scene = cache.frames["scene"][:]
    channels = list(cache.attrs.get("road_channels", []))
    names = cache.scene_names
    views: dict[int, FrameView] = {}
    torch.manual_seed(seed)
    for s in sorted({int(frame_scene[f]) for f in frames}):
        logged = LoggedScenes(cache, [s], read_fused=cache.fused is not None)
        a, b = logged.scene_span[s]
        wanted = [f for f in frames if int(frame_scene[f]) == s]
        items = {f: logged.frame_data(logged.local(f)) for f in wanted}
        t0 = logged.timestamp_us[a]
        for f, it in items.items():
            i = logged.local(f)
            full = bool(logged.ego_future_mask[i].all())
            views[f] = FrameView(
                frame=f, scene=s, scene_name=str(names[s]), frame_in_scene=i - a, scene_frames=b - a,
                time_s=float((logged.timestamp_us[i] - t0) / 1e6),
                road=np.asarray(it["road"]), road_channels=channels, obs_ogm=np.asarray(it["obs_ogm"]),
                fused=None if it["fused"] is None else np.asarray(it["fused"]),
                agents_state=it["agents_state"], agents_size=it["agents_size"],
                agents_visible=np.asarray(it["agents_visible"], bool), agents_xy=it["agents_xy"],
                agents_mask=it["agents_mask"], lanes=it["lanes"], lanes_mask=np.asarray(it["lanes_mask"], bool),
                goal=it["goal"] if full else None,
            )
        plannable = [f for f in wanted if views[f].goal is not None]
        for c0 in range(0, len(plannable), max(1, batch_size)):
            chunk = plannable[c0 : c0 + batch_size]
            batch = collate([items[f] for f in chunk], torch.float64, device)
            with torch.no_grad():
                for m in methods:
                    aset = m.agent_set(batch)
                    res = planner.plan(batch.ego_state, batch.goal, batch.lanes, batch.lanes_mask, aset.xy, aset.mask,
                                       aset.weight)
                    hs = planner.hindsight_cost(res.traj, batch.goal, batch.lanes, batch.lanes_mask, batch.agents_xy,
                                                batch.agents_mask)
                    for j, f in enumerate(chunk):
                        v = views[f]
                        v.plans[m.name] = res.traj[j].double().cpu().numpy()
                        v.hindsight[m.name] = float(hs.total[j])
                        if isinstance(m, SampledMethod) and aset.samples_xy is not None:
                            sx = aset.samples_xy[j].double().cpu().numpy()
                            sm = aset.samples_mask[j].cpu().numpy()
                            v.samples_total[m.name] = int(sm.any(-1).sum())
                            v.samples[m.name] = subsample_samples(sx, sm, max_plot_samples)
    return [views[f] for f in frames]


def strip_frames(cache: Any, scene: int, panels: int) -> list[int]:
    """``panels`` evenly spaced frame rows of ``scene``, among those with a complete ego future (all if none)."""
    fs, fe = int(cache.scenes["frame_start"][scene]), int(cache.scenes["frame_stop"][scene])
    rows = np.arange(fs, fe)
    full = cache.frames["ego_future_mask"][fs:fe].all(1)
    pool = rows[full] if full.any() else rows
    if len(pool) <= panels:
        return [int(r) for r in pool]
    pick = np.unique(np.linspace(0, len(pool) - 1, panels).round().astype(int))
    return [int(pool[k]) for k in pick]


def pick_frame(frames_csv: str | Path, tol: float = 1e-6) -> tuple[int, str]:
    """A frame worth a figure from ``plan_frames.csv`` (:func:`bivo.plan.report.write_frames_csv`).

    The frame where the Occlusion agnostic plan's hindsight cost exceeds the Oracle's the most
    (a critical frame, difference > ``tol``); else the frame with the most hidden agents; else
    the first frame. Returns (cache frame row, why it was chosen).
    """
    best: dict[int, tuple[float, int]] = {}
    with Path(frames_csv).open(newline="") as fh:
        for r in csv.DictReader(fh):
            d = r.get("agnostic_minus_oracle") or "nan"
            best[int(r["frame"])] = (float(d), int(r["n_hidden"]))
    if not best:
        raise ValueError(f"{frames_csv}: no frames")
    frame, (diff, _) = max(best.items(), key=lambda kv: (np.nan_to_num(abs(kv[1][0]), nan=-1.0), kv[1][1], -kv[0]))
    if math.isfinite(diff) and abs(diff) > tol:
        return frame, f"critical frame: Occlusion agnostic - Oracle hindsight cost = {diff:+.3f}"
    frame, (_, hidden) = max(best.items(), key=lambda kv: (kv[1][1], -kv[0]))
    if hidden > 0:
        return frame, f"no critical frame; the frame with the most hidden agents ({hidden})"
    return min(best), "no critical frame and no hidden agents; the first frame"


# --------------------------------------------------------------------------------------------
# Drawing


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plan_style(names: Sequence[str]) -> dict[str, tuple[str, str]]:
    """Colour and line style of each method's plan."""
    out, k = {}, 0
    for n in names:
        if n in PLAN_STYLE:
            out[n] = PLAN_STYLE[n]
        else:
            out[n] = (EXTRA_COLOURS[k % len(EXTRA_COLOURS)], "-")
            k += 1
    return out


def road_rgb(road: np.ndarray, channels: Sequence[str]) -> tuple[np.ndarray, list[str]]:
    """The road raster [C, H, W] as an RGB image [H, W, 3] (white off-road) and the layer names drawn."""
    from matplotlib.colors import to_rgb

    h, w = road.shape[-2:]
    img = np.ones((h, w, 3))
    drawn: list[str] = []
    for name, (colour, label) in ROAD_STYLE.items():
        if name not in channels:
            continue
        m = np.asarray(road[channels.index(name)]) > 0
        if m.any():
            img[m] = to_rgb(colour)
            if label not in drawn:
                drawn.append(label)
    return img, drawn


def hidden_rgba(obs_ogm: np.ndarray) -> np.ndarray:
    """[H, W, 4]: :data:`HIDDEN_RGBA` on cells with ``obs_ogm == 2``, transparent elsewhere."""
    out = np.zeros((*obs_ogm.shape, 4))
    out[np.asarray(obs_ogm) == 2] = HIDDEN_RGBA
    return out


def hidden_outline(obs_ogm: np.ndarray, grid: GridSpec) -> list[np.ndarray]:
    """Segments [2, 2] (ego-frame metres) along the cell edges between hidden and other cells."""
    hid = np.asarray(obs_ogm) == 2
    res, x0, y1 = grid.resolution_m, grid.x_min, grid.y_max
    segs = []
    r, c = np.nonzero(hid[:-1] != hid[1:])  # edge below row r
    y = y1 - (r + 1) * res
    segs += [np.array([[x0 + cc * res, yy], [x0 + (cc + 1) * res, yy]]) for cc, yy in zip(c, y, strict=True)]
    r, c = np.nonzero(hid[:, :-1] != hid[:, 1:])  # edge right of column c
    x = x0 + (c + 1) * res
    segs += [np.array([[xx, y1 - rr * res], [xx, y1 - (rr + 1) * res]]) for rr, xx in zip(r, x, strict=True)]
    return segs


def fused_rgba(fused: np.ndarray, obs_ogm: np.ndarray, max_alpha: float = 0.8) -> np.ndarray:
    """[H, W, 4]: M_ego on the hidden cells: colour :data:`FUSED_CMAP` (p), opacity ``max_alpha * p``.

    p = P(occupied): cells the drivers' evidence clears (p near 0) stay transparent, showing the
    hidden-space shade; "no evidence" (0.5) is half strength; occupied evidence is the darkest.
    """
    import matplotlib

    p = np.clip(np.asarray(fused, np.float64), 0.0, 1.0)
    out = matplotlib.colormaps[FUSED_CMAP](0.25 + 0.75 * p)
    out[..., 3] = np.where(np.asarray(obs_ogm) == 2, max_alpha * p, 0.0)
    return out


def draw_view(ax: Any, view: FrameView, grid: GridSpec, ego_size_m: tuple[float, float] = (1.73, 4.084),
              sample_method: str = SAMPLE_METHOD, legend_costs: bool = True) -> dict[str, Any]:
    """Draw ``view`` into the matplotlib axes ``ax`` (data coordinates = ego-frame metres).

    Returns the legend handles of the scene (``handles``) and of the plans (``plan_handles``,
    labelled with their hindsight costs when ``legend_costs``), the road layers drawn
    (``road_layers``), the M_ego image or None (``fused_image``), and the scale bar artist
    (``scale_bar``).
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    extent = (grid.x_min, grid.x_max, grid.y_min, grid.y_max)
    img, layers = road_rgb(view.road, view.road_channels)
    ax.imshow(img, extent=extent, origin="upper", interpolation="nearest", zorder=0)
    for line, ok in zip(view.lanes, view.lanes_mask, strict=True):
        if ok.sum() >= 2:
            ax.plot(line[ok, 0], line[ok, 1], color="#ffffff", lw=0.8, ls=(0, (2, 2)), zorder=1)
    ax.imshow(hidden_rgba(view.obs_ogm), extent=extent, origin="upper", interpolation="nearest", zorder=2)
    from matplotlib.collections import LineCollection

    ax.add_collection(LineCollection(hidden_outline(view.obs_ogm, grid), colors=HIDDEN_EDGE, linewidths=0.6,
                                     zorder=3.5))
    fused_image = None
    if view.fused is not None:
        fused_image = ax.imshow(fused_rgba(view.fused, view.obs_ogm), extent=extent, origin="upper",
                                interpolation="nearest", zorder=3)
    st, size = np.asarray(view.agents_state), np.asarray(view.agents_size)
    vis, xy, mask = view.agents_visible, np.asarray(view.agents_xy), np.asarray(view.agents_mask)
    for a in range(len(st)):
        corners = box_corners(st[a, :2], st[a, 2], size[a, 0], size[a, 1])
        m = mask[a]
        if vis[a]:
            ax.add_patch(Polygon(corners, closed=True, fc=VISIBLE_COLOUR, ec="#0f2f60", lw=0.6, alpha=0.9, zorder=5))
            if m[1:].any():
                ax.plot(xy[a, m, 0], xy[a, m, 1], color=VISIBLE_COLOUR, lw=0.9, alpha=0.7, zorder=4)
        else:
            ax.add_patch(Polygon(corners, closed=True, fc=HIDDEN_FILL, ec=HIDDEN_COLOUR, lw=1.5,
                                 ls=(0, (3, 1.5)), zorder=6))
            if m[1:].any():
                ax.plot(xy[a, m, 0], xy[a, m, 1], color=HIDDEN_COLOUR, lw=1.1, ls=(0, (3, 2)), alpha=0.9, zorder=6)
    sample_label = None
    if sample_method in view.samples:
        sx, sm = view.samples[sample_method]
        segs = [sx[k, sm[k]] for k in range(len(sx)) if sm[k].sum() >= 2]
        if segs:
            ax.add_collection(LineCollection(segs, colors=SAMPLE_COLOUR, linewidths=0.6, alpha=0.35, zorder=7))
        starts = np.array([sx[k, sm[k]][0] for k in range(len(sx)) if sm[k].any()]).reshape(-1, 2)
        ax.scatter(starts[:, 0], starts[:, 1], s=5, color=SAMPLE_COLOUR, edgecolors="none", alpha=0.8, zorder=7)
        total = view.samples_total.get(sample_method, len(sx))
        sample_label = f"{sample_method} samples ({len(sx)} of {total} shown)" if legend_costs else \
            f"{sample_method} samples"
    ego = box_corners(np.zeros(2), 0.0, ego_size_m[0], ego_size_m[1])
    ax.add_patch(Polygon(ego, closed=True, fc="white", ec=EGO_COLOUR, lw=1.6, zorder=9))
    ax.plot([0.1 * ego_size_m[1], 0.5 * ego_size_m[1]], [0, 0], color=EGO_COLOUR, lw=1.6, zorder=9)
    styles = plan_style(list(view.plans))
    plan_handles = []
    for i, (name, p) in enumerate(view.plans.items()):
        colour, ls = styles[name]
        ax.plot(p[:, 0], p[:, 1], color=colour, ls=ls, lw=2.6 - 0.3 * min(i, 4), zorder=10 + i,
                solid_capstyle="round", dash_capstyle="round")
        ax.plot(p[-1, 0], p[-1, 1], marker="o", ms=4, color=colour, zorder=10 + i)
        label, cost = name, view.hindsight.get(name)
        if legend_costs and cost is not None:
            label += f": {cost:.2f}"
            same = next((o for o in list(view.plans)[:i] if np.allclose(view.plans[o][:, :2], p[:, :2], atol=1e-6)),
                        None)
            if same is not None:
                label += f" (same plan as {same})"
        plan_handles.append(Line2D([], [], color=colour, ls=ls, lw=2.4, label=label))
    if view.goal is not None:
        ax.plot(view.goal[0], view.goal[1], marker="*", color="gold", mec="k", ms=13, ls="none", zorder=20)
    bar = AnchoredSizeBar(ax.transData, 10.0, "10 m", loc="lower left", pad=0.4, borderpad=0.6, sep=3,
                          frameon=True, size_vertical=0.6, color="k", fontproperties={"size": 8})
    bar.patch.set_alpha(0.85)
    ax.add_artist(bar)
    ax.set_xlim(grid.x_min, grid.x_max)
    ax.set_ylim(grid.y_min, grid.y_max)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, ego frame at t)", fontsize=8)
    ax.set_ylabel("y (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    handles = []
    for colour, label in ROAD_STYLE.values():
        if label in layers and label not in [h.get_label() for h in handles]:
            handles.append(Patch(fc=colour, ec="#999999", lw=0.5, label=label))
    handles += [
        Patch(fc=HIDDEN_RGBA, ec=HIDDEN_EDGE, lw=0.6, label="hidden space (obs_ogm = occluded)"),
        Patch(fc="white", ec=EGO_COLOUR, lw=1.6, label="ego (at t)"),
        Patch(fc=VISIBLE_COLOUR, ec="#0f2f60", label="visible agent + true future"),
        Patch(fc=HIDDEN_FILL, ec=HIDDEN_COLOUR, ls="--", lw=1.5, label="hidden agent (truth) + true future"),
    ]
    if sample_label:
        handles.append(Line2D([], [], color=SAMPLE_COLOUR, lw=0.8, alpha=0.6, marker=".", ms=6, label=sample_label))
    if view.goal is not None:
        handles.append(Line2D([], [], marker="*", color="gold", mec="k", ms=11, ls="none",
                              label="goal (true ego state at t+5 s)"))
    return {"handles": handles, "plan_handles": plan_handles, "road_layers": layers, "fused_image": fused_image,
            "scale_bar": bar}


def _fused_colourbar(fig: Any, cax: Any,
                     label: str = "M_ego P(occupied), hidden cells\n(0: cleared by drivers, 0.5: no evidence)") -> None:
    """A colour bar of :func:`fused_rgba`'s colours and opacities (over white)."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import ListedColormap, Normalize

    p = np.linspace(0, 1, 256)
    cmap = ListedColormap(fused_rgba(p[None], np.full((1, 256), 2))[0])
    cb = fig.colorbar(ScalarMappable(Normalize(0, 1), cmap), cax=cax)
    cb.set_label(label, fontsize=7)
    cb.ax.tick_params(labelsize=7)


def frame_size_px(dpi: int) -> tuple[int, int]:
    """(width, height) in pixels of a single-frame figure at ``dpi``."""
    return round(FRAME_FIGSIZE_IN[0] * dpi), round(FRAME_FIGSIZE_IN[1] * dpi)


def strip_size_px(panels: int, dpi: int) -> tuple[int, int]:
    """(width, height) in pixels of a strip of ``panels`` frames at ``dpi``."""
    return round((panels * STRIP_PANEL_IN + STRIP_LEGEND_IN) * dpi), round(STRIP_HEIGHT_IN * dpi)


def frame_figure(view: FrameView, grid: GridSpec, dpi: int = 100, ego_size_m: tuple[float, float] = (1.73, 4.084),
                 sample_method: str = SAMPLE_METHOD) -> tuple[Any, Any, dict[str, Any]]:
    """A single-frame figure of :func:`frame_size_px` pixels: (figure, map axes, :func:`draw_view`'s dict)."""
    plt = _plt()
    w_in, h_in = FRAME_FIGSIZE_IN
    fig = plt.figure(figsize=FRAME_FIGSIZE_IN, dpi=dpi)
    side = 0.86 * h_in  # the map is a square of this many inches
    ax = fig.add_axes((0.07, 0.075, side / w_in, side / h_in))
    info = draw_view(ax, view, grid, ego_size_m, sample_method)
    ax.set_title(view.title + ("" if view.goal is not None else "\nno plans: the ego future is incomplete"),
                 fontsize=9)
    x0 = 0.07 + side / w_in + 0.035
    top = 0.935
    if info["fused_image"] is not None:
        _fused_colourbar(fig, fig.add_axes((x0, top - 0.24, 0.018, 0.24)))
        top -= 0.31
    fig.legend(handles=info["handles"], loc="upper left", bbox_to_anchor=(x0 - 0.01, top), fontsize=7,
               frameon=False, borderaxespad=0.0, handlelength=2.6)
    if info["plan_handles"]:
        fig.legend(handles=info["plan_handles"], loc="lower left", bbox_to_anchor=(x0 - 0.01, 0.075), fontsize=7,
                   frameon=False, borderaxespad=0.0, handlelength=2.6, title="chosen plans: hindsight cost",
                   title_fontsize=7, alignment="left")
    return fig, ax, info


def _atomic_save(path: Path, save) -> Path:
    """Calls ``save(tmp)`` for a temporary sibling of ``path``, then renames it to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        save(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_frame_png(path: str | Path, view: FrameView, grid: GridSpec, dpi: int = 100,
                    ego_size_m: tuple[float, float] = (1.73, 4.084)) -> Path:
    """One frame as a PNG of :func:`frame_size_px` pixels (written atomically)."""
    plt = _plt()
    fig, _, _ = frame_figure(view, grid, dpi, ego_size_m)
    try:
        return _atomic_save(Path(path), lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))
    finally:
        plt.close(fig)


def write_strip_png(path: str | Path, views: Sequence[FrameView], grid: GridSpec, dpi: int = 100,
                    ego_size_m: tuple[float, float] = (1.73, 4.084)) -> Path:
    """Frames side by side (time left to right) with one legend, :func:`strip_size_px` pixels (atomic)."""
    if not views:
        raise ValueError("a strip needs at least one frame")
    plt = _plt()
    n = len(views)
    w_in = n * STRIP_PANEL_IN + STRIP_LEGEND_IN
    fig = plt.figure(figsize=(w_in, STRIP_HEIGHT_IN), dpi=dpi)
    side = min(STRIP_PANEL_IN - 0.55, STRIP_HEIGHT_IN - 1.15)
    handles: dict[str, Any] = {}
    plan_handles: dict[str, Any] = {}
    fused = False
    for k, v in enumerate(views):
        ax = fig.add_axes(((0.5 + k * STRIP_PANEL_IN) / w_in, 0.55 / STRIP_HEIGHT_IN, side / w_in,
                           side / STRIP_HEIGHT_IN))
        info = draw_view(ax, v, grid, ego_size_m, legend_costs=False)
        costs = ", ".join(f"{m}: {c:.2f}" for m, c in v.hindsight.items() if m in ("Oracle", "Occlusion agnostic",
                                                                                   SAMPLE_METHOD))
        ax.set_title(f"frame {v.frame} ({v.time_s:.1f} s)\n" + (f"hindsight {costs}" if costs else "no plans"),
                     fontsize=7)
        for h in info["handles"]:
            handles.setdefault(h.get_label(), h)
        for h in info["plan_handles"]:
            plan_handles.setdefault(h.get_label(), h)
        fused |= info["fused_image"] is not None
    fig.suptitle(f"{views[0].scene_name}: {n} keyframes", fontsize=10)
    x0 = (0.5 + n * STRIP_PANEL_IN - 0.2) / w_in
    top = 0.93
    if fused:
        _fused_colourbar(fig, fig.add_axes((x0 + 0.01, top - 0.2, 0.15 / w_in, 0.2)), "M_ego\nP(occupied)")
        top -= 0.25
    road = [h for lab, h in handles.items() if lab in {v[1] for v in ROAD_STYLE.values()}]
    rest = [h for lab, h in handles.items() if lab not in {v[1] for v in ROAD_STYLE.values()}]
    fig.legend(handles=road + rest + list(plan_handles.values()), loc="upper left", bbox_to_anchor=(x0, top),
               fontsize=6.5, frameon=False, borderaxespad=0.0)
    try:
        return _atomic_save(Path(path), lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))
    finally:
        plt.close(fig)


def write_gif(path: str | Path, views: Sequence[FrameView], grid: GridSpec, dpi: int = 60, fps: float = 2.0,
              ego_size_m: tuple[float, float] = (1.73, 4.084)) -> Path:
    """The frames as an animated GIF (one figure of :func:`frame_size_px` pixels per frame, looping; atomic).

    ``fps`` frames per second (2: the keyframe rate, real time). Frames are quantised to an
    adaptive palette each (Pillow).
    """
    if not views:
        raise ValueError("an animation needs at least one frame")
    from PIL import Image

    plt = _plt()
    images = []
    for v in views:
        fig, _, _ = frame_figure(v, grid, dpi, ego_size_m)
        try:
            fig.canvas.draw()
            rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]
            images.append(Image.fromarray(rgb).convert("P", palette=Image.Palette.ADAPTIVE, colors=255))
        finally:
            plt.close(fig)

    def save(tmp: Path) -> None:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps),
                       loop=0)

    return _atomic_save(Path(path), save)
