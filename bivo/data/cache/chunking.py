"""Chunk policies: how many rows of an array go in one chunk along its leading dimension."""

from __future__ import annotations

from dataclasses import dataclass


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
