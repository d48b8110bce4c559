"""`build_cache`: run a per-scene function in parallel, stage each scene, assemble one store, publish it.

Its steps live beside it: the checks of its inputs in `scene_checks.py`, staging and the process
pool in `staging.py`, assembly in `assemble.py`, the lock and the atomic swap of the output in
`publish.py`, the hashes in `hashing.py`. docs/cache-format.md ("How a cache is built") gives the
flow and why each step is there.
"""

from __future__ import annotations

import glob
import os
import shutil
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from tqdm import tqdm

import bivo
from bivo.data.jsonable import jsonable
from bivo.errors import BivoError

from .assemble import assemble_store
from .hashing import canonical_json, config_hash, stage_hash
from .publish import build_lock, is_bivo_store, publish, recover_swap, remove_path, sibling
from .scene_checks import check_attrs, normalize_scene, scene_expectations
from .schema import SCHEMA_VERSION
from .staging import Job, ProcessFn, read_stage_meta, stage_jobs, stage_name, valid_stage_meta, worker_pool

__all__ = ["Job", "ProcessFn", "build_cache", "canonical_json", "config_hash", "normalize_scene"]


def build_cache(
    out: str | Path,
    jobs: Sequence[Any],
    process_fn: ProcessFn,
    attrs: dict,
    config: dict,
    workers: int,
    overwrite: bool,
    progress: bool = True,
    *,
    start_method: str = "spawn",
    initializer: Callable[..., None] | None = None,
    initargs: tuple = (),
) -> Path:
    """Build the cache at `out` from `process_fn(job)` for every job, in the order of `jobs`.

    `process_fn` is a module-level (picklable) function returning one scene's arrays keyed
    "group/array" with scene-local indices (see `schema.BUILT_ARRAYS`). `attrs` holds the root
    attributes listed in `schema.CALLER_ATTRS` (plus any extra JSON); `config` is the full
    preprocessing config, stored with its hash. `workers <= 1` runs in this process.
    Workers start with `start_method` ("spawn": safe with threads and torch) and run
    `initializer(*initargs)` once each (e.g. to load the devkit tables once per worker).
    Resumes from staged scenes of an interrupted run with the same config. Returns `out`.
    """
    # Everything cheap is checked first, so that a bad call fails before any work.
    out = _local_output(out)
    jobs = _checked_jobs(jobs)
    root_attrs, shash = _root_attrs(attrs, config)
    _check_output_folder(out, overwrite)

    with build_lock(sibling(out, ".lock")):
        recover_swap(out)
        _check_replaceable(out, overwrite)
        stage_dir = _open_stage_dir(out, shash)
        expect = scene_expectations(attrs)
        metas = _resumable_metas(jobs, stage_dir, shash)
        todo = [job for job in jobs if job.key not in metas]
        tmp = sibling(out, f".assembling-{shash}")
        remove_path(tmp)
        with worker_pool(workers, start_method, initializer, initargs, stage_dir) as submit:
            with tqdm(
                total=len(jobs), initial=len(metas), desc="preprocess", unit="scene", disable=not progress
            ) as bar:
                stage_jobs(todo, process_fn, stage_dir, shash, expect, bar, submit)
            metas.update(_new_metas(todo, stage_dir))
            with _removed_on_failure(tmp):
                assemble_store(tmp, [j.key for j in jobs], [str(stage_dir / stage_name(j.key)) for j in jobs],
                               [metas[j.key] for j in jobs], expect, root_attrs, progress, submit)
        with _removed_on_failure(tmp):
            publish(tmp, out, overwrite)
        shutil.rmtree(stage_dir, ignore_errors=True)
    _note_stale_stages(out, progress)
    return out


def _local_output(out: str | Path) -> Path:
    """`out` as an absolute local path (a cache is never built straight onto remote storage)."""
    out = Path(out)
    if "://" in str(out):
        raise BivoError(f"{out}: a cache is built on a local path (copy it to remote storage afterwards)")
    return out.absolute()


