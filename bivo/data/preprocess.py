"""`bivo preprocess`: nuScenes (through the devkit) -> occlusion-aware Zarr cache (schema 2).

The parent process loads the devkit once, copies each selected scene into a small
`SceneInput`, rasterizes every map once (only the part its scenes read: `map_region`) and
builds its lane graph (of the lanes their ego positions reach), then hands the scenes to
`bivo.data.cache.build_cache`, which runs `process_scene` in a forked process pool, stages
finished scenes, resumes interrupted runs and assembles the store atomically.

Per scene (`process_scene`, every step over all keyframes at once): agent states in the ego
frame with past/future windows, `gt_ogm` (every agent footprint), `obs_ogm` (line of sight
from the ego centre, `bivo.data.occlusion`), `road` (map layers cropped from the per-map
raster), `lanes` (nearby centrelines), the agents that start in occluded space, and one
DriverSensor sample per visible driver in traffic (`drivers.py` decides who is one) with its
states x_{t-T:t} in its own frame and the ground-truth occupancy of the grid ahead of it.
"""

from __future__ import annotations

import gc
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from bivo.data.categories import NUSCENES_CATEGORIES
from bivo.data.config import AGENT_PREFIXES, PreprocessConfig
from bivo.data.drivers import driver_samples, parked_instances
from bivo.data.geometry import STATE_FIELDS, box_cells
from bivo.data.grid import Bounds, points_bounds, union_bounds
from bivo.data.lanereach import LaneReach
from bivo.data.nusc import SceneInput, load_map, load_nuscenes, no_gc, scene_input, select_scenes, source_attrs
from bivo.data.occlusion import OCCLUDED, line_of_sight
from bivo.data.paths import check_parent_writable
from bivo.data.states import dense_tracks, gather_windows, to_frame, window_index, world_states
from bivo.errors import BivoError

if TYPE_CHECKING:
    from bivo.data.lanes import LaneGraph
    from bivo.data.raster import MapRaster


class MapRegion(NamedTuple):
    """World bounds (m) of what scenes read of their map (None: nothing, or the whole map).

    `rasters`: every point the rasters are read at; `lanes`: the ego positions the lane
    graph is queried at (`LaneGraph.nearby`, which reads `lane_reach` further).
    """

    rasters: Bounds | None
    lanes: Bounds | None


@dataclass
class MapContext:
    """What a scene needs from its map: the road raster, the lane graph, the lane test raster.

    Each holds the part of the map that `map_region` gives for the scenes prepared.
    """

    raster: MapRaster
    lanes: LaneGraph
    lane_layer: MapRaster  # holds the `lane` layer (the road raster itself when it has it)
    reach: LaneReach  # of the config's lane queries

    def holds(self, region: MapRegion) -> bool:
        """Whether the rasters and the lane graph read as the whole map's within `region`."""
        return (self.raster.holds(region.rasters) and self.lane_layer.holds(region.rasters)
                and self.lanes.holds(region.lanes, self.reach))


# Per-map context, set in the parent before the pool forks (copy-on-write).
_MAPS: dict[tuple, MapContext] = {}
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


def footprint_sizes(job: SceneInput, cfg: PreprocessConfig) -> tuple[np.ndarray, np.ndarray]:
    """(annotated, drawn) (width, length) per local instance, float32 [I, 2] each (m).

    Drawn footprints follow the one pedestrian rule of every grid: `pedestrian_min_size_m`.
    """
    size = np.zeros((len(job.instance_tokens), 2), np.float32)
    size[job.ann_instance] = job.ann_size  # boxes keep their size over a track
    is_ped = np.array([c.startswith("human.pedestrian.") for c in job.instance_categories], bool).reshape(-1)
    drawn = np.where(is_ped[:, None], np.maximum(size, np.float32(cfg.pedestrian_min_size_m)), size)
    return size, drawn.astype(np.float32)


