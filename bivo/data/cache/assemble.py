"""Assembly of staged scenes into one Zarr store, in chunk-aligned tasks that can run in parallel.

The parent creates the store's metadata (every group and array, the coordinate arrays and
`scenes/bivo_split`), then cuts each array's rows into tasks of whole chunks. A task reads the
rows it needs straight from the staged `.npz` files (scene order, index offsets added), and
writes its chunks; no two tasks write the same chunk, so any number of worker processes give
the same bytes. Each staged scene is read once per array, plus once more where it straddles
two tasks. The root attrs, consolidated metadata, fsync and `complete: true` come last.
"""

from __future__ import annotations

import os
import warnings
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from tqdm import tqdm
from zarr.codecs import BloscCodec, Crc32cCodec

from bivo.data.splits import split_scenes
from bivo.errors import BivoError

from .publish import fsync_tree
from .schema import BUILT_ARRAYS, COORD_SPECS, COORDS, COUNT_ATTRS, GROUP_DIMS, ArraySpec, coordinate_values

#: Arrays the builder computes over all scenes (never staged per scene).
GLOBAL_ARRAYS = ("scenes/bivo_split",)
#: Raw bytes one task writes at most (a whole chunk always, even when larger).
TASK_BYTES = 16 << 20


def codecs(spec: ArraySpec | None, is_str: bool, itemsize: int) -> list:
    """Blosc zstd, then a crc32c checksum of each stored chunk (checked on every decode).

    Byte shuffle for multi-byte numbers; bit shuffle for uint8/bool grids and masks, whose
    values use a few bits of each byte (about a third smaller than no shuffle on occupancy
    grids); no shuffle for strings.
    """
    if is_str:
        shuffle = "noshuffle"
    elif itemsize == 1:
        shuffle = "bitshuffle"
    else:
        shuffle = "shuffle"
    return [BloscCodec(cname="zstd", clevel=5, shuffle=shuffle), Crc32cCodec()]


@dataclass(frozen=True)
class Piece:
    """Rows [lo, hi) of one staged scene's array, to which `offset` is added (index arrays)."""

    stage: str
    lo: int
    hi: int
    offset: int


@dataclass(frozen=True)
class Task:
    """Rows [start, stop) of the store array `path` (whole chunks), made of `pieces` in order."""

    path: str
    start: int
    stop: int
    pieces: tuple[Piece, ...]
    nbytes: int  # raw bytes written


def member(path: str) -> str:
    """The npz member name of a store array path."""
    return path.replace("/", ".")


def create_store(tmp: Path, totals: Mapping[str, int], sizes: Mapping[str, int], attrs: Mapping,
                 scene_splits: Sequence[str]) -> None:
    """Every group and array of the store (metadata), plus the coordinate arrays and bivo_split."""
    root = zarr.open_group(str(tmp), mode="w-", zarr_format=3)
    for g in GROUP_DIMS:
        root.create_group(g)
    for spec in BUILT_ARRAYS:
        shape = (totals[spec.group], *(sizes[d] for d in spec.dims[1:]))
        root[spec.group].create_array(
            spec.name,
            shape=shape,
            dtype=str if spec.is_str else spec.dtype,
            chunks=spec.chunk_shape(sizes, shape[0]),
            compressors=codecs(spec, spec.is_str, spec.np_dtype.itemsize),
            fill_value="" if spec.is_str else 0,
            dimension_names=spec.dims,
            attributes=spec.zarr_attributes(),
            # Every chunk is stored, even all-zero ones, so a deleted chunk is a detectable fault.
            config={"write_empty_chunks": True},
        )
    for path, values in coordinate_values(attrs).items():
        c = COORD_SPECS[path]
        arr = root[c.group].create_array(
            c.name, shape=values.shape, dtype=str if c.is_str else c.dtype, chunks=(max(1, len(values)),),
            compressors=codecs(None, c.is_str, 8), fill_value="" if c.is_str else 0, dimension_names=(c.dim,),
            attributes={"description": c.description, **({"units": c.units} if c.units else {})},
            config={"write_empty_chunks": True},
        )
        with zarr.config.set({"array.write_empty_chunks": True}):
            arr[:] = values
    names = np.full(len(scene_splits), "", dtype=object)
    for name, rows in split_scenes(scene_splits, "official").items():
        names[rows] = name
    with zarr.config.set({"array.write_empty_chunks": True}):  # all-empty names (nuScenes test) too
        root["scenes/bivo_split"][:] = names


