"""The cache schema (version 2): every array declared once.

Writer (`build.py`), `bivo fuse` (`fused/`), reader (`reader.py`), checker (`verify.py`) and the
public page `docs/cache-format.md` all derive from the table `ARRAYS` below, so the format has
one definition. Each group is one index space (a "table"): its arrays all lead with that
group's dimension (`scenes` -> `scene`, `frames` -> `frame`, ...; `fused`, added later by
`bivo fuse`, has one row per frame). Arrays whose values are row numbers of another group say
so in `points_into`; that column also decides the offset the builder adds when it
concatenates scenes.

Conventions used in the descriptions:
- "ego frame at t": metres, x forward along the ego heading, y to the left, origin at the
  ego (LIDAR_TOP keyframe pose) at the frame's time; yaw in radians, counter-clockwise from +x.
- "world": the nuScenes map frame (metres, radians).
- Grids: row 0 is y_max, col 0 is x_min; cell centre x = x_min + (col + 0.5) * res,
  y = y_max - (row + 0.5) * res; root attrs `ego_grid`/`driver_grid` give the 3x3 affine
  `cell_to_frame` taking (row, col, 1) to (x, y, 1).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from bivo.data.grid import GridSpec

SCHEMA_VERSION = 2

#: What changed since each older version (for the error that refuses an old cache).
SCHEMA_HISTORY: dict[int, str] = {
    1: "dims past/future are now past_step/future_step; drivers/past holds x_{t-T:t} (dim driver_step); "
    "parked vehicles are no driver samples; new agents/parked, scenes/bivo_split and coordinate arrays",
}

#: Field names of the state vector F, in order (root attr `state_fields`).
STATE_FIELDS: tuple[str, ...] = ("x", "y", "yaw", "vx", "vy", "ax", "ay")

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

#: Root attrs that hold the row count of each group.
COUNT_ATTRS: dict[str, str] = {
    "scenes": "n_scenes",
    "frames": "n_frames",
    "instances": "n_instances",
    "agents": "n_agents",
    "occluded": "n_occluded",
    "drivers": "n_drivers",
}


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


@dataclass(frozen=True)
class ChunkPolicy:
    """Rows per chunk along the leading dimension: the largest power of two whose raw chunk
    stays within `target_bytes`, clamped to [min_rows, max_rows] and to the array length.

    Powers of two make every chunk length of a group divide the largest one, so a reader
    that takes blocks aligned to the largest chunk is chunk-aligned for every array.
    """

    name: str
    target_bytes: int
    min_rows: int
    max_rows: int
    why: str

    def rows(self, row_bytes: int, n_rows: int) -> int:
        """Rows per chunk for rows of `row_bytes` raw bytes in an array of `n_rows` rows."""
        fit = max(1, self.target_bytes // max(1, row_bytes))
        rows = 1 << (fit.bit_length() - 1)
        rows = min(max(rows, self.min_rows), self.max_rows)
        # No chunk longer than the array: a short array is one (small) chunk.
        cap = 1 << max(0, n_rows - 1).bit_length()
        return max(1, min(rows, cap))


MIB = 1 << 20

CHUNK_POLICIES: dict[str, ChunkPolicy] = {
    "grid": ChunkPolicy(
        "grid",
        MIB,
        8,
        64,
        "per-frame rasters and lane sets: 8-64 consecutive frames (~0.4-1.5 MiB raw); a training "
        "block of 64 frames decodes one chunk per array, and a chunk spans 1-2 scenes",
    ),
    "table": ChunkPolicy(
        "table",
        MIB,
        1024,
        65536,
        "flat tables and per-frame scalars: 1k-64k rows (~1 MiB raw); the rows of a block of "
        "frames are contiguous, so a block reads one or two chunks; driver grids get ~1k rows",
    ),
    "fuse_block": ChunkPolicy(
        "fuse_block",
        MIB,
        64,
        64,
        "`fused/`: blocks of 64 frames, the unit `bivo fuse` computes, writes whole and resumes from "
        "(every chunk is 64 rows, the last one padded)",
    ),
}

#: Raw bytes assumed per string element when sizing chunks (tokens are 32 hex characters).
STRING_ROW_BYTES = 40


@dataclass(frozen=True)
class ArraySpec:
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
    def path(self) -> str:
        return f"{self.group}/{self.name}"

    @property
    def is_str(self) -> bool:
        return self.dtype == "str"

    @property
    def np_dtype(self) -> np.dtype:
        """The in-memory numpy dtype (object for strings, as zarr returns them)."""
        return np.dtype(object) if self.is_str else np.dtype(self.dtype)

    @property
    def is_csr_bound(self) -> bool:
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


def count_attr(group: str) -> str:
    """The root attr that holds the row count of `group` (a later group's rows are those of its dimension's group)."""
    if group in COUNT_ATTRS:
        return COUNT_ATTRS[group]
    dim = ROW_DIMS[group]
    return COUNT_ATTRS[next(g for g, d in GROUP_DIMS.items() if d == dim)]


@dataclass(frozen=True)
class CoordSpec:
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

    @property
    def path(self) -> str:
        return f"{self.group}/{self.name}"

    @property
    def is_str(self) -> bool:
        return self.dtype == "str"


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

#: Root attrs the caller of `build_cache` provides.
CALLER_ATTRS: tuple[str, ...] = (
    "source",
    "ego_grid",
    "driver_grid",
    "road_channels",
    "state_fields",
    "category_names",
    "dt_s",
    "past_steps",
    "future_steps",
    "driver_steps",
)

#: Root attrs the builder writes itself (a caller must not set them).
BUILDER_ATTRS: tuple[str, ...] = (
    "schema_version",
    "config",
    "config_hash",
    "complete",
    *COUNT_ATTRS.values(),
)


def sizes_from_attrs(attrs: Mapping) -> dict[str, int]:
    """Sizes of the data-dependent dims as the root attrs declare them."""
    return {
        "past_step": int(attrs["past_steps"]),
        "future_step": int(attrs["future_steps"]),
        "driver_step": int(attrs["driver_steps"]),
        "field": len(attrs["state_fields"]),
        "row": int(attrs["ego_grid"]["shape"][0]),
        "col": int(attrs["ego_grid"]["shape"][1]),
        "channel": len(attrs["road_channels"]),
        "driver_row": int(attrs["driver_grid"]["shape"][0]),
        "driver_col": int(attrs["driver_grid"]["shape"][1]),
    }


# Sizes used only to show example chunk lengths in the docs (defaults of DESIGN.md; C, L, P
# are illustrative). Real chunk shapes are recorded in each array's zarr.json.
EXAMPLE_SIZES: dict[str, int] = {
    "past_step": 4,
    "future_step": 10,
    "driver_step": 5,
    "field": 7,
    "pose": 3,
    "extent": 2,
    "row": 80,
    "col": 80,
    "channel": 6,
    "lane": 32,
    "point": 20,
    "driver_row": 20,
    "driver_col": 30,
}
EXAMPLE_ROWS = 1 << 30


def markdown_table() -> str:
    """The schema as a Markdown table (pasted into docs/cache-format.md; a test keeps it in sync)."""
    lines = [
        "| array | dims | dtype | units | frame | meaning | codes / points into | chunk rows (example) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in ARRAYS:
        dtype = "string (vlen UTF-8)" if s.is_str else s.dtype
        ref = s.codes or (f"-> `{s.points_into}`" if s.points_into else "")
        if s.points_into and s.codes:
            ref = f"{s.codes}; -> `{s.points_into}`"
        rows = s.chunk_shape(EXAMPLE_SIZES, EXAMPLE_ROWS)[0]
        note = " (builder)" if s.builder_fills else ""
        lines.append(
            f"| `{s.path}`{note} | [{', '.join(s.dims)}] | {dtype} | {s.units} | {s.frame} | "
            f"{s.description} | {ref} | {rows} ({s.chunks}) |"
        )
    return "\n".join(lines)


def policies_table() -> str:
    """The chunk policies as a Markdown table."""
    lines = ["| policy | rows per chunk | used for, and why |", "|---|---|---|"]
    for p in CHUNK_POLICIES.values():
        rows = f"{p.min_rows}-{p.max_rows} (~{p.target_bytes // MIB} MiB raw)"
        if p.min_rows == p.max_rows:
            rows = str(p.min_rows)
        lines.append(f"| `{p.name}` | {rows} | {p.why} |")
    return "\n".join(lines)


def dims_table() -> str:
    """The dimensions as a Markdown table."""
    lines = ["| dim | size | meaning |", "|---|---|---|"]
    for d in DIMS.values():
        if d.size is not None:
            size = str(d.size)
        elif d.attr:
            size = f"attrs `{d.attr}`"
        elif d.name in GROUP_DIMS.values():
            size = "rows of the group"
        else:
            size = "from the data"
        lines.append(f"| `{d.name}` | {size} | {d.description} |")
    return "\n".join(lines)


def coords_table() -> str:
    """The coordinate arrays as a Markdown table."""
    lines = ["| array | dim | dtype | units | values |", "|---|---|---|---|---|"]
    for c in COORDS:
        dtype = "string (vlen UTF-8)" if c.is_str else c.dtype
        lines.append(f"| `{c.path}` | [{c.dim}] | {dtype} | {c.units} | {c.description} |")
    return "\n".join(lines)