def process_scene(job: SceneInput, timings: StageTimes | None = None) -> dict[str, np.ndarray]:
    """All cache arrays of one scene, with scene-local indices (see docs/cache-format.md)."""
    cfg = _CFG
    assert cfg is not None, "preprocess context not initialised"
    ctx = _MAPS[_map_key(job.map_name, cfg)]
    if not ctx.holds(map_region([job], cfg)):
        raise BivoError(f"scene {job.name} reads map {job.map_name} outside the part rasterized (or its lanes "
                        "built) for the prepared scenes; prepare() it with them")
    tm = timings or StageTimes()
    t0 = time.perf_counter()
    K, I = job.n_frames, len(job.instance_tokens)
    t_s = (job.timestamps_us - job.timestamps_us[0]) / 1e6
    eg = cfg.ego_grid
    cat_code = {c: i for i, c in enumerate(_CATEGORIES)}
    inst_cat = np.array([cat_code[c] for c in job.instance_categories], np.uint8)
    size, drawn = footprint_sizes(job, cfg)

    poses, present = dense_tracks(I, K, job.ann_frame, job.ann_instance, job.ann_pose)
    states_w, _ = world_states(poses, present, t_s)
    ego_w, _ = world_states(job.ego_pose[None], np.ones((1, K), bool), t_s)
    # Agent rows: frame order, then local instance order (one row per annotation).
    a_frame, a_inst = np.nonzero(present.T)
    counts = np.bincount(a_frame, minlength=K)
    agent_stop = np.cumsum(counts).astype(np.int64)
    agent_start = agent_stop - counts
    arrays = _states(job, cfg, states_w, present, ego_w, t_s, a_inst, a_frame)
    tm.states += time.perf_counter() - t0

    t1 = time.perf_counter()
    st = arrays["agents/state"]
    owners, cells = box_cells(st[:, :2], st[:, 2], drawn[a_inst], eg)
    # Labels of every frame at once; agent rows are numbered across the scene, and within a
    # frame the lower row wins an overlap (as `rasterize_boxes` does for one frame).
    n_cells = eg.shape[0] * eg.shape[1]
    best = np.full(K * n_cells, len(a_inst), np.int64)
    np.minimum.at(best, a_frame[owners] * n_cells + cells, owners)
    labels = np.where(best < len(a_inst), best, -1).reshape(K, *eg.shape)
    obs, visible = line_of_sight(labels, eg, len(a_inst), rule=cfg.los_rule, ray_step_rad=cfg.los_ray_step_rad)
    r, c, inside = eg.points_to_cells(st[:, :2].astype(np.float64))
    occluded = np.zeros(len(a_inst), bool)
    occluded[inside] = obs[a_frame[inside], r[inside], c[inside]] == OCCLUDED  # hidden where it stands
    occluded &= ~visible
    occ_rows = np.flatnonzero(occluded)
    occ_counts = np.bincount(a_frame[occ_rows], minlength=K)
    tm.occlusion += time.perf_counter() - t1

    t1 = time.perf_counter()
    road = ctx.raster.crop_many(job.ego_pose, eg)
    lanes, lanes_mask = ctx.lanes.nearby_many(job.ego_pose, radius_m=cfg.lanes_radius_m, n_lanes=cfg.lanes_max,
                                              n_points=cfg.lane_points, spacing_m=cfg.lane_spacing_m)
    tm.rasters += time.perf_counter() - t1

    t1 = time.perf_counter()
    is_vehicle = np.array([cat.startswith("vehicle.") for cat in job.instance_categories], bool).reshape(-1)
    parked = parked_instances(poses, present, ctx.lane_layer, cfg.parked_max_motion_m) & is_vehicle
    is_driver = np.array([cat in cfg.driver_categories for cat in job.instance_categories], bool).reshape(-1)
    drv = driver_samples(cfg, job.ego_pose, poses, present, states_w, t_s, drawn, size, a_inst, a_frame,
                         agent_start, agent_stop, visible & is_driver[a_inst] & ~parked[a_inst])
    drv_counts = np.bincount(drv["drivers/frame"], minlength=K)
    tm.drivers += time.perf_counter() - t1

    arrays.update({
        "scenes/name": np.array([job.name]), "scenes/token": np.array([job.token]),
        "scenes/map_name": np.array([job.map_name]), "scenes/split": np.array([job.split]),
        "scenes/log_token": np.array([job.log_token]),
        "frames/sample_token": np.array(job.sample_tokens), "frames/timestamp_us": job.timestamps_us,
        "frames/ego_pose": job.ego_pose,
        "frames/obs_ogm": obs, "frames/gt_ogm": (labels >= 0).astype(np.uint8),
        "frames/road": road, "frames/lanes": lanes, "frames/lanes_mask": lanes_mask,
        "frames/agent_start": agent_start, "frames/agent_stop": agent_stop,
        "frames/occluded_start": np.cumsum(occ_counts) - occ_counts, "frames/occluded_stop": np.cumsum(occ_counts),
        "frames/driver_start": np.cumsum(drv_counts) - drv_counts, "frames/driver_stop": np.cumsum(drv_counts),
        "instances/token": np.array(job.instance_tokens, dtype=object).astype(str) if I else np.array([], str),
        "instances/category_name": np.array(job.instance_categories).astype(str) if I else np.array([], str),
        "agents/frame": a_frame.astype(np.int64), "agents/instance": a_inst.astype(np.int64),
        "agents/category": inst_cat[a_inst] if I else np.zeros(0, np.uint8),
        "agents/size": size[a_inst], "agents/parked": parked[a_inst],
        "agents/visible": visible, "agents/occluded": occluded, "occluded/agent": occ_rows.astype(np.int64),
        **drv,
    })
    return arrays


def _states(job: SceneInput, cfg: PreprocessConfig, states_w: np.ndarray, present: np.ndarray, ego_w: np.ndarray,
            t_s: np.ndarray, a_inst: np.ndarray, a_frame: np.ndarray) -> dict[str, np.ndarray]:
    """Agent and ego states at t, past and future windows, in the ego frame at t of each frame."""
    K = job.n_frames
    tol = cfg.time_tolerance_s
    past_ix = window_index(t_s, cfg.past_steps, -1, cfg.dt_s, tol)
    fut_ix = window_index(t_s, cfg.future_steps, +1, cfg.dt_s, tol)
    pose = job.ego_pose[a_frame]
    out = {"agents/state": to_frame(states_w[a_inst, a_frame], np.ones(len(a_inst), bool), pose)}
    for name, ix in (("past", past_ix), ("future", fut_ix)):
        w, m = gather_windows(states_w, present, a_inst, a_frame, *ix)
        out[f"agents/{name}"] = to_frame(w, m, pose[:, None])
        out[f"agents/{name}_mask"] = m
        w, m = gather_windows(ego_w, np.ones((1, K), bool), np.zeros(K, np.int64), np.arange(K), *ix)
        out[f"frames/ego_{name}"] = to_frame(w, m, job.ego_pose[:, None])
        out[f"frames/ego_{name}_mask"] = m
    return out


def _map_key(name: str, cfg: PreprocessConfig) -> tuple:
    return name, tuple(cfg.road_layers), float(cfg.map_resolution_m), lane_reach(cfg)


def lane_reach(cfg: PreprocessConfig) -> LaneReach:
    """How far the config's lane query (`frames/lanes`) reads the lane graph from an ego position."""
    return LaneReach.of_query(cfg.lanes_radius_m, cfg.lane_points, cfg.lane_spacing_m)


def map_region(jobs: list[SceneInput], cfg: PreprocessConfig) -> MapRegion:
    """What the scenes read of their map (world bounds, m).

    Rasters: the road crops (the ego grid's cell centres at every keyframe's ego pose) and the
    parked test's lane lookups (every annotated agent centre). Lanes: every keyframe's ego
    position (`LaneGraph.nearby`; the agents do not query the graph).
    """
    from bivo.data.raster import crop_bounds

    rasters = union_bounds(*(b for j in jobs for b in (crop_bounds(j.ego_pose, cfg.ego_grid),
                                                        points_bounds(j.ann_pose[:, :2]))))
    return MapRegion(rasters, union_bounds(*(points_bounds(j.ego_pose[:, :2]) for j in jobs)))


def map_context(nusc_map: Any, cfg: PreprocessConfig, region: MapRegion | None,
                timings: dict | None = None) -> MapContext:
    """The rasters and the lane graph of a devkit `NuScenesMap` for what `region` reads (None: the whole map).

    `timings`: adds the seconds of the rasters (`raster_s`) and of the lane graph (`lanes_s`).
    """
    from bivo.data.lanes import LaneGraph
    from bivo.data.raster import MapRaster

    t0 = time.perf_counter()
    region = region or MapRegion(None, None)
    raster = MapRaster.from_nusc_map(nusc_map, layers=tuple(cfg.road_layers), resolution_m=cfg.map_resolution_m,
                                     region=region.rasters)
    lane_layer = raster if "lane" in raster.layers else MapRaster.from_nusc_map(
        nusc_map, layers=("lane",), resolution_m=cfg.map_resolution_m, region=region.rasters)
    t1 = time.perf_counter()
    reach = lane_reach(cfg)
    lanes = LaneGraph.from_nusc_map(nusc_map, region=region.lanes, reach=reach)
    if timings is not None:
        timings["raster_s"] = timings.get("raster_s", 0.0) + t1 - t0
        timings["lanes_s"] = timings.get("lanes_s", 0.0) + time.perf_counter() - t1
    return MapContext(raster, lanes, lane_layer, reach)


def load_scenes(dataroot: str | Path, version: str, cfg: PreprocessConfig, split: str | None = None,
                scenes_file: str | Path | None = None, timings: dict | None = None,
                announce: bool = False) -> list[SceneInput]:
    """Loads the devkit and copies the selected scenes out of it (`devkit_load_s` in `timings`).

    `announce`: a line on stderr before the devkit load (the slow part without a bar).
    """
    t0 = time.perf_counter()
    if announce:
        print(devkit_load_line(dataroot, version), file=sys.stderr, flush=True)
    nusc = load_nuscenes(dataroot, version)
    scenes = select_scenes(nusc, split=split, scenes_file=scenes_file)
    with no_gc():
        jobs = [scene_input(nusc, s, tuple(cfg.agent_prefixes)) for s in scenes]
    del nusc
    gc.collect()
    if timings is not None:
        timings["devkit_load_s"] = time.perf_counter() - t0
    return jobs


def build_maps(dataroot: str | Path, jobs: list[SceneInput], cfg: PreprocessConfig,
               timings: dict | None = None, workers: int = 1) -> None:
    """Sets the module's context for `process_scene`: the config and a `MapContext` per map.

    A map already built for the config is kept when it holds the scenes' `map_region`
    (`map_build_s` in `timings`: the seconds of this call). With `workers` > 1 the maps are
    built in that many forked processes at once (each loads its map's devkit JSON itself).
    """
    global _CFG, _CATEGORIES
    t0 = time.perf_counter()
    _CFG = cfg
    _CATEGORIES = category_names()
    todo = []
    for name in sorted({j.map_name for j in jobs}):
        key = _map_key(name, cfg)
        region = map_region([j for j in jobs if j.map_name == name], cfg)
        if key not in _MAPS or not _MAPS[key].holds(region):
            todo.append((key, (str(dataroot), name, cfg, region)))
    if workers > 1 and len(todo) > 1:
        import multiprocessing as mp

        # Imported here once, so that the forked builders inherit the devkit's map API and
        # ours instead of each importing them; the frozen heap keeps their collector off the
        # parent's objects (docs/preprocessing.md: together about 1.4 s on the small maps).
        import nuscenes.map_expansion.map_api  # noqa: F401

        import bivo.data.lanes  # noqa: F401
        import bivo.data.raster  # noqa: F401

        gc.freeze()
        try:
            with mp.get_context("fork").Pool(min(workers, len(todo))) as pool:
                built = pool.map(_build_map, [args for _, args in todo], chunksize=1)
        finally:
            gc.unfreeze()
    else:
        built = [_build_map(args) for _, args in todo]
    for (key, _), ctx in zip(todo, built):
        _MAPS[key] = ctx
    # The devkit's NuScenesMap is a reference cycle (its explorer points back at it): free it
    # now, not in the forked workers (a real-scale map holds a few hundred MB of records).
    gc.collect()
    if timings is not None:
        timings["map_build_s"] = time.perf_counter() - t0