def plan_tasks(totals: Mapping[str, int], sizes: Mapping[str, int], stages: Sequence[str],
               counts: Sequence[Mapping[str, int]]) -> list[Task]:
    """Chunk-aligned write tasks for every staged array, largest arrays first."""
    starts = {g: np.concatenate([[0], np.cumsum([int(c[g]) for c in counts])]).astype(np.int64) for g in GROUP_DIMS}
    tasks: list[Task] = []
    for spec in sorted(BUILT_ARRAYS, key=lambda s: -s.row_bytes(sizes) * totals[s.group]):
        if spec.path in GLOBAL_ARRAYS:
            continue
        n = totals[spec.group]
        chunk = spec.chunk_shape(sizes, n)[0]
        rows = chunk * max(1, TASK_BYTES // max(1, chunk * spec.row_bytes(sizes)))
        bounds = starts[spec.group]
        off = starts[spec.points_into] if spec.points_into is not None else None
        for a in range(0, n, rows):
            b = min(a + rows, n)
            first = int(np.searchsorted(bounds, a, side="right")) - 1
            last = int(np.searchsorted(bounds, b, side="left"))
            pieces = []
            for i in range(first, last):
                lo, hi = max(a, bounds[i]) - bounds[i], min(b, bounds[i + 1]) - bounds[i]
                if hi > lo:
                    pieces.append(Piece(stages[i], int(lo), int(hi), int(off[i]) if off is not None else 0))
            tasks.append(Task(spec.path, a, b, tuple(pieces), (b - a) * spec.row_bytes(sizes)))
    return tasks


def _read(stage: str, name: str, cache: dict[str, Any]) -> np.ndarray:
    if stage not in cache:
        cache.clear()  # one scene file open at a time
        cache[stage] = np.load(stage, allow_pickle=False)
    return cache[stage][name]


def write_task(tmp: str, task: Task) -> int:
    """Worker body: read the task's rows from the staged scenes and write its chunks. Returns rows."""
    spec = next(s for s in BUILT_ARRAYS if s.path == task.path)
    opened: dict[str, Any] = {}
    parts = []
    try:
        for p in task.pieces:
            data = _read(p.stage, member(task.path), opened)[p.lo : p.hi]
            if spec.points_into is not None:
                data = data + data.dtype.type(p.offset)
            parts.append(data)
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as err:
        stage = p.stage
        try:
            os.unlink(stage)
        except OSError:
            pass
        raise BivoError(f"staged scene {Path(stage).name} is unreadable ({err}); it was removed: rerun to redo it") \
            from None
    finally:
        for npz in opened.values():
            npz.close()
    block = np.concatenate(parts) if len(parts) > 1 else parts[0]
    # Every chunk is stored, even all-zero ones (a runtime setting, not part of the metadata).
    with zarr.config.set({"array.write_empty_chunks": True}):
        arr = zarr.open_array(os.path.join(tmp, task.path), mode="r+", zarr_format=3)
        arr[task.start : task.stop] = block.astype(object) if spec.is_str else block
    return task.nbytes


def run_tasks(tmp: Path, tasks: Iterable[Task], submit: Callable[..., Any] | None,
              done: Callable[[int], None]) -> None:
    """Run `write_task` for every task: in this process (`submit` None) or through a pool's submit."""
    tasks = list(tasks)
    if submit is None:
        for t in tasks:
            done(write_task(str(tmp), t))
        return
    from concurrent.futures import FIRST_COMPLETED, wait

    pending = {submit(write_task, str(tmp), t) for t in tasks}
    while pending:
        finished, pending = wait(pending, return_when=FIRST_COMPLETED)
        for fut in finished:
            done(fut.result())


def totals_and_sizes(
    keys: Sequence[str], metas: Sequence[dict], expect: dict
) -> tuple[dict[str, int], dict[str, int]]:
    """Total rows per group and the size of every dim, checked consistent across the scenes `keys`."""
    totals = {g: 0 for g in GROUP_DIMS}
    sizes: dict[str, int] = dict(expect["sizes"])
    owner: dict[str, str] = {}
    for key, meta in zip(keys, metas, strict=True):
        for g in GROUP_DIMS:
            totals[g] += int(meta["counts"][g])
        for spec in BUILT_ARRAYS:
            if spec.path in GLOBAL_ARRAYS:
                continue
            shape = meta["shapes"][spec.path]
            if shape[0] == 0:
                continue
            for d, size in zip(spec.dims[1:], shape[1:], strict=True):
                ref = sizes.setdefault(d, size)
                owner.setdefault(d, key)
                if size != ref:
                    raise BivoError(
                        f"scene {key!r}: {spec.path} dim {d} has size {size}, but "
                        f"{owner.get(d, 'the attrs')!r} has {ref}; all scenes must agree"
                    )
    for spec in BUILT_ARRAYS:  # dims seen in no scene at all (every such array empty)
        if spec.path in GLOBAL_ARRAYS:
            continue
        for d in spec.dims[1:]:
            sizes.setdefault(d, 0)
    return totals, sizes


def assemble_store(
    tmp: Path,
    keys: Sequence[str],
    stages: Sequence[str],
    metas: Sequence[dict],
    expect: dict,
    root_attrs: dict,
    progress: bool,
    submit: Callable[..., Any] | None,
) -> None:
    """Write the store at `tmp` from the staged scenes (`stages`: their files, in scene order),
    in tasks run in the pool when `submit` is given, then finish it (`finish_store`)."""
    totals, sizes = totals_and_sizes(keys, metas, expect)
    if totals["frames"] == 0:
        raise BivoError("no frames: every scene is empty")
    create_store(tmp, totals, sizes, root_attrs, [m.get("split", "") for m in metas])
    tasks = plan_tasks(totals, sizes, stages, [m["counts"] for m in metas])
    total = sum(t.nbytes for t in tasks)
    with tqdm(total=total, desc="assemble", unit="B", unit_scale=True, disable=not progress) as bar:
        run_tasks(tmp, tasks, submit, bar.update)
    finish_store(tmp, root_attrs, totals)


def finish_store(tmp: Path, root_attrs: Mapping, totals: Mapping[str, int]) -> None:
    """Root attrs and row counts, consolidated metadata, fsync of every file; `complete: true` last."""
    root = zarr.open_group(str(tmp), mode="r+", zarr_format=3)
    root.update_attributes({**root_attrs, **{COUNT_ATTRS[g]: totals[g] for g in GROUP_DIMS}})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "consolidated metadata is not in the v3 spec yet"
        zarr.consolidate_metadata(str(tmp))
    fsync_tree(tmp)
    final = zarr.open_group(str(tmp), mode="r+", zarr_format=3)
    final.update_attributes({"complete": True})
    with open(tmp / "zarr.json", "rb+") as fh:
        os.fsync(fh.fileno())


__all__ = ["GLOBAL_ARRAYS", "COORDS", "Piece", "Task", "assemble_store", "codecs", "create_store", "finish_store",
           "plan_tasks", "run_tasks", "totals_and_sizes", "write_task"]
