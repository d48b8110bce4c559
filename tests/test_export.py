"""`bivo export` and `bivo.plan.artifacts`: checkpoints as torch.export artifacts, loaded without Lightning."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import lightning as L
import pytest
import torch
from torch.utils.data import DataLoader

from bivo.data.cache import open_cache
from bivo.errors import BivoError
from bivo.models import export as E
from bivo.models.driver_sensor import DriverSensor
from bivo.models.fused_cache import file_sha256
from bivo.plan import artifacts as A

SMALL = {"num_classes": 7, "lstm_hidden": 8, "enc_channels": 8, "dec_hidden": 16, "past_steps": 4}


def _save_checkpoint(model: L.LightningModule, path: Path) -> Path:
    """A real Lightning checkpoint of an untrained model (no steps run)."""
    trainer = L.Trainer(max_steps=0, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=str(path.parent))
    trainer.fit(model, train_dataloaders=DataLoader([{"past": torch.zeros(4, 7)}], batch_size=1))
    trainer.save_checkpoint(path)
    return path


def _inputs(n: int, seed: int, tp: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, tp, 7, generator=g) * 5, torch.rand(n, tp, generator=g) < 0.7


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    return _save_checkpoint(DriverSensor(**SMALL), tmp_path_factory.mktemp("ckpt") / "ds.ckpt")


@pytest.fixture(scope="module")
def artifact(checkpoint, tmp_path_factory) -> Path:
    return E.export_checkpoint(checkpoint, tmp_path_factory.mktemp("art") / "ds")


def test_checkpoint_fixture_is_a_lightning_checkpoint(checkpoint):
    m = DriverSensor.load_from_checkpoint(checkpoint, weights_only=True)
    assert m.hparams.num_classes == 7


@pytest.mark.parametrize("n", [0, 1, 37])
def test_artifact_equals_the_lightning_module(checkpoint, artifact, n):
    model = DriverSensor.load_from_checkpoint(checkpoint, map_location="cpu", weights_only=True).eval()
    art = A.load_artifact(artifact, kind="driver-sensor")
    past, mask = _inputs(n, seed=n)
    with torch.no_grad():
        want = model.predict_ogm(past, mask)
    got = art(past, mask)
    assert got.shape == (n, 20, 30) and got.dtype == torch.float32
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)


def test_exports_the_checkpoints_inference_mode(tmp_path):
    """`inference` is a hyperparameter that predict_ogm branches on; the artifact follows the checkpoint's."""
    torch.manual_seed(2)
    ckpt = _save_checkpoint(DriverSensor(**SMALL, inference="argmax"), tmp_path / "argmax.ckpt")
    art = A.load_artifact(E.export_checkpoint(ckpt, tmp_path / "art"))
    model = DriverSensor.load_from_checkpoint(ckpt, map_location="cpu", weights_only=True).eval()
    past, mask = _inputs(11, seed=4)
    assert art.meta["inference"] == "argmax"
    torch.testing.assert_close(art(past, mask), model.predict_ogm(past, mask), rtol=0, atol=1e-6)
    mixture = model.net(past, mask, mixture=True)
    assert not torch.allclose(art(past, mask), mixture)  # the two modes differ, so the check above means something


