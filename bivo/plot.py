"""bivo's figure style and the layers of a frame figure, drawn into matplotlib axes.

Everything is in the **ego frame at t** (metres, +x along the ego heading, +y to the left;
grids row 0 = y_max, column 0 = x_min). The one home of the frame-drawing layers used by
`bivo render`, `bivo evaluate plan` and `bivo evaluate driver-sensor`:

- style: road layers in the devkit's map colours (`ROAD_STYLE`), hidden space (obs_ogm == 2)
  shaded and outlined, M_ego in purple over it, visible agents blue, hidden agents (truth)
  red dashed, occupied cells in the same two colours, the ego a white box with a black edge
  and a heading tick, samples thin green, plans by method (`PLAN_STYLE`), the goal a gold
  star, a 10 m scale bar, frame ids in every panel's title (`frame_title`), `FONT_PT` sizes;
- layers: `draw_road`, `draw_lanes`, `draw_hidden`, `draw_fused`, `draw_occupied`,
  `draw_agents`, `draw_samples`, `draw_plans`, `draw_goal`, `draw_ego`, `add_scale_bar`,
  `frame_axes`, composed by `draw_frame`; `fused_colourbar`; `save_figure` writes atomically;
- dataset items: `draw_item` (an item of `bivo.data.datasets.FrameDataset`), `item_figure`.

matplotlib is imported when something is drawn (Agg backend), not at import time; this module
imports only numpy, matplotlib and `bivo.data.geometry` / `bivo.data.grid` (`bivo.plan` uses it).
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bivo.data.geometry import box_corners
from bivo.data.grid import GridSpec

#: nuscenes-devkit's map colours (NuScenesMapExplorer's default `color_map`), by layer.
DEVKIT_MAP_COLOURS: dict[str, str] = {
    "drivable_area": "#a6cee3", "road_segment": "#1f78b4", "road_block": "#b2df8a", "lane": "#33a02c",
    "ped_crossing": "#fb9a99", "walkway": "#e31a1c", "stop_line": "#fdbf6f", "carpark_area": "#ff7f00",
    "road_divider": "#cab2d6", "lane_divider": "#6a3d9a", "traffic_light": "#7e772e",
}
#: Road channels drawn, in painting order, with their legend labels (other channels are not drawn).
ROAD_LABELS: dict[str, str] = {
    "drivable_area": "drivable area", "carpark_area": "car park", "walkway": "walkway", "lane": "lane",
    "ped_crossing": "pedestrian crossing", "road_divider": "road divider", "lane_divider": "lane divider",
    "stop_line": "stop line",
}
#: How far each devkit colour is blended towards white, so that the hidden-space shade, M_ego and
#: the agents stay readable on top (0 = the devkit's colour). Area layers are pale; the small
#: ones (crossings, stop lines) keep more of their colour, so that the walkway (devkit red) and
#: the crossing (devkit pink) differ in strength, and the lane divider (devkit dark purple, a
#: wide band in the raster) does not cover the lanes.
ROAD_LIGHTEN: dict[str, float] = {
    "drivable_area": 0.6, "carpark_area": 0.7, "walkway": 0.8, "lane": 0.7, "ped_crossing": 0.25,
    "road_divider": 0.35, "lane_divider": 0.55, "stop_line": 0.15,
}


def _lighten(colour: str, f: float) -> str:
    rgb = [int(colour[i : i + 2], 16) for i in (1, 3, 5)]
    return "#" + "".join(f"{round(c + (255 - c) * f):02x}" for c in rgb)


#: (fill colour, legend label) of each road channel drawn, in painting order.
ROAD_STYLE: dict[str, tuple[str, str]] = {
    name: (_lighten(DEVKIT_MAP_COLOURS[name], ROAD_LIGHTEN[name]), label) for name, label in ROAD_LABELS.items()
}
HIDDEN_RGBA = (0.16, 0.18, 0.28, 0.28)  # shade of obs_ogm == 2 cells (the road shows through)
HIDDEN_EDGE = "#3a3f5c"  # their outline, along the cell edges
VISIBLE_COLOUR = "#1f5fbf"
VISIBLE_EDGE = "#0f2f60"
HIDDEN_COLOUR = "#d0202a"
HIDDEN_FILL = (0.82, 0.13, 0.16, 0.25)  # inside a hidden agent's dashed outline
EGO_COLOUR = "#000000"
SAMPLE_COLOUR = "#1b9e77"
FUSED_CMAP = "Purples"
GOAL_COLOUR = "gold"
#: Ego footprint (width, length, m): the nuScenes ego (Renault Zoe).
EGO_SIZE_M = (1.73, 4.084)
#: Plan colours and line styles by method name (other methods cycle through EXTRA_COLOURS).
PLAN_STYLE: dict[str, tuple[str, str]] = {
    "Oracle": ("#000000", "-"),
    "Occlusion agnostic": ("#8a8a8a", "--"),
    "BiVO": ("#1b9e77", "-"),
    "Trajectory CVAE": ("#d95f02", "-."),
    "DriverSensor": ("#a6761d", ":"),
}
EXTRA_COLOURS = ("#e7298a", "#66a61e", "#e6ab02", "#7570b3")
#: The layers of a frame figure that can be chosen (the ego and the scale bar are always drawn).
FRAME_LAYERS = ("road", "lanes", "hidden", "fused", "agents", "samples", "plans", "goal")
#: Font sizes (points) of frame figures: titles, axis labels, ticks, legends. At 100 dpi (the
#: default of every frame figure, GIFs included) the smallest, 8 pt, is 11 px.
FONT_PT = {"title": 10, "label": 9, "tick": 8, "legend": 8}
HIDDEN_SPACE_LABEL = "hidden space (not in the ego's line of sight)"
HIDDEN_AGENT_LABEL = "hidden agent (truth) + true future"
VISIBLE_AGENT_LABEL = "visible agent + true future"
EGO_LABEL = "ego at t"
OCCUPIED_VISIBLE_LABEL = "occupied, in line of sight"
OCCUPIED_HIDDEN_LABEL = "occupied, hidden (truth)"


def plt():
    """matplotlib.pyplot with the Agg backend (no screen needed)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as pyplot

    return pyplot


