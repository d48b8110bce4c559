"""`bivo preprocess` on synthetic nuScenes data, checked against the devkit and by hand."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from nuscenes.prediction import PredictHelper

from bivo.data import preprocess as P
from bivo.data.cache import SCHEMA_VERSION, open_cache
from bivo.data.config import PreprocessConfig
from bivo.data.geometry import rasterize_boxes, to_local, transform_points
from bivo.data.nusc import SceneInput
from bivo.data.preprocess import preprocess
from bivo.errors import BivoError


def _bivo(*args, **kw):
    return subprocess.run([sys.executable, "-m", "bivo.cli.main", *args], capture_output=True, text=True, **kw)


def _arrays(path) -> dict[str, bytes]:
    """Every chunk file's bytes, keyed by relative path (metadata aside)."""
    root = Path(path)
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and "/c/" in str(p.relative_to(root)).replace(os.sep, "/")}


# -- against the devkit -----------------------------------------------------------------------


def test_states_agree_with_predict_helper(cache_path, nusc):
    c = open_cache(cache_path)
    helper = PredictHelper(nusc)
    inst_tok = c.instances["token"][:]
    sample_tok = c.frames["sample_token"][:]
    ego_pose = c.frames["ego_pose"][:]
    checked = 0
    for f in range(5, c.n_frames, 17):
        A = c.frame_agents(f)
        for r in range(0, len(A["row"]), 3):
            it, st = str(inst_tok[A["instance"][r]]), str(sample_tok[f])
            ann = helper.get_sample_annotation(it, st)
            world = transform_points(A["state"][r, :2].astype(np.float64), ego_pose[f])
            np.testing.assert_allclose(world, ann["translation"][:2], atol=1e-3)
            past = helper.get_past_for_agent(it, st, 2.0, in_agent_frame=False)  # newest first
            pm = A["past_mask"][r]
            got = transform_points(A["past"][r][pm, :2].astype(np.float64), ego_pose[f])
            if len(past) == 4:  # no gap: all four steps, oldest first in the cache
                assert pm.all()
                np.testing.assert_allclose(got, past[::-1], atol=1e-3)
            fut = helper.get_future_for_agent(it, st, 5.0, in_agent_frame=False)
            fm = A["future_mask"][r]
            if len(fut) == 10:
                assert fm.all()
                got = transform_points(A["future"][r][fm, :2].astype(np.float64), ego_pose[f])
                np.testing.assert_allclose(got, fut, atol=1e-3)
            v = helper.get_velocity_for_agent(it, st)
            # The helper differences across a gap (up to 1.5 s); the cache never does.
            if np.isfinite(v) and pm[-1]:
                assert np.hypot(*A["state"][r, 3:5]) == pytest.approx(v, rel=1e-3, abs=1e-3)
            checked += 1
    assert checked > 100


def test_masks_never_bridge_a_gap(cache_path, nusc):
    """A past step is present exactly when the instance is annotated at that keyframe."""
    c = open_cache(cache_path)
    ann_at = {(a["instance_token"], a["sample_token"]) for a in nusc.sample_annotation}
    inst_tok = c.instances["token"][:]
    sample_tok = c.frames["sample_token"][:]
    scene_of = c.frames["scene"][:]
    for f in range(4, c.n_frames, 23):
        A = c.frame_agents(f)
        for r in range(len(A["row"])):
            for j in range(1, 5):
                g = f - j
                expect = g >= 0 and scene_of[g] == scene_of[f] and \
                    (str(inst_tok[A["instance"][r]]), str(sample_tok[g])) in ann_at
                assert A["past_mask"][r, 4 - j] == expect


def test_every_keyframe_is_a_frame_in_scene_order(cache_path, nusc):
    c = open_cache(cache_path)
    assert c.n_frames == len(nusc.sample)
    names = list(c.scenes["name"][:])
    for i, scene in enumerate(nusc.scene):
        assert names[i] == scene["name"]
        fr = c.scene_frames(i)
        toks = c.frames["sample_token"][fr.start:fr.stop]
        assert toks[0] == scene["first_sample_token"] and toks[-1] == scene["last_sample_token"]
    assert c.attrs["complete"] is True and c.attrs["schema_version"] == SCHEMA_VERSION


