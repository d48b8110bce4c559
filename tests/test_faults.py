"""Fault injection (issue 15, classes 2-11): each test damages a cache, a checkpoint, an artifact
or a command line the way a crash, a bad copy or an attacker would, and checks that bivo
refuses it in one line (or does the right thing) instead of using wrong data, running code
or writing outside its folder. docs/guarantees.md states what these tests hold bivo to.
"""

from __future__ import annotations

import io
import json
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
import zarr
from torch.utils.data import DataLoader

from bivo.data.cache import open_cache, verify_cache
from bivo.errors import BivoError

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"num_classes": 7, "lstm_hidden": 8, "enc_channels": 8, "dec_hidden": 16}


def _bivo(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bivo.cli.main", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd)


def _bivo_here(capsys, *args) -> subprocess.CompletedProcess:
    """`bivo ARGS` in this process (no start-up cost), as a CompletedProcess."""
    from bivo.cli.main import main

    capsys.readouterr()
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(args, rc, out, err)


def _error_line(r: subprocess.CompletedProcess) -> str:
    """The run's one error line: exit status 2, no traceback, exactly one `error:` line and it is the last."""
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert r.returncode == 2, (r.returncode, r.stderr[-3000:])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ": error: " in ln]
    assert len(errors) == 1 and lines[-1] == errors[0], r.stderr[-3000:]
    return errors[0]


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