def plan_style(names: Sequence[str]) -> dict[str, tuple[str, str]]:
    """Colour and line style of each method's plan (`PLAN_STYLE`, else the next of `EXTRA_COLOURS`)."""
    out, k = {}, 0
    for n in names:
        if n in PLAN_STYLE:
            out[n] = PLAN_STYLE[n]
        else:
            out[n] = (EXTRA_COLOURS[k % len(EXTRA_COLOURS)], "-")
            k += 1
    return out


def frame_title(scene_name: str, keyframe: int | None = None, keyframes: int | None = None,
                frame_row: int | None = None, time_s: float | None = None, sample_token: str | None = None) -> str:
    """A frame's id for a panel title: 'scene-0014, keyframe 13/40 (6.0 s), frame row 772'.

    `keyframe` is 0-based (shown 1-based, "of `keyframes`"); `frame_row` the cache's global
    frame row; `time_s` seconds since the scene's first keyframe; a `sample_token` (the
    nuScenes sample) goes on a second line. Missing parts are left out.
    """
    parts = [str(scene_name)]
    if keyframe is not None:
        k = f"keyframe {keyframe + 1}" + (f"/{keyframes}" if keyframes is not None else "")
        parts.append(k + (f" ({time_s:.1f} s)" if time_s is not None else ""))
    if frame_row is not None:
        parts.append(f"frame row {frame_row}")
    out = ", ".join(parts)
    return out + (f"\nsample {sample_token}" if sample_token else "")


# --------------------------------------------------------------------------------------------
# Images of the grids


def road_rgb(road: np.ndarray, channels: Sequence[str]) -> tuple[np.ndarray, list[str]]:
    """The road raster [C, H, W] as an RGB image [H, W, 3] (white off-road) and the labels drawn, in order."""
    from matplotlib.colors import to_rgb

    h, w = road.shape[-2:]
    img = np.ones((h, w, 3))
    drawn: list[str] = []
    channels = list(channels)
    for name, (colour, label) in ROAD_STYLE.items():
        if name not in channels:
            continue
        m = np.asarray(road[channels.index(name)]) > 0
        if m.any():
            img[m] = to_rgb(colour)
            drawn.append(label)
    return img, drawn


