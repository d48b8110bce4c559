"""Block sampling: stream rows of one cache group at the speed of the disk.

A random read of one row decompresses a whole chunk, so the loaders here never read single
rows. They read **blocks**: contiguous runs of rows that start and end on chunk boundaries
(by default `cache.block_rows(group)` rows, which is aligned for every array of the group,
see docs/cache-format.md "Chunks"), and shuffle within a buffer of a few blocks.

The pieces:

- `Block`: rows of a group read into numpy: per-row arrays, plus optional `shared` arrays
  the rows point into (e.g. the grids of the frames of the rows), so that a frame read once
  serves all its rows.
- `BlockSource`: knows which arrays to read for a group, where its blocks begin (`bounds`),
  how to read one block, and how to turn rows of blocks into a batch of tensors. It holds a
  cache *location*, never an open Zarr array: each process (DataLoader worker, DDP rank)
  opens the cache itself on first use. `ArraySource` is the generic one (any group, any
  arrays). Batches come in two stages: `collate` keeps the stored dtypes (uint8 grids: a
  quarter of float32's bytes to move from a worker to the main process), `finish` makes
  the final tensors (float32 grids, ...). Small per-row arrays a source holds in RAM come
  through `row_arrays` instead: looked up by global row once per epoch, sliced per batch.
- `BlockDataset`: an `IterableDataset` over a set of allowed rows of a source; it yields
  collated batches. `EpochLoader`: the DataLoader for it, which finishes each batch in the
  main process and sets the epoch. Its workers send batches packed into one buffer per
  message (`pack`), several small batches per message (about `PACK_BYTES`): every tensor
  sent between processes costs a shared-memory segment and a file descriptor, whatever its
  size, so one per message instead of one per array of every batch.

## One epoch (`BlockDataset` with `shuffle=True`)

1. The allowed rows are grouped by block. A generator seeded with `(seed, epoch)` permutes
   the blocks; consecutive runs of `buffer_blocks` blocks form **windows** (the shuffle
   buffer), and the rows of each window are permuted together. Concatenated, the windows
   give the epoch's order `S` of all N allowed rows. Every process computes the same `S`
   from `(seed, epoch)` alone, so nothing needs to be communicated.
2. **Ranks** (DDP): `S` is trimmed to `W * (N // W)` rows for W ranks (the last `N mod W < W`
   rows of `S` are dropped for this epoch; they are random rows and differ from epoch to
   epoch), and rank r takes the r-th contiguous `N // W` rows. Every rank therefore gets the
   same number of rows and of batches (DDP steps must match, or the gradient all-reduce
   hangs), no row is repeated, and every kept row is seen exactly once per epoch across
   ranks. `BlockDataset.dropped(epoch)` names the dropped rows.
3. **Batches**: the rank's rows are cut into batches of `batch_size` in order (the last one
   may be smaller, on every rank alike), so batch contents do not depend on the number of
   workers. A window is read into one array per name (`BlockSource.read_window`); inside
   a batch the rows are sorted by their position in it (blocks in window order, rows
   ascending; the order inside a batch carries no meaning). The window's rows are then
   permuted once, in the background, into the order the batches take them, so that a
   batch is a slice of each array (a view) per window it touches, not a gather.
4. **Workers**: DataLoader worker w of n takes the w-th contiguous share of the rank's
   batches; a worker reads only the windows its batches touch (a window at a share border
   is read by both neighbours).

Without shuffling (evaluation, prediction) `S` is the allowed rows in ascending order, each
block is its own window, nothing is dropped (ranks get `N // W` or `N // W + 1` rows), and
workers take batches round-robin, one message (`group_size` batches) at a time, which the
DataLoader also collects round-robin: batches come out in row order whatever `num_workers`
is. A worker keeps the block it is in, so a block is read once per worker.

The epoch is set with `set_epoch` (main process, before iterating); it is kept in shared
memory, so DataLoader workers see it, persistent ones included. `EpochLoader` calls
`set_epoch` itself before each pass. Rank and world size must be fixed before a loader's
workers start.

Reading: a worker holds the window it is batching plus the next one, read ahead in a
background thread (`read_ahead`; decompression releases the GIL, so reading overlaps
batching), i.e. up to `2 * buffer_blocks` blocks. The first window's read starts before the
epoch's rows are sorted into batches, and all the zarr reads of a window are issued at once
(`read_all`), so that zarr decodes their chunks concurrently.

Memory: a window's arrays are decoded into the buffers of a window already batched
(`Buffers`: no fresh pages to fault in per window), so those buffers stay allocated between
epochs.
"""

from __future__ import annotations

import os
import threading
import weakref
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import zarr
from torch.utils.data import DataLoader, IterableDataset, get_worker_info
from zarr.core.buffer import default_buffer_prototype

from bivo.data.cache import Cache, open_cache
from bivo.errors import BivoError

Batch = dict[str, torch.Tensor]

#: Rows a worker collates at once when the dataset yields single samples (`batch_size=None`).
SAMPLE_CHUNK = 256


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

    def __len__(self) -> int:
        return len(self.rows["row"])


