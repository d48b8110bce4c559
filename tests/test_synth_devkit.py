"""The synthetic dataset, read through the real nuscenes-devkit classes."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys

import numpy as np
import pytest
from nuscenes.eval.prediction.splits import get_prediction_challenge_split
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.map_expansion.utils import get_disconnected_lanes
from nuscenes.prediction import PredictHelper
from nuscenes.utils.splits import create_splits_scenes

from bivo.data.geometry import yaw_from_quaternion
from bivo.synth.dataset import SynthConfig, scene_names, synthesize
from bivo.synth.mapjson import MAP_NAMES

TABLES = ["category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map"]


def test_all_tables_load_and_link(nusc):
    for t in TABLES:
        assert len(getattr(nusc, t)) > 0, t
    assert len(nusc.scene) == 6
    for scene in nusc.scene:
        tok = scene["first_sample_token"]
        seen, last_ts = 0, -1
        while tok:
            sample = nusc.get("sample", tok)
            assert sample["scene_token"] == scene["token"]
            assert sample["timestamp"] > last_ts
            last_ts = sample["timestamp"]
            sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            assert pose["timestamp"] == sample["timestamp"]
            for ann_tok in sample["anns"]:
                ann = nusc.get("sample_annotation", ann_tok)
                inst = nusc.get("instance", ann["instance_token"])
                assert ann["category_name"] == nusc.get("category", inst["category_token"])["name"]
                assert "_" not in ann_tok and len(ann_tok) == 32
            seen += 1
            tok = sample["next"]
        assert seen == scene["nbr_samples"] == 40
        assert tok == "" and last_ts > 0


def test_instances_chain_through_their_annotations(nusc):
    for inst in nusc.instance[:200]:
        tok, n, prev_ts = inst["first_annotation_token"], 0, -1
        while tok:
            ann = nusc.get("sample_annotation", tok)
            ts = nusc.get("sample", ann["sample_token"])["timestamp"]
            assert ts > prev_ts
            prev_ts, n = ts, n + 1
            last = tok
            tok = ann["next"]
        assert n == inst["nbr_annotations"] and last == inst["last_annotation_token"]


def test_keyframes_are_half_a_second_apart_with_jitter(nusc):
    ts = np.array([s["timestamp"] for s in nusc.sample if s["scene_token"] == nusc.scene[0]["token"]])
    dt = np.diff(np.sort(ts)) / 1e6
    assert np.all(np.abs(dt - 0.5) < 0.05)
    assert dt.std() > 0  # not exactly periodic: code must use the real time differences


def test_predict_helper_past_and_future_match_annotations(nusc, synth_root):
    helper = PredictHelper(nusc)
    tokens = get_prediction_challenge_split("train_val", dataroot=str(synth_root)) + \
        get_prediction_challenge_split("val", dataroot=str(synth_root))
    assert len(tokens) > 20
    for it in tokens[:: max(1, len(tokens) // 15)]:
        inst, sample = it.split("_")
        past = helper.get_past_for_agent(inst, sample, 2, in_agent_frame=False)
        fut = helper.get_future_for_agent(inst, sample, 6, in_agent_frame=False)
        assert past.shape == (4, 2) and fut.shape == (12, 2)
        # Independently: walk the annotation chain by hand.
        ann = helper.get_sample_annotation(inst, sample)
        nxt = ann
        for k in range(12):
            nxt = nusc.get("sample_annotation", nxt["next"])
            np.testing.assert_allclose(fut[k], nxt["translation"][:2])
        v = helper.get_velocity_for_agent(inst, sample)
        prev = nusc.get("sample_annotation", ann["prev"])
        dt = (nusc.get("sample", ann["sample_token"])["timestamp"] - nusc.get("sample", prev["sample_token"])[
            "timestamp"]) / 1e6
        expect = np.hypot(*(np.array(ann["translation"][:2]) - prev["translation"][:2])) / dt
        assert v == pytest.approx(expect, rel=1e-6)


def test_category_indices_are_the_official_lidarseg_ones(nusc):
    """`index` is nuScenes-lidarseg's class index, which the devkit's colour map lists in order."""
    from nuscenes.utils.color_map import get_colormap

    official = {name: i for i, name in enumerate(get_colormap())}  # "noise" is 0
    assert len(nusc.category) == 23
    for cat in nusc.category:
        assert cat["index"] == official[cat["name"]], cat["name"]
    assert {c["name"]: c["index"] for c in nusc.category}["vehicle.car"] == 17  # as in v1.0-trainval


def test_official_scene_splits_apply(nusc):
    splits = create_splits_scenes()
    names = [s["name"] for s in nusc.scene]
    assert all(n in splits["train"] or n in splits["val"] for n in names)
    assert any(n in splits["val"] for n in names) and any(n in splits["train"] for n in names)


def test_scene_names_interleave_the_splits():
    pairs = scene_names("v1.0-trainval", 850)
    assert len({n for n, _ in pairs}) == 850
    first = [s for _, s in pairs[:100]]
    assert 78 <= first.count("train") <= 86  # 700/850 of them
    assert [n for n, _ in scene_names("v1.0-mini", 10)] != []
    assert {s for _, s in scene_names("v1.0-mini", 10)} == {"mini_train", "mini_val"}


def test_every_map_loads_and_answers(nusc, synth_root):
    for name in MAP_NAMES:
        m = NuScenesMap(dataroot=str(synth_root), map_name=name)
        assert m.version >= "1.3"
        assert len(m.lane) > 0 and len(m.lane_connector) > 0 and len(m.arcline_path_3) == len(m.connectivity)
        assert get_disconnected_lanes(m) == []
    # Map masks and lanes around each scene's ego, on the scene's own map.
    for scene in nusc.scene:
        loc = nusc.get("log", scene["log_token"])["location"]
        m = NuScenesMap(dataroot=str(synth_root), map_name=loc)
        sample = nusc.get("sample", scene["first_sample_token"])
        pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        x, y = pose["translation"][:2]
        yaw = float(yaw_from_quaternion(np.array(pose["rotation"])))
        masks = m.get_map_mask((x + 0.3, y + 0.2, 100, 100), math.degrees(yaw) + 0.7, m.non_geometric_layers,
                               (100, 100))
        frac = dict(zip(m.non_geometric_layers, masks.reshape(len(masks), -1).mean(1)))
        assert frac["drivable_area"] > 0.15 and frac["lane"] > 0.05 and frac["walkway"] > 0.02
        assert masks[m.non_geometric_layers.index("drivable_area"), 50, 50] == 1  # the ego is on the road
        lane = m.get_closest_lane(x, y, radius=5)
        pts = np.array(m.discretize_lanes([lane], 0.5)[lane])
        d = np.hypot(pts[:, 0] - x, pts[:, 1] - y)
        assert d.min() < 1.0  # the ego drives on a lane centreline
        k = int(np.argmin(d))
        assert abs(math.remainder(pts[k, 2] - yaw, 2 * math.pi)) < 0.2  # ...in its direction
        assert m.get_outgoing_lane_ids(lane)  # and the lane leads somewhere


def _digest(root) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_files_and_different_seed_different_content(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    synthesize(a, SynthConfig(scenes=2, seed=5), workers=1, progress=False)
    synthesize(b, SynthConfig(scenes=2, seed=5), workers=2, progress=False)
    synthesize(c, SynthConfig(scenes=2, seed=6), workers=2, progress=False)
    assert _digest(a) == _digest(b)
    da, dc = _digest(a), _digest(c)
    assert da.keys() - {k for k in da if k.endswith(".png")} != set()
    assert da["v1.0-trainval/sample_annotation.json"] != dc["v1.0-trainval/sample_annotation.json"]
    assert da["maps/expansion/boston-seaport.json"] != dc["maps/expansion/boston-seaport.json"]


def _bivo(*args):
    return subprocess.run([sys.executable, "-m", "bivo.cli.main", *args], capture_output=True, text=True)


@pytest.mark.parametrize("args,needle", [
    (["--scenes", "0"], "--scenes"),
    (["--version", "v9"], "--version"),
    (["--version", "v1.0-mini", "--scenes", "11"], "between 1 and 10"),
])
def test_bad_arguments_give_one_line(tmp_path, args, needle):
    r = _bivo("synth", "--out", str(tmp_path / "x"), *args)
    assert r.returncode != 0
    assert needle in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()


def test_existing_output_is_kept_without_overwrite(tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    r = _bivo("synth", "--out", str(out), "--scenes", "1")
    assert r.returncode != 0 and "--overwrite" in r.stderr and "Traceback" not in r.stderr
    assert (out / "keep.txt").read_text() == "precious"
    r = _bivo("synth", "--out", str(out), "--scenes", "1", "--overwrite", "--quiet")
    assert r.returncode == 0, r.stderr
    assert not (out / "keep.txt").exists() and json.loads((out / "bivo_synth.json").read_text())["scenes"] == 1


def test_unwritable_output_gives_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    for out in (blocker / "sub", "/proc/bivo-synth-test"):
        r = _bivo("synth", "--out", str(out), "--scenes", "1")
        assert r.returncode != 0 and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
