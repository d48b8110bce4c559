"""The grids as images: the road raster in RGB, hidden space and M_ego in RGBA, hidden space's outline.

Grid row 0 is y_max and column 0 is x_min (ego frame at t, metres), as `bivo.data.grid.GridSpec`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from bivo.data.grid import GridSpec
from bivo.data.occlusion import OCCLUDED
from bivo.plot.style import FUSED_CMAP, HIDDEN_RGBA, ROAD_STYLE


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
    """[H, W, 4]: `HIDDEN_RGBA` on cells with obs_ogm == OCCLUDED, transparent elsewhere."""
    out = np.zeros((*np.shape(obs_ogm), 4))
    out[np.asarray(obs_ogm) == OCCLUDED] = HIDDEN_RGBA
    return out


def hidden_outline(obs_ogm: np.ndarray, grid: GridSpec) -> list[np.ndarray]:
    """Segments [2, 2] (ego-frame metres) along the cell edges between hidden and other cells."""
    hid = np.asarray(obs_ogm) == OCCLUDED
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
    out[..., 3] = np.where(np.asarray(obs_ogm) == OCCLUDED, max_alpha * p, 0.0)
    return out
