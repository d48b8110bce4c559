"""bivo's figure style: colours, line styles, labels, font sizes, frame titles, pyplot.

Road layers in the devkit's map colours blended towards white (`ROAD_STYLE`), the colours of
hidden space, visible and hidden agents, the ego, samples and plans (`PLAN_STYLE`, `plan_style`),
the legend labels, `FONT_PT`, `frame_title` (a frame's id for a panel title) and `plt` (pyplot
with the Agg backend, imported when called).
"""

from __future__ import annotations

from collections.abc import Sequence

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
