"""Every array of the cache, declared once (`ARRAYS`), and the lists derived from it.

Writer (`build.py`), `bivo fuse` (`fused/`), reader (`reader.py`), checker (`verify.py`) and
docs/cache-format.md all take the format from this table. Arrays whose values are row numbers
of another group say so in `points_into`, which also decides the offset the builder adds when
it concatenates scenes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .chunking import CHUNK_POLICIES, STRING_ROW_BYTES
from .dims import GROUP_DIMS, STATE_UNITS, StoredArrayName


@dataclass(frozen=True)
class ArraySpec(StoredArrayName):
    """One array of the cache.

    `dtype` is a numpy dtype string, or "str" for text (stored as Zarr v3 `string`,
    variable-length UTF-8). `points_into` names the group whose rows the values index
    (values are row numbers, or CSR bounds when the name ends in `_start`/`_stop`).
    `allowed` lists the only legal values of a code array. `builder_fills` marks arrays the
    builder computes itself; a per-scene function may leave them out. `index` marks the arrays
    besides those with `points_into` that `bivo cache verify` reads whole for its index checks.
    """

    group: str
    name: str
    dims: tuple[str, ...]
    dtype: str
    chunks: str
    description: str
    units: str = ""
    frame: str = ""
    points_into: str | None = None
    codes: str = ""
    allowed: tuple[int, ...] | None = None
    builder_fills: bool = False
    index: bool = False
    coordinates: str = ""  # names of this group's coordinate arrays along its grid dims (xarray/CF)

    @property
    def np_dtype(self) -> np.dtype:
        """The in-memory numpy dtype (object for strings, as zarr returns them)."""
        return np.dtype(object) if self.is_str else np.dtype(self.dtype)

    @property
    def is_csr_bound(self) -> bool:
        """A CSR bound: row numbers of another group, named `*_start` or `*_stop`."""
        return self.points_into is not None and self.name.endswith(("_start", "_stop"))

    @property
    def in_index_checks(self) -> bool:
        """Read whole by `bivo cache verify`'s index checks: row numbers of another group, or marked `index`."""
        return self.points_into is not None or self.index

    def row_bytes(self, sizes: Mapping[str, int]) -> int:
        """Raw bytes of one leading-dimension row, given the sizes of the other dims."""
        n = 1
        for d in self.dims[1:]:
            n *= sizes[d]
        return n * (STRING_ROW_BYTES if self.is_str else self.np_dtype.itemsize)

    def chunk_shape(self, sizes: Mapping[str, int], n_rows: int) -> tuple[int, ...]:
        """Chunk shape: whole rows (full extent on every other dim), policy rows along dim 0."""
        rows = CHUNK_POLICIES[self.chunks].rows(self.row_bytes(sizes), n_rows)
        return (rows, *(max(1, sizes[d]) for d in self.dims[1:]))

    def zarr_attributes(self) -> dict[str, str]:
        """Per-array Zarr attributes, so that the store describes itself without bivo."""
        out = {"description": self.description}
        for key in ("units", "frame", "codes", "points_into", "coordinates"):
            value = getattr(self, key)
            if value:
                out[key] = value
        return out


def _a(
    group: str, name: str, dims: tuple[str, ...], dtype: str, chunks: str, description: str, **kw
) -> ArraySpec:
    return ArraySpec(group, name, dims, dtype, chunks, description, **kw)


_S = ("scene",)
_F = ("frame",)
_A = ("agent",)
_D = ("driver",)
# Frames named in `frame` ("ego frame at t", "world", "ego grid", ...) and the grids' row/col
# conventions are defined in docs/cache-format.md (Frames and units, Grids).
_EGO_T = "ego frame at t"
_DRV = "driver frame at t"