class _Evil:
    """Unpickling this writes `marker`: what a crafted checkpoint or archive entry would do."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('code ran')",))


def _evil_bytes(marker: Path) -> bytes:
    buf = io.BytesIO()
    torch.save({"state_dict": {}, "x": _Evil(marker)}, buf)
    return buf.getvalue()


@pytest.fixture(scope="module")
def ds_checkpoint(tmp_path_factory) -> Path:
    """A small untrained DriverSensor as a real Lightning checkpoint."""
    from bivo.models.driver_sensor import DriverSensor

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "ds.ckpt"
    trainer = L.Trainer(max_steps=0, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=str(path.parent))
    trainer.fit(DriverSensor(**SMALL), train_dataloaders=DataLoader([{"past": torch.zeros(4, 7)}], batch_size=1))
    trainer.save_checkpoint(path)
    return path


@pytest.fixture(scope="module")
def ds_artifact(ds_checkpoint, tmp_path_factory) -> Path:
    from bivo.models.export import export_checkpoint

    return export_checkpoint(ds_checkpoint, tmp_path_factory.mktemp("art") / "ds")


# -------------------------------------------------------------------------------------------
# 2. missing chunks would read as fill values


def test_2_missing_chunks_are_refused_by_every_reader(cache_path, stand_in_fused_path, ds_checkpoint, tmp_path):
    from bivo.data.datamodules import DriverSensorDataModule
    from bivo.evaluation.methods import Oracle
    from bivo.evaluation.table2 import evaluate

    drivers = _copy(cache_path, tmp_path / "drivers.zarr")
    (drivers / "drivers" / "gt_ogm" / "c" / "0" / "0" / "0").unlink()
    with pytest.raises(BivoError, match=r"drivers/gt_ogm: 1 of \d+ chunks missing .*bivo cache verify"):
        open_cache(drivers)
    with pytest.raises(BivoError, match="drivers/gt_ogm"):  # the DataModule `bivo fit` trains on
        DriverSensorDataModule(str(drivers)).setup("fit")
    assert "drivers/gt_ogm: 1 of" in " ".join(verify_cache(drivers).faults)

    frames = _copy(cache_path, tmp_path / "frames.zarr")
    (frames / "frames" / "obs_ogm" / "c" / "1" / "0" / "0").unlink()
    line = _error_line(_bivo("fuse", "--cache", frames, "--checkpoint", ds_checkpoint, "--quiet"))
    assert "frames/obs_ogm" in line and "bivo cache verify" in line
    assert not (frames / "fused").exists() and not (frames / "fused_partial").exists()
    with pytest.raises(BivoError, match="frames/obs_ogm"):  # the planner's replay reads through the reader too
        evaluate(frames, [Oracle()], tmp_path / "plan", split="all", max_scenes=1)

    fused = _copy(stand_in_fused_path, tmp_path / "fused.zarr")
    (fused / "fused" / "ego_ogm" / "c" / "0" / "0" / "0").unlink()
    c = open_cache(fused)  # the rest of the cache stays usable (bivo fuse can write fused/ again) ...
    with pytest.raises(BivoError, match="fused/ego_ogm: 1 of"):
        _ = c.fused  # ... but M_ego is refused where it is used


# -------------------------------------------------------------------------------------------
# 3. the consolidated metadata hid a node whose own metadata is gone


def test_3_verify_compares_each_nodes_own_metadata(cache_path, ds_checkpoint, tmp_path):
    c = _copy(cache_path, tmp_path / "c.zarr")
    (c / "drivers" / "zarr.json").unlink()
    report = verify_cache(c)
    assert not report.ok
    assert any(f.startswith("drivers: its own metadata") for f in report.faults), report.faults
    arr = json.loads((c / "frames" / "obs_ogm" / "zarr.json").read_text())
    arr["attributes"]["description"] = "changed"
    (c / "frames" / "obs_ogm" / "zarr.json").write_text(json.dumps(arr))
    assert any(f.startswith("frames/obs_ogm: its own metadata differs") for f in verify_cache(c).faults)
    # bivo fuse would rewrite the consolidated copy from what is on disk, dropping drivers/: refused.
    line = _error_line(_bivo("fuse", "--cache", c, "--checkpoint", ds_checkpoint, "--overwrite", "--quiet"))
    assert "drivers" in line and "bivo cache verify" in line
    listed = json.loads((c / "zarr.json").read_text())["consolidated_metadata"]["metadata"]
    assert "drivers" in listed and "drivers/gt_ogm" in listed


# -------------------------------------------------------------------------------------------
# 4. a fused/ group gone or unfinished


def test_4_a_fused_group_gone_or_incomplete_is_refused(stand_in_fused_path, tmp_path):
    from bivo.data.datamodules import GeneratorDataModule

    gone = _copy(stand_in_fused_path, tmp_path / "gone.zarr")
    shutil.rmtree(gone / "fused")  # still listed in the root's consolidated metadata
    with pytest.raises(BivoError, match="fused/ .* missing on disk"):
        _ = open_cache(gone).fused
    with pytest.raises(BivoError, match="missing on disk"):  # `bivo fit --model generator` would train on M_ego = 0.5
        GeneratorDataModule(str(gone), conditioning="fused").setup("fit")

    unfinished = _copy(stand_in_fused_path, tmp_path / "unfinished.zarr")
    meta = json.loads((unfinished / "fused" / "zarr.json").read_text())
    meta["attributes"]["complete"] = False  # its own flag; the consolidated copy still says true
    (unfinished / "fused" / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(BivoError, match="incomplete"):
        _ = open_cache(unfinished).fused
    assert any("fused" in f for f in verify_cache(unfinished).faults)


# -------------------------------------------------------------------------------------------
# 5. two bivo fuse runs on one cache

_PAUSED_FUSE = r"""
import sys
from bivo.models import fused_cache as F

real, calls = F.fuse, []

def paused(*args, **kwargs):
    calls.append(1)
    if len(calls) == 2:  # one block written: wait for the parent
        print("paused", flush=True)
        sys.stdin.readline()
    return real(*args, **kwargs)

