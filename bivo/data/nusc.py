"""Reading nuScenes through the official devkit into compact per-scene inputs.

The devkit parses the tables (`NuScenes`) and maps (`NuScenesMap`); this module only walks
them and copies what preprocessing needs into small numpy arrays (`SceneInput`), so that
worker processes never hold the devkit's multi-GB object graph. Every failure a user can
cause (missing folders, missing or malformed tables and map files, unknown scene names)
becomes a one-line `BivoError` naming the culprit.
"""

from __future__ import annotations

import contextlib
import gc
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bivo.data.geometry import yaw_from_quaternion
from bivo.errors import BivoError

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
MAP_NAMES = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")


@dataclass
class SceneInput:
    """One scene's keyframes and annotations, in world coordinates (metres, radians)."""

    name: str
    token: str
    log_token: str
    map_name: str
    split: str
    sample_tokens: list[str]
    timestamps_us: np.ndarray  # [K] int64
    ego_pose: np.ndarray  # [K, 3] float64 world x, y, yaw (LIDAR_TOP keyframe ego pose)
    ann_frame: np.ndarray  # [M] int32 keyframe index of each annotation
    ann_instance: np.ndarray  # [M] int32 local instance index
    ann_pose: np.ndarray  # [M, 3] float64 world x, y, yaw of the box centre
    ann_size: np.ndarray  # [M, 2] float32 width, length
    instance_tokens: list[str]
    instance_categories: list[str]

    @property
    def key(self) -> str:
        return self.name

    @property
    def n_frames(self) -> int:
        return len(self.sample_tokens)