def _checked_jobs(jobs: Sequence[Any]) -> list[Any]:
    """`jobs` as a list, checked to be non-empty with unique non-empty str keys."""
    jobs = list(jobs)
    keys = [getattr(job, "key", None) for job in jobs]
    if not keys:
        raise BivoError("no scenes to preprocess")
    if not all(isinstance(k, str) and k for k in keys):
        raise TypeError("every job needs a non-empty str attribute `key`")
    dup = sorted({k for k in keys if keys.count(k) > 1}) if len(set(keys)) != len(keys) else []
    if dup:
        raise BivoError(f"duplicate scene keys: {', '.join(dup[:5])}")
    return jobs


def _root_attrs(attrs: Mapping, config: Mapping) -> tuple[dict, str]:
    """The store's root attrs (the caller's, checked, plus schema version, config and its hash),
    and the stage hash of this build."""
    check_attrs(attrs)
    try:
        chash = config_hash(config)
        shash = stage_hash(config, attrs)
        canonical_json(attrs)
    except (TypeError, ValueError) as err:
        raise BivoError(f"config or attrs are not plain JSON: {err}") from None
    root_attrs = {
        **jsonable(attrs),
        "schema_version": SCHEMA_VERSION,
        "bivo_version": attrs.get("bivo_version", bivo.__version__),
        "config": jsonable(config),
        "config_hash": chash,
    }
    return root_attrs, shash


def _check_output_folder(out: Path, overwrite: bool) -> None:
    """Create the folder of `out`, check that it is writable and that `out` may be written."""
    parent = out.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise BivoError(f"cannot create output folder {parent}: {err.strerror or err}") from None
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise BivoError(f"output folder {parent} is not writable")
    if (out.exists() or out.is_symlink()) and not overwrite:
        raise BivoError(f"{out} exists; pass --overwrite to replace it")


def _check_replaceable(out: Path, overwrite: bool) -> None:
    """An existing `out` is replaced only with `overwrite`, and only when it is a bivo cache (under the lock)."""
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise BivoError(f"{out} exists; pass --overwrite to replace it")
        if not is_bivo_store(out):
            raise BivoError(
                f"{out} exists and is not a bivo cache; not replacing it (remove it yourself)"
            )


def _open_stage_dir(out: Path, shash: str) -> Path:
    """The staging folder of this build, created if new, without the temp files of a killed run."""
    stage_dir = sibling(out, f".staging-{shash}")
    try:
        stage_dir.mkdir(exist_ok=True)
    except OSError as err:
        raise BivoError(f"cannot write in {out.parent}: {err.strerror or err}") from None
    for leftover in stage_dir.glob("*.tmp"):  # temp files of a run killed mid-write
        leftover.unlink()
    return stage_dir


def _resumable_metas(jobs: Sequence[Any], stage_dir: Path, shash: str) -> dict[str, dict]:
    """Job key -> stage metadata, for the jobs an earlier run staged whole (every CRC checked)."""
    metas: dict[str, dict] = {}
    for job in jobs:
        meta = valid_stage_meta(stage_dir / stage_name(job.key), job.key, shash)
        if meta is not None:
            metas[job.key] = meta
    return metas


def _new_metas(todo: Sequence[Any], stage_dir: Path) -> dict[str, dict]:
    """Job key -> stage metadata, for the jobs this run just staged."""
    metas: dict[str, dict] = {}
    for job in todo:
        meta = read_stage_meta(stage_dir / stage_name(job.key), full_check=False)
        if meta is None:
            raise BivoError(f"staged scene {job.key!r} vanished from {stage_dir}; rerun")
        metas[job.key] = meta
    return metas


@contextmanager
def _removed_on_failure(path: Path) -> Iterator[None]:
    """Remove `path` when the block raises anything (Ctrl-C included), then re-raise."""
    try:
        yield
    except BaseException:
        remove_path(path)
        raise


def _note_stale_stages(out: Path, progress: bool) -> None:
    """Name, on stderr, the staging folders of other configs left beside `out` (when `progress`)."""
    stale = sorted(p.name for p in out.parent.glob(f"{glob.escape(out.name)}.staging-*"))
    if stale and progress:
        print(
            f"note: staging folders of other configs remain beside {out}: {', '.join(stale)}", file=sys.stderr
        )
