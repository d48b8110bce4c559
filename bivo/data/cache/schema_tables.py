"""The schema as the Markdown tables of docs/cache-format.md (a test keeps the page in sync)."""

from __future__ import annotations

from .arrays import ARRAYS
from .chunking import CHUNK_POLICIES, MIB
from .coords import COORDS
from .dims import DIMS, GROUP_DIMS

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
