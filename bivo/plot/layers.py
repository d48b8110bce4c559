"""The layers of a frame figure, each drawn into matplotlib axes, and `draw_frame`, which composes them.

Road, lanes, hidden space, M_ego, occupied cells, agents, samples, plans, the goal, the ego,
the scale bar, the axes (`frame_axes`) and M_ego's colour bar (`fused_colourbar`); each
returns the legend handles of what it drew.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from bivo.data.geometry import box_corners
from bivo.data.grid import GridSpec
from bivo.plot.images import fused_rgba, hidden_outline, hidden_rgba, road_rgb
from bivo.plot.style import (
    EGO_COLOUR,
    EGO_LABEL,
    EGO_SIZE_M,
    FONT_PT,
    GOAL_COLOUR,
    HIDDEN_AGENT_LABEL,
    HIDDEN_COLOUR,
    HIDDEN_EDGE,
    HIDDEN_FILL,
    HIDDEN_RGBA,
    HIDDEN_SPACE_LABEL,
    OCCUPIED_HIDDEN_LABEL,
    OCCUPIED_VISIBLE_LABEL,
    ROAD_STYLE,
    SAMPLE_COLOUR,
    VISIBLE_AGENT_LABEL,
    VISIBLE_COLOUR,
    VISIBLE_EDGE,
    plan_style,
)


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