def hidden_rgba(obs_ogm: np.ndarray) -> np.ndarray:
    """[H, W, 4]: `HIDDEN_RGBA` on cells with obs_ogm == 2 (occluded), transparent elsewhere."""
    out = np.zeros((*np.shape(obs_ogm), 4))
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
    """[H, W, 4]: M_ego on the hidden cells, colour `FUSED_CMAP`(p) and opacity `max_alpha * p`.

    p = P(occupied): cells the drivers' evidence clears (p near 0) stay transparent, showing the
    hidden-space shade; "no evidence" (0.5) is half strength; occupied evidence is the darkest.
    """
    import matplotlib

    p = np.clip(np.asarray(fused, np.float64), 0.0, 1.0)
    out = matplotlib.colormaps[FUSED_CMAP](0.25 + 0.75 * p)
    out[..., 3] = np.where(np.asarray(obs_ogm) == 2, max_alpha * p, 0.0)
    return out


# --------------------------------------------------------------------------------------------
# Layers


def _extent(grid: GridSpec) -> tuple[float, float, float, float]:
    return (grid.x_min, grid.x_max, grid.y_min, grid.y_max)


def draw_road(ax: Any, grid: GridSpec, road: np.ndarray, channels: Sequence[str]) -> list[Any]:
    """The road raster [C, H, W] (`road_rgb`); returns one legend patch per layer drawn."""
    from matplotlib.patches import Patch

    img, layers = road_rgb(np.asarray(road), channels)
    ax.imshow(img, extent=_extent(grid), origin="upper", interpolation="nearest", zorder=0)
    return [Patch(fc=c, ec="#999999", lw=0.5, label=lab) for c, lab in ROAD_STYLE.values() if lab in layers]


def draw_lanes(ax: Any, lanes: np.ndarray, lanes_mask: np.ndarray | None = None) -> None:
    """Lane centrelines [L, P, >=2] (metres) with their mask [L, P]: thin dotted white lines."""
    lanes = np.asarray(lanes)
    lm = np.ones(lanes.shape[:2], bool) if lanes_mask is None else np.asarray(lanes_mask, bool)
    for line, ok in zip(lanes, lm, strict=True):
        if ok.sum() >= 2:
            ax.plot(line[ok, 0], line[ok, 1], color="#ffffff", lw=0.9, ls=(0, (2, 2)), zorder=1)


def draw_hidden(ax: Any, grid: GridSpec, obs_ogm: np.ndarray) -> Any:
    """Hidden space: the obs_ogm == 2 cells shaded and outlined; returns its legend patch."""
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Patch

    ax.imshow(hidden_rgba(obs_ogm), extent=_extent(grid), origin="upper", interpolation="nearest", zorder=2)
    ax.add_collection(LineCollection(hidden_outline(obs_ogm, grid), colors=HIDDEN_EDGE, linewidths=0.5,
                                     alpha=0.8, zorder=3.5))
    return Patch(fc=HIDDEN_RGBA, ec=HIDDEN_EDGE, lw=0.5, label=HIDDEN_SPACE_LABEL)


def draw_fused(ax: Any, grid: GridSpec, fused: np.ndarray, obs_ogm: np.ndarray) -> Any:
    """M_ego over the hidden cells (`fused_rgba`); returns the image (for a colour bar)."""
    return ax.imshow(fused_rgba(fused, obs_ogm), extent=_extent(grid), origin="upper", interpolation="nearest",
                     zorder=3)


