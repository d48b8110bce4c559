"""The coordinate arrays: one-dimensional labels of a group's dims, written from the root attrs."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from bivo.data.grid import GridSpec

from .dims import StoredArrayName


@dataclass(frozen=True)
class CoordSpec(StoredArrayName):
    """A coordinate array: one-dimensional, written by the builder from the root attrs.

    It labels a dimension of its group for xarray: named like the dimension (`channel`,
    `field`, ...) it is an index (``ds.road.sel(channel="lane")``); `x`/`y` give the grid
    cells' centres in metres and are listed in the grid arrays' `coordinates` attribute.
    """

    group: str
    name: str
    dim: str
    dtype: str
    description: str
    units: str = ""


_POSE_NAMES = ("x", "y", "yaw")
_EXTENT_NAMES = ("width", "length")

COORDS: tuple[CoordSpec, ...] = (
    CoordSpec("frames", "channel", "channel", "str", "road channel names (attrs road_channels)"),
    CoordSpec("frames", "field", "field", "str", "state field names (attrs state_fields)"),
    CoordSpec("frames", "pose", "pose", "str", "pose components: x, y, yaw"),
    CoordSpec("frames", "x", "col", "float64", "x of the ego grid's cell centres, per column", units="m"),
    CoordSpec("frames", "y", "row", "float64", "y of the ego grid's cell centres, per row", units="m"),
    CoordSpec("agents", "field", "field", "str", "state field names (attrs state_fields)"),
    CoordSpec("agents", "extent", "extent", "str", "footprint components: width, length"),
    CoordSpec("drivers", "field", "field", "str", "state field names (attrs state_fields)"),
    CoordSpec("drivers", "pose", "pose", "str", "pose components: x, y, yaw"),
    CoordSpec("drivers", "x", "driver_col", "float64", "x of the driver grid's cell centres, per column",
              units="m"),
    CoordSpec("drivers", "y", "driver_row", "float64", "y of the driver grid's cell centres, per row", units="m"),
)
COORD_SPECS: dict[str, CoordSpec] = {c.path: c for c in COORDS}


def coordinate_values(attrs: Mapping) -> dict[str, np.ndarray]:
    """The values of every coordinate array, from the root attrs (path -> 1-D array)."""
    ego, drv = GridSpec.from_attrs(dict(attrs["ego_grid"])), GridSpec.from_attrs(dict(attrs["driver_grid"]))
    out: dict[str, np.ndarray] = {}
    for c in COORDS:
        if c.dim == "channel":
            v = list(attrs["road_channels"])
        elif c.dim == "field":
            v = list(attrs["state_fields"])
        elif c.dim == "pose":
            v = list(_POSE_NAMES)
        elif c.dim == "extent":
            v = list(_EXTENT_NAMES)
        else:
            grid = ego if c.group == "frames" else drv
            centres = grid.cell_centers()
            v = centres[0, :, 0] if c.name == "x" else centres[:, 0, 1]
        out[c.path] = np.array(v, dtype=object) if c.is_str else np.asarray(v, np.float64)
    return out
