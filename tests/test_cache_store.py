"""Cache storage layer: build (parallel, resumable, atomic), read, verify, docs, CLI.

The per-scene function here is a fake that makes small random scenes, seeded by the scene
key, with varying numbers of frames and agents (one scene has none). Functions and jobs are
module-level so that worker processes can unpickle them.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import uuid
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zarr

from bivo.data.cache import SCHEMA_VERSION, build_cache, open_cache, verify_cache
from bivo.data.cache.schema import (
    ARRAYS,
    BUILT_ARRAYS,
    CSR_BOUNDS,
    INDEX_ARRAYS,
    STATE_FIELDS,
    coords_table,
    dims_table,
    markdown_table,
    policies_table,
)
from bivo.data.grid import GridSpec
from bivo.errors import BivoError

TP, TF, TD, C, L, P = 3, 4, 2, 2, 3, 4
EGO = GridSpec(1.0, -2.0, 8.0, -3.0, 3.0)  # 6 x 10 cells
DRIVER = GridSpec(1.0, 0.0, 5.0, -2.0, 2.0)  # 4 x 5 cells
H, W = EGO.shape
DH, DW = DRIVER.shape
ATTRS = {
    "source": {"dataset": "fake", "version": "v0"},
    "ego_grid": EGO.to_attrs(),
    "driver_grid": DRIVER.to_attrs(),
    "road_channels": ["drivable_area", "lane"],
    "state_fields": list(STATE_FIELDS),
    "category_names": ["car", "pedestrian", "bicycle"],
    "dt_s": 0.5,
    "past_steps": TP,
    "future_steps": TF,
    "driver_steps": TD,
}
CONFIG = {"dt_s": 0.5, "grid": {"res": 1.0}, "seed": 7}
KEYS = ["scene-0000", "scene-0001", "scene-0002-empty", "scene-0003", "scene-0004", "scene-0005"]
DOC = Path(__file__).resolve().parents[1] / "docs" / "cache-format.md"


@dataclass(frozen=True)
class FakeJob:
    key: str
    marker_dir: str = ""
    fail_after: int = -1  # once this many calls have started, fail
    mode: str = "raise"  # or "kill": SIGKILL the process
    lanes: int = L


def _csr(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    stop = np.cumsum(counts).astype(np.int64)
    return stop - counts, stop


def fake_scene(key: str, lanes: int = L) -> dict[str, np.ndarray]:
    """A small random scene, the same for the same key; indices local to the scene."""
    rng = np.random.default_rng(zlib.crc32(key.encode()))
    n = int(rng.integers(1, 6))
    per = np.zeros(n, np.int64) if "empty" in key else rng.integers(0, 4, n)
    a = int(per.sum())
    frame_of = np.repeat(np.arange(n, dtype=np.int64), per)
    n_inst = int(rng.integers(1, 4)) if a else 0
    occluded = rng.random(a) < 0.4
    occ = np.flatnonzero(occluded & (rng.random(a) < 0.8))
    drv = np.flatnonzero(~occluded & (rng.random(a) < 0.7))

    def f(*shape: int) -> np.ndarray:
        return rng.standard_normal(shape).astype(np.float32)

    def m(*shape: int) -> np.ndarray:
        return rng.random(shape) < 0.7

    o_start, o_stop = _csr(np.bincount(frame_of[occ], minlength=n))
    d_start, d_stop = _csr(np.bincount(frame_of[drv], minlength=n))
    a_start, a_stop = _csr(per)
    return {
        "scenes/name": np.array([key]),
        "scenes/token": np.array([f"tok{zlib.crc32(key.encode())}"]),
        "scenes/map_name": np.array(["boston-seaport"]),
        "scenes/split": np.array(["val" if key.endswith(("1", "3")) else "train"]),
        "scenes/log_token": np.array([f"log-{key}"]),
        "frames/sample_token": np.array([f"{key}-s{i}" for i in range(n)], dtype=object),
        "frames/timestamp_us": 1_500_000_000_000_000 + np.arange(n) * 500_000 + int(rng.integers(0, 999)),
        "frames/ego_pose": rng.standard_normal((n, 3)),
        "frames/ego_past": f(n, TP, 7),
        "frames/ego_past_mask": m(n, TP),
        "frames/ego_future": f(n, TF, 7).astype(np.float64),  # cast to float32 by the builder
        "frames/ego_future_mask": m(n, TF),
        "frames/obs_ogm": rng.integers(0, 3, (n, H, W)).astype(np.uint8),
        "frames/gt_ogm": rng.integers(0, 2, (n, H, W)).astype(np.uint8),
        "frames/road": rng.integers(0, 2, (n, C, H, W)).astype(np.uint8),
        "frames/lanes": f(n, lanes, P, 3),
        "frames/lanes_mask": m(n, lanes, P),
        "frames/agent_start": a_start,
        "frames/agent_stop": a_stop,
        "frames/occluded_start": o_start,
        "frames/occluded_stop": o_stop,
        "frames/driver_start": d_start,
        "frames/driver_stop": d_stop,
        "instances/token": np.array([f"{key}-i{j}" for j in range(n_inst)]),
        "instances/category_name": np.array(["vehicle.car"] * n_inst),
        "agents/frame": frame_of,
        "agents/instance": rng.integers(0, max(n_inst, 1), a),
        "agents/category": rng.integers(0, 3, a).astype(np.uint8),
        "agents/size": f(a, 2),
        "agents/state": f(a, 7),
        "agents/past": f(a, TP, 7),
        "agents/past_mask": m(a, TP),
        "agents/future": f(a, TF, 7),
        "agents/future_mask": m(a, TF),
        "agents/visible": ~occluded,
        "agents/occluded": occluded,
        "agents/parked": rng.random(a) < 0.2,
        "occluded/agent": occ,
        "drivers/agent": drv,
        "drivers/frame": frame_of[drv],
        "drivers/pose_in_ego": f(len(drv), 3),
        "drivers/past": f(len(drv), TD, 7),
        "drivers/past_mask": m(len(drv), TD),
        "drivers/gt_ogm": rng.integers(0, 2, (len(drv), DH, DW)).astype(np.uint8),
    }


def fake_process(job: FakeJob) -> dict[str, np.ndarray]:
    """The per-scene function: leaves a marker per call, can fail or die after k calls."""
    if job.marker_dir:
        marks = Path(job.marker_dir)
        started = len(list(marks.iterdir()))
        (marks / f"{job.key}.{uuid.uuid4().hex}").touch()
        if 0 <= job.fail_after <= started:
            if job.mode == "kill":
                os.kill(os.getpid(), signal.SIGKILL)
            raise RuntimeError(f"injected failure in {job.key}")
    return fake_scene(job.key, job.lanes)


def missing_array_process(job: FakeJob) -> dict[str, np.ndarray]:
    scene = fake_scene(job.key)
    del scene["agents/visible"]
    return scene


def bad_code_process(job: FakeJob) -> dict[str, np.ndarray]:
    scene = fake_scene(job.key)
    scene["frames/gt_ogm"][0, 0, 0] = 2
    return scene


def _build(
    out: Path, jobs=None, fn=fake_process, workers: int = 1, overwrite: bool = False, config: dict = CONFIG
) -> Path:
    jobs = [FakeJob(k) for k in KEYS] if jobs is None else jobs
    return build_cache(out, jobs, fn, ATTRS, config, workers=workers, overwrite=overwrite, progress=False)


def _tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def _marks(marker_dir: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for p in marker_dir.iterdir():
        key = p.name.rsplit(".", 1)[0]
        counts[key] = counts.get(key, 0) + 1
    return counts


@pytest.fixture(scope="module")
def ref(tmp_path_factory) -> Path:
    """The reference cache: all scenes, one process, uninterrupted."""
    return _build(tmp_path_factory.mktemp("ref") / "ref.zarr")


def _siblings(out: Path) -> list[str]:
    return sorted(p.name for p in out.parent.iterdir() if p.name != out.name and p.name.startswith(out.name))


# ----------------------------------------------------------------------------- content


def test_offsets_and_content(ref: Path) -> None:
    cache = open_cache(ref)
    scenes = {k: fake_scene(k) for k in KEYS}
    assert cache.n_scenes == len(KEYS)
    assert cache.n_frames == sum(len(s["frames/timestamp_us"]) for s in scenes.values())
    assert cache.n_agents == sum(len(s["agents/frame"]) for s in scenes.values())
    assert cache.attrs["schema_version"] == SCHEMA_VERSION and cache.attrs["complete"] is True
    assert cache.ego_grid.shape == (H, W) and cache.driver_grid == DRIVER
    assert list(cache.scene_names) == KEYS
    assert cache.block_rows("frames") == max(
        a.chunks[0] for _, a in cache.frames.arrays() if a.metadata.dimension_names[0] == "frame"
    )

    full = {s.path: cache.root[s.path][:] for s in BUILT_ARRAYS}
    off = {"scenes": 0, "frames": 0, "instances": 0, "agents": 0, "occluded": 0, "drivers": 0}
    for s_idx, key in enumerate(KEYS):
        local = scenes[key]
        n = {
            "scenes": 1,
            "frames": len(local["frames/timestamp_us"]),
            "instances": len(local["instances/token"]),
            "agents": len(local["agents/frame"]),
            "occluded": len(local["occluded/agent"]),
            "drivers": len(local["drivers/agent"]),
        }
        assert cache.scene_frames(key) == range(off["frames"], off["frames"] + n["frames"])
        for spec in BUILT_ARRAYS:
            got = full[spec.path][off[spec.group] : off[spec.group] + n[spec.group]]
            if spec.path == "frames/scene":
                want = np.full(n["frames"], s_idx)
            elif spec.path == "scenes/frame_start":
                want = np.array([off["frames"]])
            elif spec.path == "scenes/frame_stop":
                want = np.array([off["frames"] + n["frames"]])
            elif spec.path == "scenes/bivo_split":
                # val scenes 1 and 3 alternate into bivo's val and test; train stays train
                want = np.array([{1: "val", 3: "test"}.get(s_idx, "train")])
            else:
                want = local[spec.path]
                if spec.points_into:
                    want = want + off[spec.points_into]
            if spec.is_str:
                assert got.tolist() == np.asarray(want).tolist(), spec.path
            else:
                assert got.dtype == spec.np_dtype, spec.path
                np.testing.assert_array_equal(got, np.asarray(want).astype(spec.np_dtype), err_msg=spec.path)
        for g in off:
            off[g] += n[g]

    # every frame: CSR rows carry that frame; occluded and drivers point at that frame's agents
    for f in range(cache.n_frames):
        rows = cache.frame_agents(f)
        assert (rows["frame"] == f).all()
        assert (full["agents/frame"][full["frames/agent_start"][f] : full["frames/agent_stop"][f]] == f).all()
        drv = cache.frame_drivers(f)
        assert (drv["frame"] == f).all() and (full["agents/frame"][drv["agent"]] == f).all()
        occ = full["occluded/agent"][full["frames/occluded_start"][f] : full["frames/occluded_stop"][f]]
        assert (full["agents/frame"][occ] == f).all() and full["agents/occluded"][occ].all()

    traj = cache.occluded_trajectories()
    assert len(traj["agent"]) == cache.n_occluded > 0
    np.testing.assert_array_equal(traj["future"], full["agents/future"][traj["agent"]])
    some = cache.occluded_trajectories(frames=range(3))
    assert (some["frame"] < 3).all()
    assert len(cache.occluded_trajectories(frames=[])["agent"]) == 0
    val = cache.split_frames("val")
    assert set(full["frames/scene"][val]) == {1, 3}
    with pytest.raises(BivoError, match="no scene of split"):
        cache.split_frames("test")
    assert verify_cache(ref).ok


def test_workers_give_identical_bytes(ref: Path, tmp_path: Path) -> None:
    out = _build(tmp_path / "two.zarr", workers=2)
    assert _tree(out) == _tree(ref)
    assert _siblings(out) == []  # staging, temp store and lock are gone


# ----------------------------------------------------------------------------- resume


def _run_killed(out: Path, marks: Path, kill_after: int) -> int:
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import test_cache_store as t; "
        "from pathlib import Path; "
        "jobs = [t.FakeJob(k, sys.argv[3], int(sys.argv[4]), 'kill') for k in t.KEYS]; "
        "t._build(Path(sys.argv[2]), jobs)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(Path(__file__).parent), str(out), str(marks), str(kill_after)],
        capture_output=True,
        timeout=60,
    )
    return proc.returncode


def test_sigkill_then_resume(ref: Path, tmp_path: Path) -> None:
    out, marks = tmp_path / "c.zarr", tmp_path / "marks"
    marks.mkdir()
    assert _run_killed(out, marks, kill_after=3) == -signal.SIGKILL
    assert not out.exists()
    (stage_dir,) = [p for p in tmp_path.iterdir() if ".staging-" in p.name]
    assert len(list(stage_dir.glob("*.npz"))) == 3
    _build(out, [FakeJob(k, str(marks)) for k in KEYS])
    calls = _marks(marks)
    assert [calls[k] for k in KEYS] == [1, 1, 1, 2, 1, 1]  # only the scene being killed is redone
    assert _tree(out) == _tree(ref)
    assert not stage_dir.exists()


def test_dead_worker_then_resume(ref: Path, tmp_path: Path) -> None:
    out, marks = tmp_path / "c.zarr", tmp_path / "marks"
    marks.mkdir()
    jobs = [FakeJob(k, str(marks), fail_after=2, mode="kill") for k in KEYS]
    with pytest.raises(BivoError, match="worker process died.*rerun to resume"):
        _build(out, jobs, workers=2)
    assert not out.exists()
    _build(out, workers=2)
    assert _tree(out) == _tree(ref)


def test_failure_keeps_existing_store_and_resumes(ref: Path, tmp_path: Path) -> None:
    out, marks = tmp_path / "c.zarr", tmp_path / "marks"
    marks.mkdir()
    shutil.copytree(ref, out)
    before = _tree(out)
    with pytest.raises(BivoError, match="exists"):
        _build(out)
    assert _siblings(out) == []  # refused before any work
    jobs = [FakeJob(k, str(marks), fail_after=2) for k in KEYS]
    with pytest.raises(RuntimeError, match="injected failure"):
        _build(out, jobs, overwrite=True, config={**CONFIG, "seed": 8})
    assert _tree(out) == before
    assert all(".staging-" in s for s in _siblings(out))
    # a staged file cut short is detected and its scene redone
    (stage_dir,) = [p for p in tmp_path.iterdir() if ".staging-" in p.name]
    staged = sorted(stage_dir.glob("*.npz"))
    assert len(staged) == 2
    staged[0].write_bytes(staged[0].read_bytes()[:100])
    _build(out, [FakeJob(k, str(marks)) for k in KEYS], overwrite=True, config={**CONFIG, "seed": 8})
    calls = _marks(marks)
    assert sorted(calls.values()) == [1, 1, 1, 1, 2, 2]  # the truncated scene and the failed one
    replaced = open_cache(out)
    assert replaced.attrs["config"]["seed"] == 8 and replaced.config_hash != open_cache(ref).config_hash
    assert {k: v for k, v in _tree(out).items() if "zarr.json" not in k} == {
        k: v for k, v in _tree(ref).items() if "zarr.json" not in k
    }
    assert _siblings(out) == []


def test_refuses_bad_outputs(tmp_path: Path) -> None:
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(BivoError, match="not a bivo cache"):
        _build(foreign, overwrite=True)
    assert (foreign / "notes.txt").read_text() == "keep me"
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(BivoError, match=re.escape(str(blocker))):
        _build(blocker / "c.zarr")


def test_scene_errors_name_the_scene(tmp_path: Path) -> None:
    with pytest.raises(BivoError, match=r"scene 'scene-0000': missing arrays agents/visible"):
        _build(tmp_path / "a.zarr", fn=missing_array_process)
    with pytest.raises(BivoError, match=r"frames/gt_ogm.*codes 2 not in \[0, 1\]"):
        _build(tmp_path / "b.zarr", fn=bad_code_process)
    jobs = [FakeJob(k, lanes=L + (k == "scene-0003")) for k in KEYS]
    with pytest.raises(BivoError, match=r"scene 'scene-0003': frames/lanes dim lane has size 4"):
        _build(tmp_path / "c.zarr", jobs)


# ----------------------------------------------------------------------------- reading


def _set_root_attr(path: Path, **kw) -> None:
    meta = json.loads((path / "zarr.json").read_text())
    meta["attributes"].update(kw)
    (path / "zarr.json").write_text(json.dumps(meta))


def test_open_refuses(ref: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.zarr"
    shutil.copytree(ref, bad)
    _set_root_attr(bad, complete=False)
    with pytest.raises(BivoError, match="incomplete cache.*rerun bivo preprocess"):
        open_cache(bad)
    assert not verify_cache(bad).ok
    _set_root_attr(bad, complete=True, schema_version=99)
    with pytest.raises(BivoError, match="schema version 99"):
        open_cache(bad)
    _set_root_attr(bad, schema_version=1)  # a cache of the previous format names what changed
    with pytest.raises(BivoError, match=r"schema version 1 .*since then: dims past/future.*rebuild it"):
        open_cache(bad)
    (tmp_path / "empty").mkdir()
    with pytest.raises(BivoError, match="not a bivo cache"):
        open_cache(tmp_path / "empty")
    zarr.open_group(tmp_path / "plain.zarr", mode="w")
    with pytest.raises(BivoError, match="not a bivo cache"):
        open_cache(tmp_path / "plain.zarr")
    with pytest.raises(BivoError, match="does not exist"):
        open_cache(tmp_path / "nowhere")


def test_verify_detects_flipped_byte(ref: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.zarr"
    shutil.copytree(ref, bad)
    chunk = bad / "frames" / "obs_ogm" / "c" / "0" / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x40
    chunk.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="checksum"):
        zarr.open_array(bad / "frames" / "obs_ogm", mode="r")[:]
    report = verify_cache(bad)
    assert len(report.faults) == 1
    assert re.search(r"frames/obs_ogm: chunk \(0, 0, 0\).*checksum", report.faults[0])


def test_verify_detects_index_faults(ref: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.zarr"
    shutil.copytree(ref, bad)
    frame = zarr.open_array(bad / "agents" / "frame", mode="r+")
    frame[0] = frame[0] + 1
    obs = zarr.open_array(bad / "frames" / "obs_ogm", mode="r+")
    obs[0, 0, 0] = 7
    (bad / "drivers" / "gt_ogm" / "c" / "0" / "0" / "0").unlink()
    faults = "\n".join(verify_cache(bad).faults)
    assert "agents/frame: disagrees with frames/agent_start..agent_stop at agents 0" in faults
    assert "frames/obs_ogm rows 0.." in faults and "codes 7 not in [0, 1, 2]" in faults
    assert "drivers/gt_ogm: 1 of 1 chunks missing" in faults


def _add_fused(path: Path, dtype: str = "float32", name: str = "ego_ogm") -> None:
    """A stand-in fused/ group as bivo fuse lays it out (values 0.5), consolidated."""
    root = zarr.open_group(path, mode="r+")
    n, h, w = root["frames/obs_ogm"].shape
    g = root.create_group("fused", attributes={"complete": True})
    arr = g.create_array(name, shape=(n, h, w), chunks=(64, h, w), dtype=dtype, dimension_names=("frame", "row", "col"),
                         fill_value=0.5, config={"write_empty_chunks": True})
    arr[:] = 0.5
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # consolidated metadata is not in the v3 spec yet
        zarr.consolidate_metadata(str(path))


def test_fused_is_in_the_schema_and_checked_against_it(ref: Path, tmp_path: Path) -> None:
    assert "fused/ego_ogm" in {s.path for s in ARRAYS} and "fused/ego_ogm" not in {s.path for s in BUILT_ARRAYS}
    # The reader's and verify's index lists come from the schema.
    assert set(open_cache(ref)._index) == set(CSR_BOUNDS) and set(CSR_BOUNDS) <= set(INDEX_ARRAYS)
    good = tmp_path / "good.zarr"
    shutil.copytree(ref, good)
    _add_fused(good)
    assert verify_cache(good).faults == [] and open_cache(good).fused is not None
    wrong = tmp_path / "wrong.zarr"
    shutil.copytree(ref, wrong)
    _add_fused(wrong, dtype="float64")
    assert "fused/ego_ogm: dtype float64, expected float32" in verify_cache(wrong).faults
    other = tmp_path / "other.zarr"
    shutil.copytree(ref, other)
    _add_fused(other, name="something_else")
    assert "fused/ego_ogm: missing" in verify_cache(other).faults
    with pytest.raises(BivoError, match="has no ego_ogm array"):
        _ = open_cache(other).fused


def test_plain_zarr_and_xarray(ref: Path) -> None:
    xr = pytest.importorskip("xarray")
    root = zarr.open_group(ref, mode="r")
    assert root["frames/obs_ogm"].metadata.dimension_names == ("frame", "row", "col")
    assert root["scenes/name"][:].tolist() == KEYS
    frames = xr.open_zarr(ref, group="frames", consolidated=False)
    assert frames["road"].dims == ("frame", "channel", "row", "col")
    assert frames.sizes["frame"] == root.attrs["n_frames"]
    assert frames["sample_token"].values[0] == "scene-0000-s0"
    agents = xr.open_zarr(ref, group="agents")
    assert agents["future"].dims == ("agent", "future_step", "field")
    assert agents["future"].attrs["frame"] == "ego frame at t"
    assert "past" in agents.data_vars and "future" in agents.data_vars  # no array reads as a coordinate
    # Coordinates label the dims: names of channels and state fields, cell centres in metres.
    lane = frames["road"].sel(channel="lane").values
    np.testing.assert_array_equal(lane, root["frames/road"][:, 1])
    np.testing.assert_array_equal(agents["state"].sel(field="vx").values, root["agents/state"][:, 3])
    np.testing.assert_allclose(frames["obs_ogm"].x.values, EGO.cell_centers()[0, :, 0])
    np.testing.assert_allclose(frames["obs_ogm"].y.values, EGO.cell_centers()[:, 0, 1])
    drivers = xr.open_zarr(ref, group="drivers")
    np.testing.assert_allclose(drivers["gt_ogm"].x.values, DRIVER.cell_centers()[0, :, 0])
    assert drivers["past"].dims == ("driver", "driver_step", "field")
    scenes = xr.open_zarr(ref, group="scenes")
    assert scenes["bivo_split"].values.tolist() == ["train", "val", "train", "test", "train", "train"]


def test_url_open(ref: Path) -> None:
    cache = open_cache(ref.as_uri())
    assert cache.n_frames == open_cache(ref).n_frames
    np.testing.assert_array_equal(cache.frames["obs_ogm"][:2], zarr.open_array(ref / "frames" / "obs_ogm")[:2])
    fsspec = pytest.importorskip("fsspec")
    fs = fsspec.filesystem("memory")
    name = f"/c{uuid.uuid4().hex}.zarr"
    fs.put(str(ref), name, recursive=True)
    try:
        mem = open_cache(f"memory://{name}")
        assert mem.n_agents == cache.n_agents
        assert verify_cache(f"memory://{name}").ok
    finally:
        fs.rm(name, recursive=True)


# ----------------------------------------------------------------------------- docs, CLI


def test_docs_match_schema_and_snippets_run(ref: Path) -> None:
    text = DOC.read_text()
    assert markdown_table() in text
    assert dims_table() in text
    assert coords_table() in text
    assert policies_table() in text
    snippets = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert snippets
    for code in snippets:
        exec(compile(code.replace('"cache/nuscenes.zarr"', repr(str(ref))), str(DOC), "exec"), {})


def _cli(argv: list[str]) -> int:
    from bivo.cli import cache as cache_cmd

    parser = argparse.ArgumentParser(prog="bivo")
    cache_cmd.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.run(args)


def test_cli_info_and_verify(ref: Path, tmp_path: Path, capsys) -> None:
    assert _cli(["cache", "info", str(ref)]) == 0
    out = capsys.readouterr().out
    assert "scenes" in out and "train 4" in out and "val 2" in out
    assert "config hash" in out and open_cache(ref).config_hash in out
    assert _cli(["cache", "verify", str(ref)]) == 0
    assert "OK" in capsys.readouterr().out
    bad = tmp_path / "bad.zarr"
    shutil.copytree(ref, bad)
    (bad / "agents" / "state" / "c" / "0" / "0").write_bytes(b"garbage")
    assert _cli(["cache", "verify", str(bad)]) == 1
    assert "agents/state: chunk (0, 0)" in capsys.readouterr().out
