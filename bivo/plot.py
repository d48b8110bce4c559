"""Drawing one keyframe in bivo's figure style: road layers, hidden space, M_ego, agents, ego.

`draw_frame(ax, ...)` draws arrays in the **ego frame at t** (metres, +x along the ego
heading, +y to the left) into matplotlib axes; `draw_item(item, ds)` draws an item of
`bivo.data.datasets.FrameDataset` with it, and `item_figure` makes a whole figure of one item.
Colours: road layers after the devkit's map colours (`ROAD_STYLE`), hidden space shaded,
visible agents blue, hidden agents (truth) red dashed, the ego a white box with a black edge.
matplotlib is imported when something is drawn (Agg backend), not at import time.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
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
#: How far the devkit's colours are blended towards white, so that the hidden-space shade, M_ego
#: and the agents stay readable on top (0 = the devkit's colours as they are).
ROAD_LIGHTEN = 0.55


def _lighten(colour: str, f: float) -> str:
    rgb = [int(colour[i : i + 2], 16) for i in (1, 3, 5)]
    return "#" + "".join(f"{round(c + (255 - c) * f):02x}" for c in rgb)


#: (fill colour, legend label) of each road channel drawn, in painting order.
ROAD_STYLE: dict[str, tuple[str, str]] = {
    name: (_lighten(DEVKIT_MAP_COLOURS[name], ROAD_LIGHTEN), label) for name, label in ROAD_LABELS.items()
}
HIDDEN_RGBA = (0.22, 0.25, 0.36, 0.45)  # shade of obs_ogm == 2 cells
HIDDEN_EDGE = "#2b2f45"
VISIBLE_COLOUR = "#1f5fbf"
VISIBLE_EDGE = "#0f2f60"
HIDDEN_COLOUR = "#d0202a"
HIDDEN_FILL = (0.82, 0.13, 0.16, 0.22)  # inside a hidden agent's dashed outline
EGO_COLOUR = "#000000"
SAMPLE_COLOUR = "#1b9e77"
FUSED_CMAP = "Purples"
#: Ego footprint (width, length, m): the nuScenes ego (Renault Zoe).
EGO_SIZE_M = (1.73, 4.084)


def plt():
    """matplotlib.pyplot with the Agg backend (no screen needed)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as pyplot

    return pyplot


def road_rgb(road: np.ndarray, channels: Sequence[str]) -> tuple[np.ndarray, list[str]]:
    """The road raster [C, H, W] as an RGB image [H, W, 3] (white off-road) and the labels drawn."""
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


def draw_frame(ax: Any, grid: GridSpec, road: np.ndarray | None = None, road_channels: Sequence[str] = (),
               obs_ogm: np.ndarray | None = None, fused: np.ndarray | None = None,
               agents_state: np.ndarray | None = None, agents_size: np.ndarray | None = None,
               agents_visible: np.ndarray | None = None, agents_xy: np.ndarray | None = None,
               agents_mask: np.ndarray | None = None, lanes: np.ndarray | None = None,
               lanes_mask: np.ndarray | None = None, samples_xy: np.ndarray | None = None,
               samples_mask: np.ndarray | None = None, ego_size_m: tuple[float, float] = EGO_SIZE_M,
               title: str | None = None) -> dict[str, Any]:
    """Draw one frame's layers into `ax` (data coordinates = ego-frame metres); every layer optional.

    `road` [C, H, W] with `road_channels`; `obs_ogm` [H, W] codes (0 free, 1 occupied, 2
    occluded); `fused` [H, W] M_ego; agents: `agents_state` [N, >=3] (x, y, yaw), `agents_size`
    [N, 2] (width, length), `agents_visible` [N] bool, `agents_xy` [N, T, 2] with `agents_mask`
    [N, T] (their positions from t on); `lanes` [L, P, >=2] with `lanes_mask` [L, P]; samples
    `samples_xy` [S, T, 2] with `samples_mask` [S, T]. Returns the legend handles (`handles`),
    the road labels drawn (`road_layers`) and the M_ego image or None (`fused_image`).
    """
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    extent = (grid.x_min, grid.x_max, grid.y_min, grid.y_max)
    layers: list[str] = []
    handles: list[Any] = []
    if road is not None:
        img, layers = road_rgb(np.asarray(road), road_channels)
        ax.imshow(img, extent=extent, origin="upper", interpolation="nearest", zorder=0)
        handles += [Patch(fc=c, ec="#999999", lw=0.5, label=lab) for c, lab in ROAD_STYLE.values() if lab in layers]
    if lanes is not None:
        lm = np.ones(np.shape(lanes)[:2], bool) if lanes_mask is None else np.asarray(lanes_mask, bool)
        for line, ok in zip(np.asarray(lanes), lm, strict=True):
            if ok.sum() >= 2:
                ax.plot(line[ok, 0], line[ok, 1], color="#ffffff", lw=0.8, ls=(0, (2, 2)), zorder=1)
    if obs_ogm is not None:
        ax.imshow(hidden_rgba(obs_ogm), extent=extent, origin="upper", interpolation="nearest", zorder=2)
        ax.add_collection(LineCollection(hidden_outline(obs_ogm, grid), colors=HIDDEN_EDGE, linewidths=0.6,
                                         zorder=3.5))
        handles.append(Patch(fc=HIDDEN_RGBA, ec=HIDDEN_EDGE, lw=0.6, label="hidden space (obs_ogm = occluded)"))
    fused_image = None
    if fused is not None and obs_ogm is not None:
        fused_image = ax.imshow(fused_rgba(fused, obs_ogm), extent=extent, origin="upper", interpolation="nearest",
                                zorder=3)
    if agents_state is not None and len(agents_state):
        _draw_agents(ax, np.asarray(agents_state), np.asarray(agents_size),
                     np.ones(len(agents_state), bool) if agents_visible is None else np.asarray(agents_visible, bool),
                     agents_xy, agents_mask)
        handles += [Patch(fc=VISIBLE_COLOUR, ec=VISIBLE_EDGE, label="visible agent + true future"),
                    Patch(fc=HIDDEN_FILL, ec=HIDDEN_COLOUR, ls="--", lw=1.5,
                          label="hidden agent (truth) + true future")]
    if samples_xy is not None and len(samples_xy):
        sx = np.asarray(samples_xy)
        sm = np.ones(sx.shape[:2], bool) if samples_mask is None else np.asarray(samples_mask, bool)
        segs = [sx[k, sm[k]] for k in range(len(sx)) if sm[k].sum() >= 2]
        ax.add_collection(LineCollection(segs, colors=SAMPLE_COLOUR, linewidths=0.6, alpha=0.35, zorder=7))
        starts = np.array([sx[k, sm[k]][0] for k in range(len(sx)) if sm[k].any()]).reshape(-1, 2)
        ax.scatter(starts[:, 0], starts[:, 1], s=5, color=SAMPLE_COLOUR, edgecolors="none", alpha=0.8, zorder=7)
        handles.append(Line2D([], [], color=SAMPLE_COLOUR, lw=0.8, alpha=0.6, marker=".", ms=6, label="samples"))
    ego = box_corners(np.zeros(2), 0.0, ego_size_m[0], ego_size_m[1])
    ax.add_patch(Polygon(ego, closed=True, fc="white", ec=EGO_COLOUR, lw=1.6, zorder=9))
    ax.plot([0.1 * ego_size_m[1], 0.5 * ego_size_m[1]], [0, 0], color=EGO_COLOUR, lw=1.6, zorder=9)
    handles.append(Patch(fc="white", ec=EGO_COLOUR, lw=1.6, label="ego (at t)"))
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
    if title:
        ax.set_title(title, fontsize=9)
    return {"handles": handles, "road_layers": layers, "fused_image": fused_image}


