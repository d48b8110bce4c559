"""Rows of one cache group read in chunk-aligned blocks: the map-style dataset of the DataModules.

- `BlockSource` knows which arrays of a group to read, where its blocks begin (`bounds`),
  how to read blocks (`read_blocks`, all zarr reads issued at once), how to collate rows of
  blocks into a compact batch (stored dtypes) and how to `finish` one (final dtypes, on the
  batch's device). It holds a cache location, never an open array: each process opens the
  cache itself. `ArraySource` is the generic one (any group, any arrays).
- `BlockRows` is a map-style `Dataset` over chosen rows of a source. The DataLoader calls
  its `__getitems__` with a batch of indices (from `bivo.data.sampler.ChunkBlockSampler`):
  it reads the blocks the batch touches whole, keeps the last few decoded, and gathers.
"""

from __future__ import annotations

import asyncio
import os
from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import zarr
from torch.utils.data import Dataset, get_worker_info
from zarr.core.buffer import default_buffer_prototype
from zarr.core.sync import sync

from bivo.data.cache import Cache, open_cache
from bivo.errors import BivoError

Batch = dict[str, torch.Tensor]


@dataclass
class Block:
    """Rows of a group held in memory.

    `rows` maps names to arrays whose leading dimension is the row (it always has `row`, the
    global row numbers, int64). `shared` maps names to arrays that the rows point into
    through an index column of `rows` that the source defines (for example the grids of the
    frames of the rows, read once for all the rows of a frame).
    """

    rows: dict[str, np.ndarray]
    shared: dict[str, np.ndarray] = field(default_factory=dict)
    #: Arrays that blocks read together share: `rows[k]` is `whole[k][offset : offset + len]`.
    whole: dict[str, np.ndarray] = field(default_factory=dict)
    offset: int = 0

    def __len__(self) -> int:
        return len(self.rows["row"])


#: The rows of a batch, block by block: (block, positions in that block), concatenated in turn.
Parts = Sequence[tuple[Block, np.ndarray]]