def test_occluded_agents_start_in_occluded_cells(cache_path):
    c = open_cache(cache_path)
    g = c.ego_grid
    occ = c.occluded_trajectories()
    assert len(occ["row"]) > 50
    obs = c.frames["obs_ogm"][:]
    r, col, inside = g.points_to_cells(occ["state"][:, :2].astype(np.float64))
    assert inside.all()
    assert np.all(obs[occ["frame"], r, col] == 2)
    # ... and every visible agent's cell is marked occupied.
    vis = c.agents["visible"][:]
    st = c.agents["state"][:][vis]
    fr = c.agents["frame"][:][vis]
    r, col, inside = g.points_to_cells(st[:, :2].astype(np.float64))
    assert np.mean(obs[fr[inside], r[inside], col[inside]] == 1) > 0.97


def test_driver_samples_look_ahead_of_visible_drivers(cache_path):
    c = open_cache(cache_path)
    d_agent = c.drivers["agent"][:]
    assert len(d_agent) > 100
    vis = c.agents["visible"][:]
    assert vis[d_agent].all()
    assert c.drivers["past_mask"][:].all()
    # x_{t-T:t}: 4 keyframes before t, then the state at t, which is the origin of the driver's
    # own frame (x = y = yaw = 0) and keeps its velocity and acceleration (braking shows at t).
    past = c.drivers["past"][:]
    assert past.shape[1] == c.attrs["driver_steps"] == 5
    np.testing.assert_allclose(past[:, -1, :3], 0, atol=1e-6)
    state = c.agents["state"][:][d_agent]
    np.testing.assert_allclose(np.hypot(*past[:, -1, 3:5].T), np.hypot(*state[:, 3:5].T), atol=1e-4)
    np.testing.assert_allclose(np.hypot(*past[:, -1, 5:7].T), np.hypot(*state[:, 5:7].T), atol=1e-3)
    moving = np.hypot(*state[:, 3:5].T) > 3.0
    assert np.median(past[moving, -2, 0]) < 0 and np.all(np.abs(past[moving, -2, 1]) < 3.0)
    ogm = c.drivers["gt_ogm"][:]
    assert set(np.unique(ogm)) <= {0, 1} and 0.005 < ogm.mean() < 0.5


def _parked_by_devkit(nusc, nusc_maps, max_motion_m: float = 1.0) -> dict[str, bool]:
    """Instance token -> parked, from the annotations and the devkit's own map lookup."""
    maps = {s["token"]: nusc_maps[nusc.get("log", s["log_token"])["location"]] for s in nusc.scene}
    scene_of = {smp["token"]: smp["scene_token"] for smp in nusc.sample}
    out = {}
    for inst in nusc.instance:
        anns, tok = [], inst["first_annotation_token"]
        while tok:
            ann = nusc.get("sample_annotation", tok)
            anns.append(ann)
            tok = ann["next"]
        xy = np.array([a["translation"][:2] for a in anns])
        m = maps[scene_of[anns[0]["sample_token"]]]
        still = np.hypot(*(xy - xy[0]).T).max() <= max_motion_m
        on_lane = any(m.record_on_point(x, y, "lane") for x, y in xy)
        vehicle = nusc.get("category", inst["category_token"])["name"].startswith("vehicle.")
        out[inst["token"]] = bool(vehicle and still and not on_lane)
    return out


def test_parked_vehicles_are_no_drivers(cache_path, nusc, nusc_maps):
    c = open_cache(cache_path)
    expect = _parked_by_devkit(nusc, nusc_maps)
    tokens = c.instances["token"][:]
    inst = c.agents["instance"][:]
    parked = c.agents["parked"][:]
    want = np.array([expect[str(tokens[i])] for i in inst])
    np.testing.assert_array_equal(parked, want)
    assert 0 < parked.mean() < 0.9  # the test bed has parked cars, and traffic
    # The driver set is exactly the visible, unparked drivers' categories with a full past.
    names = np.array(c.attrs["category_names"])[c.agents["category"][:]]
    driver_cat = np.isin(names, PreprocessConfig().driver_categories)
    full = c.agents["past_mask"][:].all(axis=1)
    rows = np.flatnonzero(c.agents["visible"][:] & driver_cat & ~parked & full)
    np.testing.assert_array_equal(np.sort(c.drivers["agent"][:]), rows)
    assert (driver_cat & parked & c.agents["visible"][:] & full).any()  # some were left out


def test_driver_targets_equal_a_per_driver_raster(cache_path):
    """Batched targets against `rasterize_boxes` of each driver's neighbours, via the ego frame."""
    c = open_cache(cache_path)
    cfg = PreprocessConfig()
    dg = cfg.driver_grid
    st, size, frame = c.agents["state"][:], c.agents["size"][:], c.agents["frame"][:]
    d_agent, d_pose, ogm = c.drivers["agent"][:], c.drivers["pose_in_ego"][:], c.drivers["gt_ogm"][:]
    start, stop = c.frames["agent_start"][:], c.frames["agent_stop"][:]
    mismatched = 0
    for k in range(0, len(d_agent), 7):
        f = frame[d_agent[k]]
        others = np.array([r for r in range(start[f], stop[f]) if r != d_agent[k]], int)
        pose = d_pose[k].astype(np.float64)
        ctr = np.concatenate([to_local(st[others, :2].astype(np.float64), pose), to_local(np.zeros((1, 2)), pose)])
        yaw = np.concatenate([st[others, 2] - pose[2], [-pose[2]]])
        sizes = np.concatenate([size[others], [cfg.ego_size_m]])
        ref = rasterize_boxes(ctr, yaw, sizes, dg) >= 0
        mismatched += int((ref != ogm[k].astype(bool)).sum())
    # float32 states move a box edge by micrometres: a cell centre exactly on an edge may flip
    assert mismatched <= 2
# -- by hand ----------------------------------------------------------------------------------


def _hand_scene(map_name: str, ego_pose, agents: list[tuple[float, float, float, float, float, str]]) -> SceneInput:
    """Two keyframes at one ego pose; agents (x, y, yaw, width, length, category) in the ego frame."""
    K = 2
    poses, frames, inst, sizes = [], [], [], []
    for k in range(K):
        for i, (x, y, yaw, w, length, _) in enumerate(agents):
            wx, wy = transform_points(np.array([x, y]), ego_pose)
            poses.append((wx, wy, ego_pose[2] + yaw))
            frames.append(k)
            inst.append(i)
            sizes.append((w, length))
    return SceneInput(name="hand", token="0" * 32, log_token="1" * 32, map_name=map_name, split="train",
                      sample_tokens=["a" * 32, "b" * 32], timestamps_us=np.array([0, 500_000], np.int64),
                      ego_pose=np.array([ego_pose, ego_pose], float), ann_frame=np.array(frames, np.int32),
                      ann_instance=np.array(inst, np.int32), ann_pose=np.array(poses, float),
                      ann_size=np.array(sizes, np.float32), instance_tokens=[f"{i:032x}" for i in range(len(agents))],
                      instance_categories=[a[5] for a in agents])


@pytest.fixture(scope="module")
def context(synth_root):
    """The preprocessing context (maps of the synthetic dataset) in this process."""
    jobs, _ = P.prepare(synth_root, "v1.0-trainval", PreprocessConfig())
    return jobs


def test_hand_built_frame_truck_hides_car_and_far_pedestrian_is_seen(context):
    job0 = context[0]
    ego = job0.ego_pose[0]
    agents = [
        (15.0, 0.0, 0.0, 2.5, 8.0, "vehicle.truck"),  # truck 11-19 m ahead, straddling the axis
        (30.0, 0.0, 0.0, 1.9, 4.5, "vehicle.car"),  # car directly behind it: hidden
        (30.0, 20.0, 0.0, 1.9, 4.5, "vehicle.car"),  # car off to the side: seen
        (55.2, -30.3, 0.0, 0.7, 0.7, "human.pedestrian.adult"),  # thin pedestrian at ~63 m, alone
        (58.3, -31.7, 0.0, 0.7, 0.7, "human.pedestrian.adult"),  # another right behind it
    ]
    out = P.process_scene(_hand_scene(job0.map_name, ego, agents))
    vis = out["agents/visible"][:5]
    occ = out["agents/occluded"][:5]
    assert vis.tolist() == [True, False, True, True, False]
    assert occ.tolist() == [False, True, False, False, True]
    obs = out["frames/obs_ogm"][0]
    g = PreprocessConfig().ego_grid

    def cell(x, y):
        r, c, _ = g.points_to_cells(np.array([[x, y]]))
        return obs[r[0], c[0]]

    assert cell(15.0, 0.0) == 1 and cell(30.0, 0.0) == 2 and cell(45.0, 0.0) == 2  # behind the truck
    assert cell(5.0, 0.0) == 0 and cell(15.0, 6.0) == 0  # in front of and beside it: free
    assert cell(30.0, 20.0) == 1 and cell(55.2, -30.3) == 1 and cell(58.3, -31.7) == 2
    assert list(out["occluded/agent"][:2]) == [1, 4]
    # Drivers: the visible truck and side car (full past needs 4 steps: none here).
    assert len(out["drivers/agent"]) == 0


def _moving_scene(map_name: str, ego_pose, agents: list[tuple[float, float, float, float, float, str]],
                  n_frames: int = 6) -> SceneInput:
    """A static ego; agents (x, y, vx, width, length, category) in its frame at the last keyframe,
    moving along +x at vx (m/s) over `n_frames` keyframes 0.5 s apart."""
    poses, frames, inst, sizes = [], [], [], []
    for k in range(n_frames):
        t = (k - (n_frames - 1)) * 0.5
        for i, (x, y, vx, w, length, _) in enumerate(agents):
            wx, wy = transform_points(np.array([x + vx * t, y]), ego_pose)
            poses.append((wx, wy, ego_pose[2]))
            frames.append(k)
            inst.append(i)
            sizes.append((w, length))
    return SceneInput(name="moving", token="0" * 32, log_token="1" * 32, map_name=map_name, split="train",
                      sample_tokens=[f"{k:032x}" for k in range(n_frames)],
                      timestamps_us=np.arange(n_frames, dtype=np.int64) * 500_000,
                      ego_pose=np.repeat(np.asarray(ego_pose, float)[None], n_frames, 0),
                      ann_frame=np.array(frames, np.int32), ann_instance=np.array(inst, np.int32),
                      ann_pose=np.array(poses, float), ann_size=np.array(sizes, np.float32),
                      instance_tokens=[f"{i:032x}" for i in range(len(agents))],
                      instance_categories=[a[5] for a in agents])


@pytest.mark.parametrize("ped_size, cells", [(0.0, 1), (1.5, 4)])
def test_one_pedestrian_footprint_rule_in_ego_truth_and_driver_targets(synth_root, context, ped_size, cells):
    """A 0.7 m pedestrian at (20, 3) m: the same footprint in the ego's truth and in a driver's target."""
    cfg = PreprocessConfig(pedestrian_min_size_m=ped_size)
    try:
        jobs, _ = P.prepare(synth_root, "v1.0-trainval", cfg)
        agents = [(10.0, 0.0, 5.0, 1.9, 4.5, "vehicle.car"), (20.0, 3.0, 0.0, 0.7, 0.7, "human.pedestrian.adult")]
        out = P.process_scene(_moving_scene(jobs[0].map_name, jobs[0].ego_pose[0], agents))
    finally:
        P.prepare(synth_root, "v1.0-trainval", PreprocessConfig())  # the module's context again
    assert out["drivers/frame"].tolist() == [4, 5]  # the car, once it has 4 keyframes of past
    assert out["drivers/past"].shape == (2, 5, 7)
    np.testing.assert_allclose(out["drivers/past"][1, :, 0], [-10, -7.5, -5, -2.5, 0], atol=1e-4)
    np.testing.assert_allclose(out["drivers/past"][1, -1, 3], 5.0, atol=1e-4)  # its speed at t
    gt = out["frames/gt_ogm"][5]
    g = cfg.ego_grid
    r0, c0, _ = g.points_to_cells(np.array([[19.0, 4.0]]))  # the 4 x 4 cells around the pedestrian
    assert gt[r0[0] - 1 : r0[0] + 3, c0[0] - 1 : c0[0] + 3].sum() == cells
    assert out["drivers/gt_ogm"][1].sum() == cells  # nothing else ahead of the car


def test_maps_hold_what_the_scenes_read_and_no_more(context, nusc_maps, monkeypatch):
    """Each map is rasterized over its scenes' `map_region`, its lane graph built for their ego
    positions; a scene outside the part held is refused."""
    from bivo.data.lanes import LaneGraph
    from bivo.data.raster import MapRaster, crop_bounds

    cfg = PreprocessConfig()
    job = context[0]
    key = P._map_key(job.map_name, cfg)
    ctx = P._MAPS[key]
    assert ctx.holds(P.map_region([j for j in context if j.map_name == job.map_name], cfg))
    assert ctx.lanes.region is not None and ctx.lanes.reach == P.lane_reach(cfg)
    part = MapRaster.from_nusc_map(nusc_maps[job.map_name], region=crop_bounds(job.ego_pose[:1], cfg.ego_grid))
    monkeypatch.setitem(P._MAPS, key, P.MapContext(part, ctx.lanes, part, ctx.reach))
    with pytest.raises(BivoError, match="outside the part rasterized"):
        P.process_scene(job)
    x, y = job.ego_pose[0, :2]
    lanes = LaneGraph.from_nusc_map(nusc_maps[job.map_name], region=(x, y, x, y), reach=ctx.reach)
    monkeypatch.setitem(P._MAPS, key, P.MapContext(ctx.raster, lanes, ctx.lane_layer, ctx.reach))
    with pytest.raises(BivoError, match="or its lanes built"):
        P.process_scene(job)