#: `np.empty`-like allocator of a window's arrays: (shape, dtype) -> uninitialised array.
Empty = Callable[[tuple[int, ...], Any], np.ndarray]

#: The rows of a batch, block by block: (block, positions in that block: an index array, or a
#: slice of rows already in batch order), concatenated in turn.
Parts = Sequence[tuple[Block, np.ndarray | slice]]


def take(pieces: Sequence[tuple[np.ndarray, np.ndarray | slice]]) -> np.ndarray:
    """`concatenate([arr[idx] for arr, idx in pieces])`, written once into one output array.

    `np.take` along axis 0 into the output slice is several times faster than fancy indexing
    of multi-dimensional uint8 arrays, and makes no intermediate copies. A slice (rows of a
    window already in batch order, see `_WindowReader`) is copied as it is, or, when it is the
    only piece, returned as a view.
    """
    if len(pieces) == 1 and isinstance(pieces[0][1], slice):
        return pieces[0][0][pieces[0][1]]
    first = pieces[0][0]
    sizes = [len(range(*i.indices(len(a)))) if isinstance(i, slice) else len(i) for a, i in pieces]
    out = np.empty((sum(sizes), *first.shape[1:]), first.dtype)
    s = 0
    for (arr, idx), n in zip(pieces, sizes):
        if isinstance(idx, slice):
            out[s : s + n] = arr[idx]
        else:
            np.take(arr, idx, axis=0, out=out[s : s + n], mode="clip")  # "clip": unbuffered; idx are valid
        s += n
    return out


class BlockSource(ABC):
    """How to read one cache group in blocks; picklable, opens the cache lazily per process.

    Subclasses say where blocks begin (`bounds`), how to read the rows `[start, stop)` of a
    block (`read`) and how to make a batch from rows of blocks (`collate`). `load()` reads
    the whole group into RAM once (for small caches); `BlockDataset` then serves every block
    from that copy, with identical results.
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
    def read(self, start: int, stop: int) -> Block:
        """Rows `[start, stop)` (within one block) from the cache."""

    def read_window(self, spans: Sequence[tuple[int, int]], empty: Empty = np.empty) -> Block:
        """The rows of several blocks (`spans`, each `(start, stop)` as for `read`), concatenated
        in the order given: one shuffle window, so that a batch gathers each array in one pass.

        `empty(shape, dtype)` allocates the window's large arrays (`Buffers.empty` reuses those
        of windows already batched). The loader hands `collate` the window's rows permuted into
        fresh arrays (slices of them may be returned as views), but its `shared` arrays as read:
        `collate` must copy from those, never return views of them.
        The default reads each span and concatenates the rows; a source whose blocks carry
        `shared` arrays must override it (only it knows how to shift its index column).
        """
        blocks = [self.read(s, e) for s, e in spans]
        if len(blocks) == 1:
            return blocks[0]
        if any(b.shared for b in blocks):
            raise TypeError(f"{type(self).__name__} has shared arrays: it must override read_window")
        return Block({k: np.concatenate([b.rows[k] for b in blocks]) for k in blocks[0].rows})

    def row_nbytes(self) -> int:
        """Bytes per row of a collated batch (sizes the messages of loader workers); reads one row."""
        if self.n_rows == 0:
            return 0
        block = self.memory if self.memory is not None else self.read(0, 1)
        batch = self.collate([(block, np.zeros(1, np.int64))])
        extra = self.row_arrays(np.zeros(1, np.int64))
        return sum(t.numel() * t.element_size() for t in batch.values()) + sum(a.nbytes for a in extra.values())

    @abstractmethod
    def collate(self, parts: Parts) -> Batch:
        """The batch of tensors of `parts`: for each (block, idx), the rows idx of block, in turn.

        Tensors keep compact dtypes where `finish` will widen them.
        """

    def row_arrays(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Per-row arrays of the batches looked up by global row instead of read per window.

        `BlockDataset` calls it once per epoch with all of a worker's rows in batch order and
        gives each batch its slice (no gather per batch); `collate` leaves these names out.
        Default: none.
        """
        return {}

    def finish(self, batch: Batch) -> Batch:
        """The final batch from a collated one (e.g. uint8 grids to float32); in place, returned.

        Outputs are pinned where their inputs are (DataLoader `pin_memory`).
        """
        return batch

    def load(self) -> Block:
        """Read every row into RAM once (idempotent) and serve blocks from there."""
        if self.memory is None:
            self.memory = self.read(0, self.n_rows)
        return self.memory


def read_into(array: zarr.Array, start: int, stop: int, out: np.ndarray) -> None:
    """`out[:] = array[start:stop]`, decoded straight into `out` (no intermediate array)."""
    if array.dtype.kind in "biufc" and out.flags.c_contiguous:
        array.get_basic_selection(slice(start, stop), out=default_buffer_prototype().nd_buffer.from_numpy_array(out))
    else:  # strings and other object data: zarr returns a new array
        out[...] = array[start:stop]


#: Threads that issue a window's zarr reads at once (`read_all`); they mostly wait on zarr's own
#: event loop and decoding threads, so a few suffice whatever the number of cores.
READ_THREADS = 4

_read_pool: tuple[int, ThreadPoolExecutor] | None = None


