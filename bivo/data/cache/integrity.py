"""Cheap structural checks of a cache store: missing chunks, metadata, damaged chunks named.

These read no array data: they list the store's keys once and read a few small JSON
documents. `open_cache` runs `missing_chunk_faults` on every array that must be full (every
schema array, and `fused/ego_ogm` when present), so a deleted chunk is refused instead of
read as its fill value; `bivo cache verify` and `bivo fuse` also run `metadata_faults`,
which compares each group's and array's own `zarr.json` with the root's consolidated copy
(a reader that trusts the consolidated copy never notices a node whose own metadata is gone).
`describe_read_error` turns a chunk's failed crc32c check into a line naming the array and
the chunk.
"""

from __future__ import annotations

import itertools
import json
import os
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import zarr
from zarr.core.buffer import default_buffer_prototype
from zarr.core.sync import sync
from zarr.storage import LocalStore

#: Work folders of `bivo fuse` that may sit in a cache without being part of it.
FUSE_WORK_NODES = ("fused_partial", "fused.previous")


def _prefix(group: zarr.Group) -> str:
    path = group.store_path.path
    return f"{path}/" if path else ""


def stored_keys(group: zarr.Group) -> set[str]:
    """Every key stored under `group`, relative to it (one listing of the store; no data read)."""
    store, prefix = group.store_path.store, _prefix(group)
    if isinstance(store, LocalStore):  # os.walk: no stat per file, unlike LocalStore.list_prefix
        base = Path(store.root) / prefix
        keys = set()
        for dirpath, _, files in os.walk(base):
            rel = os.path.relpath(dirpath, base)
            head = "" if rel == "." else rel.replace(os.sep, "/") + "/"
            keys.update(head + f for f in files)
        return keys

    async def collect() -> list[str]:
        return [k async for k in store.list_prefix(prefix)]

    return {k[len(prefix):] for k in sync(collect())}