def _draw_agents(ax: Any, st: np.ndarray, size: np.ndarray, vis: np.ndarray, xy: np.ndarray | None,
                 mask: np.ndarray | None) -> None:
    from matplotlib.patches import Polygon

    for a in range(len(st)):
        corners = box_corners(st[a, :2], st[a, 2], size[a, 0], size[a, 1])
        path = None
        if xy is not None:
            m = np.ones(np.shape(xy)[1], bool) if mask is None else np.asarray(mask[a], bool)
            path = np.asarray(xy[a])[m] if m[1:].any() else None
        if vis[a]:
            ax.add_patch(Polygon(corners, closed=True, fc=VISIBLE_COLOUR, ec=VISIBLE_EDGE, lw=0.6, alpha=0.9, zorder=5))
            if path is not None:
                ax.plot(path[:, 0], path[:, 1], color=VISIBLE_COLOUR, lw=0.9, alpha=0.7, zorder=4)
        else:
            ax.add_patch(Polygon(corners, closed=True, fc=HIDDEN_FILL, ec=HIDDEN_COLOUR, lw=1.5, ls=(0, (3, 1.5)),
                                 zorder=6))
            if path is not None:
                ax.plot(path[:, 0], path[:, 1], color=HIDDEN_COLOUR, lw=1.1, ls=(0, (3, 2)), alpha=0.9, zorder=6)


def _np(x: Any) -> Any:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else x


def draw_item(item: Mapping[str, Any], grid: GridSpec, road_channels: Sequence[str], ax: Any = None,
              title: str | None = None) -> dict[str, Any]:
    """Draw a `FrameDataset` item (one frame, not a batch) with `draw_frame`; returns its dict.

    Uses whatever fields the item has: road, obs_ogm, m_ego, agents (boxes at t, true futures
    from t on), lanes. `grid` and `road_channels` come from the dataset (`ds.ego_grid`,
    `ds.road_channels`). The title defaults to the scene name and frame row when the item has ids.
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
    if title is None and "scene_name" in item and "frame" in item:
        title = f"{item['scene_name']}, frame {int(item['frame'])}"
    return draw_frame(ax, grid, road_channels=road_channels, title=title, **kw)


def item_figure(item: Mapping[str, Any], grid: GridSpec, road_channels: Sequence[str], dpi: int = 100) -> Any:
    """A figure (7.5 x 6 in) of one dataset item with its legend on the right; the caller saves and closes it."""
    fig = plt().figure(figsize=(7.5, 6.0), dpi=dpi)
    ax = fig.add_axes((0.08, 0.08, 0.6, 0.84))
    info = draw_item(item, grid, road_channels, ax=ax)
    fig.legend(handles=info["handles"], loc="upper left", bbox_to_anchor=(0.7, 0.92), fontsize=7, frameon=False)
    return fig