ARRAYS: tuple[ArraySpec, ...] = (
    # scenes
    _a("scenes", "name", _S, "str", "table", "nuScenes scene name, e.g. scene-0061"),
    _a("scenes", "token", _S, "str", "table", "nuScenes scene token"),
    _a("scenes", "map_name", _S, "str", "table", "map location, e.g. singapore-onenorth"),
    _a("scenes", "split", _S, "str", "table", "split the scene belongs to (train, val, mini_train, ...)"),
    _a("scenes", "log_token", _S, "str", "table", "nuScenes log token"),
    _a(
        "scenes",
        "bivo_split",
        _S,
        "str",
        "table",
        "bivo's set of the scene: train, val, test (the val/test halves of nuScenes val, "
        "bivo.data.splits 'official' policy), or empty (unused, e.g. nuScenes test)",
        builder_fills=True,
    ),
    _a(
        "scenes",
        "frame_start",
        _S,
        "int64",
        "table",
        "first frame row of the scene (CSR start)",
        points_into="frames",
        builder_fills=True,
    ),
    _a(
        "scenes",
        "frame_stop",
        _S,
        "int64",
        "table",
        "one past the last frame row of the scene (CSR stop)",
        points_into="frames",
        builder_fills=True,
    ),
    # frames
    _a("frames", "sample_token", _F, "str", "table", "nuScenes sample (keyframe) token"),
    _a(
        "frames",
        "scene",
        _F,
        "int32",
        "table",
        "scene row of the frame",
        points_into="scenes",
        builder_fills=True,
    ),
    _a(
        "frames",
        "timestamp_us",
        _F,
        "int64",
        "table",
        "sample timestamp, Unix epoch (nuScenes clock)",
        units="us",
        index=True,
    ),
    _a(
        "frames",
        "ego_pose",
        ("frame", "pose"),
        "float64",
        "table",
        "ego pose (LIDAR_TOP keyframe pose): x, y, yaw",
        units="m, m, rad",
        frame="world",
    ),
    _a(
        "frames",
        "ego_past",
        ("frame", "past_step", "field"),
        "float32",
        "table",
        "ego past states",
        units=STATE_UNITS,
        frame=_EGO_T,
    ),
    _a("frames", "ego_past_mask", ("frame", "past_step"), "bool", "table", "true where ego_past is valid"),
    _a(
        "frames",
        "ego_future",
        ("frame", "future_step", "field"),
        "float32",
        "table",
        "ego future states",
        units=STATE_UNITS,
        frame=_EGO_T,
    ),
    _a("frames", "ego_future_mask", ("frame", "future_step"), "bool", "table", "true where ego_future is valid"),
    _a(
        "frames",
        "obs_ogm",
        ("frame", "row", "col"),
        "uint8",
        "grid",
        "occupancy seen from the ego by line of sight (2 reads as probability 0.5)",
        frame="ego grid",
        codes="0 free, 1 occupied, 2 occluded",
        allowed=(0, 1, 2),
        coordinates="y x",
    ),
    _a(
        "frames",
        "gt_ogm",
        ("frame", "row", "col"),
        "uint8",
        "grid",
        "true occupancy of all agents",
        frame="ego grid",
        codes="0 free, 1 occupied",
        allowed=(0, 1),
        coordinates="y x",
    ),
    _a(
        "frames",
        "road",
        ("frame", "channel", "row", "col"),
        "uint8",
        "grid",
        "map layers rasterized in the ego grid, channel names in attrs road_channels",
        frame="ego grid",
        codes="0 absent, >0 present",
        coordinates="y x",
    ),
    _a(
        "frames",
        "lanes",
        ("frame", "lane", "point", "pose"),
        "float32",
        "grid",
        "nearby lane centrelines: x, y, yaw per point",
        units="m, m, rad",
        frame=_EGO_T,
    ),
    _a("frames", "lanes_mask", ("frame", "lane", "point"), "bool", "grid", "true where lanes is valid"),
    _a(
        "frames",
        "agent_start",
        _F,
        "int64",
        "table",
        "first agents row of the frame (CSR start)",
        points_into="agents",
    ),
    _a(
        "frames",
        "agent_stop",
        _F,
        "int64",
        "table",
        "one past the last agents row of the frame",
        points_into="agents",
    ),
    _a(
        "frames",
        "occluded_start",
        _F,
        "int64",
        "table",
        "first occluded row of the frame (CSR start)",
        points_into="occluded",
    ),
    _a(
        "frames",
        "occluded_stop",
        _F,
        "int64",
        "table",
        "one past the last occluded row of the frame",
        points_into="occluded",
    ),
    _a(
        "frames",
        "driver_start",
        _F,
        "int64",
        "table",
        "first drivers row of the frame (CSR start)",
        points_into="drivers",
    ),
    _a(
        "frames",
        "driver_stop",
        _F,
        "int64",
        "table",
        "one past the last drivers row of the frame",
        points_into="drivers",
    ),
    # instances
    _a("instances", "token", ("instance",), "str", "table", "nuScenes instance token", index=True),
    _a(
        "instances",
        "category_name",
        ("instance",),
        "str",
        "table",
        "nuScenes category name, e.g. vehicle.car",
    ),
    # agents
    _a("agents", "frame", _A, "int64", "table", "frame row of the agent", points_into="frames"),
    _a("agents", "instance", _A, "int64", "table", "instance row of the agent", points_into="instances"),
    _a("agents", "category", _A, "uint8", "table", "category code", codes="index into attrs category_names",
       index=True),
    _a("agents", "size", ("agent", "extent"), "float32", "table", "footprint width, length", units="m"),
    _a(
        "agents",
        "state",
        ("agent", "field"),
        "float32",
        "table",
        "state at t",
        units=STATE_UNITS,
        frame=_EGO_T,
    ),
    _a(
        "agents",
        "past",
        ("agent", "past_step", "field"),
        "float32",
        "table",
        "past states",
        units=STATE_UNITS,
        frame=_EGO_T,
    ),
    _a("agents", "past_mask", ("agent", "past_step"), "bool", "table", "true where past is valid"),
    _a(
        "agents",
        "future",
        ("agent", "future_step", "field"),
        "float32",
        "table",
        "future states",
        units=STATE_UNITS,
        frame=_EGO_T,
    ),
    _a("agents", "future_mask", ("agent", "future_step"), "bool", "table", "true where future is valid"),
    _a("agents", "visible", _A, "bool", "table", "agent seen from the ego (line of sight)"),
    _a("agents", "occluded", _A, "bool", "table", "agent hidden from the ego (line of sight)", index=True),
    _a(
        "agents",
        "parked",
        _A,
        "bool",
        "table",
        "a parked vehicle: its track stays within parked_max_motion_m and off the lane layer (no driver sample)",
    ),
    # occluded
    _a(
        "occluded",
        "agent",
        ("occluded",),
        "int64",
        "table",
        "agents row whose trajectory starts in occluded space",
        points_into="agents",
    ),
    # drivers
    _a("drivers", "agent", _D, "int64", "table", "agents row of the driver", points_into="agents"),
    _a("drivers", "frame", _D, "int64", "table", "frame row of the sample", points_into="frames"),
    _a(
        "drivers",
        "pose_in_ego",
        ("driver", "pose"),
        "float32",
        "table",
        "driver pose x, y, yaw",
        units="m, m, rad",
        frame=_EGO_T,
    ),
    _a(
        "drivers",
        "past",
        ("driver", "driver_step", "field"),
        "float32",
        "table",
        "driver states x_{t-T:t}: driver_steps - 1 keyframes before t, then the state at t, oldest first",
        units=STATE_UNITS,
        frame=_DRV,
    ),
    _a("drivers", "past_mask", ("driver", "driver_step"), "bool", "table", "true where past is valid"),
    _a(
        "drivers",
        "gt_ogm",
        ("driver", "driver_row", "driver_col"),
        "uint8",
        "table",
        "true occupancy ahead of the driver",
        frame="driver grid",
        codes="0 free, 1 occupied",
        allowed=(0, 1),
        coordinates="y x",
    ),
    # fused (bivo fuse)
    _a(
        "fused",
        "ego_ogm",
        ("frame", "row", "col"),
        "float32",
        "fuse_block",
        "M_ego: P(occupied) of each ego-grid cell, the DriverSensor outputs fused with Dempster-Shafer "
        "(0.5: no evidence); the group's attrs name the checkpoint and the fusion settings",
        frame="ego grid",
    ),
)

SPECS: dict[str, ArraySpec] = {s.path: s for s in ARRAYS}
#: The arrays `bivo preprocess` builds (the groups of `GROUP_DIMS`), in schema order.
BUILT_ARRAYS: tuple[ArraySpec, ...] = tuple(s for s in ARRAYS if s.group in GROUP_DIMS)
#: The arrays of the `fused` group (`bivo fuse`).
FUSED_ARRAYS: tuple[ArraySpec, ...] = tuple(s for s in ARRAYS if s.group == "fused")
#: The CSR bounds (`_start` / `_stop` arrays), which the reader loads once for its row helpers.
CSR_BOUNDS: tuple[str, ...] = tuple(s.path for s in ARRAYS if s.is_csr_bound)
#: The arrays `bivo cache verify` reads whole for its index checks (`verify.index_faults`).
INDEX_ARRAYS: tuple[str, ...] = tuple(s.path for s in ARRAYS if s.in_index_checks)