def draw_occupied(ax: Any, grid: GridSpec, occupied: np.ndarray, hidden: np.ndarray | None = None) -> list[Any]:
    """Occupied cells [H, W] bool: in line of sight blue, inside `hidden` [H, W] bool red (the agents' colours).

    Returns a legend patch per kind drawn.
    """
    from matplotlib.colors import to_rgba
    from matplotlib.patches import Patch

    occ = np.asarray(occupied, bool)
    hid = np.zeros_like(occ) if hidden is None else np.asarray(hidden, bool)
    img = np.zeros((*occ.shape, 4))
    img[occ & ~hid] = to_rgba(VISIBLE_COLOUR, 0.85)
    img[occ & hid] = to_rgba(HIDDEN_COLOUR, 0.85)
    ax.imshow(img, extent=_extent(grid), origin="upper", interpolation="nearest", zorder=4)
    handles = []
    if (occ & ~hid).any():
        handles.append(Patch(fc=to_rgba(VISIBLE_COLOUR, 0.85), label=OCCUPIED_VISIBLE_LABEL))
    if (occ & hid).any():
        handles.append(Patch(fc=to_rgba(HIDDEN_COLOUR, 0.85), label=OCCUPIED_HIDDEN_LABEL))
    return handles


def draw_agents(ax: Any, state: np.ndarray, size: np.ndarray, visible: np.ndarray | None = None,
                xy: np.ndarray | None = None, mask: np.ndarray | None = None) -> list[Any]:
    """Agent boxes at t and their true paths; returns legend patches for the kinds drawn.

    `state` [N, >=3] (x, y, yaw), `size` [N, 2] (width, length, m), `visible` [N] bool (default
    all visible), `xy` [N, T, 2] positions from t on with `mask` [N, T]. Visible agents are
    filled blue with a blue path; hidden ones (truth) a red dashed outline and a dashed path.
    """
    from matplotlib.patches import Patch, Polygon

    st, size = np.asarray(state), np.asarray(size)
    vis = np.ones(len(st), bool) if visible is None else np.asarray(visible, bool)
    for a in range(len(st)):
        corners = box_corners(st[a, :2], st[a, 2], size[a, 0], size[a, 1])
        path = None
        if xy is not None:
            m = np.ones(np.shape(xy)[1], bool) if mask is None else np.asarray(mask[a], bool)
            path = np.asarray(xy[a])[m] if m[1:].any() else None
        if vis[a]:
            ax.add_patch(Polygon(corners, closed=True, fc=VISIBLE_COLOUR, ec=VISIBLE_EDGE, lw=0.6, alpha=0.9,
                                 zorder=5))
            if path is not None:
                ax.plot(path[:, 0], path[:, 1], color=VISIBLE_COLOUR, lw=1.0, alpha=0.7, zorder=4)
        else:
            ax.add_patch(Polygon(corners, closed=True, fc=HIDDEN_FILL, ec=HIDDEN_COLOUR, lw=1.5, ls=(0, (3, 1.5)),
                                 zorder=6))
            if path is not None:
                ax.plot(path[:, 0], path[:, 1], color=HIDDEN_COLOUR, lw=1.2, ls=(0, (3, 2)), alpha=0.9, zorder=6)
    handles = []
    if vis.any():
        handles.append(Patch(fc=VISIBLE_COLOUR, ec=VISIBLE_EDGE, label=VISIBLE_AGENT_LABEL))
    if (~vis).any():
        handles.append(Patch(fc=HIDDEN_FILL, ec=HIDDEN_COLOUR, ls="--", lw=1.5, label=HIDDEN_AGENT_LABEL))
    return handles


def draw_samples(ax: Any, xy: np.ndarray, mask: np.ndarray | None = None, colour: str = SAMPLE_COLOUR,
                 label: str = "samples") -> Any:
    """Sampled trajectories [S, T, 2] (mask [S, T]): thin lines, a dot at each start; returns the legend handle."""
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D

    sx = np.asarray(xy)
    sm = np.ones(sx.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    segs = [sx[k, sm[k]] for k in range(len(sx)) if sm[k].sum() >= 2]
    if segs:
        ax.add_collection(LineCollection(segs, colors=colour, linewidths=0.7, alpha=0.35, zorder=7))
    starts = np.array([sx[k, sm[k]][0] for k in range(len(sx)) if sm[k].any()]).reshape(-1, 2)
    ax.scatter(starts[:, 0], starts[:, 1], s=6, color=colour, edgecolors="none", alpha=0.8, zorder=7)
    return Line2D([], [], color=colour, lw=0.9, alpha=0.7, marker=".", ms=6, label=label)


def draw_plans(ax: Any, plans: Mapping[str, np.ndarray], costs: Mapping[str, float] | None = None) -> list[Any]:
    """Each method's plan [T, >=2] (t .. t+T), thick, in `plan_style`; returns legend handles.

    With `costs` (hindsight cost by method) the labels carry them, and a plan equal to an
    earlier one says so (both are drawn, the later one thinner and on top).
    """
    from matplotlib.lines import Line2D

    styles = plan_style(list(plans))
    handles = []
    for i, (name, p) in enumerate(plans.items()):
        p = np.asarray(p)
        colour, ls = styles[name]
        ax.plot(p[:, 0], p[:, 1], color=colour, ls=ls, lw=3.0 - 0.35 * min(i, 4), zorder=10 + i,
                solid_capstyle="round", dash_capstyle="round")
        ax.plot(p[-1, 0], p[-1, 1], marker="o", ms=4.5, color=colour, zorder=10 + i)
        label, cost = name, None if costs is None else costs.get(name)
        if cost is not None:
            label += f": {cost:.2f}"
            same = next((o for o in list(plans)[:i] if np.allclose(np.asarray(plans[o])[:, :2], p[:, :2], atol=1e-6)),
                        None)
            if same is not None:  # a long label breaks, to stay inside a legend column
                note = f"(same plan as {same})"
                label += ("\n" if len(label) + len(note) > 40 else " ") + note
        handles.append(Line2D([], [], color=colour, ls=ls, lw=2.6, label=label))
    return handles


def draw_goal(ax: Any, goal: np.ndarray, label: str = "goal (true ego state at t+5 s)") -> Any:
    """The planners' goal (x, y first), a gold star; returns the legend handle."""
    from matplotlib.lines import Line2D

    ax.plot(goal[0], goal[1], marker="*", color=GOAL_COLOUR, mec="k", ms=14, ls="none", zorder=20)
    return Line2D([], [], marker="*", color=GOAL_COLOUR, mec="k", ms=11, ls="none", label=label)


def draw_ego(ax: Any, ego_size_m: tuple[float, float] = EGO_SIZE_M) -> Any:
    """The ego's box at the origin (heading +x): white, black edge, a heading tick; returns its legend patch."""
    from matplotlib.patches import Patch, Polygon

    w, length = ego_size_m
    ax.add_patch(Polygon(box_corners(np.zeros(2), 0.0, w, length), closed=True, fc="white", ec=EGO_COLOUR, lw=1.6,
                         zorder=9))
    ax.plot([0.0, 0.5 * length], [0, 0], color=EGO_COLOUR, lw=1.6, zorder=9, solid_capstyle="butt")
    return Patch(fc="white", ec=EGO_COLOUR, lw=1.6, label=EGO_LABEL)


def add_scale_bar(ax: Any, metres: float = 10.0, loc: str = "lower left", size_pt: float | None = None) -> Any:
    """A `metres` scale bar in the axes' corner `loc`; returns the artist."""
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    bar = AnchoredSizeBar(ax.transData, metres, f"{metres:g} m", loc=loc, pad=0.3, borderpad=0.5, sep=2,
                          frameon=True, size_vertical=0.5, color="k",
                          fontproperties={"size": size_pt or FONT_PT["tick"]})
    bar.patch.set_alpha(0.8)
    bar.patch.set_edgecolor("none")
    ax.add_artist(bar)
    return bar


def frame_axes(ax: Any, grid: GridSpec, title: str | None = None, labels: bool = True) -> None:
    """The grid's extent, equal aspect, metre labels, the title (a frame id, by convention)."""
    ax.set_xlim(grid.x_min, grid.x_max)
    ax.set_ylim(grid.y_min, grid.y_max)
    ax.set_aspect("equal")
    if labels:
        ax.set_xlabel("x (m, ego frame at t)", fontsize=FONT_PT["label"])
        ax.set_ylabel("y (m)", fontsize=FONT_PT["label"])
    ax.tick_params(labelsize=FONT_PT["tick"])
    if title:
        ax.set_title(title, fontsize=FONT_PT["title"])


def fused_colourbar(fig: Any, cax: Any,
                    label: str = "M_ego P(occupied), hidden cells\n(0: cleared by drivers, 0.5: no evidence)") -> Any:
    """A colour bar of `fused_rgba`'s colours and opacities (over white) in the axes `cax`."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import ListedColormap, Normalize

    p = np.linspace(0, 1, 256)
    cmap = ListedColormap(fused_rgba(p[None], np.full((1, 256), 2))[0])
    cb = fig.colorbar(ScalarMappable(Normalize(0, 1), cmap), cax=cax)
    cb.set_label(label, fontsize=FONT_PT["legend"])
    cb.ax.tick_params(labelsize=FONT_PT["tick"])
    return cb


def draw_frame(ax: Any, grid: GridSpec, road: np.ndarray | None = None, road_channels: Sequence[str] = (),
               obs_ogm: np.ndarray | None = None, fused: np.ndarray | None = None,
               agents_state: np.ndarray | None = None, agents_size: np.ndarray | None = None,
               agents_visible: np.ndarray | None = None, agents_xy: np.ndarray | None = None,
               agents_mask: np.ndarray | None = None, lanes: np.ndarray | None = None,
               lanes_mask: np.ndarray | None = None, samples_xy: np.ndarray | None = None,
               samples_mask: np.ndarray | None = None, samples_label: str = "samples",
               plans: Mapping[str, np.ndarray] | None = None, plan_costs: Mapping[str, float] | None = None,
               goal: np.ndarray | None = None, ego_size_m: tuple[float, float] = EGO_SIZE_M,
               title: str | None = None, scale_bar: bool = True, labels: bool = True,
               hidden: bool = True) -> dict[str, Any]:
    """Draw one frame's layers into `ax` (data coordinates = ego-frame metres); every layer optional.

    `road` [C, H, W] with `road_channels`; `obs_ogm` [H, W] codes (0 free, 1 occupied, 2
    occluded), whose hidden space is shaded when `hidden`; `fused` [H, W] M_ego (drawn over the
    hidden cells of `obs_ogm`); agents:
    `agents_state` [N, >=3] (x, y, yaw), `agents_size` [N, 2] (width, length), `agents_visible`
    [N] bool, `agents_xy` [N, T, 2] with `agents_mask` [N, T] (their positions from t on); `lanes`
    [L, P, >=2] with `lanes_mask` [L, P]; samples `samples_xy` [S, T, 2] with `samples_mask`
    [S, T]; `plans` method -> states [T, >=2] with `plan_costs`; `goal` [>=2]. Returns the legend
    handles of the scene (`handles`) and of the plans (`plan_handles`), the road labels drawn
    (`road_layers`), the M_ego image or None (`fused_image`) and the scale bar or None (`scale_bar`).
    """
    handles: list[Any] = []
    layers: list[str] = []
    if road is not None:
        handles += draw_road(ax, grid, road, road_channels)
        layers = [h.get_label() for h in handles]
    if lanes is not None:
        draw_lanes(ax, lanes, lanes_mask)
    if obs_ogm is not None and hidden:
        handles.append(draw_hidden(ax, grid, obs_ogm))
    fused_image = draw_fused(ax, grid, fused, obs_ogm) if fused is not None and obs_ogm is not None else None
    handles.append(draw_ego(ax, ego_size_m))
    if agents_state is not None and len(agents_state):
        handles += draw_agents(ax, agents_state, agents_size, agents_visible, agents_xy, agents_mask)
    if samples_xy is not None and len(samples_xy):
        handles.append(draw_samples(ax, samples_xy, samples_mask, label=samples_label))
    plan_handles = draw_plans(ax, plans, plan_costs) if plans else []
    if goal is not None:
        handles.append(draw_goal(ax, goal))
    bar = add_scale_bar(ax) if scale_bar else None
    frame_axes(ax, grid, title, labels)
    return {"handles": handles, "plan_handles": plan_handles, "road_layers": layers, "fused_image": fused_image,
            "scale_bar": bar}


# --------------------------------------------------------------------------------------------
# Files


def atomic_save(path: str | Path, save: Callable[[Path], Any]) -> Path:
    """Calls `save(tmp)` for a temporary sibling of `path`, then renames it to `path` (no partial file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        save(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def save_figure(fig: Any, path: str | Path, dpi: int = 100, close: bool = True) -> Path:
    """`fig` as a PNG at `dpi` (fixed size: no tight bounding box), written atomically; closes it."""
    try:
        return atomic_save(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))
    finally:
        if close:
            plt().close(fig)


# --------------------------------------------------------------------------------------------
# Dataset items


def _np(x: Any) -> Any:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else x


def item_title(item: Mapping[str, Any]) -> str | None:
    """`frame_title` of an item with ids (scene name, frame row, sample token), else None."""
    if "scene_name" in item and "frame" in item:
        return frame_title(item["scene_name"], frame_row=int(item["frame"]), sample_token=item.get("sample_token"))
    return None


def draw_item(item: Mapping[str, Any], grid: GridSpec, road_channels: Sequence[str], ax: Any = None,
              title: str | None = None, **layers: Any) -> dict[str, Any]:
    """Draw a `FrameDataset` item (one frame, not a batch) with `draw_frame`; returns its dict.

    Uses whatever fields the item has: road, obs_ogm, m_ego, agents (boxes at t, true futures
    from t on), lanes. `grid` and `road_channels` come from the dataset (`ds.ego_grid`,
    `ds.road_channels`). The title defaults to the scene name and frame row when the item has ids;
    `layers` go to `draw_frame` (e.g. `fused=None` to leave M_ego out, `samples_xy=...`).
    """
    if ax is None:
        ax = plt().gca()
    kw: dict[str, Any] = {}
    for key in ("road", "obs_ogm", "lanes", "lanes_mask"):
        if key in item:
            kw[key] = _np(item[key])
    if "m_ego" in item:
        kw["fused"] = _np(item["m_ego"])
    if "agents_state" in item:
        st = _np(item["agents_state"])
        fut, fm = _np(item["agents_future"]), _np(item["agents_future_mask"])
        kw.update(agents_state=st, agents_size=_np(item["agents_size"]), agents_visible=_np(item["agents_visible"]),
                  agents_xy=np.concatenate([st[:, None, :2], fut[..., :2]], 1),
                  agents_mask=np.concatenate([np.ones((len(st), 1), bool), fm], 1))
    kw.update(layers)
    return draw_frame(ax, grid, road_channels=road_channels, title=title or item_title(item), **kw)


def item_figure(item: Mapping[str, Any], grid: GridSpec, road_channels: Sequence[str], dpi: int = 100,
                **layers: Any) -> Any:
    """A figure (9.6 x 6 in) of one dataset item, its legend on the right; the caller saves and closes it.

    `layers` go to `draw_frame` through `draw_item` (samples, plans with their costs, a goal...).
    """
    w_in, h_in = 9.6, 6.0
    fig = plt().figure(figsize=(w_in, h_in), dpi=dpi)
    side = 0.84 * h_in  # the map is a square of this many inches
    ax = fig.add_axes((0.07, 0.08, side / w_in, side / h_in))
    info = draw_item(item, grid, road_channels, ax=ax, **layers)
    x0, top = 0.07 + side / w_in + 0.05, 0.92
    if info["fused_image"] is not None:
        fused_colourbar(fig, fig.add_axes((x0, top - 0.2, 0.02, 0.2)), "M_ego P(occupied)")
        top -= 0.27
    fig.legend(handles=info["handles"] + info["plan_handles"], loc="upper left", bbox_to_anchor=(x0 - 0.01, top),
               fontsize=FONT_PT["legend"], frameon=False, borderaxespad=0.0)
    return fig
