"""The cache's groups, the dimension each one's rows index, and every named dimension.

A group is one index space (a "table"): its arrays all lead with that group's dimension
(`scenes` -> `scene`, `frames` -> `frame`, ...). The state vector's fields name the `field` dim.
"""

from __future__ import annotations

from dataclasses import dataclass

from bivo.data.geometry import STATE_FIELDS  # field names of the state vector F (root attr `state_fields`)

#: Units of the state fields, in the same order.
STATE_UNITS = "m, m, rad, m/s, m/s, m/s^2, m/s^2"

#: Group name -> the dimension its rows index (its "index space"): the groups `bivo preprocess` writes.
GROUP_DIMS: dict[str, str] = {
    "scenes": "scene",
    "frames": "frame",
    "instances": "instance",
    "agents": "agent",
    "occluded": "occluded",
    "drivers": "driver",
}

#: Groups another command adds to a finished cache (optional: a cache without them is whole) -> the
#: dimension their rows index.
LATER_GROUPS: dict[str, str] = {"fused": "frame"}  # bivo fuse: M_ego

#: Every group of the schema -> the dimension its rows index.
ROW_DIMS: dict[str, str] = {**GROUP_DIMS, **LATER_GROUPS}


@dataclass(frozen=True)
class Dim:
    """A named array dimension.

    `size` is fixed by the schema, or None when it is taken from the data (and must then be
    the same in every scene); `attr` names the root attribute that records it.
    """

    name: str
    description: str
    size: int | None = None
    attr: str = ""


DIMS: dict[str, Dim] = {
    d.name: d
    for d in [
        Dim("scene", "one row per scene (index space of `scenes`)"),
        Dim("frame", "one row per keyframe, in scene order then time order"),
        Dim("instance", "one row per nuScenes instance"),
        Dim("agent", "one row per annotated agent per frame"),
        Dim("occluded", "one row per occluded-start trajectory"),
        Dim("driver", "one row per DriverSensor sample"),
        Dim("past_step", "past time steps Tp before t, dt_s apart, oldest first", attr="past_steps"),
        Dim("future_step", "future time steps Tf after t, dt_s apart, nearest first", attr="future_steps"),
        Dim("driver_step", "DriverSensor input steps: driver_steps - 1 before t, then t, oldest first",
            attr="driver_steps"),
        Dim("field", "state fields " + ", ".join(STATE_FIELDS), size=len(STATE_FIELDS), attr="state_fields"),
        Dim("pose", "x, y, yaw", size=3),
        Dim("extent", "width, length", size=2),
        Dim("row", "ego grid rows H (row 0 = y_max)", attr="ego_grid.shape[0]"),
        Dim("col", "ego grid columns W (col 0 = x_min)", attr="ego_grid.shape[1]"),
        Dim("channel", "road channels C", attr="road_channels"),
        Dim("lane", "lane slots L"),
        Dim("point", "points per lane P"),
        Dim("driver_row", "driver grid rows (row 0 = y_max)", attr="driver_grid.shape[0]"),
        Dim("driver_col", "driver grid columns (col 0 = x_min)", attr="driver_grid.shape[1]"),
    ]
}


class StoredArrayName:
    """What an array's and a coordinate's spec share: its path in the store and whether it is
    text (the spec dataclasses have ``group``, ``name`` and ``dtype`` fields)."""

    group: str
    name: str
    dtype: str

    @property
    def path(self) -> str:
        """"group/name", the array's path in the store."""
        return f"{self.group}/{self.name}"

    @property
    def is_str(self) -> bool:
        """Text, stored as Zarr v3 `string`."""
        return self.dtype == "str"