def take(pieces: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """`concatenate([arr[idx] for arr, idx in pieces])`, written once into one output array
    (`np.take` into the output slice: several times faster than fancy indexing of
    multi-dimensional uint8 arrays, and no intermediate copies)."""
    if len(pieces) == 1:
        return pieces[0][0].take(pieces[0][1], axis=0, mode="clip")
    first = pieces[0][0]
    out = np.empty((sum(len(i) for _, i in pieces), *first.shape[1:]), first.dtype)
    s = 0
    for arr, idx in pieces:
        arr.take(idx, axis=0, out=out[s : s + len(idx)], mode="clip")  # "clip": unbuffered; idx are valid
        s += len(idx)
    return out


def _decodes_into(array: zarr.Array, out: np.ndarray) -> bool:
    """Whether zarr can decode `array`'s chunks straight into `out` (numbers, C-contiguous)."""
    return array.dtype.kind in "biufc" and out.flags.c_contiguous


def read_into(array: zarr.Array, start: int, stop: int, out: np.ndarray) -> None:
    """`out[:] = array[start:stop]`, decoded straight into `out` (no intermediate array)."""
    if _decodes_into(array, out):
        array.get_basic_selection(slice(start, stop), out=default_buffer_prototype().nd_buffer.from_numpy_array(out))
    else:  # strings and other object data: zarr returns a new array
        out[...] = array[start:stop]


async def _read_gathered(jobs: Sequence[tuple[zarr.Array, int, int, np.ndarray]]) -> None:
    prototype = default_buffer_prototype()
    results = await asyncio.gather(*(
        array.async_array.get_orthogonal_selection((slice(start, stop),), out=prototype.nd_buffer.from_numpy_array(out))
        for array, start, stop, out in jobs
    ), return_exceptions=True)  # every read finished before any error is raised
    for result in results:
        if isinstance(result, BaseException):
            raise result


def read_all(jobs: Sequence[tuple[zarr.Array, int, int, np.ndarray]]) -> None:
    """`read_into(array, start, stop, out)` for every job, issued together as one gathered
    coroutine on zarr's own event loop (`zarr.core.sync.sync`, what zarr's synchronous API
    runs on), so that zarr fetches and decodes the chunks of all of them concurrently.
    Returns when all are done (no read is left running when a DataLoader forks its workers).

    One gather rather than a thread per read: docs/models.md, "One gathered read per window"."""
    direct, other = [], []
    for job in jobs:
        (direct if _decodes_into(job[0], job[3]) else other).append(job)
    if direct:
        sync(_read_gathered(direct))
    for job in other:
        read_into(*job)


def aligned_bounds(n_rows: int, block_rows: int) -> np.ndarray:
    """Offsets of blocks of `block_rows` rows starting at multiples of it, last one short."""
    if block_rows < 1:
        raise ValueError(f"block_rows must be >= 1, got {block_rows}")
    return np.append(np.arange(0, n_rows, block_rows, dtype=np.int64), np.int64(n_rows))


def empty_like_on(x: torch.Tensor, shape: Sequence[int] | None = None,
                  dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """An uninitialised tensor on `x`'s device (pinned when `x` is pinned host memory)."""
    shape = tuple(x.shape if shape is None else shape)
    if x.device.type == "cpu":
        return torch.empty(shape, dtype=dtype, pin_memory=x.is_pinned())
    return torch.empty(shape, dtype=dtype, device=x.device)


def as_float32(x: torch.Tensor) -> torch.Tensor:
    """`x` as float32 on its device, in pinned memory when `x` is pinned (host->device copies stay async)."""
    if x.dtype == torch.float32:
        return x
    return empty_like_on(x).copy_(x)


def merged(parts: Parts, name: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """`take` pieces of array `name` of `parts`, consecutive parts whose blocks were read into
    one array (`Block.offset`) merged into one piece of that array."""
    pieces: list[tuple[np.ndarray, list[np.ndarray]]] = []
    for b, i in parts:
        arr, base = b.rows[name], b.whole.get(name)
        if base is not None and pieces and pieces[-1][0] is base:
            pieces[-1][1].append(i + b.offset)
        elif base is not None:
            pieces.append((base, [i + b.offset]))
        else:
            pieces.append((arr, [i]))
    return [(a, idx[0] if len(idx) == 1 else np.concatenate(idx)) for a, idx in pieces]


class BlockSource(ABC):
    """How to read one cache group in blocks; picklable, opens the cache lazily per process.

    Subclasses say where blocks begin (`bounds`), how to read row spans of blocks
    (`read_blocks`) and how to make a compact batch from rows of blocks (`collate`); `finish`
    widens it. `load()` reads the whole group into RAM once (`memory`); `BlockRows` then
    gathers from that copy, with identical batches.
    """

    def __init__(self, location: str, storage_options: dict[str, Any] | None = None) -> None:
        self.location = str(location)
        self.storage_options = storage_options
        self.memory: Block | None = None
        self._cache: Cache | None = None
        self._arrays: dict[str, zarr.Array] = {}
        self._pid = -1

    @property
    def cache(self) -> Cache:
        """The open cache of this process (reopened after a fork: stores may hold sockets)."""
        if self._cache is None or self._pid != os.getpid():
            self._cache = open_cache(self.location, self.storage_options)
            self._arrays = {}
            self._pid = os.getpid()
        return self._cache

    def array(self, path: str) -> zarr.Array:
        """The array `group/name` of this process's cache, opened once (an open reads metadata)."""
        cache = self.cache
        if path not in self._arrays:
            self._arrays[path] = cache.root[path]
        return self._arrays[path]

    def __getstate__(self) -> dict[str, Any]:
        # Open Zarr arrays must not travel to worker processes; each opens its own.
        state = self.__dict__.copy()
        state["_cache"], state["_arrays"], state["_pid"] = None, {}, -1
        return state

    @property
    @abstractmethod
    def n_rows(self) -> int:
        """Rows of the group."""

    @abstractmethod
    def bounds(self) -> np.ndarray:
        """Ascending int64 row offsets `[0, b1, ..., n_rows]`: block k is rows `[b_k, b_k+1)`."""

    @abstractmethod
    def read_blocks(self, spans: Sequence[tuple[int, int]]) -> list[Block]:
        """One Block per span `(start, stop)` of rows (each within one block), read at once."""

    @abstractmethod
    def collate(self, parts: Parts) -> Batch:
        """The compact batch of `parts`: for each (block, positions), those rows of the block, in
        turn; tensors keep the stored dtypes where `finish` widens them, and never share memory
        with a block (blocks are reused for later batches)."""

    def row_arrays(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Per-row arrays of a batch looked up by global row (held in RAM) instead of read per
        block; `collate` leaves these names out. Default: `row` only."""
        return {"row": rows}

    def finish(self, batch: Batch) -> Batch:
        """The final batch from a compact one (e.g. uint8 grids to float32); in place, returned.

        Outputs are pinned where their inputs are (DataLoader `pin_memory`).
        """
        return batch

    def load(self) -> Block:
        """Read every row into RAM once (idempotent) and serve batches from there."""
        if self.memory is None:
            self.memory = self.read_blocks([(0, self.n_rows)])[0]
        return self.memory


class ArraySource(BlockSource):
    """Any group, any of its arrays: each batch maps array name -> tensor of the rows, + `row`.

    Arrays named in `hold` (small ones: a few bytes per row) are read whole into RAM here,
    once, and given to batches by global row (`row_arrays`); the others are read per block.
    Blocks are `block_rows` rows, by default the largest chunk of the arrays read per block:
    chunk-aligned for each of them (chunk lengths are powers of two), and so is any multiple
    of it. Smaller blocks give the same batches but decode some chunks more than once (tiny
    caches, tests). Arrays named in `as_float` are cast to float32 (e.g. uint8 grids) by `finish`.
    """

    def __init__(
        self,
        location: str,
        group: str,
        arrays: Sequence[str],
        as_float: Sequence[str] = (),
        block_rows: int | None = None,
        storage_options: dict[str, Any] | None = None,
        hold: Sequence[str] = (),
    ) -> None:
        super().__init__(location, storage_options)
        self.group = group
        self.arrays = list(arrays)
        self.as_float = set(as_float)
        missing = [a for a in self.arrays if a not in self.cache.root[group]]
        if missing:
            raise BivoError(f"{self.location}: group {group!r} has no array(s) {', '.join(missing)}")
        if not set(hold) <= set(self.arrays):
            raise ValueError(f"hold {sorted(hold)} must be among the arrays {self.arrays}")
        self._n = int(self.cache.root[group][self.arrays[0]].shape[0])
        self.held = {a: self.cache.root[group][a][:] for a in hold}
        streamed = [a for a in self.arrays if a not in self.held] or self.arrays
        chunk = max(int(self.cache.root[group][a].chunks[0]) for a in streamed)
        self.block_rows = int(block_rows) if block_rows else chunk

    @property
    def n_rows(self) -> int:
        return self._n

    def bounds(self) -> np.ndarray:
        return aligned_bounds(self._n, self.block_rows)

    def read_blocks(self, spans: Sequence[tuple[int, int]]) -> list[Block]:
        # The blocks read together share one array per name, so a batch of rows from several
        # of them is gathered with one `np.take` per name (`collate`).
        offsets = np.cumsum([0] + [e - s for s, e in spans]).tolist()
        whole = {"row": np.concatenate([np.arange(s, e, dtype=np.int64) for s, e in spans])}
        jobs = []
        for a in self.arrays:
            if a in self.held:  # given by row_arrays
                continue
            array = self.array(f"{self.group}/{a}")
            whole[a] = np.empty((offsets[-1], *array.shape[1:]), array.dtype)
            jobs += [(array, s, e, whole[a][o : o + e - s]) for (s, e), o in zip(spans, offsets)]
        read_all(jobs)
        return [Block({k: v[o : o + e - s] for k, v in whole.items()}, whole=whole, offset=o)
                for (s, e), o in zip(spans, offsets)]

    def row_arrays(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        return {"row": rows, **{a: h.take(rows, axis=0) for a, h in self.held.items()}}

    def collate(self, parts: Parts) -> Batch:
        names = [n for n in parts[0][0].rows if n != "row"]
        return {name: torch.from_numpy(take(merged(parts, name))) for name in names}

    def finish(self, batch: Batch) -> Batch:
        for name in self.as_float:
            batch[name] = as_float32(batch[name])
        return batch


class BlockRows(Dataset):
    """Map-style dataset over `rows` (global rows of `source`'s group): item i is row `rows[i]`.

    `__getitems__(indices)` (what a DataLoader with automatic batching calls) returns the
    compact batch of those items (`source.collate`, in the order given): it reads the blocks
    they touch whole, from the first to the last of `rows` in each, all at once, keeps the
    last `keep_blocks` decoded, and gathers. `ChunkBlockSampler` over `block_ids()` orders
    items so that each block is decoded about once per epoch and loader worker. `ds[i]` is one
    finished sample (no batch dimension). Picklable; each process keeps its own blocks.
    """

    def __init__(self, source: BlockSource, rows: np.ndarray | Sequence[int], keep_blocks: int = 8) -> None:
        rows = np.unique(np.asarray(rows, dtype=np.int64))
        if len(rows) and not (0 <= rows[0] and rows[-1] < source.n_rows):
            raise IndexError(f"rows out of range [0, {source.n_rows})")
        if keep_blocks < 1:
            raise ValueError(f"keep_blocks must be >= 1, got {keep_blocks}")
        self.source, self.rows, self.keep_blocks = source, rows, int(keep_blocks)
        bounds = source.bounds()
        self._block_of = (np.searchsorted(bounds, rows, side="right") - 1).astype(np.int64)
        # Each block is read from its first to its last row of `rows`: chunks wholly outside
        # them (other splits) are not decompressed.
        blocks, first = np.unique(self._block_of, return_index=True)
        last = np.append(first[1:], len(rows)) - 1
        self._spans = {int(b): (int(rows[f]), int(rows[e]) + 1) for b, f, e in zip(blocks, first, last)}
        self._decoded: OrderedDict[int, Block] = OrderedDict()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_decoded"] = OrderedDict()
        return state

    def __len__(self) -> int:
        return len(self.rows)

    def block_ids(self) -> np.ndarray:
        """The block of each item (non-decreasing): what `ChunkBlockSampler` shuffles by."""
        return self._block_of

    @property
    def block_spans(self) -> dict[int, tuple[int, int]]:
        """Block number -> the rows `(start, stop)` read for it: its first to last row of `rows`."""
        return dict(self._spans)

    def _blocks(self, needed: list[int]) -> dict[int, Block]:
        """The decoded blocks `needed` (distinct), reading the missing ones at once; keeps the last few."""
        decoded = self._decoded
        missing = [b for b in needed if b not in decoded]
        if missing:
            for b, block in zip(missing, self.source.read_blocks([self._spans[b] for b in missing])):
                decoded[b] = block
        for b in needed:
            decoded.move_to_end(b)
        while len(decoded) > max(self.keep_blocks, len(needed)):
            decoded.popitem(last=False)
        return {b: decoded[b] for b in needed}

    def __getitems__(self, indices: Sequence[int]) -> Batch:
        idx = np.asarray(indices, dtype=np.int64)
        if not len(idx):
            raise IndexError("a batch needs at least one index")
        rows = self.rows[idx]
        memory = self.source.memory
        if memory is not None:  # the whole group, whose positions are the rows
            parts = [(memory, rows)]
        else:
            blk = self._block_of[idx]
            cuts = (np.flatnonzero(blk[1:] != blk[:-1]) + 1).tolist()
            starts, stops = [0, *cuts], [*cuts, len(idx)]
            run_blocks = blk[starts].tolist()  # the block of each run of rows (the sampler groups them)
            blocks = self._blocks(list(dict.fromkeys(run_blocks)))
            parts = [(blocks[b], rows[s:e] - self._spans[b][0]) for b, s, e in zip(run_blocks, starts, stops)]
        batch = self.source.collate(parts)
        batch.update({k: torch.from_numpy(v) for k, v in self.source.row_arrays(rows).items()})
        return batch

    def __getitem__(self, i: int) -> Batch:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} rows")
        return {k: v[0] for k, v in self.source.finish(self.__getitems__([i % len(self)])).items()}


#: Byte alignment of the tensors inside a worker's one-buffer batch (enough for any dtype's view).
_ALIGN = 16


def _views(buf: torch.Tensor, layout: tuple[tuple[str, torch.dtype, tuple[int, ...], int], ...]) -> Batch:
    """The tensors of a `_OneBuffer` batch, as views into its buffer (no copy)."""
    out = {}
    for name, dtype, shape, off in layout:
        n = int(np.prod(shape, dtype=np.int64)) * torch.empty((), dtype=dtype).element_size()
        out[name] = buf[off : off + n].view(dtype).view(shape)
    return out


class _OneBuffer:
    """A batch packed by a loader worker into one shared-memory buffer; unpickled in the main
    process it *is* the batch again (a dict of views). torch sends every tensor's storage with
    its own file descriptor, fetched from the worker over a socket when unpickled: for
    bivo's batches of 6-11 small tensors that cost several times the batch's decoding
    (`benchmarks/loader.py`, workers=2), one buffer costs one descriptor."""

    def __init__(self, batch: Batch) -> None:
        layout, offset = [], 0
        for name, t in batch.items():
            layout.append((name, t.dtype, tuple(t.shape), offset))
            offset += -(-t.numel() * t.element_size() // _ALIGN) * _ALIGN
        self.buf = torch.empty(0, dtype=torch.uint8).set_(torch.UntypedStorage._new_shared(max(offset, 1)))
        for (*_, off), t in zip(layout, batch.values()):
            flat = t.contiguous().view(-1).view(torch.uint8)
            self.buf[off : off + len(flat)] = flat
        self.layout = tuple(layout)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return _views, (self.buf, self.layout)


def _tensors(arrays: dict[str, np.ndarray]) -> Batch:
    return {k: torch.from_numpy(v) for k, v in arrays.items()}


class _InPipe:
    """A small batch sent by a loader worker inside the message itself (its arrays pickled as
    bytes), without shared memory; unpickled it is the batch (a dict of tensors)."""

    def __init__(self, batch: Batch) -> None:
        self.arrays = {k: v.numpy() for k, v in batch.items()}

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return _tensors, (self.arrays,)


#: A worker's batch up to this many bytes travels in the message (`_InPipe`), a larger one in
#: one shared-memory buffer (`_OneBuffer`): copying a small batch through the pipe is cheaper
#: than a descriptor's round trip (benchmarks/loader.py, DriverSensor with workers).
PIPE_BYTES = 1 << 20


def _sendable(batch: Batch) -> Batch | _InPipe | _OneBuffer:
    """`batch` as a loader worker should send it; as it is in the main process."""
    if get_worker_info() is None:
        return batch
    if sum(t.numel() * t.element_size() for t in batch.values()) <= PIPE_BYTES:
        return _InPipe(batch)
    return _OneBuffer(batch)


def keep_batch(batch: Batch) -> Batch:
    """The DataLoader `collate_fn` for `BlockRows`: its batches are collated already (a loader
    worker sends one in a single buffer; the main process receives the dict)."""
    return _sendable(batch)


class FinishBatch:
    """A DataLoader `collate_fn` for `BlockRows` that finishes each batch (`source.finish`) in
    the loader (on the CPU); picklable."""

    def __init__(self, source: BlockSource) -> None:
        self.source = source

    def __call__(self, batch: Batch) -> Batch:
        return _sendable(self.source.finish(batch))