def read_all(jobs: Sequence[tuple[zarr.Array, int, int, np.ndarray]]) -> None:
    """`read_into(array, start, stop, out)` for every job, all issued at once.

    zarr then decodes the chunks of all of them concurrently; one call after another leaves
    cores idle between calls and while an array with a single chunk in the span decodes (on
    the 850-scene cache a DriverSensor window reads about 20 % faster this way).
    """
    global _read_pool
    if len(jobs) < 2:
        for job in jobs:
            read_into(*job)
        return
    if _read_pool is None or _read_pool[0] != os.getpid():  # a forked worker needs its own threads
        _read_pool = (os.getpid(), ThreadPoolExecutor(READ_THREADS, thread_name_prefix="bivo-read"))
    for fut in [_read_pool[1].submit(read_into, *job) for job in jobs]:
        fut.result()


def aligned_bounds(n_rows: int, block_rows: int) -> np.ndarray:
    """Offsets of blocks of `block_rows` rows starting at multiples of it, last one short."""
    if block_rows < 1:
        raise ValueError(f"block_rows must be >= 1, got {block_rows}")
    return np.append(np.arange(0, n_rows, block_rows, dtype=np.int64), np.int64(n_rows))


class ArraySource(BlockSource):
    """Any group, any of its arrays: each batch maps array name -> tensor of the rows, + `row`.

    Arrays named in `hold` (small ones: a few bytes per row) are read whole into RAM here,
    once, and given to batches by global row (`row_arrays`, with `row` itself), never read
    or gathered per window; the others are read per block. Blocks are `block_rows` rows,
    by default the largest chunk of the arrays read per block: chunk-aligned for each of
    them (chunk lengths are powers of two), and so is any multiple of it (a larger shuffle
    unit). So a tiny array with long chunks does not force long blocks on the large ones.
    Smaller blocks still give the same samples but decode some chunks more than once (tiny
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

    def read(self, start: int, stop: int) -> Block:
        return self.read_window([(start, stop)])

    def read_window(self, spans: Sequence[tuple[int, int]], empty: Empty = np.empty) -> Block:
        n = sum(e - s for s, e in spans)
        rows, jobs = {}, []
        for a in self.arrays:
            if a in self.held:  # given by row_arrays
                continue
            array = self.array(f"{self.group}/{a}")
            out = (empty if array.dtype.kind in "biufc" else np.empty)((n, *array.shape[1:]), array.dtype)
            o = 0
            for s, e in spans:
                jobs.append((array, s, e, out[o : o + e - s]))
                o += e - s
            rows[a] = out
        read_all(jobs)
        rows["row"] = np.concatenate([np.arange(s, e, dtype=np.int64) for s, e in spans])
        return Block(rows)

    def row_nbytes(self) -> int:
        arrays = [self.array(f"{self.group}/{a}") for a in self.arrays]
        return 8 + sum(int(np.prod(a.shape[1:], dtype=np.int64)) * a.dtype.itemsize for a in arrays)

    def row_arrays(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        return {"row": rows, **{a: np.take(h, rows, axis=0) for a, h in self.held.items()}}

    def collate(self, parts: Parts) -> Batch:
        names = [n for n in parts[0][0].rows if n != "row"]
        return {name: torch.from_numpy(take([(b.rows[name], i) for b, i in parts])) for name in names}

    def finish(self, batch: Batch) -> Batch:
        for name in self.as_float:
            batch[name] = as_float32(batch[name])
        return batch


Packed = tuple[torch.Tensor, tuple[tuple[int, str, torch.dtype, tuple[int, ...], int], ...]]

#: Byte alignment of the tensors inside a packed buffer (enough for any dtype's view).
_ALIGN = 16

#: A loader worker sends its batches in messages of about this many bytes (several small
#: batches per message: each message costs a shared-memory segment and a file descriptor).
PACK_BYTES = 4 << 20

#: At most this many batches per message.
PACK_MAX = 16


def pack(batches: Sequence[Batch]) -> Packed:
    """One uint8 buffer holding every tensor of `batches`, and where each one lies in it."""
    layout, offset = [], 0
    for i, batch in enumerate(batches):
        for name, t in batch.items():
            layout.append((i, name, t.dtype, tuple(t.shape), offset))
            offset += -(-t.numel() * t.element_size() // _ALIGN) * _ALIGN
    if get_worker_info() is None:
        buf = torch.empty(offset, dtype=torch.uint8)
    else:  # straight into shared memory, as DataLoader's own collate does: sending it copies nothing
        buf = torch.empty(0, dtype=torch.uint8).set_(torch.UntypedStorage._new_shared(offset))
    tensors = [t for batch in batches for t in batch.values()]
    for (*_, off), t in zip(layout, tensors):
        flat = t.contiguous().view(-1).view(torch.uint8)
        buf[off : off + len(flat)] = flat
    return buf, tuple(layout)


def unpack(packed: Packed | list) -> list[Batch]:
    """The batches of `pack`, as views into its buffer (no copy)."""
    buf, layout = packed
    out: list[Batch] = []
    for i, name, dtype, shape, off in layout:
        if i == len(out):
            out.append({})
        n = int(np.prod(shape, dtype=np.int64)) * torch.empty((), dtype=dtype).element_size()
        out[i][name] = buf[off : off + n].view(dtype).view(tuple(shape))
    return out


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


def resolve_distributed(rank: int | None = None, world_size: int | None = None) -> tuple[int, int]:
    """(rank, world size): the given values, else `torch.distributed`'s, else (0, 1)."""
    if rank is not None and world_size is not None:
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} out of range for world size {world_size}")
        return int(rank), int(world_size)
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


