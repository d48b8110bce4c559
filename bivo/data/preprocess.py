"""`bivo preprocess`: nuScenes (through the devkit) -> occlusion-aware Zarr cache, schema 1.

The parent process loads the devkit once, copies each selected scene into a small
`SceneInput`, rasterizes every map once and builds its lane graph, then hands the scenes to
`bivo.data.cache.build_cache`, which runs `process_scene` in a forked process pool, stages
finished scenes, resumes interrupted runs and assembles the store atomically.

Per keyframe (`process_scene`): agent states in the ego frame with past/future windows,
`gt_ogm` (every agent footprint), `obs_ogm` (exact line of sight from the ego centre, the
object rule of People as Sensors), `road` (map layers cropped from the per-map raster),
`lanes` (nearby centrelines), the agents that start in occluded space, and one
DriverSensor sample per visible driver with a full past: its past in its own frame and the
ground-truth occupancy of the 20 x 30 grid ahead of it.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bivo.data.categories import NUSCENES_CATEGORIES
from bivo.data.config import AGENT_PREFIXES, PreprocessConfig
from bivo.data.geometry import rasterize_boxes, to_local, transform_states
from bivo.data.nusc import SceneInput, load_map, load_nuscenes, scene_input, select_scenes, source_attrs
from bivo.data.occlusion import OCCLUDED, line_of_sight
from bivo.data.paths import check_parent_writable
from bivo.data.states import dense_tracks, to_frame, windows, world_states
from bivo.errors import BivoError

STATE_FIELDS = ["x", "y", "yaw", "vx", "vy", "ax", "ay"]

# Per-map rasters and lane graphs, set in the parent before the pool forks (copy-on-write).
_MAPS: dict[str, tuple] = {}
_CFG: PreprocessConfig | None = None
_CATEGORIES: list[str] = []


@dataclass
class StageTimes:
    """Seconds spent per stage in one scene (summed by the benchmark)."""

    states: float = 0.0
    occlusion: float = 0.0
    rasters: float = 0.0
    drivers: float = 0.0


def category_names() -> list[str]:
    """The code table of `agents/category`: the nuScenes agent categories, in a fixed order."""
    return [c for c, _ in NUSCENES_CATEGORIES if c.startswith(AGENT_PREFIXES)]


def process_scene(job: SceneInput, timings: StageTimes | None = None) -> dict[str, np.ndarray]:
    """All cache arrays of one scene, with scene-local indices (see docs/cache-format.md)."""
    cfg = _CFG
    assert cfg is not None, "preprocess context not initialised"
    raster, lanes_graph = _MAPS[job.map_name]
    tm = timings or StageTimes()
    t0 = time.perf_counter()
    K = job.n_frames
    I = len(job.instance_tokens)
    t_s = (job.timestamps_us - job.timestamps_us[0]) / 1e6
    Tp, Tf = cfg.past_steps, cfg.future_steps
    eg, dg = cfg.ego_grid, cfg.driver_grid
    cat_code = {c: i for i, c in enumerate(_CATEGORIES)}
    inst_cat = np.array([cat_code[c] for c in job.instance_categories], np.uint8)
    is_driver_cat = np.array([c in cfg.driver_categories for c in job.instance_categories], bool)
    is_ped = np.array([c.startswith("human.pedestrian.") for c in job.instance_categories], bool)

    poses, present = dense_tracks(I, K, job.ann_frame, job.ann_instance, job.ann_pose)
    size = np.zeros((I, 2), np.float32)
    size[job.ann_instance] = job.ann_size  # boxes keep their size over a track
    states_w, _ = world_states(poses, present, t_s)
    ego_states_w, _ = world_states(job.ego_pose[None], np.ones((1, K), bool), t_s)
    tm.states += time.perf_counter() - t0

    out: dict[str, list] = {k: [] for k in (
        "ego_past", "ego_past_mask", "ego_future", "ego_future_mask", "obs_ogm", "gt_ogm", "road", "lanes",
        "lanes_mask", "a_frame", "a_inst", "a_state", "a_past", "a_past_mask", "a_future", "a_future_mask",
        "a_visible", "a_occluded", "occluded", "d_agent", "d_frame", "d_pose", "d_past", "d_past_mask", "d_ogm")}
    agent_start, agent_stop, occ_start, occ_stop, drv_start, drv_stop = [], [], [], [], [], []
    n_agents = n_occ = n_drv = 0
    ped_box = np.maximum(size, cfg.driver_ped_box_m)
    driver_sizes = np.where(is_ped[:, None], ped_box, size)
    for k in range(K):
        t1 = time.perf_counter()
        ego_pose = job.ego_pose[k]
        rows = np.flatnonzero(present[:, k])
        n = len(rows)
        st = to_frame(states_w[rows, k], np.ones(n, bool), ego_pose)
        past_w, past_m = windows(states_w[rows], present[rows], t_s, k, Tp, -1, cfg.dt_s, cfg.time_tolerance_s)
        fut_w, fut_m = windows(states_w[rows], present[rows], t_s, k, Tf, +1, cfg.dt_s, cfg.time_tolerance_s)
        ep, epm = windows(ego_states_w, np.ones((1, K), bool), t_s, k, Tp, -1, cfg.dt_s, cfg.time_tolerance_s)
        ef, efm = windows(ego_states_w, np.ones((1, K), bool), t_s, k, Tf, +1, cfg.dt_s, cfg.time_tolerance_s)
        out["ego_past"].append(to_frame(ep[0], epm[0], ego_pose))
        out["ego_past_mask"].append(epm[0])
        out["ego_future"].append(to_frame(ef[0], efm[0], ego_pose))
        out["ego_future_mask"].append(efm[0])
        out["a_past"].append(to_frame(past_w, past_m, ego_pose))
        out["a_past_mask"].append(past_m)
        out["a_future"].append(to_frame(fut_w, fut_m, ego_pose))
        out["a_future_mask"].append(fut_m)
        out["a_state"].append(st)
        out["a_frame"].append(np.full(n, k, np.int64))
        out["a_inst"].append(rows.astype(np.int64))
        tm.states += time.perf_counter() - t1

        t1 = time.perf_counter()
        labels = rasterize_boxes(st[:, :2], st[:, 2], size[rows], eg)
        obs, visible = line_of_sight(labels, eg, n)
        gt = (labels >= 0).astype(np.uint8)
        # Occluded space at the agent's own position: an agent nobody sees, centred on the grid.
        r, c, inside = eg.points_to_cells(st[:, :2].astype(np.float64))
        occluded = np.zeros(n, bool)
        occluded[inside] = obs[r[inside], c[inside]] == OCCLUDED
        occluded &= ~visible
        out["obs_ogm"].append(obs)
        out["gt_ogm"].append(gt)
        out["a_visible"].append(visible)
        out["a_occluded"].append(occluded)
        occ_rows = np.flatnonzero(occluded)
        out["occluded"].append(occ_rows + n_agents)
        tm.occlusion += time.perf_counter() - t1

        t1 = time.perf_counter()
        out["road"].append(raster.crop(ego_pose, eg))
        lanes, lmask = lanes_graph.nearby(ego_pose, radius_m=cfg.lanes_radius_m, n_lanes=cfg.lanes_max,
                                          n_points=cfg.lane_points, spacing_m=cfg.lane_spacing_m)
        out["lanes"].append(lanes)
        out["lanes_mask"].append(lmask)
        tm.rasters += time.perf_counter() - t1

        t1 = time.perf_counter()
        drv = np.flatnonzero(visible & is_driver_cat[rows] & past_m.all(axis=1))
        for d in drv:
            gi = rows[d]
            dpose_w = poses[gi, k]
            half_len = float(size[gi, 1]) / 2
            c_, s_ = np.cos(dpose_w[2]), np.sin(dpose_w[2])
            # The driver grid's frame: the centre of the front bumper, heading along +x.
            bumper_w = np.array([dpose_w[0] + half_len * c_, dpose_w[1] + half_len * s_, dpose_w[2]])
            others = np.delete(np.arange(n), d)
            ctr = to_local(poses[rows[others], k, :2], bumper_w)
            yaw = poses[rows[others], k, 2] - bumper_w[2]
            ego_local = to_local(ego_pose[None, :2], bumper_w)
            lab = rasterize_boxes(np.concatenate([ctr, ego_local]), np.concatenate([yaw, [ego_pose[2] - bumper_w[2]]]),
                                  np.concatenate([driver_sizes[rows[others]], [cfg.ego_size_m]]), dg)
            out["d_ogm"].append((lab >= 0).astype(np.uint8))
            dp = past_w[d]
            out["d_past"].append(to_frame(dp, past_m[d], dpose_w))
            out["d_past_mask"].append(past_m[d])
            bp = transform_states(np.concatenate([bumper_w, np.zeros(4)]), ego_pose)[:3]
            out["d_pose"].append(bp.astype(np.float32))
            out["d_agent"].append(n_agents + d)
            out["d_frame"].append(k)
        tm.drivers += time.perf_counter() - t1

        agent_start.append(n_agents)
        n_agents += n
        agent_stop.append(n_agents)
        occ_start.append(n_occ)
        n_occ += len(occ_rows)
        occ_stop.append(n_occ)
        drv_start.append(n_drv)
        n_drv += len(drv)
        drv_stop.append(n_drv)

    def cat(key, shape, dtype):
        return np.concatenate(out[key]).astype(dtype) if out[key] else np.zeros(shape, dtype)

    def stack(key, shape, dtype):
        return np.stack(out[key]).astype(dtype) if out[key] else np.zeros(shape, dtype)

    a_inst = cat("a_inst", (0,), np.int64)
    arrays = {
        "scenes/name": np.array([job.name]), "scenes/token": np.array([job.token]),
        "scenes/map_name": np.array([job.map_name]), "scenes/split": np.array([job.split]),
        "scenes/log_token": np.array([job.log_token]),
        "frames/sample_token": np.array(job.sample_tokens), "frames/timestamp_us": job.timestamps_us,
        "frames/ego_pose": job.ego_pose,
        "frames/ego_past": stack("ego_past", (0, Tp, 7), np.float32),
        "frames/ego_past_mask": stack("ego_past_mask", (0, Tp), bool),
        "frames/ego_future": stack("ego_future", (0, Tf, 7), np.float32),
        "frames/ego_future_mask": stack("ego_future_mask", (0, Tf), bool),
        "frames/obs_ogm": stack("obs_ogm", (0, *eg.shape), np.uint8),
        "frames/gt_ogm": stack("gt_ogm", (0, *eg.shape), np.uint8),
        "frames/road": stack("road", (0, len(cfg.road_layers), *eg.shape), np.uint8),
        "frames/lanes": stack("lanes", (0, cfg.lanes_max, cfg.lane_points, 3), np.float32),
        "frames/lanes_mask": stack("lanes_mask", (0, cfg.lanes_max, cfg.lane_points), bool),
        "frames/agent_start": np.array(agent_start, np.int64), "frames/agent_stop": np.array(agent_stop, np.int64),
        "frames/occluded_start": np.array(occ_start, np.int64), "frames/occluded_stop": np.array(occ_stop, np.int64),
        "frames/driver_start": np.array(drv_start, np.int64), "frames/driver_stop": np.array(drv_stop, np.int64),
        "instances/token": np.array(job.instance_tokens, dtype=object).astype(str) if I else np.array([], str),
        "instances/category_name": np.array(job.instance_categories).astype(str) if I else np.array([], str),
        "agents/frame": cat("a_frame", (0,), np.int64), "agents/instance": a_inst,
        "agents/category": inst_cat[a_inst] if len(a_inst) else np.zeros(0, np.uint8),
        "agents/size": size[a_inst] if len(a_inst) else np.zeros((0, 2), np.float32),
        "agents/state": cat("a_state", (0, 7), np.float32),
        "agents/past": cat("a_past", (0, Tp, 7), np.float32), "agents/past_mask": cat("a_past_mask", (0, Tp), bool),
        "agents/future": cat("a_future", (0, Tf, 7), np.float32),
        "agents/future_mask": cat("a_future_mask", (0, Tf), bool),
        "agents/visible": cat("a_visible", (0,), bool), "agents/occluded": cat("a_occluded", (0,), bool),
        "occluded/agent": cat("occluded", (0,), np.int64),
        "drivers/agent": np.array(out["d_agent"], np.int64), "drivers/frame": np.array(out["d_frame"], np.int64),
        "drivers/pose_in_ego": stack("d_pose", (0, 3), np.float32),
        "drivers/past": stack("d_past", (0, Tp, 7), np.float32),
        "drivers/past_mask": stack("d_past_mask", (0, Tp), bool),
        "drivers/gt_ogm": stack("d_ogm", (0, *dg.shape), np.uint8),
    }
    return arrays


def prepare(dataroot: str | Path, version: str, cfg: PreprocessConfig, split: str | None = None,
            scenes_file: str | Path | None = None, timings: dict | None = None) -> tuple[list[SceneInput], dict]:
    """Loads the devkit, selects scenes and builds the per-map context. Returns (jobs, attrs)."""
    global _CFG, _CATEGORIES
    from bivo.data.lanes import LaneGraph
    from bivo.data.raster import MapRaster

    t0 = time.perf_counter()
    nusc = load_nuscenes(dataroot, version)
    scenes = select_scenes(nusc, split=split, scenes_file=scenes_file)
    jobs = [scene_input(nusc, s, tuple(cfg.agent_prefixes)) for s in scenes]
    del nusc
    gc.collect()
    if timings is not None:
        timings["devkit_load_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    _CFG = cfg
    _CATEGORIES = category_names()
    for name in sorted({j.map_name for j in jobs}):
        if name not in _MAPS:
            m = load_map(dataroot, name)
            _MAPS[name] = (MapRaster.from_nusc_map(m, layers=tuple(cfg.road_layers),
                                                   resolution_m=cfg.map_resolution_m),
                           LaneGraph.from_nusc_map(m))
    if timings is not None:
        timings["map_build_s"] = time.perf_counter() - t0
    attrs = {
        "source": source_attrs(dataroot, version),
        "ego_grid": cfg.ego_grid.to_attrs(), "driver_grid": cfg.driver_grid.to_attrs(),
        "road_channels": list(cfg.road_layers), "state_fields": STATE_FIELDS,
        "category_names": _CATEGORIES, "dt_s": cfg.dt_s, "past_steps": cfg.past_steps,
        "future_steps": cfg.future_steps,
    }
    return jobs, attrs


def preprocess(dataroot: str | Path, version: str, out: str | Path, cfg: PreprocessConfig | None = None,
               split: str | None = None, scenes_file: str | Path | None = None, workers: int = 1,
               overwrite: bool = False, progress: bool = True) -> Path:
    """The whole `bivo preprocess` command as a function."""
    from bivo.data.cache import build_cache

    cfg = cfg or PreprocessConfig()
    _precheck(Path(out), overwrite)
    jobs, attrs = prepare(dataroot, version, cfg, split=split, scenes_file=scenes_file)
    return build_cache(out, jobs, process_scene, attrs=attrs, config=cfg.to_dict(), workers=workers,
                       overwrite=overwrite, progress=progress, start_method="fork")


def _precheck(out: Path, overwrite: bool) -> None:
    """Fails before the (slow) devkit load on an output that cannot be written."""
    if "://" in str(out):
        raise BivoError(f"--out {out}: a cache is built on a local path (copy it to remote storage afterwards)")
    if out.exists() and not overwrite:
        raise BivoError(f"--out {out} exists; pass --overwrite to replace it")
    check_parent_writable(out)
