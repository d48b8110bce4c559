"""`ChunkBlockSampler`: chunk-local shuffling and rank sharding for map-style cache datasets.

A random read of one row decompresses a whole chunk, so an epoch is ordered block by block:
the blocks (chunk-aligned runs of items) are permuted, consecutive runs of `window` of them
form a shuffle window, and the items of a window are permuted together. Ranks take
contiguous equal shares of that order (the last `N mod W` items are dropped for the epoch, as
`DistributedSampler(drop_last=True)` does), so each rank reads its own windows. Given the
loader's `batch_size` and `num_workers`, the items of each batch come sorted by (block,
item), and the batches are arranged for the DataLoader's round-robin assignment of batches
to workers: worker w fetches the w-th contiguous share of the batches, so it decodes only the
windows of its share. The order depends only on (seed, epoch, rank, world size, batch size,
workers); see docs/datasets.md.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import torch.distributed as dist
from torch.utils.data import DistributedSampler


def resolve_distributed(rank: int | None = None, world_size: int | None = None) -> tuple[int, int]:
    """(rank, world size): the given values, else `torch.distributed`'s, else (0, 1)."""
    if rank is not None and world_size is not None:
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} out of range for world size {world_size}")
        return int(rank), int(world_size)
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _sort_batches(items: np.ndarray, key: np.ndarray, batch_size: int) -> np.ndarray:
    """`items` (distinct ints in [0, n)) sorted by `key[items]` (ints >= 0) within each
    consecutive run of `batch_size` (the batches; the last may be short). Sorting one int64
    per item, `key * n + item`, row by row of a [batches, batch_size] view is several times
    faster than one argsort of the epoch; `np.lexsort` where that int could overflow."""
    if not len(items):
        return items
    n = int(items.max()) + 1
    if (int(key.max()) + 1) * n >= 2**62:
        return items[np.lexsort((items, key[items], np.arange(len(items)) // batch_size))]
    packed = key[items] * n + items
    full = len(packed) // batch_size * batch_size
    packed[:full].reshape(-1, batch_size).sort(axis=1)
    packed[full:].sort()
    return packed % n


class ChunkBlockSampler(DistributedSampler):
    """Item indices of a map-style dataset, shuffled block-locally and sharded by rank.

    `blocks` int [N] is the block of each item, non-decreasing (`dataset.block_ids()`). An
    epoch's order is drawn from `(seed, epoch)` (`set_epoch`, as for `DistributedSampler`;
    Lightning calls it every epoch). Rank r of W takes the r-th contiguous `N // W` items of
    it; `shuffle=False` keeps dataset order and every item (ranks get `N // W` or `N // W + 1`).
    `batch_size` and `num_workers`, when given, must be the DataLoader's: see the module doc.
    `num_replicas` and `rank` default to `torch.distributed`'s, else 1 and 0.
    """

    def __init__(self, blocks: np.ndarray | Sequence[int], shuffle: bool = True, seed: int = 0, window: int = 1,
                 num_replicas: int | None = None, rank: int | None = None, batch_size: int | None = None,
                 num_workers: int = 0) -> None:
        # DistributedSampler's own __init__ wants a dataset and an initialised process group;
        # its attributes are set here, so Lightning sees a distributed sampler and injects none.
        self.blocks = np.asarray(blocks, np.int64)
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if len(self.blocks) and (np.diff(self.blocks) < 0).any():
            raise ValueError("blocks must be non-decreasing (items in block order)")
        self.rank, self.num_replicas = resolve_distributed(rank, num_replicas)
        self.shuffle, self.seed, self.window = shuffle, int(seed), int(window)
        self.batch_size, self.num_workers = batch_size, int(num_workers)
        self.epoch, self.drop_last, self.dataset = 0, True, None
        a, b = self._rank_span()
        self.num_samples = b - a
        self.total_size = self.num_samples * self.num_replicas

    def _rank_span(self) -> tuple[int, int]:
        n, w, r = len(self.blocks), self.num_replicas, self.rank
        if self.shuffle:
            return r * (n // w), (r + 1) * (n // w)
        return r * n // w, (r + 1) * n // w

    def _block_ranks(self) -> tuple[np.ndarray, np.ndarray]:
        """(order, block_rank): the epoch's item order, and each item's block's place in it."""
        n = len(self.blocks)
        first = np.flatnonzero(np.diff(self.blocks, prepend=-1)) if n else np.zeros(0, np.int64)
        ends = np.append(first[1:], n)
        if not self.shuffle:
            return np.arange(n, dtype=np.int64), np.repeat(np.arange(len(first)), ends - first)
        rng = np.random.default_rng([self.seed, self.epoch])
        perm = rng.permutation(len(first))
        parts, place = [], np.empty(len(first), np.int64)
        place[perm] = np.arange(len(first))
        for w in range(0, len(perm), self.window):
            window = np.concatenate([np.arange(first[i], ends[i]) for i in perm[w : w + self.window]])
            parts.append(window[rng.permutation(len(window))])
        order = np.concatenate(parts).astype(np.int64) if parts else np.zeros(0, np.int64)
        return order, np.repeat(place, ends - first)

    def order(self) -> np.ndarray:
        """The whole epoch's item order, before the rank's share is taken."""
        return self._block_ranks()[0]

    def dropped(self) -> np.ndarray:
        """Items left out of this epoch so that every rank gets the same count (sorted)."""
        order = self.order()
        kept = (len(order) // self.num_replicas) * self.num_replicas if self.shuffle else len(order)
        return np.sort(order[kept:])

    def indices(self) -> np.ndarray:
        """This rank's items of the epoch, in the order the DataLoader should batch them."""
        order, block_rank = self._block_ranks()
        a, b = self._rank_span()
        mine = order[a:b]
        if self.batch_size is None or not len(mine):
            return mine
        # Inside a batch: by block, then item (the order inside a batch carries no meaning).
        mine = _sort_batches(mine, block_rank, self.batch_size)
        n_batches, n = -(-len(mine) // self.batch_size), self.num_workers
        if not self.shuffle or n <= 1 or n_batches < 2:
            return mine
        # Worker w gets the w-th contiguous share of batches; DataLoader hands batch i to worker
        # i mod n, so the shares are interleaved (exhausted shares skipped).
        share = np.searchsorted([(w + 1) * n_batches // n for w in range(n)], np.arange(n_batches), side="right")
        local = np.arange(n_batches) - np.array([w * n_batches // n for w in range(n)])[share]
        by_batch = np.lexsort((share, local))
        starts = by_batch * self.batch_size
        sizes = np.minimum(starts + self.batch_size, len(mine)) - starts
        return np.concatenate([mine[s : s + k] for s, k in zip(starts, sizes)])

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices().tolist())

    def __len__(self) -> int:
        return self.num_samples
