"""Fault: keyframes without any annotation (all of nuScenes v1.0-test; any empty keyframe).

Such frames must preprocess (no agents; everything in line of sight is free) and the cache must
pass `bivo cache verify`, through the commands a user types.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from bivo.data import preprocess as P
from bivo.data.cache import open_cache
from bivo.data.config import PreprocessConfig
from bivo.data.geometry import transform_points
from bivo.data.nusc import SceneInput
from bivo.data.occlusion import FREE, OCCLUDED, OCCUPIED


def _bivo(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bivo.cli.main", *args], capture_output=True, text=True)


def _strip_annotations(root, version: str) -> None:
    """Make the tables look like the official v1.0-test: no annotation, no instance."""
    tables = root / version
    for name in ("sample_annotation", "instance"):
        (tables / f"{name}.json").write_text("[]")
    anns = json.loads((tables / "sample.json").read_text())
    for s in anns:
        s.pop("anns", None)
    (tables / "sample.json").write_text(json.dumps(anns))


def test_v1_0_test_synth_preprocess_verify_end_to_end(tmp_path):
    root, out = tmp_path / "nuscenes", tmp_path / "test.zarr"
    r = _bivo("synth", "--out", str(root), "--version", "v1.0-test", "--scenes", "2", "--workers", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    _strip_annotations(root, "v1.0-test")
    r = _bivo("preprocess", "--dataroot", str(root), "--version", "v1.0-test", "--out", str(out),
              "--workers", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    r = _bivo("cache", "verify", str(out))
    assert r.returncode == 0 and "OK: no faults" in r.stdout, r.stdout + r.stderr

    c = open_cache(out)
    samples = json.loads((root / "v1.0-test" / "sample.json").read_text())
    assert c.n_frames == len(samples) > 0
    assert c.n_agents == c.n_occluded == c.n_drivers == c.n_instances == 0
    assert set(c.scene_splits.tolist()) == {"test"}
    obs, gt = c.frames["obs_ogm"][:], c.frames["gt_ogm"][:]
    assert (obs == FREE).all() and (gt == 0).all()  # nothing blocks the view: all free
    assert (c.frames["agent_stop"][:] == 0).all()


def _scene(map_name: str, ego_pose: np.ndarray, empty_frame: int) -> SceneInput:
    """Three keyframes at one ego pose; a truck 15 m ahead and a car behind it, except in `empty_frame`."""
    agents = [(15.0, 0.0, 2.5, 8.0, "vehicle.truck"), (30.0, 0.0, 1.9, 4.5, "vehicle.car")]
    K = 3
    poses, frames, inst, sizes = [], [], [], []
    for k in range(K):
        if k == empty_frame:
            continue
        for i, (x, y, w, length, _) in enumerate(agents):
            wx, wy = transform_points(np.array([x, y]), ego_pose)
            poses.append((wx, wy, ego_pose[2]))
            frames.append(k)
            inst.append(i)
            sizes.append((w, length))
    return SceneInput(name="gap", token="0" * 32, log_token="1" * 32, map_name=map_name, split="train",
                      sample_tokens=[c * 32 for c in "abc"], timestamps_us=np.arange(K, dtype=np.int64) * 500_000,
                      ego_pose=np.repeat(ego_pose[None], K, 0), ann_frame=np.array(frames, np.int32),
                      ann_instance=np.array(inst, np.int32), ann_pose=np.array(poses, float),
                      ann_size=np.array(sizes, np.float32), instance_tokens=[f"{i:032x}" for i in range(2)],
                      instance_categories=[a[4] for a in agents])


def test_an_empty_keyframe_between_annotated_ones(synth_root):
    jobs, _ = P.prepare(synth_root, "v1.0-trainval", PreprocessConfig())
    ego = jobs[0].ego_pose[0]
    out = P.process_scene(_scene(jobs[0].map_name, ego, empty_frame=1))
    start, stop = out["frames/agent_start"], out["frames/agent_stop"]
    assert (stop - start).tolist() == [2, 0, 2]
    obs = out["frames/obs_ogm"]
    assert (obs[1] == FREE).all() and (out["frames/gt_ogm"][1] == 0).all()
    g = PreprocessConfig().ego_grid
    r, c, _ = g.points_to_cells(np.array([[15.0, 0.0], [30.0, 0.0]]))
    for k in (0, 2):  # the annotated frames around it are unchanged: truck seen, car behind it hidden
        assert obs[k, r[0], c[0]] == OCCUPIED and obs[k, r[1], c[1]] == OCCLUDED
    # The empty frame cuts both tracks: no past or future bridges it.
    f0 = out["agents/future_mask"][start[0]:stop[0]]
    p2 = out["agents/past_mask"][start[2]:stop[2]]
    assert not f0[:, 0].any() and not p2[:, -1].any()
