"""Open a bivo cache (a folder, a `.zip`, an fsspec URL or a zarr store) and read it by scene/frame.

`open_cache` refuses anything that is not a complete cache of a known schema version, or
whose arrays lack chunks (`bivo.data.cache.integrity`); a damaged `fused/` group is refused
when it is used. The
`Cache` it returns exposes the Zarr groups directly (`cache.frames["obs_ogm"]` is a
`zarr.Array`; slice it to read) plus a few index helpers that use the CSR intervals. The
helpers read whole chunks; DataModules should read chunk-aligned blocks instead.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import zarr
import zarr.errors
from zarr.abc.store import Store
from zarr.storage import StorePath, ZipStore

from bivo.data.grid import GridSpec
from bivo.errors import BivoError

from .integrity import (
    comparable_metadata,
    consolidated_entries,
    missing_chunk_faults,
    read_json,
    store_name,
    stored_keys,
)
from .schema import (
    BUILT_ARRAYS,
    COUNT_ATTRS,
    CSR_BOUNDS,
    FUSED_ARRAYS,
    GROUP_DIMS,
    ROW_DIMS,
    SCHEMA_HISTORY,
    SCHEMA_VERSION,
    SPECS,
)

#: The arrays every cache has (`bivo preprocess`'s); `fused/` is checked when it is used.
_BUILT_PATHS = tuple(s.path for s in BUILT_ARRAYS)

#: What `open_cache` reads: a folder, a `.zip` file, an fsspec URL, or a zarr store object.
CacheSource = str | Path | Store | StorePath


def _location(source: CacheSource) -> str:
    if isinstance(source, Store):
        return store_name(source)
    if isinstance(source, StorePath):
        return f"{store_name(source.store)}/{source.path}".rstrip("/")
    return str(source)


def _store_arg(source: CacheSource, storage_options: dict | None) -> tuple[Any, dict]:
    """What to hand `zarr.open_group` for `source`: a store object, a `.zip` file, a URL or a path."""
    if isinstance(source, (Store, StorePath)):
        return source, {}
    loc = str(source)
    if "://" in loc:
        return loc, {"storage_options": storage_options}
    if not Path(loc).exists():
        raise BivoError(f"{loc}: no such cache (path does not exist)")
    if Path(loc).is_file() and loc.lower().endswith(".zip"):
        return ZipStore(loc, mode="r"), {}
    return loc, {}


def open_root(path_or_url: CacheSource, storage_options: dict | None = None,
              use_consolidated: bool | None = None) -> zarr.Group:
    """The root group of a bivo cache, read-only, whatever its state (complete or not).

    `path_or_url`: a folder, a `.zip` file, an fsspec URL, or a zarr store object. Raises
    `BivoError` when there is no Zarr v3 group there, or its root has no `schema_version`
    attribute (then it is not a bivo cache). `use_consolidated=False` reads each node's own
    metadata instead of the root's consolidated copy.
    """
    loc = _location(path_or_url)
    store, kwargs = _store_arg(path_or_url, storage_options)
    try:
        with warnings.catch_warnings():
            # Zarr warns that consolidated metadata is not yet in the v3 spec; it is optional here.
            warnings.simplefilter("ignore")
            root = zarr.open_group(store, mode="r", zarr_format=3, use_consolidated=use_consolidated, **kwargs)
    except (zarr.errors.NodeNotFoundError, zarr.errors.ContainsArrayError, FileNotFoundError):
        raise BivoError(f"{loc}: not a bivo cache (no Zarr v3 group there)") from None
    except Exception as err:  # noqa: BLE001 - zarr/fsspec raise many kinds; all mean "cannot open"
        raise BivoError(f"{loc}: cannot open as a Zarr v3 group ({type(err).__name__}: {err})") from None
    if "schema_version" not in root.attrs:
        raise BivoError(f"{loc}: not a bivo cache (root has no schema_version attribute)")
    return root


def open_cache(path_or_url: CacheSource, storage_options: dict | None = None, check_chunks: bool = True) -> Cache:
    """Open a complete bivo cache for reading.

    `path_or_url` is a local folder, a `.zip` file of one, an fsspec URL (`file://`,
    `s3://`, `memory://`, ...) or a zarr store object; `storage_options` are passed to fsspec
    for URLs. The cache is refused (`BivoError`, one line) when it is incomplete, of another
    schema version, lacks a group or array of the schema, or when an array that must be full
    has chunks missing from the store (they would read as fill values): one listing of the
    store's keys, no data read (`check_chunks=False` skips it, for a caller that has just
    checked the same store). A damaged `fused/` group is refused when it is used
    (`Cache.fused`), so that `bivo fuse` can still write it again.
    """
    root = open_root(path_or_url, storage_options)
    loc = _location(path_or_url)
    version = root.attrs.get("schema_version")
    if version != SCHEMA_VERSION:
        why = f" (since then: {SCHEMA_HISTORY[version]})" if version in SCHEMA_HISTORY else ""
        raise BivoError(
            f"{loc}: cache schema version {version!r} is not supported by this bivo (it reads "
            f"version {SCHEMA_VERSION}{why}); rebuild it with bivo preprocess or use a matching bivo"
        )
    if root.attrs.get("complete") is not True:
        raise BivoError(f"{loc}: incomplete cache (its build did not finish); rerun bivo preprocess")
    missing = [g for g in GROUP_DIMS if g not in root] or [p for p in _BUILT_PATHS if p not in root]
    if missing:
        raise BivoError(f"{loc}: not a whole bivo cache (no {', '.join(missing[:5])}"
                        f"{', ...' if len(missing) > 5 else ''}); run bivo cache verify {loc}")
    keys = stored_keys(root) if check_chunks else None
    if keys is not None:
        faults = missing_chunk_faults(root, _BUILT_PATHS, keys)
        if faults:
            more = f" (and {len(faults) - 1} more arrays)" if len(faults) > 1 else ""
            raise BivoError(f"{loc}: {faults[0]}{more}; run bivo cache verify {loc}")
    root, fused, problem = _open_fused(root, path_or_url, storage_options, loc, keys)
    return Cache(root, loc, fused=fused, fused_problem=problem)


def _open_fused(root: zarr.Group, source: CacheSource, storage_options: dict | None, loc: str,
                keys: set[str] | None) -> tuple[zarr.Group, zarr.Group | None, str | None]:
    """(root, fused group or None, why the fused group must not be used or None).

    `bivo fuse` publishes `fused/` with one rename and then rewrites the consolidated
    metadata, so the group's own metadata on disk is the truth: when the consolidated copy
    disagrees with it (a run killed between the two), the root is reopened without it.
    """
    listed = consolidated_entries(root) or {}
    own = read_json(root, "fused/zarr.json")
    if own is None:
        if "fused" in listed:
            return root, None, (f"{loc}: fused/ (M_ego) is listed in the cache's metadata but missing on disk (a bivo "
                                "fuse interrupted while publishing?); run bivo fuse again to write it")
        return root, None, None
    paths = [s.path for s in FUSED_ARRAYS]
    stale = ("fused" not in listed or comparable_metadata(listed["fused"]) != comparable_metadata(own)
             or any(read_json(root, f"{p}/zarr.json") != listed.get(p) for p in paths))
    if stale:
        root = open_root(source, storage_options, use_consolidated=False)
    fused = root["fused"]
    where = f"{loc}: fused/ (M_ego)"
    if fused.attrs.get("complete") is not True:
        return root, None, f"{where} is incomplete (its complete flag is not true); run bivo fuse again to finish it"
    n = int(root.attrs["n_frames"])
    for spec in FUSED_ARRAYS:
        if spec.name not in fused:
            return root, None, f"{where} has no {spec.name} array; run bivo fuse again"
        rows = fused[spec.name].shape[0]
        if rows != n:
            return root, None, f"{where}: {spec.name} has {rows} rows for {n} frames; run bivo fuse again"
    if keys is not None:
        faults = missing_chunk_faults(root, paths, keys)
        if faults:
            return root, None, f"{loc}: {faults[0]}; run bivo cache verify {loc}, then bivo fuse --overwrite"
    return root, fused, None


FrameSelection = int | range | slice | Iterable[int] | np.ndarray | None


def _row_arrays(group: zarr.Group, name: str) -> list[tuple[str, zarr.Array]]:
    """The arrays of a group that have one row per group row (not its coordinate arrays)."""
    dim = ROW_DIMS[name]
    return [(n, a) for n, a in group.arrays() if (a.metadata.dimension_names or (None,))[0] == dim]


class Cache:
    """A read-only view of a complete bivo cache.

    Groups: `.scenes`, `.frames`, `.instances`, `.agents`, `.occluded`, `.drivers` (and
    `.fused` when `bivo fuse` has written it, else None) are `zarr.Group`s; `.root` is the root.
    Row dicts returned by the helpers map array names to numpy arrays and add `row`, the
    global row numbers of the returned rows.
    """

    def __init__(self, root: zarr.Group, location: str, fused: zarr.Group | None = None,
                 fused_problem: str | None = None) -> None:
        self.root = root
        self.location = location
        self.attrs: dict[str, Any] = dict(root.attrs)
        self.scenes = root["scenes"]
        self.frames = root["frames"]
        self.instances = root["instances"]
        self.agents = root["agents"]
        self.occluded = root["occluded"]
        self.drivers = root["drivers"]
        self._fused = fused
        #: Why the cache's `fused/` group must not be used (one line), or None.
        self.fused_problem = fused_problem

    @property
    def fused(self) -> zarr.Group | None:
        """The `fused` group (complete, every chunk present), None when `bivo fuse` has not written one.

        Raises `BivoError` when a `fused/` group is there but unusable (`fused_problem`):
        missing on disk while listed, incomplete, or with chunks missing.
        """
        if self.fused_problem is not None:
            raise BivoError(self.fused_problem)
        return self._fused

    def __repr__(self) -> str:
        counts = ", ".join(f"{k}={self.attrs.get(v)}" for k, v in COUNT_ATTRS.items())
        return f"Cache({self.location!r}, {counts})"

    # counts (from root attrs; `bivo cache verify` checks them against the arrays)
    @property
    def n_scenes(self) -> int:
        return int(self.attrs["n_scenes"])

    @property
    def n_frames(self) -> int:
        return int(self.attrs["n_frames"])

    @property
    def n_instances(self) -> int:
        return int(self.attrs["n_instances"])

    @property
    def n_agents(self) -> int:
        return int(self.attrs["n_agents"])

    @property
    def n_occluded(self) -> int:
        return int(self.attrs["n_occluded"])

    @property
    def n_drivers(self) -> int:
        return int(self.attrs["n_drivers"])

    @property
    def config_hash(self) -> str:
        return str(self.attrs["config_hash"])

    @cached_property
    def ego_grid(self) -> GridSpec:
        """The ego grid (metres in the ego frame at t); see `bivo.data.grid`."""
        return GridSpec.from_attrs(self.attrs["ego_grid"])

    @cached_property
    def driver_grid(self) -> GridSpec:
        """The driver grid (metres in the driver's frame at t)."""
        return GridSpec.from_attrs(self.attrs["driver_grid"])

    def block_rows(self, group: str) -> int:
        """Rows of the largest chunk among `group`'s arrays.

        Chunk lengths are powers of two, so blocks of this many rows starting at multiples
        of it are chunk-aligned for every array of the group: the unit a DataModule should read.
        """
        return max(arr.chunks[0] for _, arr in _row_arrays(self.root[group], group))

    # small index arrays, loaded once (a few MB for the full nuScenes trainval)
    @cached_property
    def _index(self) -> dict[str, np.ndarray]:
        return {p: self.root[p][:] for p in CSR_BOUNDS}

    @cached_property
    def scene_names(self) -> np.ndarray:
        """Scene names, by scene row (object array of str)."""
        return self.scenes["name"][:]

    @cached_property
    def scene_splits(self) -> np.ndarray:
        """Split of each scene, by scene row (object array of str)."""
        return self.scenes["split"][:]

    @property
    def splits(self) -> list[str]:
        """The splits present, sorted."""
        return sorted(set(self.scene_splits.tolist()))

    def scene_index(self, scene: int | str) -> int:
        """Scene row of a scene given by row number or by name."""
        if isinstance(scene, str):
            hits = np.flatnonzero(self.scene_names == scene)
            if not len(hits):
                raise KeyError(f"no scene named {scene!r} in {self.location}")
            return int(hits[0])
        s = int(scene)
        if not 0 <= s < self.n_scenes:
            raise IndexError(f"scene {s} out of range [0, {self.n_scenes})")
        return s

    def scene_frames(self, scene: int | str) -> range:
        """Frame rows of a scene (row number or name), in time order."""
        s = self.scene_index(scene)
        return range(int(self._index["scenes/frame_start"][s]), int(self._index["scenes/frame_stop"][s]))

    def _check_frame(self, frame: int) -> int:
        f = int(frame)
        if not 0 <= f < self.n_frames:
            raise IndexError(f"frame {f} out of range [0, {self.n_frames})")
        return f

    def _rows(self, group: zarr.Group, start: int, stop: int) -> dict[str, np.ndarray]:
        rows = _row_arrays(group, group.basename)
        out = {name: arr[start:stop] for name, arr in sorted(rows)}
        out["row"] = np.arange(start, stop, dtype=np.int64)
        return out

    def frame_agents(self, frame: int) -> dict[str, np.ndarray]:
        """All `agents` arrays for the rows of one frame (states in that frame's ego frame)."""
        f = self._check_frame(frame)
        i = self._index
        return self._rows(self.agents, int(i["frames/agent_start"][f]), int(i["frames/agent_stop"][f]))

    def frame_drivers(self, frame: int) -> dict[str, np.ndarray]:
        """All `drivers` arrays for the DriverSensor samples of one frame."""
        f = self._check_frame(frame)
        i = self._index
        return self._rows(self.drivers, int(i["frames/driver_start"][f]), int(i["frames/driver_stop"][f]))

    def _frame_list(self, frames: FrameSelection) -> np.ndarray:
        if frames is None:
            return np.arange(self.n_frames, dtype=np.int64)
        if isinstance(frames, slice):
            return np.arange(self.n_frames, dtype=np.int64)[frames]
        if isinstance(frames, (int, np.integer)):
            frames = [int(frames)]
        out = np.asarray(list(frames) if not isinstance(frames, np.ndarray) else frames, dtype=np.int64)
        bad = out[(out < 0) | (out >= self.n_frames)]
        if len(bad):
            raise IndexError(f"frames {bad[:5].tolist()} out of range [0, {self.n_frames})")
        return out

    def occluded_trajectories(self, frames: FrameSelection = None) -> dict[str, np.ndarray]:
        """Agents whose trajectory starts in occluded space, for `frames` (all when None).

        Returns `agent` (agents rows), `frame`, `instance`, `category`, `size` [O, 2],
        `state` [O, F], `future` [O, Tf, F], `future_mask` [O, Tf] (ego frame of `frame`), and
        `row` (occluded rows), ordered by frame then agent row.
        """
        i = self._index
        fl = self._frame_list(frames)
        starts, stops = i["frames/occluded_start"][fl], i["frames/occluded_stop"][fl]
        spans = [np.arange(a, b, dtype=np.int64) for a, b in zip(starts, stops, strict=True)]
        occ_rows = np.concatenate(spans) if spans else np.zeros(0, np.int64)
        agent_rows = self.occluded["agent"][:][occ_rows] if len(occ_rows) else np.zeros(0, np.int64)
        out: dict[str, np.ndarray] = {"row": occ_rows, "agent": agent_rows}
        for name in ("frame", "instance", "category", "size", "state", "future", "future_mask"):
            arr = self.agents[name]
            if len(agent_rows):
                out[name] = arr.oindex[(agent_rows,) + (slice(None),) * (arr.ndim - 1)]
            else:
                out[name] = np.zeros((0, *arr.shape[1:]), SPECS[f"agents/{name}"].np_dtype)
        return out

    def split_frames(self, split: str) -> np.ndarray:
        """Frame rows (int64, ascending) of the scenes whose split is `split`."""
        scenes = np.flatnonzero(self.scene_splits == split)
        if not len(scenes):
            raise BivoError(f"{self.location}: no scene of split {split!r} (splits here: {', '.join(self.splits)})")
        i = self._index
        return np.concatenate(
            [np.arange(i["scenes/frame_start"][s], i["scenes/frame_stop"][s], dtype=np.int64) for s in scenes]
        )