@dataclass(frozen=True)
class EpochLayout:
    """The order of one epoch: `order` (global rows) cut into windows, each read as a unit.

    Window u is `order[offsets[u]:offsets[u+1]]` and lives in the blocks `windows[u]` (block
    numbers, indexes into the source's `bounds`); `window_of[k]` is the window of block k.
    """

    order: np.ndarray
    offsets: np.ndarray
    windows: list[np.ndarray]
    window_of: np.ndarray


def epoch_layout(
    rows: np.ndarray, bounds: np.ndarray, shuffle: bool, buffer_blocks: int, seed: int, epoch: int
) -> EpochLayout:
    """The epoch order of `rows` (ascending, unique) over blocks `bounds`; see the module doc."""
    block_of = np.searchsorted(bounds, rows, side="right") - 1
    first = np.flatnonzero(np.diff(block_of, prepend=-1))  # rows ascend: so do their blocks
    blocks = block_of[first]
    ends = np.append(first[1:], len(rows))
    window_of = np.full(max(len(bounds) - 1, 0), -1, np.int64)
    if not shuffle:
        window_of[blocks] = np.arange(len(blocks))
        offsets = np.append(first, len(rows)).astype(np.int64)
        return EpochLayout(rows, offsets, [np.array([b]) for b in blocks], window_of)
    rng = np.random.default_rng([seed, epoch])
    perm = rng.permutation(len(blocks))
    parts, offsets, windows = [], [0], []
    for w in range(0, len(perm), buffer_blocks):
        chosen = perm[w : w + buffer_blocks]
        window = np.concatenate([rows[first[i] : ends[i]] for i in chosen])
        parts.append(window[rng.permutation(len(window))])
        offsets.append(offsets[-1] + len(window))
        window_of[blocks[chosen]] = len(windows)
        windows.append(blocks[chosen])
    order = np.concatenate(parts) if parts else np.zeros(0, np.int64)
    return EpochLayout(order, np.asarray(offsets, np.int64), windows, window_of)


