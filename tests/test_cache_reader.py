"""`open_cache` reads what zarr reads: a folder, a `.zip` of one, a store object (issue 16, item 3)."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest
import zarr

from bivo.data.cache import open_cache, verify_cache
from bivo.errors import BivoError


def _zip(folder: Path, out: Path, skip: str | None = None) -> Path:
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        for p in sorted(folder.rglob("*")):
            rel = p.relative_to(folder).as_posix()
            if p.is_file() and rel != skip:
                z.write(p, rel)
    return out


def test_a_zip_and_a_store_object_read_as_the_folder(cache_path, tmp_path):
    folder = open_cache(cache_path)
    zipped = open_cache(_zip(cache_path, tmp_path / "c.zip"))
    store = open_cache(zarr.storage.LocalStore(cache_path, read_only=True))
    for c in (zipped, store):
        assert c.n_frames == folder.n_frames and c.fused is None
        np.testing.assert_array_equal(c.frames["obs_ogm"][:70], folder.frames["obs_ogm"][:70])
        np.testing.assert_array_equal(c.agents["state"][:], folder.agents["state"][:])
    assert zipped.location == str(tmp_path / "c.zip") and store.location == str(cache_path)
    assert verify_cache(tmp_path / "c.zip").ok


def test_a_zip_missing_a_chunk_is_refused(cache_path, tmp_path):
    # The missing-chunk check lists the zip's entries as it lists a folder's files.
    bad = _zip(cache_path, tmp_path / "bad.zip", skip="agents/state/c/0/0")
    with pytest.raises(BivoError, match=r"agents/state: 1 of \d+ chunks missing"):
        open_cache(bad)
