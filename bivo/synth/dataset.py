"""`bivo synth`: a synthetic dataset in the exact nuScenes on-disk format.

Writes `DIR/<version>/*.json` (the 13 tables), `DIR/maps/expansion/<map>.json` (the four map
expansions, small or real-scale: `SynthConfig.map_scale`), `DIR/maps/<token>.png` (the
semantic prior masks the `map` table points to),
`DIR/maps/prediction/prediction_scenes.json` (the prediction challenge split) and
`DIR/bivo_synth.json` (the generator's configuration and a summary). No sensor files are
written: `sample_data` records point to LIDAR_TOP files that do not exist, which is fine for
everything that reads only tables and maps (the devkit loads no sensor file at start-up).

Scene names come from the devkit's official split lists, so `create_splits_scenes()` applies
unchanged. The output appears atomically: it is written beside `DIR` and renamed at the end.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import shutil
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
from nuscenes.utils.splits import create_splits_scenes
from tqdm import tqdm

from bivo import __version__
from bivo.data.paths import check_parent_writable
from bivo.errors import BivoError

from .agents import ATTRIBUTES, CATEGORIES, LIDARSEG_INDEX, VISIBILITY
from .annotate import annotated_keyframes, sensor_view
from .mapjson import DEFAULT_MAP_SCALE, MAP_NAMES, MAP_SCALES, build_map, map_json, write_prior
from .scenarios import ScenarioConfig, Scene, simulate_scene
from .tokens import make_token

# Share of scenes per location in nuScenes trainval (approximately).
LOCATION_WEIGHTS = {"boston-seaport": 0.55, "singapore-onenorth": 0.18, "singapore-queenstown": 0.15,
                    "singapore-hollandvillage": 0.12}
SCENES_PER_LOG = 12
VERSION_SPLITS = {"v1.0-trainval": ("train", "val"), "v1.0-mini": ("mini_train", "mini_val"),
                  "v1.0-test": ("test",)}
SENSORS = [("CAM_FRONT", "camera"), ("CAM_FRONT_RIGHT", "camera"), ("CAM_FRONT_LEFT", "camera"),
           ("CAM_BACK", "camera"), ("CAM_BACK_LEFT", "camera"), ("CAM_BACK_RIGHT", "camera"),
           ("LIDAR_TOP", "lidar"), ("RADAR_FRONT", "radar"), ("RADAR_FRONT_LEFT", "radar"),
           ("RADAR_FRONT_RIGHT", "radar"), ("RADAR_BACK_LEFT", "radar"), ("RADAR_BACK_RIGHT", "radar")]
EPOCH_US = 1_533_000_000_000_000  # August 2018, as in nuScenes


@dataclass
class SynthConfig:
    """Everything that determines a synthetic dataset (recorded in bivo_synth.json)."""

    scenes: int = 10
    seed: int = 0
    version: str = "v1.0-trainval"
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    # "small": six sites along one arterial per map; "real": a street grid of the real map's
    # size and about its layer counts, with the same six sites in it (mapjson.MAP_SCALES).
    map_scale: str = DEFAULT_MAP_SCALE

    def summary_config(self) -> dict:
        """The config as bivo_synth.json records it: `map_scale` only when it is not the default,
        so that small-map datasets keep the bytes they had before the option existed."""
        out = asdict(self)
        if self.map_scale == SynthConfig.map_scale:
            del out["map_scale"]
        return out


def scene_names(version: str, n: int) -> list[tuple[str, str]]:
    """The first n official scene names of `version`, the splits interleaved in proportion.

    Returns (name, split) pairs, so 10 trainval scenes hold about 8 train and 2 val scenes.
    """
    if version not in VERSION_SPLITS:
        raise BivoError(f"unknown --version {version!r}; expected one of {', '.join(VERSION_SPLITS)}")
    splits = create_splits_scenes()
    lists = [(s, splits[s]) for s in VERSION_SPLITS[version]]
    total = sum(len(v) for _, v in lists)
    if not 1 <= n <= total:
        raise BivoError(f"--scenes must be between 1 and {total} for {version}, got {n}")
    out, used = [], [0] * len(lists)
    for j in range(total):
        # Take from the split that is furthest behind its share (largest remainder).
        k = max(range(len(lists)), key=lambda i: (j + 1) * len(lists[i][1]) / total - used[i])
        out.append((lists[k][1][used[k]], lists[k][0]))
        used[k] += 1
    return out[:n]


def _quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


@lru_cache(maxsize=8)
def _map(name: str, seed: int, scale: str = DEFAULT_MAP_SCALE):
    return build_map(name, seed, scale)


def _scene_sites(name: str, seed: int, scale: str):
    """The sites a scene of map `name` may take place at (only those are built at real scale)."""
    if scale == "small":
        return _map(name, seed).sites
    from .real_map import real_scene_sites

    return real_scene_sites(name, seed)


@dataclass
class _SceneJob:
    index: int
    name: str
    log_index: int
    map_name: str
    seed: int
    scenario: ScenarioConfig
    map_scale: str = DEFAULT_MAP_SCALE


def _attribute(role: str, kind: str, speed: float) -> str:
    if kind in ("bicycle", "motorcycle"):
        return "cycle.with_rider"
    if role == "ped":
        return "pedestrian.moving" if speed > 0.3 else "pedestrian.standing"
    if role == "parked":
        return "vehicle.parked"
    if role in ("stopped", "mover"):
        return "vehicle.moving" if speed > 0.3 else "vehicle.stopped"
    return ""


def _scene_records(job: _SceneJob) -> dict:
    """Simulates one scene and returns its table records (plain dicts, JSON-ready)."""
    seed = job.seed
    sites = _scene_sites(job.map_name, seed, job.map_scale)
    rng = np.random.default_rng([seed, job.index, 104729])
    site = sites[int(rng.integers(len(sites)))]
    scene: Scene = simulate_scene(site, job.scenario, rng)
    cfg = job.scenario
    K = len(scene.times)

    def tok(*parts):
        return make_token(seed, "scene", job.name, *parts)

    t0 = EPOCH_US + job.index * 3_600_000_000 + int(rng.integers(0, 600_000_000))
    ts = [t0 + int(round(t * 1e6)) for t in scene.times]
    log_token = make_token(seed, "log", job.log_index)
    calib = make_token(seed, "calibrated_sensor", job.log_index, "LIDAR_TOP")
    logfile = _logfile(job.log_index, job.map_name)
    samples, sdata, poses = [], [], []
    for k in range(K):
        st, sd, ep = tok("sample", k), tok("sample_data", k), tok("ego_pose", k)
        x, y, yaw = scene.ego[k]
        samples.append({"token": st, "timestamp": ts[k], "prev": tok("sample", k - 1) if k else "",
                        "next": tok("sample", k + 1) if k < K - 1 else "", "scene_token": tok("scene")})
        poses.append({"token": ep, "timestamp": ts[k], "rotation": _quat(float(yaw)),
                      "translation": [round(float(x), 4), round(float(y), 4), 0.0]})
        sdata.append({"token": sd, "sample_token": st, "ego_pose_token": ep, "calibrated_sensor_token": calib,
                      "timestamp": ts[k], "fileformat": "pcd", "is_key_frame": True, "height": 0, "width": 0,
                      "filename": f"samples/LIDAR_TOP/{logfile}__LIDAR_TOP__{ts[k]}.pcd.bin",
                      "prev": tok("sample_data", k - 1) if k else "",
                      "next": tok("sample_data", k + 1) if k < K - 1 else ""})

    cat_tok = {name: make_token(seed, "category", name) for name, _ in CATEGORIES}
    attr_tok = {name: make_token(seed, "attribute", name) for name, _ in ATTRIBUTES}
    anns, insts, predict = [], [], []
    view, keep_all = _annotation(scene, cfg, rng)
    for ai, a in enumerate(scene.agents):
        keep = keep_all[ai]
        ks = np.nonzero(keep)[0]
        if len(ks) == 0:
            continue
        it = tok("instance", ai)
        atoks = [tok("ann", ai, int(k)) for k in ks]
        for j, k in enumerate(ks):
            w, l, h = a.size
            attr = _attribute(a.role, a.kind, float(a.speed[k]))
            anns.append({
                "token": atoks[j], "sample_token": tok("sample", int(k)), "instance_token": it,
                "visibility_token": str(int(view.visibility[ai, k])),
                "attribute_tokens": [attr_tok[attr]] if attr else [],
                "translation": [round(float(a.xy[k, 0]), 4), round(float(a.xy[k, 1]), 4), round(h / 2, 3)],
                "size": [round(w, 3), round(l, 3), round(h, 3)], "rotation": _quat(float(a.yaw[k])),
                "prev": atoks[j - 1] if j else "", "next": atoks[j + 1] if j < len(ks) - 1 else "",
                "num_lidar_pts": int(view.num_lidar_pts[ai, k]),
                "num_radar_pts": int(view.distance[ai, k] < 60 and a.role != "ped"
                                     and view.visible_fraction[ai, k] > 0),
            })
        insts.append({"token": it, "category_token": cat_tok[a.category], "nbr_annotations": len(ks),
                      "first_annotation_token": atoks[0], "last_annotation_token": atoks[-1]})
        # Prediction challenge: moving vehicles with 2 s of past and 6 s of future annotated.
        if a.category.startswith("vehicle.") and a.role == "mover":
            run = keep.astype(int)
            for k in range(4, K - 12):
                if run[k - 4:k + 13].all() and a.speed[k] > 0.5:
                    predict.append(f"{it}_{tok('sample', k)}")
    description = _describe(scene)
    scene_rec = {"token": tok("scene"), "log_token": log_token, "nbr_samples": K,
                 "first_sample_token": samples[0]["token"], "last_sample_token": samples[-1]["token"],
                 "name": job.name, "description": description}
    return {"scene": [scene_rec], "sample": samples, "sample_data": sdata, "ego_pose": poses,
            "sample_annotation": anns, "instance": insts, "predict": predict,
            "stats": {"hazard": scene.hazard, "cue_events": scene.cue_events, "agents": len(insts),
                      "annotations": len(anns), "site": site.name}}


def _annotation(scene: Scene, cfg: ScenarioConfig, rng: np.random.Generator):
    """The sensor cast of the scene's agents and the keyframes each is annotated at ([A, K])."""
    A, K = len(scene.agents), len(scene.times)
    xy = np.array([a.xy for a in scene.agents]).reshape(A, K, 2)
    yaw = np.array([a.yaw for a in scene.agents]).reshape(A, K)
    size = np.array([a.size for a in scene.agents]).reshape(A, 3)
    present = np.array([a.present for a in scene.agents]).reshape(A, K)
    view = sensor_view(scene.ego, xy, yaw, size, present, cfg.annotation_range_m)
    keep = annotated_keyframes(view, present, cfg.annotation_range_m, cfg.dropout_range_m, cfg.dropout_prob, rng)
    return view, keep


