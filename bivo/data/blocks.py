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
  the final tensors (float32 grids, ...).
- `BlockDataset`: an `IterableDataset` over a set of allowed rows of a source; it yields
  collated batches. `EpochLoader`: the DataLoader for it, which finishes each batch in the
  main process and sets the epoch. Its workers send each batch packed into one buffer
  (`pack`): every tensor sent between processes costs a shared-memory segment, whatever its
  size, so one per batch instead of one per array.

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
   workers. Inside a batch the rows are put in block order (stable), so that each block
   contributes one contiguous slice, gathered in one pass; the order inside a batch carries
   no meaning.
4. **Workers**: DataLoader worker w of n takes the w-th contiguous share of the rank's
   batches; a worker reads only the windows its batches touch (a window at a share border
   is read by both neighbours).

Without shuffling (evaluation, prediction) `S` is the allowed rows in ascending order, each
block is its own window, nothing is dropped (ranks get `N // W` or `N // W + 1` rows), and
workers take batches round-robin, which the DataLoader also collects round-robin: batches
come out in row order whatever `num_workers` is. A worker keeps the block it is in, so a
block is read once per worker.

The epoch is set with `set_epoch` (main process, before iterating); it is kept in shared
memory, so DataLoader workers see it, persistent ones included. `EpochLoader` calls
`set_epoch` itself before each pass. Rank and world size must be fixed before a loader's
workers start.

Memory: a worker holds the window it is batching plus the next one, read ahead in a
background thread (`read_ahead`; decompression releases the GIL, so reading overlaps
batching), i.e. up to `2 * buffer_blocks` blocks.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import zarr
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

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


#: The rows of a batch, block by block: (block, positions in that block), concatenated in turn.
Parts = Sequence[tuple[Block, np.ndarray]]