F.fuse = paused
F.fuse_cache(sys.argv[1], sys.argv[2], progress=False)
print("done", flush=True)
"""


def test_5_a_second_fuse_run_is_refused_and_the_first_publishes_alone(cache_path, ds_checkpoint, tmp_path):
    from bivo.models.fused_cache import fuse_cache

    c = _copy(cache_path, tmp_path / "c.zarr")
    first = subprocess.Popen([sys.executable, "-c", _PAUSED_FUSE, str(c), str(ds_checkpoint)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert first.stdout.readline().strip() == "paused", first.stderr.read()[-3000:]
        # Another run, with other parameters, while the first holds the cache mid-way.
        second = _bivo("fuse", "--cache", c, "--checkpoint", ds_checkpoint, "--evidence", "0.5", "--overwrite",
                       "--quiet")
        first.stdin.write("go\n")
        first.stdin.flush()
        out, err = first.communicate(timeout=900)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0 and out.strip().endswith("done"), err[-3000:]
    line = _error_line(second)
    assert "another bivo fuse" in line and "already running" in line and f"pid {first.pid}" in line
    # What was published is the first run's alone: its attributes and the data of an undisturbed run.
    fused = open_cache(c).fused
    assert fused.attrs["fusion_requested"]["evidence"] == 0.95 and fused.attrs["complete"] is True
    alone = _copy(cache_path, tmp_path / "alone.zarr")
    fuse_cache(alone, ds_checkpoint, progress=False)
    np.testing.assert_array_equal(fused["ego_ogm"][:], open_cache(alone).fused["ego_ogm"][:])
    assert verify_cache(c).ok


def test_5_a_run_whose_partial_group_is_taken_over_publishes_nothing(cache_path, ds_checkpoint, tmp_path,
                                                                     monkeypatch):
    from bivo.models import fused_cache as F

    c = _copy(cache_path, tmp_path / "c.zarr")
    F.fuse_cache(c, ds_checkpoint, progress=False)
    before = open_cache(c).fused["ego_ogm"][:]
    real, calls = F.fuse, []

    def intruder(*args, **kwargs):  # another writer (no lock: say an older bivo) re-creates the partial group
        calls.append(1)
        if len(calls) == 2:
            zarr.open_group(str(c / "fused_partial"), mode="r+").attrs["run_id"] = "someone-else"
        return real(*args, **kwargs)

    monkeypatch.setattr(F, "fuse", intruder)
    with pytest.raises(BivoError, match="taken over by another writer"):
        F.fuse_cache(c, ds_checkpoint, F.FusionConfig(evidence=0.5), overwrite=True, progress=False)
    after = open_cache(c).fused
    assert after.attrs["fusion_requested"]["evidence"] == 0.95  # the previous fused/ is untouched
    np.testing.assert_array_equal(after["ego_ogm"][:], before)


def test_5_a_publish_killed_between_its_renames_is_finished_by_the_next_run(cache_path, ds_checkpoint, tmp_path,
                                                                           monkeypatch):
    from bivo.models import fused_cache as F

    c = _copy(cache_path, tmp_path / "c.zarr")
    F.fuse_cache(c, ds_checkpoint, progress=False)

    def killed(tmp: Path, out: Path, aside: Path) -> None:
        out.rename(aside)  # the old group moved aside, then the process dies
        raise KeyboardInterrupt

    monkeypatch.setattr(F, "publish_dir", killed)
    with pytest.raises(KeyboardInterrupt):
        F.fuse_cache(c, ds_checkpoint, F.FusionConfig(evidence=0.5), overwrite=True, progress=False)
    with pytest.raises(BivoError, match="missing on disk"):
        _ = open_cache(c).fused
    monkeypatch.undo()
    attrs = F.fuse_cache(c, ds_checkpoint, F.FusionConfig(evidence=0.5), overwrite=True, progress=False)
    fused = open_cache(c).fused
    assert attrs["complete"] and fused.attrs["fusion_requested"]["evidence"] == 0.5
    assert not (c / "fused.previous").exists() and not (c / "fused_partial").exists() and verify_cache(c).ok


# -------------------------------------------------------------------------------------------
# 6. checkpoints are read as data


def test_6_a_crafted_checkpoint_never_runs_code(cache_path, ds_checkpoint, tmp_path, monkeypatch):
    from bivo.evaluation import elbo as eval_elbo
    from bivo.models.export import export_checkpoint
    from bivo.models.fused_cache import load_driver_sensor

    marker = tmp_path / "marker"
    out = tmp_path / "ev"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "generator-seed0.ckpt").write_bytes(_evil_bytes(marker))

    class Stop(Exception):
        pass

    def no_training(*args, **kwargs):
        raise Stop

    monkeypatch.setattr(eval_elbo, "train_ensemble", no_training)
    with pytest.raises(Stop):  # the saved checkpoint is unreadable as data: trained again, not unpickled
        eval_elbo.train_or_load("generator", str(cache_path), (0,), out, 1, 64, False)
    assert not marker.exists()
    evil = tmp_path / "evil.ckpt"
    evil.write_bytes(_evil_bytes(marker))
    for load in (load_driver_sensor, lambda p: export_checkpoint(p, tmp_path / "art")):
        with pytest.raises(BivoError, match="refusing to unpickle"):
            load(evil)
    assert not marker.exists()


def test_6_every_checkpoint_load_in_bivo_is_weights_only():
    """A static guard: no `torch.load` or `load_from_checkpoint` in bivo's code without weights_only=True."""
    offenders = []
    for path in [*(ROOT / "bivo").rglob("*.py"), *(ROOT / "cli").rglob("*.py")]:
        for m in re.finditer(r"(torch\.load|load_from_checkpoint)\((.*?)\)\s*(?:\n|$|\.)", path.read_text(), re.S):
            if "weights_only=True" not in m.group(2):
                offenders.append(f"{path.relative_to(ROOT)}: {m.group(0)[:80]!r}")
    assert not offenders, offenders


# -------------------------------------------------------------------------------------------
# 7. artifacts are loaded as data


def _rewrite_archive(src: Path, dst: Path, edit) -> None:
    archive = zipfile.ZipFile(src)
    entries = {i.filename: archive.read(i) for i in archive.infolist()}
    edit(entries, next(iter(entries)).split("/")[0])
    with zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED) as out:
        for name, data in entries.items():
            out.writestr(name, data)


def _pickled_weight(marker: Path):
    def edit(e: dict, root: str) -> None:
        key = f"{root}/data/weights/model_weights_config.json"
        cfg = json.loads(e[key])
        entry = next(iter(cfg["config"].values()))
        entry["use_pickle"] = True
        e[key] = json.dumps(cfg).encode()
        e[f"{root}/data/weights/{entry['path_name']}"] = _evil_bytes(marker)
    return edit


def _pickled_sample_inputs(marker: Path):
    def edit(e: dict, root: str) -> None:  # torch falls back to weights_only=False when these fail to load
        e[f"{root}/data/sample_inputs/model.pt"] = _evil_bytes(marker)
    return edit


def _guard_code(marker: Path):
    def edit(e: dict, root: str) -> None:  # guards become Python code run on every call
        key = f"{root}/models/model.json"
        program = json.loads(e[key])
        program["guards_code"].append(f"__import__('pathlib').Path('{marker}').touch() is None")
        e[key] = json.dumps(program).encode()
    return edit


def _sympy_expression(marker: Path):
    def edit(e: dict, root: str) -> None:  # symbolic shapes are parsed with sympy.sympify (an eval)
        key = f"{root}/models/model.json"
        text = e[key].decode()
        sym = re.search(r"Symbol\('s\d+', positive=True, integer=True\)", text).group(0)
        code = f"__import__('pathlib').Path('{marker}').touch()"
        e[key] = text.replace(sym, f"({code} or {sym})", 1).encode()
    return edit