def _build_map(args: tuple[str, str, PreprocessConfig, MapRegion]) -> MapContext:
    """`map_context` of one map, loaded from the dataroot (what `build_maps` runs per map)."""
    dataroot, name, cfg, region = args
    return map_context(load_map(dataroot, name), cfg, region)


def prepare(dataroot: str | Path, version: str, cfg: PreprocessConfig, split: str | None = None,
            scenes_file: str | Path | None = None, timings: dict | None = None,
            announce: bool = False, workers: int = 1) -> tuple[list[SceneInput], dict]:
    """Loads the devkit, selects scenes and builds the per-map context. Returns (jobs, attrs).

    `announce`: a line on stderr before the devkit load (the slow part without a bar);
    `workers`: processes that build the maps at once.
    """
    jobs = load_scenes(dataroot, version, cfg, split=split, scenes_file=scenes_file, timings=timings,
                       announce=announce)
    build_maps(dataroot, jobs, cfg, timings=timings, workers=workers)
    attrs = {
        "source": source_attrs(dataroot, version),
        "ego_grid": cfg.ego_grid.to_attrs(), "driver_grid": cfg.driver_grid.to_attrs(),
        "road_channels": list(cfg.road_layers), "state_fields": list(STATE_FIELDS),
        "category_names": _CATEGORIES, "dt_s": cfg.dt_s, "past_steps": cfg.past_steps,
        "future_steps": cfg.future_steps, "driver_steps": cfg.driver_steps,
    }
    return jobs, attrs


def devkit_load_line(dataroot: str | Path, version: str) -> str:
    """'loading nuScenes v1.0-trainval from DIR with nuscenes-devkit 1.2.0 ...': what `bivo preprocess` waits for."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as package_version

    try:
        devkit = f"nuscenes-devkit {package_version('nuscenes-devkit')}"
    except PackageNotFoundError:
        devkit = "the nuscenes-devkit"
    return (f"loading nuScenes {version} from {dataroot} with {devkit} (the tables and each scene's records; "
            "about half a minute for trainval)")


def preprocess(dataroot: str | Path, version: str, out: str | Path, cfg: PreprocessConfig | None = None,
               split: str | None = None, scenes_file: str | Path | None = None, workers: int = 1,
               overwrite: bool = False, progress: bool = True) -> Path:
    """The whole `bivo preprocess` command as a function."""
    from bivo.data.cache import build_cache

    cfg = cfg or PreprocessConfig()
    _precheck(Path(out), overwrite)
    jobs, attrs = prepare(dataroot, version, cfg, split=split, scenes_file=scenes_file, announce=progress,
                          workers=workers)
    return build_cache(out, jobs, process_scene, attrs=attrs, config=cfg.to_dict(), workers=workers,
                       overwrite=overwrite, progress=progress, start_method="fork")


def _precheck(out: Path, overwrite: bool) -> None:
    """Fails before the (slow) devkit load on an output that cannot be written."""
    if "://" in str(out):
        raise BivoError(f"--out {out}: a cache is built on a local path (copy it to remote storage afterwards)")
    if out.exists() and not overwrite:
        raise BivoError(f"--out {out} exists; pass --overwrite to replace it")
    check_parent_writable(out)
