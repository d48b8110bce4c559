"""Which scenes form the train, val and test sets (the split policy; no Lightning, no torch).

nuScenes' own test split has no annotations, so val and test are made from the official val
scenes: `"official"`: train = split train (or mini_train); the val (or mini_val) scenes, in
cache order, alternate into val (even positions) and test (odd positions); a cache without
val scenes falls back to `"holdout"`: every 5th train scene is held out and the held-out
scenes alternate into val and test. Used by the DataModules and by the planner's replay.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from bivo.errors import BivoError

TRAIN_SPLITS = ("train", "mini_train")
VAL_SPLITS = ("val", "mini_val")
#: Held-out fraction of the "holdout" policy: every HOLDOUT_EVERY-th train scene.
HOLDOUT_EVERY = 5


def split_scenes(scene_splits: Sequence[str] | np.ndarray, policy: str = "official") -> dict[str, np.ndarray]:
    """Scene rows (int64, ascending) of `train`, `val` and `test` under `policy` (module doc)."""
    splits = np.asarray(scene_splits, dtype=object)
    train = np.flatnonzero(np.isin(splits, TRAIN_SPLITS)).astype(np.int64)
    official_val = np.flatnonzero(np.isin(splits, VAL_SPLITS)).astype(np.int64)
    if policy == "official" and len(official_val):
        pool = official_val
    elif policy in ("official", "holdout"):
        held = np.zeros(len(train), bool)
        held[HOLDOUT_EVERY - 1 :: HOLDOUT_EVERY] = True
        pool, train = train[held], train[~held]
    else:
        raise BivoError(f"unknown split_policy {policy!r} (choose official or holdout)")
    return {"train": train, "val": pool[0::2], "test": pool[1::2]}


def require_rows(rows: Sequence | np.ndarray, split: str, where: str, unit: str = "scenes") -> None:
    """BivoError when `split` selected no `unit`: evaluating it would give an empty table and exit 0."""
    if len(rows) == 0:
        raise BivoError(f"{where}: the {split} split has no {unit}, so there is nothing to evaluate (use a cache "
                        "with more scenes, or another split)")


def split_scene_rows(scene_splits: Sequence[str] | np.ndarray, policy: str = "official") -> dict[str, np.ndarray]:
    """Scene rows of ``train``, ``val``, ``test`` (`split_scenes`) and ``all``."""
    out = split_scenes(scene_splits, policy)
    out["all"] = np.arange(len(scene_splits), dtype=np.int64)
    return out


def split_frame_rows(cache, split: str | None, policy: str = "official") -> np.ndarray:
    """Frame rows (int64, ascending) of bivo's split `split` of a `bivo.data.cache.Cache`.

    train, val, test (`split_scenes`: val and test are the two halves of nuScenes' val scenes),
    all or None (every frame), or an official nuScenes split name (e.g. mini_train).
    """
    if split is None or split == "all":
        return np.arange(cache.n_frames, dtype=np.int64)
    rows = split_scenes(cache.scene_splits, policy)
    if split in rows:
        scenes = rows[split]
    elif split in set(cache.scene_splits.tolist()):
        scenes = np.flatnonzero(cache.scene_splits == split)
    else:
        raise BivoError(f"{cache.location}: unknown split {split!r}; use train, val, test, all or one of "
                        f"{', '.join(cache.splits)}")
    start, stop = cache.scenes["frame_start"][:], cache.scenes["frame_stop"][:]
    spans = [np.arange(start[s], stop[s], dtype=np.int64) for s in scenes]
    return np.concatenate(spans) if spans else np.zeros(0, np.int64)
