"""Output paths: checks made before slow work starts, safe file names, locks, atomic publishing.

- `check_parent_writable(out)`: refuse an `--out` that could not be created.
- `safe_name(text)` / `path_under(folder, name)`: a file name made from data (a scene name)
  that stays inside its output folder whatever the text holds (`/`, `..`, NUL, ...).
- `exclusive_lock(path, what)`: one writer at a time (an `flock` on a lock file); the
  loser is refused with one line naming the holder.
- `publish_dir(tmp, out)`: a finished folder made visible with one rename, the previous one
  kept aside until the new one is in place.
- `atomic_file(path)` / `write_text_atomic(path, text)`: a file written beside its place and
  renamed over it when complete, so a killed run leaves the previous file whole.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import re
import shutil
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

from bivo.errors import BivoError

#: Characters kept in a file name made from data; every other one becomes "_".
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")
_MAX_NAME = 120


def check_parent_writable(out: Path) -> None:
    """BivoError unless `out` could be created: its nearest existing ancestor is a writable folder."""
    probe = out.absolute().parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise BivoError(f"cannot create --out {out}: {probe} is not a folder")
    if not os.access(probe, os.W_OK):
        raise BivoError(f"cannot write to {probe} (permission denied)")


def safe_name(text: str) -> str:
    """`text` as one file-name component: letters, digits, `.`, `_`, `-` only, no leading dot.

    Names that had to change get 8 hex digits of the original's sha256 appended, so two
    different texts never map to the same name (`a/b` and `a_b` stay apart).
    """
    cleaned = _UNSAFE.sub("_", str(text)).lstrip(".") or "_"
    if cleaned == text and len(cleaned) <= _MAX_NAME:
        return cleaned
    digest = hashlib.sha256(str(text).encode("utf-8", "surrogatepass")).hexdigest()[:8]
    return f"{cleaned[:_MAX_NAME]}-{digest}"


def path_under(folder: str | Path, *parts: str) -> Path:
    """`folder / parts...`, refused (BivoError) unless it resolves to a path inside `folder`.

    Give data-derived parts through `safe_name`; this check catches whatever still escapes
    (an absolute part, `..`, a symlink inside `folder` that points out of it).
    """
    base = Path(folder)
    out = base.joinpath(*parts)
    root, resolved = base.resolve(), out.resolve()
    if resolved != root and root not in resolved.parents:
        raise BivoError(f"refusing to write {out}: it resolves to {resolved}, outside the output folder {base}")
    return out


def fsync_dir(path: Path) -> None:
    """fsync a folder (its entries), where the file system allows it."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems cannot fsync a directory; the rename is done anyway
        pass
    finally:
        os.close(fd)


def remove_path(path: Path) -> None:
    """Remove the folder, file or link at `path`, if there is one."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def publish_dir(tmp: Path, out: Path, aside: Path | None = None) -> None:
    """Make the finished folder `tmp` visible as `out` with one rename.

    An existing `out` (folder, file or link) is first renamed to `aside` (default: a hidden
    sibling; whatever is there already is removed) and deleted only once `tmp` is in its
    place; if that rename fails, the old `out` is put back. A process killed between the two
    renames leaves the old folder whole at `aside`.
    """
    aside = aside if aside is not None else out.with_name(f".{out.name}.old-{uuid.uuid4().hex[:8]}")
    moved = False
    if out.exists() or out.is_symlink():
        remove_path(aside)
        os.replace(out, aside)
        moved = True
    try:
        os.replace(tmp, out)
    except OSError:
        if moved and not (out.exists() or out.is_symlink()):
            os.replace(aside, out)
        raise
    if moved:
        with contextlib.suppress(OSError):  # the new folder is in place; a leftover old one is only space
            remove_path(aside)
    fsync_dir(out.parent)


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: str = "w", **open_kw) -> Iterator:
    """Open a hidden sibling of `path` for writing; on success it replaces `path` with one rename.

    On an exception the partial file is removed and `path` (if it existed) is left as it was.
    `mode` is "w" or "wb"; `open_kw` go to `open` (e.g. `newline=""` for csv).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, mode, **open_kw) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    """`Path(path).write_text(text)`, atomically (`atomic_file`)."""
    with atomic_file(path) as f:
        f.write(text)


@contextlib.contextmanager
def exclusive_lock(lock_file: Path, what: str) -> Iterator[None]:
    """Hold an exclusive `flock` on `lock_file` (created if needed) for the block.

    When another process holds it, raises `BivoError` at once (no waiting): "`what` is
    already running (pid N, since T)"; the file records the holder's pid and start time.
    The lock is released when the block ends or the process dies.
    """
    fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "another process"
            raise BivoError(f"{what} is already running ({holder}); wait for it to finish") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}, since {time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock
