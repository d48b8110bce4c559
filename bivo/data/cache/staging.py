"""Staging: each scene computed in a worker, checked and written to its own `.npz`; the build's process pool."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import re
import time
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from tqdm import tqdm

from bivo.errors import BivoError

from .scene_checks import normalize_scene
from .schema import SCHEMA_VERSION


class Job(Protocol):
    """A unit of work: any picklable object with a stable, unique `key` (e.g. the scene name)."""

    key: str


ProcessFn = Callable[[Any], Mapping[str, np.ndarray]]

_META = "__meta__"


def stage_name(key: str) -> str:
    """A safe, unique file name for a job key (readable prefix + hash of the exact key)."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", key)[:80]
    return f"{safe}-{hashlib.sha1(key.encode()).hexdigest()[:10]}.npz"


def _write_stage(path: Path, arrays: Mapping[str, np.ndarray], meta: dict) -> None:
    """Write a stage file atomically: temp file, rename.

    Not fsynced: a stage cut short by a crash fails the CRC check of every member that a
    resumed run makes (`valid_stage_meta`), and is then computed again; the store is fsynced.
    """
    payload = {p.replace("/", "."): a for p, a in arrays.items()}
    payload[_META] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **payload)
    os.replace(tmp, path)


def read_stage_meta(path: Path, full_check: bool) -> dict | None:
    """The metadata of a stage file, or None if it is missing, truncated or corrupt."""
    try:
        with zipfile.ZipFile(path) as zf:
            if full_check and zf.testzip() is not None:  # CRC of every member
                return None
            with zf.open(_META + ".npy") as fh:
                return json.loads(np.lib.format.read_array(fh).tobytes())
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError):
        return None


def stage_job(
    process_fn: ProcessFn, job: Any, stage_dir: str, stage_hash: str, expect: dict
) -> tuple[str, int]:
    """Worker body: compute one scene, validate it, stage it. Returns (key, frames)."""
    key = job.key
    try:
        arrays = process_fn(job)
    except BivoError as err:
        raise BivoError(f"scene {key!r}: {err}") from None
    except Exception as err:
        if hasattr(err, "add_note"):
            err.add_note(f"while preprocessing scene {key!r}")
        raise
    clean, counts = normalize_scene(arrays, key, expect)
    meta = {
        "key": key,
        "stage_hash": stage_hash,
        "schema_version": SCHEMA_VERSION,
        "counts": counts,
        "shapes": {p: list(a.shape) for p, a in clean.items()},
        "split": str(clean["scenes/split"][0]),
    }
    _write_stage(Path(stage_dir) / stage_name(key), clean, meta)
    return key, counts["frames"]


def valid_stage_meta(path: Path, key: str, stage_hash: str) -> dict | None:
    """The metadata of the stage file of `key`, if it is whole (every CRC checked) and of this `stage_hash`."""
    meta = read_stage_meta(path, full_check=True)
    if meta is None or meta.get("key") != key or meta.get("stage_hash") != stage_hash:
        return None
    return meta


def stage_jobs(
    todo: Sequence[Any],
    process_fn: ProcessFn,
    stage_dir: Path,
    stage_hash: str,
    expect: dict,
    bar: tqdm,
    submit: Callable[..., Any] | None,
) -> None:
    """Compute and stage `todo`, in-process (`submit` None) or in the pool; the bar counts scenes."""
    t0, frames = time.monotonic(), 0

    def done(n_frames: int) -> None:
        nonlocal frames
        frames += n_frames
        bar.update(1)
        bar.set_postfix(frames_per_s=f"{frames / max(time.monotonic() - t0, 1e-9):.1f}")

    args = (str(stage_dir), stage_hash, expect)
    if submit is None:
        for job in todo:
            done(stage_job(process_fn, job, *args)[1])
        return
    pending = {submit(stage_job, process_fn, job, *args) for job in todo}
    while pending:
        finished, pending = wait(pending, return_when=FIRST_COMPLETED)
        for fut in finished:
            done(fut.result()[1])


@contextmanager
def worker_pool(
    workers: int, start_method: str, initializer: Callable[..., None] | None, initargs: tuple, stage_dir: Path
) -> Iterator[Callable[..., Any] | None]:
    """The `submit` of a process pool for staging and assembly (None: run in this process)."""
    if workers <= 1:
        if initializer is not None:
            initializer(*initargs)
        yield None
        return
    ctx = multiprocessing.get_context(start_method)
    pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=initializer, initargs=initargs)
    try:
        yield pool.submit
    except BrokenProcessPool:
        pool.shutdown(wait=False, cancel_futures=True)
        raise BivoError(
            f"a worker process died (killed, or out of memory?); finished scenes are staged in "
            f"{stage_dir}: rerun to resume, with fewer workers if memory is short"
        ) from None
    except KeyboardInterrupt:
        # Stop now: a worker killed mid-write leaves only a temp file, which the next run drops.
        procs = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.terminate()
        raise
    except BaseException:
        # Let scenes already running finish and stage (they count on the next run), drop the rest.
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)