def _describe(scene: Scene) -> str:
    kinds = {a.role for a in scene.agents}
    parts = [f"{scene.site.params.kind.replace('_', '-')} road"]
    if "parked" in kinds:
        parts.append("parked cars")
    if "stopped" in kinds:
        parts.append("stopped truck")
    if "ped" in kinds:
        parts.append("peds")
    if scene.hazard:
        parts.append(scene.hazard.replace("+", " with ") + " hazard")
    return ", ".join(parts)


def _logfile(log_index: int, map_name: str) -> str:
    vehicle = "n008" if map_name.startswith("boston") else "n015"
    day = 1 + log_index % 28
    return f"{vehicle}-2018-08-{day:02d}-15-{log_index % 60:02d}-00+0800"


class _JsonArray:
    """Writes a JSON array record by record, so big tables never sit in memory."""

    def __init__(self, path: Path):
        self.f = open(path, "w")
        self.f.write("[\n")
        self.first = True

    def extend(self, records: list[dict]) -> None:
        for r in records:
            self.f.write(("" if self.first else ",\n") + json.dumps(r, separators=(", ", ": ")))
            self.first = False

    def close(self) -> None:
        self.f.write("\n]\n")
        self.f.close()


def _check_output(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise BivoError(f"--out {out} exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise BivoError(f"--out {out} exists and is not empty; pass --overwrite to replace it")
    check_parent_writable(out)


def synthesize(out: str | Path, cfg: SynthConfig, overwrite: bool = False, workers: int | None = None,
               progress: bool = True) -> dict:
    """Writes a synthetic nuScenes-format dataset to `out`. Returns the summary written."""
    out = Path(out)
    names = scene_names(cfg.version, cfg.scenes)  # validates version and count first
    if cfg.map_scale not in MAP_SCALES:
        raise BivoError(f"unknown --map-scale {cfg.map_scale!r}; expected one of {', '.join(MAP_SCALES)}")
    _check_output(out, overwrite)
    parent = out.resolve().parent
    tmp = parent / f".{out.name}.tmp-{os.getpid()}"
    try:
        parent.mkdir(parents=True, exist_ok=True)
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
    except OSError as err:
        raise BivoError(f"cannot write to {parent}: {err.strerror}") from None
    try:
        summary = _write(tmp, cfg, names, workers, progress)
        if out.exists():
            old = parent / f".{out.name}.old-{os.getpid()}"
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old)
        else:
            tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return summary


def _write(root: Path, cfg: SynthConfig, names: list[tuple[str, str]], workers: int | None,
           progress: bool) -> dict:
    seed = cfg.seed
    tables = root / cfg.version
    tables.mkdir(parents=True)
    (root / "maps" / "expansion").mkdir(parents=True)
    (root / "maps" / "prediction").mkdir(parents=True)

    # Logs: consecutive scenes share a log (and so a location), as in nuScenes.
    n_logs = math.ceil(len(names) / SCENES_PER_LOG)
    loc_rng = np.random.default_rng([seed, 31337])
    locs = list(LOCATION_WEIGHTS)
    w = np.array([LOCATION_WEIGHTS[n] for n in locs])
    log_map = [locs[int(i)] for i in loc_rng.choice(len(locs), size=n_logs, p=w / w.sum())]

    # Static tables.
    simple = {
        "category": [{"token": make_token(seed, "category", n), "name": n, "description": d,
                      "index": LIDARSEG_INDEX[n]} for n, d in CATEGORIES],
        "attribute": [{"token": make_token(seed, "attribute", n), "name": n, "description": d}
                      for n, d in ATTRIBUTES],
        "visibility": [{"token": t, "level": lv, "description": d} for t, lv, d in VISIBILITY],
        "sensor": [{"token": make_token(seed, "sensor", c), "channel": c, "modality": mo} for c, mo in SENSORS],
    }
    logs, calibs = [], []
    for li in range(n_logs):
        logs.append({"token": make_token(seed, "log", li), "logfile": _logfile(li, log_map[li]),
                     "vehicle": "n008" if log_map[li].startswith("boston") else "n015",
                     "date_captured": f"2018-08-{1 + li % 28:02d}", "location": log_map[li]})
        calibs.append({"token": make_token(seed, "calibrated_sensor", li, "LIDAR_TOP"),
                       "sensor_token": make_token(seed, "sensor", "LIDAR_TOP"),
                       "translation": [0.943713, 0.0, 1.84023],
                       "rotation": [0.7077955119163518, -0.006492242056004365, 0.010646214713995808,
                                    -0.7063073142877817],
                       "camera_intrinsic": []})
    maps = []
    workers = workers or os.cpu_count() or 1
    ctx = mp.get_context("fork") if hasattr(os, "fork") else mp.get_context()
    pool = ctx.Pool(min(workers, max(len(names), len(MAP_NAMES)))) if workers > 1 else None
    try:
        map_jobs = [(str(root), name, seed, cfg.map_scale) for name in MAP_NAMES]
        for name, token, png in (pool.imap(_write_map, map_jobs) if pool else map(_write_map, map_jobs)):
            maps.append({"token": token, "log_tokens": [lg["token"] for lg in logs if lg["location"] == name],
                         "category": "semantic_prior", "filename": png})
        simple.update({"log": logs, "calibrated_sensor": calibs, "map": maps})
        for tname, recs in simple.items():
            with open(tables / f"{tname}.json", "w") as f:
                json.dump(recs, f, indent=0)
        return _write_scenes(root, tables, cfg, names, log_map, pool, progress, n_logs)
    finally:
        if pool:
            pool.terminate()


def _write_map(job: tuple[str, str, int, str]) -> tuple[str, str, str]:
    """Writes one map's expansion JSON and semantic prior PNG; returns (name, token, png path)."""
    root, name, seed, scale = job
    m = build_map(name, seed, scale) if scale != "small" else _map(name, seed)
    png = f"maps/{m.token}.png"
    write_prior(m, Path(root) / png)
    with open(Path(root) / "maps" / "expansion" / f"{name}.json", "w") as f:
        json.dump(map_json(m, seed), f)
    return name, m.token, png


def _write_scenes(root: Path, tables: Path, cfg: SynthConfig, names: list[tuple[str, str]], log_map: list[str],
                  pool, progress: bool, n_logs: int) -> dict:
    """Simulates the scenes (in the pool if any) and streams their records into the tables."""
    seed = cfg.seed

    jobs = [_SceneJob(i, n, i // SCENES_PER_LOG, log_map[i // SCENES_PER_LOG], seed, cfg.scenario, cfg.map_scale)
            for i, (n, _) in enumerate(names)]
    streamed = ["scene", "sample", "sample_data", "ego_pose", "sample_annotation", "instance"]
    writers = {t: _JsonArray(tables / f"{t}.json") for t in streamed}
    predict: dict[str, list[str]] = {}
    stats = {"hazard_scenes": 0, "cue_events": 0, "annotations": 0, "instances": 0,
             "hazard_kinds": {}}
    # One step per scene once its records are in the tables; the bar closes (at 100 %) after the
    # tables are finished, so it covers all the writing.
    bar = tqdm(total=len(jobs), desc="bivo synth", unit="scene", disable=not progress)
    try:
        results = pool.imap(_scene_records, jobs, chunksize=1) if pool else map(_scene_records, jobs)
        for job, rec in zip(jobs, results):
            for t in streamed:
                writers[t].extend(rec[t])
            bar.update()
            predict[job.name] = rec["predict"]
            s = rec["stats"]
            stats["hazard_scenes"] += bool(s["hazard"])
            if s["hazard"]:
                stats["hazard_kinds"][s["hazard"]] = stats["hazard_kinds"].get(s["hazard"], 0) + 1
            stats["cue_events"] += s["cue_events"]
            stats["annotations"] += s["annotations"]
            stats["instances"] += s["agents"]
    finally:
        bar.set_postfix_str("closing the tables")
        for wr in writers.values():
            wr.close()
        bar.close()
    split_of = dict(names)
    pred = {}
    for split in ("train", "val", "mini_train", "mini_val"):
        for name, toks in predict.items():
            if name in create_splits_scenes().get(split, []) and split_of.get(name):
                pred[name] = toks
    with open(root / "maps" / "prediction" / "prediction_scenes.json", "w") as f:
        json.dump(pred, f)
    summary = {
        "bivo_version": __version__, "config": cfg.summary_config(), "scenes": len(names),
        "samples": len(names) * cfg.scenario.n_keyframes,
        "splits": {s: sum(1 for _, sp in names if sp == s) for s in sorted({sp for _, sp in names})},
        "logs": n_logs, **stats,
    }
    with open(root / "bivo_synth.json", "w") as f:
        json.dump(summary, f, indent=2)
    return summary