def _batch_order(batch_of: np.ndarray, window_of: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """The permutation sorting rows by (batch, window, position): one int64 key (several times
    faster than `np.lexsort`), unless the key could overflow."""
    n_pos, n_win = int(pos.max()) + 1, int(window_of.max()) + 1
    if n_pos * n_win * (int(batch_of[-1]) + 1) >= 2**62:
        return np.lexsort((pos, window_of, batch_of))
    return np.argsort((batch_of * n_win + window_of) * n_pos + pos)  # keys are unique: any sort will do


class Buffers:
    """Window arrays for reuse: a window is decoded into the buffers of one already batched.

    A fresh array of many MiB is mapped anew by the allocator and costs a page fault per
    4 KiB page on first touch, every window; reused buffers cost none. `empty` hands out
    (a view of) a free buffer of that dtype and row shape with enough rows, or a new one;
    `recycle` takes back those of a window nobody reads any more (batches are copies). At
    most `keep` free buffers per dtype and row shape are kept. Thread-safe; not pickled.
    """

    def __init__(self, keep: int = 1) -> None:
        self.keep = keep
        self._free: dict[tuple[str, tuple[int, ...]], list[np.ndarray]] = {}
        self._mine: weakref.WeakValueDictionary[int, np.ndarray] = weakref.WeakValueDictionary()
        self._lock = threading.Lock()

    def __getstate__(self) -> dict[str, Any]:
        return {"keep": self.keep}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["keep"])

    def empty(self, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
        """An uninitialised array of `shape` and `dtype` (a reused buffer where one fits)."""
        key = (np.dtype(dtype).str, tuple(shape[1:]))
        with self._lock:
            free = self._free.get(key, [])
            for i, buf in enumerate(free):
                if len(buf) >= shape[0]:
                    return free.pop(i)[: shape[0]]
        buf = np.empty(shape, dtype)
        with self._lock:
            self._mine[id(buf)] = buf
        return buf

    def recycle(self, block: Block) -> None:
        """Take back the buffers of `block` that `empty` handed out."""
        with self._lock:
            for arr in (*block.rows.values(), *block.shared.values()):
                buf = arr if arr.base is None else arr.base
                if self._mine.get(id(buf)) is not buf:
                    continue
                free = self._free.setdefault((buf.dtype.str, buf.shape[1:]), [])
                if all(b is not buf for b in free):
                    free.append(buf)
                    free.sort(key=len, reverse=True)
                    del free[self.keep :]


#: Background reads of this process not yet finished. A fork waits for them: a thread inside
#: zarr at the moment of a fork leaves its locks held in the child (a DataLoader worker), which
#: then hangs (seen when the next epoch's first window was still being read).
_in_flight: set[Future] = set()
_in_flight_lock = threading.Lock()


def _submit(pool: ThreadPoolExecutor, fn: Callable[..., Block], *args: Any) -> Future:
    """`pool.submit(fn, *args)`, tracked until done (see `_in_flight`)."""
    fut = pool.submit(fn, *args)
    with _in_flight_lock:
        _in_flight.add(fut)
    fut.add_done_callback(_untrack)
    return fut


def _untrack(fut: Future) -> None:
    with _in_flight_lock:
        _in_flight.discard(fut)


def _finish_reads_before_fork() -> None:
    with _in_flight_lock:
        pending = list(_in_flight)
    wait(pending)


def _forget_reads_in_child() -> None:
    global _in_flight_lock
    _in_flight.clear()
    _in_flight_lock = threading.Lock()


os.register_at_fork(before=_finish_reads_before_fork, after_in_child=_forget_reads_in_child)


class _WindowReader:
    """The windows a worker needs, in order, each read once and put in batch order.

    A window is read (`source.read_window`: one Block) and then permuted once
    (`BlockDataset._permute`): its rows in the order this worker's batches take them
    (`set_orders`), in fresh arrays, so that each batch is a slice of them. With `read_ahead`
    both happen in the dataset's background thread while the previous window is being
    batched, and once the last window is fetched the first one of the next epoch is read
    (`BlockDataset._read_next_epoch`). Reads may start before the orders are known (`start`);
    they are permuted once they are (`set_orders`).
    """

    def __init__(self, ds: BlockDataset, lay: EpochLayout, needed: list[int], read_ahead: bool) -> None:
        self.ds, self.lay = ds, lay
        self.next = dict(zip(needed, needed[1:]))
        self.last = needed[-1]
        self.orders: dict[int, np.ndarray] | None = None
        self.raw: dict[int, Future] = {}  # reads started before the orders were known
        self.ready: dict[int, Block] = {}
        self.pending: dict[int, Future] = {}
        self.pool = ds._read_pool() if read_ahead else None

    def start(self, u: int, read: Future | None = None) -> None:
        """Start reading window u now (or adopt `read`, a read of it already running)."""
        if self.pool is not None and u not in self.raw:
            self.raw[u] = read if read is not None else _submit(self.pool, self.ds._read, self.lay, u)

    def set_orders(self, orders: dict[int, np.ndarray]) -> None:
        """Window u's positions in batch order; reads already started get permuted by them."""
        self.orders = orders
        for u, read in self.raw.items():
            self.pending[u] = _submit(self.pool, self._load, u, read)
        self.raw = {}

    def _load(self, u: int, read: Future | None = None) -> Block:
        block = read.result() if read is not None else self.ds._read(self.lay, u)
        return self.ds._permute(block, self.orders[u])

    def prefetch(self, u: int) -> None:
        if self.pool is not None and u not in self.ready and u not in self.pending:
            self.pending[u] = _submit(self.pool, self._load, u)

    def get(self, u: int) -> Block:
        if u not in self.ready:
            fut = self.pending.pop(u, None)
            self.ready[u] = fut.result() if fut is not None else self._load(u)
            nxt = self.next.get(u)
            if nxt is not None:
                self.prefetch(nxt)
            elif u == self.last and self.pool is not None:
                self.ds._read_next_epoch(self.pool)
        return self.ready[u]

    def release_before(self, u: int) -> None:
        # A worker's windows are visited in increasing order: the ones before u are done.
        for k in [k for k in self.ready if k < u]:
            self.ds.buffers.recycle(self.ready.pop(k))

    def close(self) -> None:
        # Reads still running write into buffers: wait for them before handing buffers back.
        for fut in (*self.raw.values(), *self.pending.values()):
            self.ds._drop_read(fut)
        self.raw, self.pending = {}, {}
        for k in list(self.ready):
            self.ds.buffers.recycle(self.ready.pop(k))


class BlockDataset(IterableDataset):
    """Rows `rows` of a `BlockSource`, read in blocks, shuffled within a buffer of blocks.

    Yields collated batches (dicts of tensors with leading dim <= `batch_size`; pass them to
    `finish`, as `EpochLoader` does) when `batch_size` is set, for a DataLoader with
    `batch_size=None`; else single finished samples (those of batches of `SAMPLE_CHUNK`, in
    order), for a plain DataLoader that batches them. `shuffle=True` is the training
    mode (drops `N mod W` rows per epoch under W ranks, see the module doc); `shuffle=False`
    keeps row order and every row. `rank`/`world_size` default to `torch.distributed`'s
    (re-read at `set_epoch` unless given). `in_memory=True` reads the whole group into RAM
    once (`source.load()`), with the same output. `pack_batches=True` yields batches
    `pack`ed (batch mode; `EpochLoader` sets it when it has workers, and unpacks).
    """

    def __init__(
        self,
        source: BlockSource,
        rows: np.ndarray | Sequence[int],
        batch_size: int | None = None,
        shuffle: bool = True,
        buffer_blocks: int = 4,
        seed: int = 0,
        rank: int | None = None,
        world_size: int | None = None,
        in_memory: bool = False,
        read_ahead: bool = True,
        pack_batches: bool = False,
    ) -> None:
        super().__init__()
        rows = np.unique(np.asarray(rows, dtype=np.int64))
        if len(rows) and not (0 <= rows[0] and rows[-1] < source.n_rows):
            raise IndexError(f"rows out of range [0, {source.n_rows})")
        if buffer_blocks < 1:
            raise ValueError(f"buffer_blocks must be >= 1, got {buffer_blocks}")
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.source = source
        self.rows = rows
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.buffer_blocks = int(buffer_blocks)
        self.seed = int(seed)
        self.read_ahead = read_ahead
        self.pack_batches = pack_batches
        # The epoch lives in shared memory so that persistent DataLoader workers see set_epoch.
        self._epoch = torch.zeros((), dtype=torch.int64).share_memory_()
        self._explicit = rank is not None and world_size is not None
        self.rank, self.world_size = resolve_distributed(rank, world_size)
        self._bounds = source.bounds()
        self._spans = self._block_spans()
        self._span_start = np.zeros(max(len(self._bounds) - 1, 0), np.int64)
        self._span_len = np.zeros_like(self._span_start)
        for k, (a, b) in self._spans.items():
            self._span_start[k], self._span_len[k] = a, b - a
        self._group: int | None = None
        #: This process's reusable window buffers (see `Buffers`; fresh in each worker).
        self.buffers = Buffers()
        self._pool: tuple[int, ThreadPoolExecutor] | None = None
        #: The next epoch's first window, read at the end of this one: (key, layout, window, Future).
        self._ahead: tuple[tuple, EpochLayout, int, Future] | None = None
        if in_memory:
            source.load()

    def __getstate__(self) -> dict[str, Any]:
        # Threads and pending reads stay in their process; a worker starts its own.
        state = self.__dict__.copy()
        state["_pool"], state["_ahead"] = None, None
        return state

    # --- background reading ----------------------------------------------------------------
    def _read_pool(self) -> ThreadPoolExecutor:
        """This process's read-ahead thread (one; kept across epochs)."""
        if self._pool is None or self._pool[0] != os.getpid():
            self._pool = (os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="bivo-read-ahead"))
            self._ahead = None
        return self._pool[1]

    def _read(self, lay: EpochLayout, u: int) -> Block:
        """Window u of an epoch's layout, read from the cache into reusable buffers."""
        return self.source.read_window([self._spans[int(k)] for k in lay.windows[u]], self.buffers.empty)

    def _permute(self, block: Block, order: np.ndarray) -> Block:
        """`block`'s rows `order` in fresh arrays (batches may be views of them); its shared arrays
        as they are. The decoded row buffers go back to `buffers` for the next window."""
        out = Block({k: np.take(v, order, axis=0) for k, v in block.rows.items()}, block.shared)
        self.buffers.recycle(Block(block.rows))
        return out

    def _needed(self, lay: EpochLayout, batches: list[tuple[int, int]]) -> list[int]:
        """The windows that batches (contiguous runs `[a, b)` of the epoch order) touch, ascending."""
        first = np.searchsorted(lay.offsets, [a for a, _ in batches], side="right") - 1
        last = np.searchsorted(lay.offsets, [b - 1 for _, b in batches], side="right") - 1
        return np.unique(np.concatenate([np.arange(f, e + 1) for f, e in zip(first, last)])).tolist()

    def _ahead_key(self, epoch: int) -> tuple:
        info = get_worker_info()
        worker = (info.id, info.num_workers) if info is not None else (0, 1)
        # Without shuffling every epoch has the same order.
        return (epoch if self.shuffle else None, self.rank, self.world_size, self.batch_size, *worker)

    def _read_next_epoch(self, pool: ThreadPoolExecutor) -> None:
        """Start reading the first window of epoch + 1 (what the next pass needs first, unless
        the epoch is set otherwise); `iter_batches` takes it up if its epoch matches."""
        batches = self._my_batches()
        if self._ahead is not None or not batches:
            return
        lay = self.layout(self.epoch + 1)
        u = self._needed(lay, batches)[0]
        self._ahead = (self._ahead_key(self.epoch + 1), lay, u, _submit(pool, self._read, lay, u))

    def _take_ahead(self) -> tuple[EpochLayout, int, Future] | None:
        """The read started by `_read_next_epoch` if it is this pass's (else its buffers are freed)."""
        ahead, self._ahead = self._ahead, None
        if ahead is None:
            return None
        key, lay, u, fut = ahead
        if key == self._ahead_key(self.epoch) and (self._pool is not None and self._pool[0] == os.getpid()):
            return lay, u, fut
        self._drop_read(fut)
        return None

    def _drop_read(self, fut: Future) -> None:
        """Cancel a background read, or wait for it and take back its buffers."""
        if not fut.cancel() and fut.exception() is None:
            self.buffers.recycle(fut.result())

    def _block_spans(self) -> dict[int, tuple[int, int]]:
        # Read only from the first to the last allowed row of each block: chunks wholly
        # outside the allowed rows (other splits) are not decompressed.
        block_of = np.searchsorted(self._bounds, self.rows, side="right") - 1
        blocks, first = np.unique(block_of, return_index=True)
        last = np.append(first[1:], len(self.rows)) - 1
        return {int(b): (int(self.rows[f]), int(self.rows[e]) + 1) for b, f, e in zip(blocks, first, last)}

    @property
    def block_spans(self) -> dict[int, tuple[int, int]]:
        """Block number -> the rows `(start, stop)` read for it: its first to last allowed row."""
        return dict(self._spans)

    @property
    def epoch(self) -> int:
        """The current epoch (its order is drawn from `(seed, epoch)`)."""
        return int(self._epoch)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch's order (seed + epoch); call before iterating, in the main process.

        Workers see it too, persistent ones included (the value is in shared memory).
        """
        self._epoch.fill_(int(epoch))
        if not self._explicit:
            self.rank, self.world_size = resolve_distributed()

    def unpacked(self, item: Batch | Packed) -> list[Batch]:
        """The collated (compact) batches of one yielded item: a batch, or a packed message of several."""
        # DataLoader's conversion and pinning turn the packed tuple into a list.
        return unpack(item) if isinstance(item, (tuple, list)) else [item]

    def finish(self, item: Batch | Packed) -> list[Batch]:
        """The final batches of one yielded item, each through `source.finish`."""
        return [self.source.finish(b) for b in self.unpacked(item)]

    def group_size(self) -> int:
        """Batches per message of a loader worker (`pack_batches`): about `PACK_BYTES` of them."""
        if not self.pack_batches or self.batch_size is None:
            return 1
        if self._group is None:
            per_batch = max(self.source.row_nbytes() * self.batch_size, 1)
            self._group = int(np.clip(PACK_BYTES // per_batch, 1, PACK_MAX))
        return self._group

    def set_distributed(self, rank: int, world_size: int) -> None:
        """Fix this dataset's rank and world size (e.g. from Lightning's trainer)."""
        self._explicit = True
        self.rank, self.world_size = resolve_distributed(rank, world_size)

    # --- sizes -------------------------------------------------------------------------------
    def _rank_span(self) -> tuple[int, int]:
        n, w, r = len(self.rows), self.world_size, self.rank
        if self.shuffle:
            per = n // w
            return r * per, (r + 1) * per
        return r * n // w, (r + 1) * n // w

    def __len__(self) -> int:
        """Batches (or samples, when `batch_size` is None) this rank yields per epoch."""
        a, b = self._rank_span()
        return -(-(b - a) // self.batch_size) if self.batch_size else b - a

    def n_samples(self) -> int:
        """Samples this rank yields per epoch."""
        a, b = self._rank_span()
        return b - a

    def layout(self, epoch: int | None = None) -> EpochLayout:
        """The order of an epoch (default: the current one), identical in every process."""
        e = self.epoch if epoch is None else epoch
        return epoch_layout(self.rows, self._bounds, self.shuffle, self.buffer_blocks, self.seed, e)

    def dropped(self, epoch: int | None = None) -> np.ndarray:
        """Rows left out of an epoch to give every rank the same count (`N mod W` of them)."""
        order = self.layout(epoch).order
        kept = (len(order) // self.world_size) * self.world_size if self.shuffle else len(order)
        return np.sort(order[kept:])

    # --- iteration ---------------------------------------------------------------------------
    def _my_batches(self) -> list[tuple[int, int]]:
        a, b = self._rank_span()
        step = self.batch_size or SAMPLE_CHUNK
        batches = [(s, min(s + step, b)) for s in range(a, b, step)]
        info = get_worker_info()
        if info is None or info.num_workers == 1:
            return batches
        w, n = info.id, info.num_workers
        if self.shuffle:  # contiguous shares: a worker reads its own windows
            return batches[w * len(batches) // n : (w + 1) * len(batches) // n]
        # round-robin by message (group_size batches each): the DataLoader returns them in row order
        g = self.group_size()
        return [x for i in range(w * g, len(batches), n * g) for x in batches[i : i + g]]

    def _window_base(self, lay: EpochLayout) -> np.ndarray:
        """Per block k: position in its window's Block of global row r is `r + base[k]`."""
        base = np.zeros_like(self._span_start)
        for blocks in lay.windows:
            start, n = self._span_start[blocks], self._span_len[blocks]
            base[blocks] = np.cumsum(n) - n - start
        return base

    def iter_batches(self) -> Iterator[Batch]:
        """This rank's and this worker's batches of the current epoch, in order."""
        batches = self._my_batches()
        if not batches:
            return
        memory = self.source.memory
        ahead = self._take_ahead() if memory is None else None
        lay = ahead[0] if ahead is not None else self.layout()
        reader = None
        if memory is None:
            # The first window is decoding in the background (since the end of the previous
            # pass, or from here on) while the rows are sorted below.
            needed = self._needed(lay, batches)
            reader = _WindowReader(self, lay, needed, self.read_ahead)
            if ahead is not None:
                reader.start(ahead[1], ahead[2])
            reader.start(needed[0])
        try:
            yield from self._batches(batches, lay, memory, reader)
        finally:
            if reader is not None:
                reader.close()

    def _batches(self, batches: list[tuple[int, int]], lay: EpochLayout, memory: Block | None,
                 reader: _WindowReader | None) -> Iterator[Batch]:
        # All of this worker's rows at once (vectorised, once per epoch): the window of each
        # row and its position in the window's Block; each batch's rows sorted by (window,
        # position), so that a batch is a run of rows per window it touches, in ascending order.
        sizes = np.array([b - a for a, b in batches])
        rows = np.concatenate([lay.order[a:b] for a, b in batches])
        batch_of = np.repeat(np.arange(len(batches)), sizes)
        block_of = np.searchsorted(self._bounds, rows, side="right") - 1
        window_of, pos = lay.window_of[block_of], rows + self._window_base(lay)[block_of]
        by = _batch_order(batch_of, window_of, pos)
        window_of, pos, rows = window_of[by], pos[by], rows[by]
        # Arrays looked up by row: gathered for the whole epoch here, sliced per batch below.
        by_row = self.source.row_arrays(rows)
        batch_starts = np.append(0, np.cumsum(sizes))
        runs = np.union1d(np.flatnonzero(np.diff(window_of) != 0) + 1, batch_starts[:-1])  # never across batches
        run_stops = np.append(runs[1:], len(pos))
        first_run = np.searchsorted(runs, batch_starts)
        if reader is None:  # one Block for everything, its positions are the rows: gather from it
            where = [(memory, rows[a:b]) for a, b in zip(runs, run_stops)]
        else:
            # Each window's rows in batch order (permuted once, in the background): a run of
            # window u is then the slice of them from its offset among u's rows.
            by_window = np.argsort(window_of, kind="stable")
            windows, w_first = np.unique(window_of[by_window], return_index=True)
            w_stop = np.append(w_first[1:], len(by_window))
            reader.set_orders({int(u): pos[by_window[a:b]] for u, a, b in zip(windows, w_first, w_stop)})
            offset = np.empty(len(pos), np.int64)
            offset[by_window] = np.arange(len(pos)) - np.repeat(w_first, w_stop - w_first)
            where = [slice(int(offset[a]), int(offset[a]) + int(b - a)) for a, b in zip(runs, run_stops)]
        for i in range(len(batches)):
            parts = []
            for r in range(first_run[i], first_run[i + 1]):
                u = int(window_of[runs[r]])
                parts.append(where[r] if reader is None else (reader.get(u), where[r]))
            batch = self.source.collate(parts)
            s, e = batch_starts[i], batch_starts[i + 1]
            # Views of this epoch's own arrays (never reused): nothing to copy.
            batch.update({k: torch.from_numpy(v[s:e]) for k, v in by_row.items()})
            if reader is not None:
                reader.release_before(u)
            yield batch

    def __iter__(self) -> Iterator[Batch | Packed]:
        if self.batch_size is not None:
            if not self.pack_batches:
                yield from self.iter_batches()
                return
            group, g = [], self.group_size()
            for batch in self.iter_batches():
                group.append(batch)
                if len(group) == g:
                    yield pack(group)
                    group = []
            if group:
                yield pack(group)
            return
        for batch in self.iter_batches():
            batch = self.source.finish(batch)
            for i in range(len(batch["row"])):
                yield {k: v[i] for k, v in batch.items()}