def test_meta_describes_the_program(checkpoint, artifact):
    assert sorted(p.name for p in artifact.iterdir()) == ["model.json", "model.pt2"]
    assert not [p for p in artifact.parent.iterdir() if p.name.startswith(".")]  # no temp folder left
    meta = A.load_artifact(artifact).meta
    assert meta["format"] == A.ARTIFACT_FORMAT == E.ARTIFACT_FORMAT
    assert meta["artifact_version"] == E.ARTIFACT_VERSION and E.ARTIFACT_VERSION in A.SUPPORTED_VERSIONS
    assert (A.PROGRAM_FILE, A.META_FILE) == (E.PROGRAM_FILE, E.META_FILE)
    assert meta["kind"] == "driver-sensor" and meta["class_path"] == "bivo.models.driver_sensor.DriverSensor"
    assert meta["inputs"] == [{"name": "past", "shape": ["batch", 4, 7], "dtype": "float32"},
                              {"name": "past_mask", "shape": ["batch", 4], "dtype": "bool"}]
    assert meta["outputs"] == [{"name": "ogm", "shape": ["batch", 20, 30], "dtype": "float32"}]
    assert meta["batch"] == {"dim_name": "batch", "min": 0}
    assert meta["checkpoint"]["sha256"] == file_sha256(checkpoint) and len(meta["checkpoint"]["sha256"]) == 16
    assert meta["checkpoint"]["class_found_by"] == "state_dict"  # a plain Trainer records no class
    assert meta["hyperparameters"]["num_classes"] == 7 and meta["hyperparameters"]["lstm_hidden"] == 8
    # No cache given nor recorded: no geometry, but what the model itself knows.
    assert meta["cache"] is None and meta["driver_grid"] is None and meta["dt_s"] is None
    assert meta["driver_steps"] == 4 and meta["num_classes"] == 7 and meta["inference"] == "mixture"


