"""Whole figures and their files: a dataset item's frame (`draw_item`, `item_figure`) and PNGs written atomically.

`draw_item` draws an item of `bivo.data.datasets.FrameDataset` with `draw_frame`;
`save_figure` writes a figure through `atomic_save` (a temporary sibling, then a rename).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from bivo.data.grid import GridSpec
from bivo.data.paths import atomic_file
from bivo.plot.layers import draw_frame, fused_colourbar
from bivo.plot.style import FONT_PT, frame_title, plt


def atomic_save(path: str | Path, save: Callable[[BinaryIO], Any]) -> Path:
    """Calls `save(f)` with a binary file open on a temporary sibling of `path`, which then
    replaces `path` with one rename (`bivo.data.paths.atomic_file`: no partial file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path, "wb") as f:
        save(f)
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
