"""bivo's figure style and the layers of a frame figure, drawn into matplotlib axes.

Everything is in the **ego frame at t** (metres, +x along the ego heading, +y to the left;
grids row 0 = y_max, column 0 = x_min). The one home of the frame-drawing layers used by
`bivo render`, `bivo evaluate plan` and `bivo evaluate driver-sensor`, in four modules, all
re-exported here (`from bivo.plot import draw_frame`):

- `style`: colours, labels and font sizes (`ROAD_STYLE`, `PLAN_STYLE`, `FONT_PT`, ...),
  `plan_style`, `frame_title`, `plt`;
- `images`: the grids as images (`road_rgb`, `hidden_rgba`, `hidden_outline`, `fused_rgba`);
- `layers`: `draw_road`, `draw_lanes`, `draw_hidden`, `draw_fused`, `draw_occupied`,
  `draw_agents`, `draw_samples`, `draw_plans`, `draw_goal`, `draw_ego`, `add_scale_bar`,
  `frame_axes`, `fused_colourbar`, composed by `draw_frame`;
- `figures`: dataset items (`draw_item`, `item_figure`) and files (`save_figure`, `atomic_save`).

matplotlib is imported when something is drawn (Agg backend), not at import time; this package
imports only numpy, matplotlib and `bivo.data.geometry` / `bivo.data.grid` (`bivo.plan` uses it).
"""

from bivo.plot.figures import atomic_save, draw_item, item_figure, item_title, save_figure
from bivo.plot.images import fused_rgba, hidden_outline, hidden_rgba, road_rgb
from bivo.plot.layers import (
    add_scale_bar,
    draw_agents,
    draw_ego,
    draw_frame,
    draw_fused,
    draw_goal,
    draw_hidden,
    draw_lanes,
    draw_occupied,
    draw_plans,
    draw_road,
    draw_samples,
    frame_axes,
    fused_colourbar,
)
from bivo.plot.style import (
    DEVKIT_MAP_COLOURS,
    EGO_COLOUR,
    EGO_LABEL,
    EGO_SIZE_M,
    EXTRA_COLOURS,
    FONT_PT,
    FRAME_LAYERS,
    FUSED_CMAP,
    GOAL_COLOUR,
    HIDDEN_AGENT_LABEL,
    HIDDEN_COLOUR,
    HIDDEN_EDGE,
    HIDDEN_FILL,
    HIDDEN_RGBA,
    HIDDEN_SPACE_LABEL,
    OCCUPIED_HIDDEN_LABEL,
    OCCUPIED_VISIBLE_LABEL,
    PLAN_STYLE,
    ROAD_LABELS,
    ROAD_LIGHTEN,
    ROAD_STYLE,
    SAMPLE_COLOUR,
    VISIBLE_AGENT_LABEL,
    VISIBLE_COLOUR,
    VISIBLE_EDGE,
    frame_title,
    plan_style,
    plt,
)

__all__ = [
    "DEVKIT_MAP_COLOURS", "EGO_COLOUR", "EGO_LABEL", "EGO_SIZE_M", "EXTRA_COLOURS", "FONT_PT", "FRAME_LAYERS",
    "FUSED_CMAP", "GOAL_COLOUR", "HIDDEN_AGENT_LABEL", "HIDDEN_COLOUR", "HIDDEN_EDGE", "HIDDEN_FILL", "HIDDEN_RGBA",
    "HIDDEN_SPACE_LABEL", "OCCUPIED_HIDDEN_LABEL", "OCCUPIED_VISIBLE_LABEL", "PLAN_STYLE", "ROAD_LABELS",
    "ROAD_LIGHTEN", "ROAD_STYLE", "SAMPLE_COLOUR", "VISIBLE_AGENT_LABEL", "VISIBLE_COLOUR", "VISIBLE_EDGE",
    "add_scale_bar", "atomic_save", "draw_agents", "draw_ego", "draw_frame", "draw_fused", "draw_goal", "draw_hidden",
    "draw_item", "draw_lanes", "draw_occupied", "draw_plans", "draw_road", "draw_samples", "frame_axes",
    "frame_title", "fused_colourbar", "fused_rgba", "hidden_outline", "hidden_rgba", "item_figure", "item_title",
    "plan_style", "plt", "road_rgb", "save_figure",
]