def _check_dataroot(dataroot: Path, version: str) -> None:
    if not dataroot.is_dir():
        raise BivoError(f"--dataroot {dataroot} does not exist")
    tables = dataroot / version
    if not tables.is_dir():
        found = sorted(p.name for p in dataroot.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        hint = f" (found: {', '.join(found)})" if found else ""
        raise BivoError(f"no table folder {tables}: is --version {version} right?{hint}")
    for t in TABLES:
        if not (tables / f"{t}.json").is_file():
            raise BivoError(f"missing nuScenes table {tables / (t + '.json')}")


def _find_bad_table(tables: Path) -> str:
    """Names the table that does not parse or lacks a field (only called after a failure)."""
    for t in TABLES:
        path = tables / f"{t}.json"
        try:
            with open(path) as f:
                data = json.load(f)
        except json.JSONDecodeError as err:
            return f"malformed nuScenes table {path}: {err.msg} at line {err.lineno}"
        if not isinstance(data, list) or any(not isinstance(r, dict) or "token" not in r for r in data[:1000]):
            return f"malformed nuScenes table {path}: expected a list of records with a 'token'"
    return ""


@contextlib.contextmanager
def no_gc():
    """The cyclic garbage collector off: building millions of small records (the tables) then
    takes about half the time, as the collector would rescan them at every generation."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def load_nuscenes(dataroot: str | Path, version: str):
    """`NuScenes(version, dataroot)` with one-line errors for bad input."""
    root = Path(dataroot)
    _check_dataroot(root, version)  # before the devkit import (2 s): bad input fails at once
    from nuscenes.nuscenes import NuScenes

    try:
        with contextlib.redirect_stdout(io.StringIO()), no_gc():
            return NuScenes(version=version, dataroot=str(root), verbose=False)
    except (json.JSONDecodeError, KeyError, TypeError, AssertionError, ValueError, AttributeError) as err:
        msg = _find_bad_table(root / version)
        if msg:
            raise BivoError(msg) from None
        raise BivoError(f"the devkit could not load {root / version}: {type(err).__name__}: {err}") from None
    except FileNotFoundError as err:
        raise BivoError(f"missing file {err.filename} (referenced by the map table)") from None


def load_map(dataroot: str | Path, map_name: str):
    """`NuScenesMap(dataroot, map_name)` with one-line errors naming the expansion file."""
    from nuscenes.map_expansion.map_api import NuScenesMap

    path = Path(dataroot) / "maps" / "expansion" / f"{map_name}.json"
    if map_name not in MAP_NAMES:
        raise BivoError(f"unknown map {map_name!r} in the log table; expected one of {', '.join(MAP_NAMES)}")
    if not path.is_file():
        raise BivoError(f"missing map expansion {path} (download the nuScenes map expansion v1.3)")
    try:
        with no_gc():  # a real map is a million small records, as the tables are
            return NuScenesMap(dataroot=str(dataroot), map_name=map_name)
    except json.JSONDecodeError as err:
        raise BivoError(f"malformed map expansion {path}: {err.msg} at line {err.lineno}") from None
    except (KeyError, TypeError, IndexError) as err:
        raise BivoError(f"malformed map expansion {path}: missing or bad field {err}") from None
    except Exception as err:  # the devkit raises bare Exception for outdated maps
        raise BivoError(f"cannot use map expansion {path}: {err}") from None


def scene_split(name: str) -> str:
    """The official split of a scene name ('train', 'val', 'test', or '' if none)."""
    from nuscenes.utils.splits import create_splits_scenes

    for split in ("train", "val", "test"):
        if name in _SPLITS_CACHE.setdefault(split, set(create_splits_scenes()[split])):
            return split
    return ""


_SPLITS_CACHE: dict[str, set[str]] = {}


def select_scenes(nusc, split: str | None = None, scenes_file: str | Path | None = None) -> list[dict]:
    """Scene records to process, in the order of the scene table (deterministic)."""
    from nuscenes.utils.splits import create_splits_scenes

    records = list(nusc.scene)
    if scenes_file is not None:
        path = Path(scenes_file)
        if not path.is_file():
            raise BivoError(f"--scenes {path} does not exist")
        wanted = [ln.strip() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
        if not wanted:
            raise BivoError(f"--scenes {path} lists no scene names")
        names = {r["name"] for r in records}
        unknown = [w for w in wanted if w not in names]
        if unknown:
            more = f" and {len(unknown) - 3} more" if len(unknown) > 3 else ""
            raise BivoError(f"unknown scene name(s) in {path}: {', '.join(unknown[:3])}{more}")
        keep = set(wanted)
        records = [r for r in records if r["name"] in keep]
    if split and split != "all":
        splits = create_splits_scenes()
        if split not in splits:
            raise BivoError(f"unknown --split {split!r}; expected all or one of {', '.join(sorted(splits))}")
        keep = set(splits[split])
        records = [r for r in records if r["name"] in keep]
        if not records:
            raise BivoError(f"no scene of split {split!r} in {nusc.version}")
    return records


def scene_input(nusc, scene: dict, agent_prefixes: tuple[str, ...]) -> SceneInput:
    """Copies one scene's keyframes and agent annotations out of the devkit.

    The devkit's tables are walked directly (`nusc.get` per record, in the devkit's order of
    `sample["anns"]`); rotations are turned into yaws in one numpy call per scene.
    """
    index = nusc._token2ind  # the devkit's own token -> row maps, as `nusc.get` uses them
    samples, sample_data, ego_poses = nusc.sample, nusc.sample_data, nusc.ego_pose
    anns_table, ann_index = nusc.sample_annotation, index["sample_annotation"]
    tokens, ts, ego_xy, ego_rot = [], [], [], []
    ann_frame, ann_inst, ann_xy, ann_rot, ann_size = [], [], [], [], []
    inst_index: dict[str, int] = {}
    inst_cat: list[str] = []
    tok = scene["first_sample_token"]
    k = 0
    while tok:
        sample = samples[index["sample"][tok]]
        sd = sample_data[index["sample_data"][sample["data"]["LIDAR_TOP"]]]
        ep = ego_poses[index["ego_pose"][sd["ego_pose_token"]]]
        tokens.append(tok)
        ts.append(sample["timestamp"])
        ego_xy.append(ep["translation"][:2])
        ego_rot.append(ep["rotation"])
        for at in sample["anns"]:
            ann = anns_table[ann_index[at]]
            cat = ann["category_name"]
            if not cat.startswith(agent_prefixes):
                continue
            it = ann["instance_token"]
            if it not in inst_index:
                inst_index[it] = len(inst_index)
                inst_cat.append(cat)
            ann_frame.append(k)
            ann_inst.append(inst_index[it])
            ann_xy.append(ann["translation"][:2])
            ann_rot.append(ann["rotation"])
            ann_size.append(ann["size"][:2])
        tok = sample["next"]
        k += 1
    log = nusc.get("log", scene["log_token"])

    def poses(xy: list, rot: list) -> np.ndarray:
        out = np.zeros((len(xy), 3), np.float64)
        if xy:
            out[:, :2] = xy
            out[:, 2] = yaw_from_quaternion(np.asarray(rot, np.float64))
        return out

    return SceneInput(
        name=scene["name"], token=scene["token"], log_token=scene["log_token"], map_name=log["location"],
        split=scene_split(scene["name"]), sample_tokens=tokens, timestamps_us=np.asarray(ts, np.int64),
        ego_pose=poses(ego_xy, ego_rot),
        ann_frame=np.asarray(ann_frame, np.int32), ann_instance=np.asarray(ann_inst, np.int32),
        ann_pose=poses(ann_xy, ann_rot),
        ann_size=np.asarray(ann_size, np.float32).reshape(-1, 2),
        instance_tokens=list(inst_index), instance_categories=inst_cat,
    )


def devkit_version() -> str:
    try:
        from importlib.metadata import version

        return version("nuscenes-devkit")
    except Exception:  # pragma: no cover - metadata missing in odd installs
        return "unknown"


def source_attrs(dataroot: str | Path, version: str) -> dict:
    return {"dataset": "nuScenes", "version": version, "dataroot_name": os.path.basename(os.path.abspath(dataroot)),
            "devkit": f"nuscenes-devkit {devkit_version()}"}