def as_is(item: Any) -> Any:
    """The identity, as a picklable `collate_fn` (DataLoader workers pickle it)."""
    return item


class EpochLoader(DataLoader):
    """A DataLoader over a `BlockDataset`: sets its epoch before every pass, finishes batches.

    `epoch_fn` returns the epoch to use (e.g. Lightning's `trainer.current_epoch`), or None
    to keep the dataset's own. The dataset yields whole batches (`batch_size=None` here);
    workers send them collated (compact) and packed, and the main process unpacks them.
    With `finish=True` (default) it also finishes them (`source.finish`: final dtypes and
    shapes); with `finish=False` it yields the compact batches, for a consumer that finishes
    them itself after moving them to its device (the DataModules' `on_after_batch_transfer`).
    """

    def __init__(self, dataset: BlockDataset, epoch_fn: Callable[[], int | None] | None = None, finish: bool = True,
                 **kwargs: Any) -> None:
        if dataset.batch_size is None or kwargs.setdefault("batch_size", None) is not None:
            raise ValueError("EpochLoader batches in the dataset: give BlockDataset a batch_size, not the loader")
        # The dataset's items are batches of tensors already: DataLoader's default_convert would
        # only walk them (about a tenth of the main process's time per DriverSensor batch).
        kwargs.setdefault("collate_fn", as_is)
        dataset.pack_batches = kwargs.get("num_workers", 0) > 0
        super().__init__(dataset, **kwargs)
        self.epoch_fn = epoch_fn
        self.finish = finish

    def __iter__(self):  # noqa: ANN204 - DataLoader's own iterator type is private
        if self.epoch_fn is not None and (epoch := self.epoch_fn()) is not None:
            self.dataset.set_epoch(epoch)
        items = super().__iter__()
        if self.finish:
            return (batch for item in items for batch in self.dataset.finish(item))
        return (batch for item in items for batch in self.dataset.unpacked(item))
