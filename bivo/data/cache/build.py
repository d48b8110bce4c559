"""Build a cache: run a per-scene function in parallel, stage each scene, assemble one store.

The flow, and why each step is there:

1. Check everything cheap first (output, parent folder, attrs, job keys), so that a bad
   call fails before any work.
2. Run `process_fn` over the jobs not yet staged, in a process pool. Each worker validates
   its scene against the schema and writes it to `<out>.staging-<stage_hash>/` as an
   uncompressed `.npz` (temp file, rename; every member carries a CRC-32, checked when a run
   resumes, so a stage cut short by a crash is redone), and an interrupted run (Ctrl-C,
   SIGKILL, power loss) resumes by skipping staged scenes. `stage_hash` covers the config,
   the caller's attrs, the schema and bivo versions, so a changed config never picks up
   stale stages.
3. Assemble (`assemble.py`) in job order (never completion order) into
   `<out>.assembling-<stage_hash>/`: the parent writes the metadata, the same pool writes the
   chunks in chunk-aligned tasks read straight from the stages (index offsets added), so the
   bytes do not depend on the worker count. Root attrs go in, metadata is consolidated, files
   are fsynced, and `complete: true` is written last.
4. Publish with a rename; an existing output (with `overwrite`) is first renamed to
   `<out>.previous` and deleted only once the new store is in place. A lock file
   `<out>.lock` keeps two builds from writing the same output at once.
"""

from __future__ import annotations

import glob
import hashlib
import json
import multiprocessing
import os
import re
import shutil
import sys
import time
import warnings
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import zarr
from tqdm import tqdm

import bivo
from bivo.data.grid import GridSpec
from bivo.data.jsonable import jsonable
from bivo.data.paths import fsync_dir
from bivo.errors import BivoError

from .assemble import GLOBAL_ARRAYS, create_store, plan_tasks, run_tasks
from .schema import (
    BUILDER_ATTRS,
    BUILT_ARRAYS,
    CALLER_ATTRS,
    COUNT_ATTRS,
    DIMS,
    GROUP_DIMS,
    SCHEMA_VERSION,
    STATE_FIELDS,
    ArraySpec,
    sizes_from_attrs,
)
from .verify import index_faults, value_faults


class Job(Protocol):
    """A unit of work: any picklable object with a stable, unique `key` (e.g. the scene name)."""

    key: str


ProcessFn = Callable[[Any], Mapping[str, np.ndarray]]

_META = "__meta__"
_GLOBAL = GLOBAL_ARRAYS


# ----------------------------------------------------------------------------- hashing