@pytest.mark.parametrize("craft", [_pickled_weight, _pickled_sample_inputs, _guard_code, _sympy_expression])
def test_7_a_crafted_artifact_never_runs_code(ds_artifact, tmp_path, craft):
    from bivo.plan.artifacts import load_artifact

    marker = tmp_path / "marker"
    art = _copy(ds_artifact, tmp_path / "art")
    _rewrite_archive(ds_artifact / "model.pt2", art / "model.pt2", craft(marker))
    with pytest.raises(BivoError, match="refusing to load it"):
        loaded = load_artifact(art)
        loaded(torch.zeros(2, 4, 7), torch.ones(2, 4, dtype=torch.bool))  # where a guard would run
    assert not marker.exists()
    load_artifact(ds_artifact)  # the untouched artifact still loads


# -------------------------------------------------------------------------------------------
# 8. names from the data never lead outside --out


def test_8_a_scene_name_cannot_write_outside_out(stand_in_fused_path, tmp_path):
    from bivo.evaluation.methods import OcclusionAgnostic, Oracle
    from bivo.evaluation.table2 import evaluate

    c = _copy(stand_in_fused_path, tmp_path / "c.zarr")
    out = tmp_path / "deep" / "er" / "plan"
    evil = "x/../../../../../escaped/NAME"  # from out/figures/critical_x: up to tmp_path, then escaped/
    names = zarr.open_array(str(c / "scenes" / "name"), mode="r+")
    values = names[:]
    values[1] = evil  # scene 1 of the session cache is critical
    names[:] = values
    res = evaluate(c, [Oracle(), OcclusionAgnostic()], out, split="all", max_scenes=2, closed_loop=False,
                   gap_by_class=False)
    assert res["critical_scene_names"] == [evil]  # the scene is critical, so its figure is drawn
    written = [p for p in tmp_path.rglob("*.png")]
    assert written and all(out in p.parents for p in written), written
    assert not (tmp_path / "escaped").exists()
    (fig,) = res["figures"]
    assert Path(fig).parent == out / "figures" and "/" not in Path(fig).name[len("critical_"):]

    from bivo.data.paths import path_under, safe_name

    assert safe_name("scene-0001") == "scene-0001"
    assert safe_name("a/b") != safe_name("a_b") and "/" not in safe_name("a/b")
    assert safe_name("..") not in ("..", ".", "") and not safe_name(".hidden").startswith(".")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "link").symlink_to(tmp_path)
    for parts in (("..", "x.png"), ("/etc/x.png",), ("link", "x.png")):
        with pytest.raises(BivoError, match="outside the output folder"):
            path_under(tmp_path / "out", *parts)
    assert path_under(tmp_path / "out", "figures", "x.png") == tmp_path / "out" / "figures" / "x.png"


# -------------------------------------------------------------------------------------------
# 9. one line for what a user can act on, a traceback for a bug


def test_9_data_and_checkpoint_errors_are_one_line(cache_path, ds_checkpoint, tmp_path, capsys):
    damaged = _copy(cache_path, tmp_path / "damaged.zarr")
    chunk = damaged / "frames" / "obs_ogm" / "c" / "1" / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    line = _error_line(_bivo("fuse", "--cache", damaged, "--checkpoint", ds_checkpoint, "--quiet"))
    assert "chunk [1, 0, 0] of frames/obs_ogm" in line and "checksum" in line and "bivo cache verify" in line

    empty, truncated, text = tmp_path / "empty.ckpt", tmp_path / "truncated.ckpt", tmp_path / "text.ckpt"
    empty.write_bytes(b"")
    truncated.write_bytes(ds_checkpoint.read_bytes()[:2000])
    text.write_text("not a checkpoint\n")
    for bad, why in ((empty, "truncated"), (truncated, "truncated"), (text, "not a torch checkpoint")):
        line = _error_line(_bivo_here(capsys, "fuse", "--cache", cache_path, "--checkpoint", bad, "--quiet"))
        assert str(bad) in line and why in line
    line = _error_line(_bivo("test", "--model", "driver-sensor", "--data.cache", cache_path, "--ckpt_path", truncated,
                             "--trainer.logger", "false", cwd=tmp_path))
    assert f"--ckpt_path {truncated} is truncated" in line

    bare = tmp_path / "bare.zarr"  # a "cache" with root attributes and no groups
    from bivo.data.cache.schema import SCHEMA_VERSION

    zarr.open_group(str(bare), mode="w", zarr_format=3, attributes={"schema_version": SCHEMA_VERSION,
                                                                    "complete": True})
    line = _error_line(_bivo_here(capsys, "cache", "info", bare))
    assert "not a whole bivo cache" in line and "scenes" in line