# -- determinism, resumption, bad input -------------------------------------------------------


def test_one_and_two_workers_give_identical_arrays(synth_root, cache_path, tmp_path):
    one = tmp_path / "one.zarr"
    preprocess(synth_root, "v1.0-trainval", one, workers=1, progress=False)
    a, b = _arrays(one), _arrays(cache_path)
    assert a.keys() == b.keys() and len(a) > 50
    assert all(a[k] == b[k] for k in a)


def test_killed_run_resumes_to_the_same_cache(synth_root, cache_path, tmp_path):
    out = tmp_path / "resumed.zarr"
    cmd = [sys.executable, "-m", "bivo.cli.main", "preprocess", "--dataroot", str(synth_root), "--out", str(out),
           "--workers", "1", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    staged: list[Path] = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        staged = [p for p in tmp_path.glob("resumed.zarr.staging-*/*.npz")]
        if len(staged) >= 2:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert len(staged) >= 2 and not out.exists()  # killed after staging, before the store appeared
    n_staged = len(list(tmp_path.glob("resumed.zarr.staging-*/*.npz")))
    r = subprocess.run(cmd[:-1], capture_output=True, text=True)  # with the progress bar this time
    assert r.returncode == 0, r.stderr
    assert _arrays(out) == _arrays(cache_path)
    # The progress bar starts at the staged scenes: they were reused, not recomputed.
    first = next(ln for ln in r.stderr.replace("\r", "\n").splitlines() if ln.startswith("preprocess"))
    assert f"{n_staged}/6" in first, first
    assert not list(tmp_path.glob("resumed.zarr.staging-*"))  # staging cleaned up after success


def _copy_root(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("*.png"))
    for png in src.glob("maps/*.png"):
        os.symlink(png, dst / "maps" / png.name)
    return dst


@pytest.mark.parametrize("case", ["no_dataroot", "no_version", "missing_table", "malformed_table",
                                  "missing_map", "malformed_map", "unknown_scenes", "out_exists", "out_unwritable"])
def test_bad_input_is_one_line_and_leaves_nothing(case, synth_root, tmp_path):
    root = synth_root
    out = tmp_path / "out.zarr"
    extra: list[str] = []
    needle = ""
    if case == "no_dataroot":
        root, needle = tmp_path / "nowhere", "does not exist"
    elif case == "no_version":
        extra, needle = ["--version", "v1.0-mini"], "v1.0-mini"
    elif case in ("missing_table", "malformed_table", "missing_map", "malformed_map"):
        root = _copy_root(synth_root, tmp_path / "root")
        if case == "missing_table":
            (root / "v1.0-trainval" / "instance.json").unlink()
            needle = "instance.json"
        elif case == "malformed_table":
            (root / "v1.0-trainval" / "sample.json").write_text('[{"token": "x",')
            needle = "sample.json"
        else:
            loc = json.loads((root / "v1.0-trainval" / "log.json").read_text())[0]["location"]
            path = root / "maps" / "expansion" / f"{loc}.json"
            if case == "missing_map":
                path.unlink()
            else:
                path.write_text("{not json")
            needle = f"{loc}.json"
    elif case == "unknown_scenes":
        lst = tmp_path / "scenes.txt"
        lst.write_text("scene-0001\nscene-9999\n")
        extra, needle = ["--scenes", str(lst)], "scene-9999"
    elif case == "out_exists":
        out.mkdir()
        (out / "precious").write_text("keep")
        needle = "--overwrite"
    elif case == "out_unwritable":
        blocker = tmp_path / "file"
        blocker.write_text("")
        out, needle = blocker / "out.zarr", "not a folder"
    r = _bivo("preprocess", "--dataroot", str(root), "--out", str(out), "--workers", "1", "--quiet", *extra)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr and needle in lines[0], r.stderr
    if case == "out_exists":
        assert (out / "precious").read_text() == "keep"
    else:
        assert not Path(out).exists()


def test_readable_with_plain_zarr_and_xarray(cache_path):
    xr = pytest.importorskip("xarray")
    root = zarr.open_group(str(cache_path), mode="r")
    assert root.attrs["schema_version"] == SCHEMA_VERSION
    obs = root["frames/obs_ogm"]
    assert obs.metadata.dimension_names == ("frame", "row", "col")
    ds = xr.open_zarr(str(cache_path), group="frames", consolidated=False)
    assert ds["obs_ogm"].dims == ("frame", "row", "col")
    np.testing.assert_array_equal(ds["obs_ogm"][3].values, obs[3])