def take(pieces: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """`concatenate([arr[idx] for arr, idx in pieces])`, written once into one output array.

    `np.take` along axis 0 into the output slice is several times faster than fancy indexing
    of multi-dimensional uint8 arrays, and makes no intermediate copies.
    """
    first = pieces[0][0]
    out = np.empty((sum(len(i) for _, i in pieces), *first.shape[1:]), first.dtype)
    s = 0
    for arr, idx in pieces:
        np.take(arr, idx, axis=0, out=out[s : s + len(idx)], mode="clip")  # "clip": unbuffered; idx are valid
        s += len(idx)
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

    @abstractmethod
    def collate(self, parts: Parts) -> Batch:
        """The batch of tensors of `parts`: for each (block, idx), the rows idx of block, in turn.

        Tensors keep compact dtypes where `finish` will widen them.
        """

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


def aligned_bounds(n_rows: int, block_rows: int) -> np.ndarray:
    """Offsets of blocks of `block_rows` rows starting at multiples of it, last one short."""
    if block_rows < 1:
        raise ValueError(f"block_rows must be >= 1, got {block_rows}")
    return np.append(np.arange(0, n_rows, block_rows, dtype=np.int64), np.int64(n_rows))


class ArraySource(BlockSource):
    """Any group, any of its arrays: each batch maps array name -> tensor of the rows, + `row`.

    Blocks are `block_rows` rows, by default `cache.block_rows(group)`: chunk-aligned for
    every array of the group, and so is any multiple of it (a larger shuffle unit). Smaller
    blocks still give the same samples but decode some chunks more than once (tiny caches,
    tests). Arrays named in `as_float` are cast to float32 (e.g. uint8 grids) by `finish`.
    """

    def __init__(
        self,
        location: str,
        group: str,
        arrays: Sequence[str],
        as_float: Sequence[str] = (),
        block_rows: int | None = None,
        storage_options: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(location, storage_options)
        self.group = group
        self.arrays = list(arrays)
        self.as_float = set(as_float)
        missing = [a for a in self.arrays if a not in self.cache.root[group]]
        if missing:
            raise BivoError(f"{self.location}: group {group!r} has no array(s) {', '.join(missing)}")
        self._n = int(self.cache.root[group][self.arrays[0]].shape[0])
        self.block_rows = int(block_rows) if block_rows else self.cache.block_rows(group)

    @property
    def n_rows(self) -> int:
        return self._n

    def bounds(self) -> np.ndarray:
        return aligned_bounds(self._n, self.block_rows)

    def read(self, start: int, stop: int) -> Block:
        rows = {a: self.array(f"{self.group}/{a}")[start:stop] for a in self.arrays}
        rows["row"] = np.arange(start, stop, dtype=np.int64)
        return Block(rows)

    def collate(self, parts: Parts) -> Batch:
        return {name: torch.from_numpy(take([(b.rows[name], i) for b, i in parts])) for name in parts[0][0].rows}

    def finish(self, batch: Batch) -> Batch:
        for name in self.as_float:
            batch[name] = as_float32(batch[name])
        return batch


Packed = tuple[torch.Tensor, tuple[tuple[str, torch.dtype, tuple[int, ...], int], ...]]

#: Byte alignment of the tensors inside a packed buffer (enough for any dtype's view).
_ALIGN = 16


def pack(batch: Batch) -> Packed:
    """One uint8 buffer holding every tensor of `batch`, and where each one lies in it."""
    layout, offset = [], 0
    for name, t in batch.items():
        layout.append((name, t.dtype, tuple(t.shape), offset))
        offset += -(-t.numel() * t.element_size() // _ALIGN) * _ALIGN
    buf = torch.empty(offset, dtype=torch.uint8)
    for (_, _, _, off), t in zip(layout, batch.values()):
        flat = t.contiguous().view(-1).view(torch.uint8)
        buf[off : off + len(flat)] = flat
    return buf, tuple(layout)


def unpack(packed: Packed | list) -> Batch:
    """The batch of `pack`, as views into its buffer (no copy)."""
    buf, layout = packed
    out = {}
    for name, dtype, shape, off in layout:
        n = int(np.prod(shape, dtype=np.int64)) * torch.empty((), dtype=dtype).element_size()
        out[name] = buf[off : off + n].view(dtype).view(tuple(shape))
    return out


def as_float32(x: torch.Tensor) -> torch.Tensor:
    """`x` as float32, in pinned memory when `x` is pinned (so host->device copies stay async)."""
    if x.dtype == torch.float32:
        return x
    out = torch.empty(x.shape, dtype=torch.float32, pin_memory=x.is_pinned())
    return out.copy_(x)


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
    blocks, first = np.unique(block_of, return_index=True)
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


class _Window:
    """The blocks of one window, each as read (joining them would copy them all)."""

    def __init__(self, source: BlockSource, spans: dict[int, tuple[int, int]], blocks: np.ndarray) -> None:
        self.memory = source.memory
        self.blocks = {} if self.memory is not None else {int(k): source.read(*spans[int(k)]) for k in blocks}
        self.starts = {int(k): spans[int(k)][0] for k in blocks}

    def block(self, k: int) -> tuple[Block, int]:
        """Block k and the global row of its first row."""
        if self.memory is not None:
            return self.memory, 0
        return self.blocks[k], self.starts[k]


class _WindowReader:
    """The windows a worker needs, in order, each read once; with `read_ahead` the next one is
    read in a background thread while the current one is being batched."""

    def __init__(self, ds: BlockDataset, lay: EpochLayout, needed: list[int], read_ahead: bool) -> None:
        self.ds, self.lay = ds, lay
        self.next = dict(zip(needed, needed[1:]))
        self.ready: dict[int, _Window] = {}
        self.pending: dict[int, Future] = {}
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="bivo-read-ahead") if read_ahead else None

    def _load(self, u: int) -> _Window:
        return _Window(self.ds.source, self.ds._spans, self.lay.windows[u])

    def get(self, u: int) -> _Window:
        if u not in self.ready:
            fut = self.pending.pop(u, None)
            self.ready[u] = fut.result() if fut is not None else self._load(u)
            nxt = self.next.get(u)
            if self.pool is not None and nxt is not None and nxt not in self.ready and nxt not in self.pending:
                self.pending[nxt] = self.pool.submit(self._load, nxt)
        return self.ready[u]

    def release_before(self, u: int) -> None:
        # A worker's windows are visited in increasing order: the ones before u are done.
        for k in [k for k in self.ready if k < u]:
            del self.ready[k]

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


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
        if in_memory:
            source.load()

    def _block_spans(self) -> dict[int, tuple[int, int]]:
        # Read only from the first to the last allowed row of each block: chunks wholly
        # outside the allowed rows (other splits) are not decompressed.
        block_of = np.searchsorted(self._bounds, self.rows, side="right") - 1
        blocks, first = np.unique(block_of, return_index=True)
        last = np.append(first[1:], len(self.rows)) - 1
        return {int(b): (int(self.rows[f]), int(self.rows[e]) + 1) for b, f, e in zip(blocks, first, last)}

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

    def finish(self, batch: Batch | Packed) -> Batch:
        """The final batch from a yielded one (unpacked, then `source.finish`)."""
        # DataLoader's conversion and pinning turn the packed tuple into a list.
        return self.source.finish(unpack(batch) if isinstance(batch, (tuple, list)) else batch)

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
        return batches[w::n]  # round-robin: the DataLoader returns them in row order

    def iter_batches(self) -> Iterator[Batch]:
        """This rank's and this worker's batches of the current epoch, in order."""
        batches = self._my_batches()
        if not batches:
            return
        lay = self.layout()
        # All of this worker's rows at once (vectorised, once per epoch): put each batch's
        # rows in block order and find the runs of one block (the parts of a batch).
        sizes = np.array([b - a for a, b in batches])
        rows = np.concatenate([lay.order[a:b] for a, b in batches])
        batch_of = np.repeat(np.arange(len(batches)), sizes)
        block_of = np.searchsorted(self._bounds, rows, side="right") - 1
        by_block = np.lexsort((block_of, batch_of))  # stable: batch, then block
        rows, block_of = rows[by_block], block_of[by_block]
        run_starts = np.flatnonzero(np.diff(block_of) != 0) + 1
        batch_starts = np.append(0, np.cumsum(sizes))
        runs = np.union1d(np.append(run_starts, batch_starts[1:-1]), [0])  # a run never spans batches
        run_stops = np.append(runs[1:], len(rows))
        first_run = np.searchsorted(runs, batch_starts)
        memory = self.source.memory is not None
        first_window = np.searchsorted(lay.offsets, [a for a, _ in batches], side="right") - 1
        last_window = np.searchsorted(lay.offsets, [b - 1 for _, b in batches], side="right") - 1
        needed = list(dict.fromkeys(u for u0, u1 in zip(first_window, last_window) for u in range(u0, u1 + 1)))
        reader = _WindowReader(self, lay, needed, self.read_ahead and not memory)
        try:
            for i, (u0, u1) in enumerate(zip(first_window, last_window)):
                for u in range(u0, u1 + 1):
                    reader.get(u)  # in window order, so that reading ahead follows it
                parts = []
                for r in range(first_run[i], first_run[i + 1]):
                    k = int(block_of[runs[r]])
                    block, base = reader.get(int(lay.window_of[k])).block(k)
                    parts.append((block, rows[runs[r] : run_stops[r]] - base))
                reader.release_before(u1)
                yield self.source.collate(parts)
        finally:
            reader.close()

    def __iter__(self) -> Iterator[Batch]:
        if self.batch_size is not None:
            yield from map(pack, self.iter_batches()) if self.pack_batches else self.iter_batches()
            return
        for batch in self.iter_batches():
            batch = self.finish(batch)
            for i in range(len(batch["row"])):
                yield {k: v[i] for k, v in batch.items()}


class EpochLoader(DataLoader):
    """A DataLoader over a `BlockDataset`: sets its epoch before every pass, finishes batches.

    `epoch_fn` returns the epoch to use (e.g. Lightning's `trainer.current_epoch`), or None
    to keep the dataset's own. The dataset yields whole batches (`batch_size=None` here);
    workers send them collated (compact) and packed, and the main process finishes them.
    """

    def __init__(self, dataset: BlockDataset, epoch_fn: Callable[[], int | None] | None = None, **kwargs: Any) -> None:
        if dataset.batch_size is None or kwargs.setdefault("batch_size", None) is not None:
            raise ValueError("EpochLoader batches in the dataset: give BlockDataset a batch_size, not the loader")
        dataset.pack_batches = kwargs.get("num_workers", 0) > 0
        super().__init__(dataset, **kwargs)
        self.epoch_fn = epoch_fn

    def __iter__(self):  # noqa: ANN204 - DataLoader's own iterator type is private
        if self.epoch_fn is not None and (epoch := self.epoch_fn()) is not None:
            self.dataset.set_epoch(epoch)
        return map(self.dataset.finish, super().__iter__())