def test_9_option_errors_are_one_line_and_come_before_the_data(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    nowhere = tmp_path / "no-such-cache.zarr"  # set up only after the options pass: never reached here
    base = ("fit", "--model", "driver-sensor", "--data.cache", nowhere)
    for extra, want in ((("--model.lr", "-1"), "--model.lr must be a positive number, got -1.0"),
                        (("--data.batch_size", "-5"), "--data.batch_size must be an integer >= 1, got -5"),
                        (("--trainer.max_epochs", "abc"), "--trainer.max_epochs: Expected a int"),
                        (("--model.inference", "bad"), "inference must be mixture or argmax"),
                        (("--model.no_such_option", "1"), "'no_such_option' is not accepted")):
        line = _error_line(_bivo_here(capsys, *base, *extra))
        assert want in line and "no-such-cache" not in line, line
    assert not (tmp_path / "runs").exists()  # nothing was set up or written


def test_9_a_bad_scenario_override_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "ds"
    for pair, want in (("no_such=1", "expected NAME=VALUE with NAME one of"),
                       ("hazard_fraction=lots", "hazard_fraction takes float values like 0.3"),
                       ("ego_speed=8", "ego_speed takes tuple values like (8.0, 12.5)")):
        line = _error_line(_bivo_here(capsys, "synth", "--out", out, "--scenario", pair, "--quiet"))
        assert repr(pair) in line and want in line, line
    assert not out.exists()
    from bivo.synth.scenarios import ScenarioConfig, scenario_config

    cfg = scenario_config(["hazard_fraction=0.5", "ego-speed=9,11", "hazard_tries=3"])
    assert cfg == ScenarioConfig(hazard_fraction=0.5, ego_speed=(9.0, 11.0), hazard_tries=3)


def test_9_a_bug_still_shows_its_traceback(monkeypatch, capsys):
    from bivo.cli import cache as cache_cmd
    from bivo.cli import main as cli_main

    def bug(args):
        return 1 // 0

    monkeypatch.setattr(cache_cmd, "run", bug)
    assert cli_main.main(["cache", "info", "x"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "ZeroDivisionError" in err and "this is a bug in bivo; please report it" in err


# -------------------------------------------------------------------------------------------
# 10. an empty split, an artifact of the wrong kind


def test_10_an_empty_split_is_an_error_not_an_empty_table(cache_path, tmp_path):
    from bivo.evaluation.methods import Oracle
    from bivo.evaluation.table2 import evaluate

    # The 6-scene session cache has one val scene of nuScenes, which the official policy gives to val: no test.
    with pytest.raises(BivoError, match="the test split has no scenes"):
        evaluate(cache_path, [Oracle()], tmp_path / "plan", split="test")
    assert not (tmp_path / "plan" / "plan_results.json").exists()
    line = _error_line(_bivo("test", "--model", "driver-sensor", "--data.cache", cache_path, "--trainer.logger",
                             "false", "--trainer.enable_progress_bar", "false", cwd=tmp_path))
    assert "the test split has no samples" in line


def test_10_a_driver_sensor_artifact_in_the_generators_place_fails_when_loaded(cache_path, ds_artifact):
    from bivo.evaluation.generator_model import GeneratorOcclusionModel

    with pytest.raises(BivoError, match="holds a 'driver-sensor' model, expected one of 'generator'"):
        GeneratorOcclusionModel(ds_artifact, open_cache(cache_path).ego_grid, n_samples=4)


# -------------------------------------------------------------------------------------------
# 11. --trainer.default_root_dir


def test_11_default_root_dir_holds_the_logs_and_checkpoints(cache_path, tmp_path):
    r = _bivo("fit", "--model", "driver-sensor", "--data.cache", cache_path, "--trainer.max_epochs", "1",
              "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1", "--model.num_classes", "7",
              "--trainer.enable_progress_bar", "false", "--trainer.default_root_dir", "elsewhere/ds", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    run = tmp_path / "elsewhere" / "ds" / "version_0"
    assert sorted(p.name.split("-")[0] for p in (run / "checkpoints").glob("*.ckpt")) == ["best", "last.ckpt"]
    assert (run / "config.yaml").is_file() and ((run / "metrics.csv").is_file() or list(run.glob("events.*")))
    assert not (tmp_path / "runs").exists()


def test_an_interrupted_result_write_keeps_the_previous_file(tmp_path, monkeypatch):
    """evaluate's results (plan_results.json, elbo.json/csv) go through atomic_file: a write that
    fails half-way leaves the previous file byte for byte and no partial sibling."""
    import bivo.data.paths as paths

    target = tmp_path / "plan_results.json"
    target.write_text('{"good": 1}')
    with pytest.raises(RuntimeError), paths.atomic_file(target) as f:
        f.write('{"half": ')
        raise RuntimeError("killed")
    assert target.read_text() == '{"good": 1}'
    assert [p.name for p in tmp_path.iterdir()] == ["plan_results.json"]
    paths.write_text_atomic(target, '{"new": 2}')
    assert target.read_text() == '{"new": 2}'
    # The result writers use it (a plain write_text there would truncate first).
    import inspect

    import bivo.evaluation.elbo as eval_elbo
    import bivo.evaluation.table2 as table2
    for mod in (eval_elbo, table2):
        src = inspect.getsource(mod)
        assert ".write_text(" not in src and 'open(out / "' not in src, mod.__name__


def test_publish_dir_swaps_whole_folders_and_puts_the_old_one_back_on_failure(tmp_path, monkeypatch):
    """bivo.data.paths.publish_dir, which the cache build, bivo export and bivo fuse publish through."""
    import os

    import bivo.data.paths as paths

    out, aside = tmp_path / "out", tmp_path / "out.previous"
    old, new = tmp_path / "old", tmp_path / "new"
    old.mkdir()
    (old / "a").write_text("old")
    old.rename(out)
    new.mkdir()
    (new / "a").write_text("new")
    aside.mkdir()  # a leftover of an earlier swap is removed first
    (aside / "stale").write_text("x")
    real_replace = os.replace

    def failing(src, dst):
        if Path(src) == new:
            raise OSError("disk gone")
        return real_replace(src, dst)

    monkeypatch.setattr(paths.os, "replace", failing)
    with pytest.raises(OSError):
        paths.publish_dir(new, out, aside=aside)
    assert (out / "a").read_text() == "old" and not aside.exists() and (new / "a").exists()
    monkeypatch.setattr(paths.os, "replace", real_replace)
    paths.publish_dir(new, out, aside=aside)
    assert (out / "a").read_text() == "new" and not aside.exists() and not new.exists()
    # An `out` that is a link (e.g. to a cache elsewhere) is replaced, not followed.
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    out2 = tmp_path / "link"
    out2.symlink_to(elsewhere)
    newer = tmp_path / "newer"
    newer.mkdir()
    paths.publish_dir(newer, out2)
    assert out2.is_dir() and not out2.is_symlink() and elsewhere.is_dir()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".link")]  # the old link is gone too