def read_json(group: zarr.Group, key: str) -> dict[str, Any] | None:
    """The JSON document at `key` (relative to `group`) in the store, or None when absent or unreadable."""
    store = group.store_path.store
    buf = sync(store.get(_prefix(group) + key, prototype=default_buffer_prototype()))
    if buf is None:
        return None
    try:
        doc = json.loads(buf.to_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return doc if isinstance(doc, dict) else None


def missing_chunks(arr: zarr.Array, path: str, keys: set[str]) -> tuple[int, tuple[int, ...] | None]:
    """(number of chunks of `arr` absent from `keys`, the first one's grid coordinates)."""
    grid = arr.cdata_shape
    if not grid or 0 in grid:
        return 0, None
    missing, first = 0, None
    for coords in itertools.product(*(range(g) for g in grid)):  # bivo's grids are (n, 1, ..., 1)
        if f"{path}/{arr.metadata.encode_chunk_key(coords)}" not in keys:
            missing += 1
            first = first or coords
    return missing, first


def missing_chunk_faults(root: zarr.Group, paths: Iterable[str], keys: set[str]) -> list[str]:
    """One fault per array of `paths` (present in `root`) that lacks chunks in the store."""
    faults = []
    for path in paths:
        if path not in root:
            continue
        arr = root[path]
        n, first = missing_chunks(arr, path, keys)
        if n:
            faults.append(f"{path}: {n} of {arr.nchunks} chunks missing (first: chunk {list(first)}; they would "
                          "read as fill values)")
    return faults


def _node_paths(keys: Iterable[str]) -> set[str]:
    return {k[: -len("/zarr.json")] for k in keys if k.endswith("/zarr.json")}


def comparable_metadata(doc: Mapping[str, Any]) -> dict[str, Any]:
    # A group's consolidated entry carries an (empty) consolidated_metadata of its own.
    return {k: v for k, v in doc.items() if k != "consolidated_metadata"}


def consolidated_entries(group: zarr.Group) -> dict[str, dict[str, Any]] | None:
    """The root's consolidated metadata (path -> node metadata, as stored), or None when there is none."""
    doc = read_json(group, "zarr.json") or {}
    cm = doc.get("consolidated_metadata")
    if not isinstance(cm, dict) or not isinstance(cm.get("metadata"), dict):
        return None
    return cm["metadata"]


def metadata_faults(root: zarr.Group, keys: set[str] | None = None) -> list[str]:
    """Faults of the store's metadata: each node's own `zarr.json` against the consolidated copy.

    A node listed in the consolidated metadata must have its own metadata on disk, equal to
    the copy; a node on disk must be listed (`bivo fuse`'s work folders excepted).
    """
    keys = stored_keys(root) if keys is None else keys
    listed = consolidated_entries(root)
    if listed is None:
        return []
    faults = []
    for path in sorted(listed):
        own = read_json(root, f"{path}/zarr.json")
        if own is None:
            faults.append(f"{path}: its own metadata ({path}/zarr.json) is missing or unreadable; only the root's "
                          "consolidated copy still lists it")
        elif comparable_metadata(own) != comparable_metadata(listed[path]):
            diff = sorted(k for k in set(own) | set(listed[path])
                          if k != "consolidated_metadata" and own.get(k) != listed[path].get(k))
            faults.append(f"{path}: its own metadata differs from the root's consolidated copy ({', '.join(diff)})")
    for path in sorted(_node_paths(keys) - set(listed)):
        if path.split("/")[0] in FUSE_WORK_NODES:
            continue
        faults.append(f"{path}: on disk, but not in the root's consolidated metadata")
    return faults


_CHUNK_KEY = re.compile(r"^(?P<array>.+?)/c(?P<sep>[/.])(?P<coords>\d+(?:[/.]\d+)*)$")


def store_name(store: Any) -> str:
    return str(store.root) if isinstance(store, LocalStore) else str(store)


def _failed_chunks(err: BaseException) -> list[tuple[str, str]]:
    """(store, key) of the chunks zarr was decoding when `err` was raised, read from the traceback.

    zarr decodes one batch of chunks per `read_batch` call (one chunk with its default
    `codec_pipeline.batch_size`); the batch is that frame's `batch_info`. Nothing is found
    (an empty list) if a zarr version names them otherwise.
    """
    found: list[tuple[str, str]] = []
    tb = err.__traceback__
    while tb is not None:
        frame = tb.tb_frame
        if frame.f_code.co_name == "read_batch" and "batch_info" in frame.f_locals:
            try:
                found += [(store_name(item[0].store), str(item[0].path)) for item in list(frame.f_locals["batch_info"])]
            except (TypeError, IndexError, AttributeError):
                pass
        tb = tb.tb_next
    return found


def describe_read_error(err: BaseException) -> str | None:
    """One line for a chunk that failed its crc32c check (naming cache, array and chunk), else None."""
    if not isinstance(err, ValueError) or "checksum" not in str(err).lower():
        return None
    found = list(dict.fromkeys(_failed_chunks(err)))
    chunks = []
    for _, key in found:
        m = _CHUNK_KEY.match(key)
        chunks.append(f"chunk {[int(c) for c in re.split(r'[/.]', m['coords'])]} of {m['array']}" if m else key)
    stores = sorted({s for s, _ in found})
    cache = stores[0] if len(stores) == 1 else "the cache"
    where = (f"{cache}: " if stores else "") + (" or ".join(chunks) if chunks else "a chunk")
    return (f"{where} failed its crc32c checksum (its stored bytes are damaged); run bivo cache verify {cache} to "
            "list every damaged chunk, and rebuild the cache with bivo preprocess")


__all__ = [
    "FUSE_WORK_NODES",
    "comparable_metadata",
    "consolidated_entries",
    "describe_read_error",
    "metadata_faults",
    "missing_chunk_faults",
    "missing_chunks",
    "read_json",
    "store_name",
    "stored_keys",
]