def test_loads_with_torch_alone(checkpoint, artifact, tmp_path):
    """A fresh interpreter that cannot import lightning nor bivo.models loads and runs the artifact."""
    model = DriverSensor.load_from_checkpoint(checkpoint, map_location="cpu", weights_only=True).eval()
    past, mask = _inputs(5, seed=3)
    with torch.no_grad():
        torch.save({"past": past, "mask": mask, "want": model.predict_ogm(past, mask)}, tmp_path / "io.pt")
    script = textwrap.dedent(f"""
        import importlib.abc, sys

        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                top = name.split(".")[0]
                if top in ("lightning", "pytorch_lightning", "lightning_fabric") or name == "bivo.models" \\
                        or name.startswith("bivo.models."):
                    raise ImportError("blocked: " + name)
                return None

        sys.meta_path.insert(0, Block())
        import torch
        from bivo.plan.artifacts import load_artifact

        art = load_artifact({str(artifact)!r})
        io = torch.load({str(tmp_path / "io.pt")!r}, weights_only=True)
        assert torch.equal(art(io["past"], io["mask"]), io["want"])
        bad = [m for m in sys.modules if m.split(".")[0] == "lightning" or m.startswith("bivo.models")]
        assert not bad, bad
        print("ok")
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-3000:]


def test_moves_to_another_device(artifact):
    """Every device constant of the graph is rewritten ("meta" stands in for a GPU without one)."""
    art = A.load_artifact(artifact, device="meta")
    past, mask = _inputs(6, seed=1)
    out = art(past.to("meta"), mask.to("meta"))
    assert out.device.type == "meta" and out.shape == (6, 20, 30)
    with pytest.raises(BivoError, match="input past is on cpu, the artifact on meta"):
        art(past, mask)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_runs_on_cuda(artifact):
    cpu, gpu = A.load_artifact(artifact), A.load_artifact(artifact, device="cuda")
    past, mask = _inputs(64, seed=2)
    torch.testing.assert_close(gpu(past.cuda(), mask.cuda()).cpu(), cpu(past, mask), rtol=1e-4, atol=1e-4)


def test_loader_errors(artifact, tmp_path):
    with pytest.raises(BivoError, match="no such artifact"):
        A.load_artifact(tmp_path / "missing")
    (tmp_path / "file").write_text("x")
    with pytest.raises(BivoError, match="is a file"):
        A.load_artifact(tmp_path / "file")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BivoError, match="no model.json"):
        A.load_artifact(tmp_path / "empty")
    future = tmp_path / "future"
    shutil.copytree(artifact, future)
    meta = json.loads((future / "model.json").read_text())
    (future / "model.json").write_text(json.dumps({**meta, "artifact_version": 99}))
    with pytest.raises(BivoError, match="artifact version 99 is not supported"):
        A.load_artifact(future)
    (future / "model.json").write_text(json.dumps(meta))
    with pytest.raises(BivoError, match="holds a 'driver-sensor' model, expected 'generator'"):
        A.load_artifact(future, kind="generator")
    (future / "model.pt2").write_bytes(b"not a zip")
    with pytest.raises(BivoError, match="cannot load the exported program"):
        A.load_artifact(future)
    (future / "model.pt2").unlink()
    with pytest.raises(BivoError, match="no model.pt2"):
        A.load_artifact(future)


def test_call_checks_inputs(artifact):
    art = A.load_artifact(artifact)
    past, mask = _inputs(3, seed=0)
    with pytest.raises(BivoError, match="takes 2 inputs"):
        art(past)
    with pytest.raises(BivoError, match="past_mask must be bool"):
        art(past, mask.float())
    with pytest.raises(BivoError, match=r"past must have shape \['batch', 4, 7\]"):
        art(past[:, :3], mask)
    with pytest.raises(BivoError, match="the same for all inputs"):
        art(past, mask[:2])


def test_cli_refuses_an_existing_out_and_overwrites_on_request(checkpoint, artifact, tmp_path, capsys):
    from bivo.cli.main import main as bivo_main

    out = tmp_path / "artifacts" / "ds"
    assert bivo_main(["export", "--checkpoint", str(checkpoint), "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["out"] == str(out) and printed["kind"] == "driver-sensor"
    assert printed["outputs"] == {"ogm": ["batch", 20, 30]} and set(printed["files"]) == {"model.pt2", "model.json"}
    before = (out / "model.pt2").read_bytes()

    other = tmp_path / "other.ckpt"
    torch.manual_seed(1)
    _save_checkpoint(DriverSensor(**SMALL), other)
    capsys.readouterr()  # Lightning's own chatter while saving
    assert bivo_main(["export", "--checkpoint", str(other), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "already exists and is not empty; pass --overwrite" in err
    assert (out / "model.pt2").read_bytes() == before  # untouched

    assert bivo_main(["export", "--checkpoint", str(other), "--out", str(out), "--overwrite"]) == 0
    capsys.readouterr()
    assert json.loads((out / "model.json").read_text())["checkpoint"]["name"] == "other.ckpt"
    assert sorted(p.name for p in out.parent.iterdir()) == ["ds"]  # no temp or old folder left
    art = A.load_artifact(out)
    model = DriverSensor.load_from_checkpoint(other, map_location="cpu", weights_only=True).eval()
    past, mask = _inputs(4, seed=9)
    torch.testing.assert_close(art(past, mask), model.predict_ogm(past, mask), rtol=0, atol=1e-6)

    # --overwrite replaces an artifact, not an unrelated folder.
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("keep me")
    assert bivo_main(["export", "--checkpoint", str(other), "--out", str(tmp_path / "notes"), "--overwrite"]) == 2
    assert "not an artifact's (todo.txt)" in capsys.readouterr().err
    assert (tmp_path / "notes" / "todo.txt").read_text() == "keep me"


def test_cli_missing_checkpoint_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "bivo.cli.main", "export", "--checkpoint", str(tmp_path / "no.ckpt"),
                        "--out", str(tmp_path / "out")], capture_output=True, text=True)
    assert r.returncode != 0
    assert r.stderr.strip() == f"bivo export: error: --checkpoint {tmp_path / 'no.ckpt'} does not exist"
    assert not (tmp_path / "out").exists()


def test_failed_export_leaves_the_old_artifact(checkpoint, artifact, tmp_path, monkeypatch):
    out = tmp_path / "ds"
    shutil.copytree(artifact, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch.export, "save", broken)
    with pytest.raises(OSError):
        E.export_checkpoint(checkpoint, out, overwrite=True)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_checkpoints_that_cannot_be_exported(checkpoint, tmp_path):
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"definitely not a checkpoint")
    with pytest.raises(BivoError, match="junk.ckpt is not a torch checkpoint"):
        E.export_checkpoint(junk, tmp_path / "a")
    ck = torch.load(checkpoint, map_location="cpu", weights_only=True)
    foreign = tmp_path / "foreign.ckpt"
    torch.save({**ck, "hyper_parameters": {**ck["hyper_parameters"], "_class_path": "somewhere.Else"}}, foreign)
    with pytest.raises(BivoError, match="holds a somewhere.Else .* which bivo cannot export"):
        E.export_checkpoint(foreign, tmp_path / "b")
    nomatch = tmp_path / "nomatch.ckpt"
    torch.save({**ck, "state_dict": {"w": torch.zeros(2)}}, nomatch)
    with pytest.raises(BivoError, match="records no model class and none of the exportable kinds"):
        E.export_checkpoint(nomatch, tmp_path / "c")
    assert not any((tmp_path / n).exists() for n in "abc")


def test_model_and_cache_must_agree():
    m = DriverSensor(**SMALL).eval()
    cache = {"driver_steps": 6, "driver_grid": {"shape": [20, 30]}, "state_fields": list("xyzabcd")}
    with pytest.raises(BivoError, match="reads 4 input steps, the cache's drivers/past has 6"):
        E._prepare_driver_sensor(m, cache)
    with pytest.raises(BivoError, match=r"predicts a \[20, 30\] grid, the cache's driver_grid is \[10, 30\]"):
        E._prepare_driver_sensor(m, {**cache, "driver_steps": 4, "driver_grid": {"shape": [10, 30]}})


def test_registry_refuses_duplicates():
    with pytest.raises(ValueError, match="already registered"):
        E.register(E.ModelKind("driver-sensor", "x.Y", E._prepare_driver_sensor))
    assert list(E.KINDS) == ["driver-sensor", "generator", "traj-cvae", "simple-cvae"]


def test_a_bivo_fit_checkpoint_with_its_cache(cache_path, tmp_path):
    """End to end: LightningCLI's checkpoint names its class; its DataModule names the cache."""
    r = subprocess.run([sys.executable, "-m", "bivo.cli.main", "fit", "--model", "driver-sensor", "--data.cache",
                        str(cache_path), "--trainer.max_steps", "2", "--trainer.limit_val_batches", "0",
                        "--model.num_classes", "5", "--trainer.enable_progress_bar", "false"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    ckpt = next((tmp_path / "runs" / "driver-sensor").glob("version_*/checkpoints/last.ckpt"))  # no validation: no best
    out = E.export_checkpoint(ckpt, tmp_path / "art")
    meta = json.loads((out / "model.json").read_text())
    attrs = open_cache(cache_path).attrs
    assert meta["checkpoint"]["class_found_by"] == "hyper_parameters._class_path"
    assert meta["cache"]["source"] == "checkpoint datamodule" and meta["cache"]["config_hash"] == attrs["config_hash"]
    for k in E.GEOMETRY_KEYS:
        assert meta[k] == attrs[k], k
    assert "_class_path" not in meta["hyperparameters"] and meta["hyperparameters"]["num_classes"] == 5
    c = open_cache(cache_path)
    past = torch.from_numpy(c.drivers["past"][:50])
    mask = torch.from_numpy(c.drivers["past_mask"][:50])
    model = DriverSensor.load_from_checkpoint(ckpt, map_location="cpu", weights_only=True).eval()
    torch.testing.assert_close(A.load_artifact(out)(past, mask), model.predict_ogm(past, mask), rtol=0, atol=1e-6)

    # Without `_class_path` the run's config.yaml names the class; an explicit cache wins.
    ck = torch.load(ckpt, map_location="cpu", weights_only=True)
    hp = {k: v for k, v in ck["hyper_parameters"].items() if k not in ("_class_path", "_instantiator")}
    bare = ckpt.with_name("bare.ckpt")
    torch.save({**ck, "hyper_parameters": hp}, bare)
    meta = json.loads((E.export_checkpoint(bare, tmp_path / "art2", cache=cache_path) / "model.json").read_text())
    assert meta["checkpoint"]["class_found_by"] == "config.yaml" and meta["cache"]["source"] == "argument"


def _straightforward_samples(net, road: torch.Tensor, cond: torch.Tensor, u: torch.Tensor):
    """`GeneratorSampler` written out directly, for comparison: the start drawn by counting CDF
    entries at or below u_0 (not searchsorted), feature maps read by indexing, and the code prior
    and decoder evaluated on every sample's row. Returns (traj [B, N, 11, 2], log_prob, cls)."""
    from torch.nn import functional as F

    g, (h, w) = net.grid, net.grid.shape
    c, maps, logits = net.features(road, cond)
    log_start = F.log_softmax(logits, -1)
    cdf = torch.cumsum(log_start.exp(), -1)
    idx = (cdf[:, None, :] <= (u[..., 0] * cdf[:, -1:])[..., None]).sum(-1).clamp(max=logits.shape[-1] - 1)
    cls, cell = idx // (h * w), idx % (h * w)
    row, col = cell // w, cell % w
    start = torch.stack([g.x_min + (col.float() + u[..., 1]) * g.resolution_m,
                         g.y_max - (row.float() + u[..., 2]) * g.resolution_m], -1)
    b = torch.arange(len(road))[:, None]
    hs = torch.cat([maps[0][b, :, row // 2, col // 2], maps[1][b, :, row // 4, col // 4]], -1)
    local = torch.cat([hs, start / 20.0, F.one_hot(cls, net.classes).float()], -1)
    log_code = F.log_softmax(net.prior(local, c), -1)
    cdf_k = torch.cumsum(log_code.exp(), -1)
    k = (cdf_k <= u[..., 3:4] * cdf_k[..., -1:]).sum(-1).clamp(max=log_code.shape[-1] - 1)
    mu, _ = net.decode(net.codebook[k], local, c, start)
    log_prob = log_start.gather(1, idx) + log_code.gather(2, k[..., None])[..., 0]
    return mu, log_prob, cls


def test_exported_sampler_is_bit_identical_to_a_straightforward_evaluation(generator_artifacts,
                                                                           stand_in_fused_path, tmp_path):
    """The exported BiVO sampler (`bivo export`) on frames of the fixture cache, 1000 samples each
    from fixed seeds, equals (torch.equal) the sampler written out directly: the bar for any speed
    work on it (docs/models.md, "Sampling speed"), which must leave Tables I and II unchanged."""
    import zarr

    from bivo.evaluation.generator_model import generator_grids
    from bivo.models.generator import TrajectoryGenerator

    ckpt = torch.load(generator_artifacts.parent / "generator.ckpt", map_location="cpu", weights_only=False)
    for name, p in ckpt["state_dict"].items():  # a start head that reads the map (the untrained one is uniform)
        if name.startswith("net.start."):
            p.copy_(torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())) * 0.05)
    torch.save(ckpt, tmp_path / "generator.ckpt")
    model = TrajectoryGenerator.load_from_checkpoint(tmp_path / "generator.ckpt", map_location="cpu").eval()
    art = A.load_artifact(E.export_checkpoint(tmp_path / "generator.ckpt", tmp_path / "generator",
                                              cache=stand_in_fused_path))
    root = zarr.open_group(str(stand_in_fused_path), mode="r")
    n_frames = root["frames/road"].shape[0]
    for seed, frames in enumerate(([0], [n_frames // 2, n_frames - 1])):
        fb = {"road": torch.from_numpy(root["frames/road"][frames]),
              "obs_ogm": torch.from_numpy(root["frames/obs_ogm"][frames]),
              "fused": torch.from_numpy(root["fused/ego_ogm"][frames])}
        grids = generator_grids(fb, "fused")
        u = torch.rand(len(frames), 1000, 4, generator=torch.Generator().manual_seed(seed))
        with torch.no_grad():
            want = _straightforward_samples(model.net, grids["road"], grids["cond"], u)
            eager = model.sampler()(grids["road"], grids["cond"], u)
        got = art(grids["road"], grids["cond"], u)
        assert len(torch.unique(want[2])) > 1  # more than one class drawn
        for name, w_, e_, g_ in zip(("traj", "log_prob", "cls"), want, eager, got):
            assert torch.equal(e_, w_), f"{name}: the LightningModule's sampler differs from the straightforward one"
            assert torch.equal(g_, w_), f"{name}: the artifact differs from the straightforward sampler"
