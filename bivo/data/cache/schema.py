"""The cache schema (version 2): its version and the root attributes of a cache.

The declarations live beside it, one home each: groups and dims in `dims.py`, chunk policies
in `chunking.py`, every array in `arrays.py`, the coordinate arrays in `coords.py`, the
tables of docs/cache-format.md in `schema_tables.py`. Every name is importable from here.
"""

from __future__ import annotations

from collections.abc import Mapping

from .arrays import ARRAYS, BUILT_ARRAYS, CSR_BOUNDS, FUSED_ARRAYS, INDEX_ARRAYS, SPECS, ArraySpec
from .chunking import CHUNK_POLICIES, MIB, STRING_ROW_BYTES, ChunkPolicy
from .coords import COORD_SPECS, COORDS, CoordSpec, coordinate_values
from .dims import DIMS, GROUP_DIMS, LATER_GROUPS, ROW_DIMS, STATE_FIELDS, STATE_UNITS, Dim
from .schema_tables import EXAMPLE_ROWS, EXAMPLE_SIZES, coords_table, dims_table, markdown_table, policies_table

SCHEMA_VERSION = 2

#: What changed since each older version (for the error that refuses an old cache).
SCHEMA_HISTORY: dict[int, str] = {
    1: "dims past/future are now past_step/future_step; drivers/past holds x_{t-T:t} (dim driver_step); "
    "parked vehicles are no driver samples; new agents/parked, scenes/bivo_split and coordinate arrays",
}

#: Root attrs that hold the row count of each group.
COUNT_ATTRS: dict[str, str] = {
    "scenes": "n_scenes",
    "frames": "n_frames",
    "instances": "n_instances",
    "agents": "n_agents",
    "occluded": "n_occluded",
    "drivers": "n_drivers",
}


def count_attr(group: str) -> str:
    """The root attr that holds the row count of `group` (a later group's rows are those of its dimension's group)."""
    if group in COUNT_ATTRS:
        return COUNT_ATTRS[group]
    dim = ROW_DIMS[group]
    return COUNT_ATTRS[next(g for g, d in GROUP_DIMS.items() if d == dim)]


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


__all__ = [
    "ARRAYS",
    "BUILDER_ATTRS",
    "BUILT_ARRAYS",
    "CALLER_ATTRS",
    "CHUNK_POLICIES",
    "COORDS",
    "COORD_SPECS",
    "COUNT_ATTRS",
    "CSR_BOUNDS",
    "DIMS",
    "EXAMPLE_ROWS",
    "EXAMPLE_SIZES",
    "FUSED_ARRAYS",
    "GROUP_DIMS",
    "INDEX_ARRAYS",
    "LATER_GROUPS",
    "MIB",
    "ROW_DIMS",
    "SCHEMA_HISTORY",
    "SCHEMA_VERSION",
    "SPECS",
    "STATE_FIELDS",
    "STATE_UNITS",
    "STRING_ROW_BYTES",
    "ArraySpec",
    "ChunkPolicy",
    "CoordSpec",
    "Dim",
    "coordinate_values",
    "coords_table",
    "count_attr",
    "dims_table",
    "markdown_table",
    "policies_table",
    "sizes_from_attrs",
]
