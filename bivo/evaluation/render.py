"""Figures of cache frames, planned: :func:`frame_views` reads and plans frames (:class:`FrameView`),
:func:`draw_view` draws one with `bivo.plot`'s layers (the one frame-drawing function of every planned figure),
and :func:`write_frame_png`, :func:`write_strip_png`, :func:`write_gif` write files atomically (docs/rendering.md)."""

from __future__ import annotations

import csv
import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import torch

from bivo import plot as P
from bivo.data.grid import GridSpec
from bivo.evaluation.frames import collate
from bivo.evaluation.logged import LoggedScenes
from bivo.evaluation.methods import Method, SampledMethod
from bivo.evaluation.open_loop import ordered_methods, plan_and_score, subsample_samples
from bivo.plan.config import PlannerConfig
from bivo.plan.planner import Planner

#: The method whose samples are drawn (the first sampled method whose name starts with it).
SAMPLE_METHOD = "BiVO"
#: What a figure can draw (``layers=`` of :func:`draw_view`, ``--layers`` of bivo render).
LAYERS = P.FRAME_LAYERS
#: Single-frame figure: inches (width, height); the map is a square on the left.
FRAME_FIGSIZE_IN = (11.4, 8.0)
#: Strip figure: inches per panel, inches for the legend column, height.
STRIP_PANEL_IN, STRIP_LEGEND_IN, STRIP_HEIGHT_IN = 4.4, 3.2, 5.0
#: Pixels per inch of PNG figures and of GIF images (text at bivo.plot.FONT_PT is 11 px or more).
PNG_DPI, GIF_DPI = 100, 100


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
    after the start filter, at most ``max_plot_samples`` of ``samples_total[name]``;
    ``sample_token`` the nuScenes sample of the keyframe.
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
    sample_token: str = ""

    @property
    def title(self) -> str:
        """'scene-0014, keyframe 13/40 (6.0 s), frame row 772' and the sample token on a second line."""
        return P.frame_title(self.scene_name, self.frame_in_scene, self.scene_frames, self.frame, self.time_s,
                             self.sample_token or None)

    @property
    def short_title(self) -> str:
        """The title without the sample token (for the panels of a strip)."""
        return P.frame_title(self.scene_name, self.frame_in_scene, self.scene_frames, self.frame, self.time_s)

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

    Oracle and Occlusion agnostic are added when missing (:func:`bivo.evaluation.open_loop.ordered_methods`).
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
    tokens = cache.frames["sample_token"]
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
                goal=it["goal"] if full else None, sample_token=str(tokens[f]),
            )
        plannable = [f for f in wanted if views[f].goal is not None]
        for c0 in range(0, len(plannable), max(1, batch_size)):
            chunk = plannable[c0 : c0 + batch_size]
            batch = collate([items[f] for f in chunk], torch.float64, device)
            with torch.no_grad():
                for m in methods:
                    aset, res, hs = plan_and_score(planner, m, batch)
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
    """A frame worth a figure from ``plan_frames.csv`` (:func:`bivo.evaluation.report.write_frames_csv`).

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


def sample_key(view: FrameView, sample_method: str = SAMPLE_METHOD) -> str | None:
    """The method of ``view.samples`` drawn: ``sample_method``, else the first whose name starts with it."""
    if sample_method in view.samples:
        return sample_method
    return next((k for k in view.samples if k.startswith(sample_method)), None)


def draw_view(ax: Any, view: FrameView, grid: GridSpec, ego_size_m: tuple[float, float] = P.EGO_SIZE_M,
              sample_method: str = SAMPLE_METHOD, legend_costs: bool = True, layers: Collection[str] = LAYERS,
              plans: Collection[str] | None = None, title: str | None = None) -> dict[str, Any]:
    """Draw ``view`` into the axes ``ax`` (data coordinates = ego-frame metres) with :func:`bivo.plot.draw_frame`.

    ``layers``: which of :data:`LAYERS` to draw (the ego and the scale bar always are);
    ``plans``: the methods whose plans are drawn (None: all). Returns draw_frame's dict: the
    legend handles of the scene (``handles``) and of the plans (``plan_handles``, labelled with
    their hindsight costs when ``legend_costs``), the road layers drawn (``road_layers``), the
    M_ego image or None (``fused_image``) and the scale bar (``scale_bar``).
    """
    layers = set(layers)
    unknown = layers - set(LAYERS)
    if unknown:
        raise ValueError(f"unknown layers {sorted(unknown)}; known: {', '.join(LAYERS)}")
    key = sample_key(view, sample_method) if "samples" in layers else None
    sx = sm = None
    label = "samples"
    if key is not None:
        sx, sm = view.samples[key]
        total = view.samples_total.get(key, len(sx))
        label = f"{key} samples ({len(sx)} of {total} shown)" if legend_costs else f"{key} samples"
    shown = {n: p for n, p in view.plans.items() if plans is None or n in plans} if "plans" in layers else {}
    agents = "agents" in layers
    return P.draw_frame(
        ax, grid, road=view.road if "road" in layers else None, road_channels=view.road_channels,
        obs_ogm=view.obs_ogm if {"hidden", "fused"} & layers else None, hidden="hidden" in layers,
        fused=view.fused if "fused" in layers else None,
        agents_state=view.agents_state if agents else None, agents_size=view.agents_size,
        agents_visible=view.agents_visible, agents_xy=view.agents_xy, agents_mask=view.agents_mask,
        lanes=view.lanes if "lanes" in layers else None, lanes_mask=view.lanes_mask,
        samples_xy=sx, samples_mask=sm, samples_label=label,
        plans=shown, plan_costs=view.hindsight if legend_costs else None,
        goal=view.goal if "goal" in layers else None, ego_size_m=ego_size_m, title=title)


def frame_size_px(dpi: int) -> tuple[int, int]:
    """(width, height) in pixels of a single-frame figure at ``dpi``."""
    return round(FRAME_FIGSIZE_IN[0] * dpi), round(FRAME_FIGSIZE_IN[1] * dpi)


def strip_size_px(panels: int, dpi: int) -> tuple[int, int]:
    """(width, height) in pixels of a strip of ``panels`` frames at ``dpi``."""
    return round((panels * STRIP_PANEL_IN + STRIP_LEGEND_IN) * dpi), round(STRIP_HEIGHT_IN * dpi)


def frame_figure(view: FrameView, grid: GridSpec, dpi: int = PNG_DPI, ego_size_m: tuple[float, float] = P.EGO_SIZE_M,
                 sample_method: str = SAMPLE_METHOD, layers: Collection[str] = LAYERS,
                 plans: Collection[str] | None = None) -> tuple[Any, Any, dict[str, Any]]:
    """A single-frame figure of :func:`frame_size_px` pixels: (figure, map axes, :func:`draw_view`'s dict).

    The map is a square on the left, titled with the frame's id (:attr:`FrameView.title`); the
    M_ego colour bar (when drawn), the scene's legend and the plans' legend (hindsight costs)
    are in the column on its right.
    """
    w_in, h_in = FRAME_FIGSIZE_IN
    fig = P.plt().figure(figsize=FRAME_FIGSIZE_IN, dpi=dpi)
    side = 0.86 * h_in  # the map is a square of this many inches
    ax = fig.add_axes((0.07, 0.07, side / w_in, side / h_in))
    no_plans = view.goal is None and "plans" in set(layers)
    title = view.title + ("  (no plans: the ego future is incomplete)" if no_plans else "")
    info = draw_view(ax, view, grid, ego_size_m, sample_method, layers=layers, plans=plans, title=title)
    x0 = 0.07 + side / w_in + 0.035
    top = 0.93
    if info["fused_image"] is not None:
        P.fused_colourbar(fig, fig.add_axes((x0, top - 0.22, 0.018, 0.22)))
        top -= 0.29
    kw = {"fontsize": P.FONT_PT["legend"], "frameon": False, "borderaxespad": 0.0, "handlelength": 2.4}
    fig.legend(handles=info["handles"], loc="upper left", bbox_to_anchor=(x0 - 0.01, top), **kw)
    if info["plan_handles"]:
        fig.legend(handles=info["plan_handles"], loc="lower left", bbox_to_anchor=(x0 - 0.01, 0.07),
                   title="chosen plans: hindsight cost", title_fontsize=P.FONT_PT["legend"], alignment="left", **kw)
    return fig, ax, info


def write_frame_png(path: str | Path, view: FrameView, grid: GridSpec, dpi: int = PNG_DPI,
                    ego_size_m: tuple[float, float] = P.EGO_SIZE_M, layers: Collection[str] = LAYERS,
                    plans: Collection[str] | None = None) -> Path:
    """One frame as a PNG of :func:`frame_size_px` pixels (written atomically); ``layers`` / ``plans`` as draw_view."""
    fig, _, _ = frame_figure(view, grid, dpi, ego_size_m, layers=layers, plans=plans)
    return P.save_figure(fig, path, dpi)


def write_strip_png(path: str | Path, views: Sequence[FrameView], grid: GridSpec, dpi: int = PNG_DPI,
                    ego_size_m: tuple[float, float] = P.EGO_SIZE_M, layers: Collection[str] = LAYERS,
                    plans: Collection[str] | None = None) -> Path:
    """Frames side by side (time left to right) with one legend, :func:`strip_size_px` pixels (atomic).

    Each panel's title is its frame id (:attr:`FrameView.short_title`) and the hindsight costs
    of Oracle, Occlusion agnostic and BiVO.
    """
    if not views:
        raise ValueError("a strip needs at least one frame")
    n = len(views)
    w_in = n * STRIP_PANEL_IN + STRIP_LEGEND_IN
    fig = P.plt().figure(figsize=(w_in, STRIP_HEIGHT_IN), dpi=dpi)
    side = min(STRIP_PANEL_IN - 0.55, STRIP_HEIGHT_IN - 1.15)
    handles: dict[str, Any] = {}
    plan_handles: dict[str, Any] = {}
    fused = False
    for k, v in enumerate(views):
        ax = fig.add_axes(((0.5 + k * STRIP_PANEL_IN) / w_in, 0.5 / STRIP_HEIGHT_IN, side / w_in,
                           side / STRIP_HEIGHT_IN))
        info = draw_view(ax, v, grid, ego_size_m, legend_costs=False, layers=layers, plans=plans)
        costs = ", ".join(f"{m} {c:.2f}" for m, c in v.hindsight.items()
                          if m in ("Oracle", "Occlusion agnostic", SAMPLE_METHOD) and (plans is None or m in plans))
        ax.set_title(v.short_title + "\n" + (f"hindsight: {costs}" if costs else "no plans"),
                     fontsize=P.FONT_PT["tick"])
        if k:
            ax.set_ylabel("")
        for h in info["handles"]:
            handles.setdefault(h.get_label(), h)
        for h in info["plan_handles"]:
            plan_handles.setdefault(h.get_label(), h)
        fused |= info["fused_image"] is not None
    fig.suptitle(f"{views[0].scene_name}: {n} keyframes", fontsize=P.FONT_PT["title"])
    x0 = (0.5 + n * STRIP_PANEL_IN - 0.2) / w_in
    top = 0.9
    if fused:
        P.fused_colourbar(fig, fig.add_axes((x0 + 0.01, top - 0.2, 0.15 / w_in, 0.2)), "M_ego\nP(occupied)")
        top -= 0.25
    road = {lab for _, lab in P.ROAD_STYLE.values()}
    ordered = [h for lab, h in handles.items() if lab in road] + [h for lab, h in handles.items() if lab not in road]
    fig.legend(handles=ordered + list(plan_handles.values()), loc="upper left", bbox_to_anchor=(x0, top),
               fontsize=P.FONT_PT["legend"], frameon=False, borderaxespad=0.0)
    return P.save_figure(fig, path, dpi)


def gif_images(views: Sequence[FrameView], grid: GridSpec, dpi: int = GIF_DPI,
               ego_size_m: tuple[float, float] = P.EGO_SIZE_M, layers: Collection[str] = LAYERS,
               plans: Collection[str] | None = None) -> list[Any]:
    """One palette image (Pillow, mode P) per view: its :func:`frame_figure` at ``dpi``."""
    from PIL import Image

    plt = P.plt()
    images = []
    for v in views:
        fig, _, _ = frame_figure(v, grid, dpi, ego_size_m, layers=layers, plans=plans)
        try:
            fig.canvas.draw()
            rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]
            images.append(Image.fromarray(rgb).convert("P", palette=Image.Palette.ADAPTIVE, colors=255))
        finally:
            plt.close(fig)
    return images


def write_gif(path: str | Path, views: Sequence[FrameView], grid: GridSpec, dpi: int = GIF_DPI, fps: float = 2.0,
              ego_size_m: tuple[float, float] = P.EGO_SIZE_M, layers: Collection[str] = LAYERS,
              plans: Collection[str] | None = None) -> Path:
    """The frames as an animated GIF (one figure of :func:`frame_size_px` pixels per frame, looping; atomic).

    ``fps`` frames per second (2: the keyframe rate, real time). Frames are quantised to an
    adaptive palette each (Pillow).
    """
    if not views:
        raise ValueError("an animation needs at least one frame")
    images = gif_images(views, grid, dpi, ego_size_m, layers, plans)

    def save(f: BinaryIO) -> None:
        images[0].save(f, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps),
                       loop=0)

    return P.atomic_save(path, save)