def canonical_json(obj: Any) -> str:
    """Canonical JSON: sorted keys, no spaces, ASCII, no NaN (the input of `config_hash`)."""
    return json.dumps(
        jsonable(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )


def config_hash(config: Mapping) -> str:
    """First 16 hex characters of the SHA-256 of the canonical JSON of `config`."""
    return hashlib.sha256(canonical_json(config).encode()).hexdigest()[:16]


def _stage_hash(config: Mapping, attrs: Mapping) -> str:
    """Identity of staged scenes: anything that could change what `process_fn` returns."""
    ident = {
        "schema_version": SCHEMA_VERSION,
        "bivo_version": bivo.__version__,
        "config": config,
        "attrs": attrs,
    }
    return hashlib.sha256(canonical_json(ident).encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- paths


def _sibling(out: Path, suffix: str) -> Path:
    return out.with_name(out.name + suffix)


def _stage_name(key: str) -> str:
    """A safe, unique file name for a job key (readable prefix + hash of the exact key)."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", key)[:80]
    return f"{safe}-{hashlib.sha1(key.encode()).hexdigest()[:10]}.npz"


def _fsync_tree(path: Path) -> None:
    """fsync every file and folder under `path` (data first, so `complete` never precedes it)."""
    for dirpath, _dirs, files in os.walk(path):
        for name in files:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(Path(dirpath))


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


@contextmanager
def _locked(lock: Path) -> Iterator[None]:
    """Exclusive advisory lock on `lock` for the whole build (released when the process dies)."""
    try:
        import fcntl
    except ImportError:  # not on POSIX: no locking, builds must not overlap
        yield
        return
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise BivoError(
                f"{lock}: another bivo preprocess is writing this output; wait for it or stop it"
            ) from None
        try:
            yield
        finally:
            try:
                lock.unlink()  # while still held, so no second build can take a stale lock file
            except OSError:
                pass
    finally:
        os.close(fd)


def _is_bivo_store(path: Path) -> bool:
    try:
        meta = json.loads((path / "zarr.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and "schema_version" in meta.get("attributes", {})


# ----------------------------------------------------------------------------- checks


def _check_attrs(attrs: Mapping) -> None:
    """The caller's attrs must hold the geometry and code tables, and nothing the builder owns."""
    missing = [k for k in CALLER_ATTRS if k not in attrs]
    if missing:
        raise ValueError(f"build_cache attrs lack {', '.join(missing)}")
    owned = [k for k in BUILDER_ATTRS if k in attrs]
    if owned:
        raise ValueError(f"build_cache attrs must not set {', '.join(owned)} (the builder writes them)")
    GridSpec.from_attrs(dict(attrs["ego_grid"]))
    GridSpec.from_attrs(dict(attrs["driver_grid"]))
    if list(attrs["state_fields"]) != list(STATE_FIELDS):
        raise ValueError(f"attrs state_fields must be {list(STATE_FIELDS)} in schema {SCHEMA_VERSION}")
    names = attrs["category_names"]
    if not (
        isinstance(names, (list, tuple)) and all(isinstance(n, str) for n in names) and len(names) <= 256
    ):
        raise ValueError("attrs category_names must be a list of at most 256 strings (uint8 codes)")
    if not all(isinstance(n, str) for n in attrs["road_channels"]):
        raise ValueError("attrs road_channels must be a list of strings")
    if not float(attrs["dt_s"]) > 0:
        raise ValueError(f"attrs dt_s must be positive, got {attrs['dt_s']}")


def _expectations(attrs: Mapping) -> dict[str, Any]:
    """What every scene must agree with: dim sizes fixed by schema or attrs, category count."""
    sizes = {d.name: d.size for d in DIMS.values() if d.size is not None}
    sizes.update(sizes_from_attrs(attrs))
    return {"sizes": sizes, "n_categories": len(attrs["category_names"])}


def _as_str_array(value: Any, where: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind == "U":
        return arr
    if arr.dtype.kind == "O" and all(isinstance(v, str) for v in arr.ravel()):
        return arr.astype(str) if arr.size else np.zeros(arr.shape, "<U1")
    if arr.size == 0:
        return np.zeros(arr.shape, "<U1")
    raise BivoError(f"{where}: expected strings, got dtype {arr.dtype}")


def _cast(spec: ArraySpec, value: Any, where: str) -> np.ndarray:
    """`value` as the schema dtype; only lossless integer and float-to-float casts are allowed."""
    if spec.is_str:
        return _as_str_array(value, where)
    arr = np.asarray(value)
    want = spec.np_dtype
    if arr.dtype == want:
        return arr
    if arr.size == 0 and arr.dtype.kind in "biuf":
        return arr.astype(want)
    if want.kind == "b":
        raise BivoError(f"{where}: expected a bool mask, got dtype {arr.dtype}")
    if want.kind == "f" and arr.dtype.kind in "f":
        return arr.astype(want)
    if want.kind in "iu" and arr.dtype.kind in "iub":
        out = arr.astype(want)
        if not np.array_equal(out, arr):
            raise BivoError(f"{where}: values do not fit {want} (e.g. {arr.min()}..{arr.max()})")
        return out
    raise BivoError(f"{where}: dtype {arr.dtype} cannot be stored as {want}")


def normalize_scene(
    arrays: Mapping[str, Any], key: str, expect: Mapping[str, Any]
) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """Check one scene's dict against the schema and return it in schema dtypes, plus row counts.

    Indices are local to the scene. Raises `BivoError` naming the scene and array at fault.
    """
    if not isinstance(arrays, Mapping):
        raise BivoError(
            f"scene {key!r}: process_fn returned {type(arrays).__name__}, expected a dict of arrays"
        )
    unknown = sorted(set(arrays) - {s.path for s in BUILT_ARRAYS})
    if unknown:
        raise BivoError(f"scene {key!r}: arrays not in schema {SCHEMA_VERSION}: {', '.join(unknown)}")
    unknown += sorted(p for p in _GLOBAL if p in arrays)
    if unknown:
        raise BivoError(f"scene {key!r}: arrays the builder writes itself: {', '.join(unknown)}")
    missing = sorted(s.path for s in BUILT_ARRAYS if not s.builder_fills and s.path not in arrays)
    if missing:
        raise BivoError(f"scene {key!r}: missing arrays {', '.join(missing)}")

    out: dict[str, np.ndarray] = {}
    counts: dict[str, int] = {}
    sizes: dict[str, int] = dict(expect["sizes"])
    for spec in BUILT_ARRAYS:
        if spec.path not in arrays:
            continue
        where = f"scene {key!r}: {spec.path}"
        arr = _cast(spec, arrays[spec.path], where)
        n = arr.shape[0] if arr.ndim else None
        trailing = tuple(sizes.get(d) for d in spec.dims[1:])
        if n == 0 and arr.ndim != len(spec.dims) and None not in trailing:
            arr = arr.reshape((0, *trailing))  # empty tables often come back as shape (0,)
        if arr.ndim != len(spec.dims):
            raise BivoError(f"{where}: shape {list(arr.shape)}, expected dims [{', '.join(spec.dims)}]")
        n = counts.setdefault(spec.group, arr.shape[0])
        if arr.shape[0] != n:
            raise BivoError(f"{where}: {arr.shape[0]} rows, other {spec.group} arrays have {n}")
        for d, size in zip(spec.dims[1:], arr.shape[1:], strict=True):
            if n == 0 and d not in sizes:
                continue  # an empty array says nothing about the sizes of its other dims
            ref = sizes.setdefault(d, size)
            if size != ref:
                raise BivoError(f"{where}: dim {d} has size {size}, expected {ref}")
        out[spec.path] = arr
    if counts["scenes"] != 1:
        raise BivoError(f"scene {key!r}: scenes arrays have {counts['scenes']} rows, expected 1")

    local = {
        "scenes/frame_start": np.zeros(1, np.int64),
        "scenes/frame_stop": np.full(1, counts["frames"], np.int64),
        "frames/scene": np.zeros(counts["frames"], np.int32),
    }
    for path, value in local.items():
        if path in out and not np.array_equal(out[path], value):
            raise BivoError(f"scene {key!r}: {path} must be local ({value.tolist()[:3]}...) or left out")
        out[path] = value
    faults = index_faults(out, expect["n_categories"])
    for spec in BUILT_ARRAYS:
        if spec.allowed is not None:
            faults += value_faults(spec, out[spec.path])
    if faults:
        raise BivoError(
            f"scene {key!r}: {faults[0]}" + (f" (and {len(faults) - 1} more)" if len(faults) > 1 else "")
        )
    return out, counts


# ----------------------------------------------------------------------------- staging


def _write_stage(path: Path, arrays: Mapping[str, np.ndarray], meta: dict) -> None:
    """Write a stage file atomically: temp file, rename.

    Not fsynced: a stage cut short by a crash fails the CRC check of every member that a
    resumed run makes (`_valid_stage`), and is then computed again; the store is fsynced.
    """
    payload = {p.replace("/", "."): a for p, a in arrays.items()}
    payload[_META] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **payload)
    os.replace(tmp, path)


def _read_meta(path: Path, full_check: bool) -> dict | None:
    """The metadata of a stage file, or None if it is missing, truncated or corrupt."""
    try:
        with zipfile.ZipFile(path) as zf:
            if full_check and zf.testzip() is not None:  # CRC of every member
                return None
            with zf.open(_META + ".npy") as fh:
                return json.loads(np.lib.format.read_array(fh).tobytes())
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError):
        return None


def _stage_job(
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
    _write_stage(Path(stage_dir) / _stage_name(key), clean, meta)
    return key, counts["frames"]


def _valid_stage(path: Path, key: str, stage_hash: str) -> dict | None:
    meta = _read_meta(path, full_check=True)
    if meta is None or meta.get("key") != key or meta.get("stage_hash") != stage_hash:
        return None
    return meta


def _run_jobs(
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
            done(_stage_job(process_fn, job, *args)[1])
        return
    pending = {submit(_stage_job, process_fn, job, *args) for job in todo}
    while pending:
        finished, pending = wait(pending, return_when=FIRST_COMPLETED)
        for fut in finished:
            done(fut.result()[1])


@contextmanager
def _pool(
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


# ----------------------------------------------------------------------------- assembly


def _plan(jobs: Sequence[Any], metas: Sequence[dict], expect: dict) -> tuple[dict[str, int], dict[str, int]]:
    """Total rows per group and the size of every dim, checked consistent across scenes."""
    totals = {g: 0 for g in GROUP_DIMS}
    sizes: dict[str, int] = dict(expect["sizes"])
    owner: dict[str, str] = {}
    for job, meta in zip(jobs, metas, strict=True):
        for g in GROUP_DIMS:
            totals[g] += int(meta["counts"][g])
        for spec in BUILT_ARRAYS:
            if spec.path in _GLOBAL:
                continue
            shape = meta["shapes"][spec.path]
            if shape[0] == 0:
                continue
            for d, size in zip(spec.dims[1:], shape[1:], strict=True):
                ref = sizes.setdefault(d, size)
                owner.setdefault(d, job.key)
                if size != ref:
                    raise BivoError(
                        f"scene {job.key!r}: {spec.path} dim {d} has size {size}, but "
                        f"{owner.get(d, 'the attrs')!r} has {ref}; all scenes must agree"
                    )
    for spec in BUILT_ARRAYS:  # dims seen in no scene at all (every such array empty)
        if spec.path in _GLOBAL:
            continue
        for d in spec.dims[1:]:
            sizes.setdefault(d, 0)
    return totals, sizes


def _assemble(
    tmp: Path,
    jobs: Sequence[Any],
    stage_dir: Path,
    metas: Sequence[dict],
    expect: dict,
    root_attrs: dict,
    progress: bool,
    submit: Callable[..., Any] | None,
) -> None:
    """Write the store at `tmp` from the staged scenes (tasks in the pool when `submit` is given)."""
    totals, sizes = _plan(jobs, metas, expect)
    if totals["frames"] == 0:
        raise BivoError("no frames: every scene is empty")
    create_store(tmp, totals, sizes, root_attrs, [m.get("split", "") for m in metas])
    stages = [str(stage_dir / _stage_name(job.key)) for job in jobs]
    tasks = plan_tasks(totals, sizes, stages, [m["counts"] for m in metas])
    total = sum(t.nbytes for t in tasks)
    with tqdm(total=total, desc="assemble", unit="B", unit_scale=True, disable=not progress) as bar:
        run_tasks(tmp, tasks, submit, bar.update)

    root = zarr.open_group(str(tmp), mode="r+", zarr_format=3)
    root.update_attributes({**root_attrs, **{COUNT_ATTRS[g]: totals[g] for g in GROUP_DIMS}})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "consolidated metadata is not in the v3 spec yet"
        zarr.consolidate_metadata(str(tmp))
    _fsync_tree(tmp)
    final = zarr.open_group(str(tmp), mode="r+", zarr_format=3)
    final.update_attributes({"complete": True})
    with open(tmp / "zarr.json", "rb+") as fh:
        os.fsync(fh.fileno())


def _publish(tmp: Path, out: Path, overwrite: bool) -> None:
    """Move the assembled store to `out`; an old store is removed only after the swap."""
    aside = _sibling(out, ".previous")
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise BivoError(f"{out} appeared during the build; not replacing it (use --overwrite)")
        os.replace(out, aside)
    os.replace(tmp, out)
    fsync_dir(out.parent)
    if aside.exists() or aside.is_symlink():
        _remove(aside)


def _recover(out: Path) -> None:
    """Undo a swap cut short: restore `<out>.previous` if `out` is gone, else drop it."""
    aside = _sibling(out, ".previous")
    if not (aside.exists() or aside.is_symlink()):
        return
    if out.exists() or out.is_symlink():
        _remove(aside)
    else:
        os.replace(aside, out)


# ----------------------------------------------------------------------------- entry point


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
    out = Path(out)
    if "://" in str(out):
        raise BivoError(f"{out}: a cache is built on a local path (copy it to remote storage afterwards)")
    out = out.absolute()
    jobs = list(jobs)
    keys = [getattr(job, "key", None) for job in jobs]
    if not keys:
        raise BivoError("no scenes to preprocess")
    if not all(isinstance(k, str) and k for k in keys):
        raise TypeError("every job needs a non-empty str attribute `key`")
    dup = sorted({k for k in keys if keys.count(k) > 1}) if len(set(keys)) != len(keys) else []
    if dup:
        raise BivoError(f"duplicate scene keys: {', '.join(dup[:5])}")
    _check_attrs(attrs)
    try:
        chash = config_hash(config)
        shash = _stage_hash(config, attrs)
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

    parent = out.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise BivoError(f"cannot create output folder {parent}: {err.strerror or err}") from None
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise BivoError(f"output folder {parent} is not writable")
    if (out.exists() or out.is_symlink()) and not overwrite:
        raise BivoError(f"{out} exists; pass --overwrite to replace it")

    with _locked(_sibling(out, ".lock")):
        _recover(out)
        if out.exists() or out.is_symlink():
            if not overwrite:
                raise BivoError(f"{out} exists; pass --overwrite to replace it")
            if not _is_bivo_store(out):
                raise BivoError(
                    f"{out} exists and is not a bivo cache; not replacing it (remove it yourself)"
                )
        stage_dir = _sibling(out, f".staging-{shash}")
        try:
            stage_dir.mkdir(exist_ok=True)
        except OSError as err:
            raise BivoError(f"cannot write in {parent}: {err.strerror or err}") from None
        for leftover in stage_dir.glob("*.tmp"):  # temp files of a run killed mid-write
            leftover.unlink()
        expect = _expectations(attrs)

        metas: dict[str, dict] = {}
        for job in jobs:
            meta = _valid_stage(stage_dir / _stage_name(job.key), job.key, shash)
            if meta is not None:
                metas[job.key] = meta
        todo = [job for job in jobs if job.key not in metas]
        tmp = _sibling(out, f".assembling-{shash}")
        _remove(tmp)
        with _pool(workers, start_method, initializer, initargs, stage_dir) as submit:
            with tqdm(
                total=len(jobs), initial=len(metas), desc="preprocess", unit="scene", disable=not progress
            ) as bar:
                _run_jobs(todo, process_fn, stage_dir, shash, expect, bar, submit)
            for job in todo:
                meta = _read_meta(stage_dir / _stage_name(job.key), full_check=False)
                if meta is None:
                    raise BivoError(f"staged scene {job.key!r} vanished from {stage_dir}; rerun")
                metas[job.key] = meta
            try:
                _assemble(tmp, jobs, stage_dir, [metas[j.key] for j in jobs], expect, root_attrs, progress, submit)
            except BaseException:
                _remove(tmp)
                raise
        try:
            _publish(tmp, out, overwrite)
        except BaseException:
            _remove(tmp)
            raise
        shutil.rmtree(stage_dir, ignore_errors=True)
    stale = sorted(p.name for p in parent.glob(f"{glob.escape(out.name)}.staging-*"))
    if stale and progress:
        print(
            f"note: staging folders of other configs remain beside {out}: {', '.join(stale)}", file=sys.stderr
        )
    return out
