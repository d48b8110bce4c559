"""The build's output on disk: sibling paths, the build lock, fsync, and the swap that publishes a store."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from bivo.data.paths import fsync_dir, publish_dir, remove_path
from bivo.errors import BivoError


def sibling(out: Path, suffix: str) -> Path:
    """`out` with `suffix` added to its name (`<out>.lock`, `<out>.previous`, `<out>.staging-<hash>`)."""
    return out.with_name(out.name + suffix)


def fsync_tree(path: Path) -> None:
    """fsync every file and folder under `path` (data first, so `complete` never precedes it)."""
    for dirpath, _dirs, files in os.walk(path):
        for name in files:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(Path(dirpath))


@contextmanager
def build_lock(lock: Path) -> Iterator[None]:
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


def is_bivo_store(path: Path) -> bool:
    """Whether `path` is a Zarr group whose root attrs carry a `schema_version` (a store bivo may replace)."""
    try:
        meta = json.loads((path / "zarr.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and "schema_version" in meta.get("attributes", {})


def publish(tmp: Path, out: Path, overwrite: bool) -> None:
    """Move the assembled store to `out` (`publish_dir`, the old store aside at `<out>.previous`
    until the swap is done: `recover_swap` finishes a swap a killed process cut short)."""
    if (out.exists() or out.is_symlink()) and not overwrite:
        raise BivoError(f"{out} appeared during the build; not replacing it (use --overwrite)")
    publish_dir(tmp, out, aside=sibling(out, ".previous"))


def recover_swap(out: Path) -> None:
    """Undo a swap cut short: restore `<out>.previous` if `out` is gone, else drop it."""
    aside = sibling(out, ".previous")
    if not (aside.exists() or aside.is_symlink()):
        return
    if out.exists() or out.is_symlink():
        remove_path(aside)
    else:
        os.replace(aside, out)

