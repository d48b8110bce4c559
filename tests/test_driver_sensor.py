"""The DriverSensor's loss, its training through `bivo fit`, `bivo fuse` and the evaluation."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

from bivo.data.cache import open_cache
from bivo.evaluation import ogm_metrics as M
from bivo.models.driver_sensor import DriverSensor


def _batch(n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"past": torch.randn(n, 5, 7, generator=g), "past_mask": torch.ones(n, 5, dtype=torch.bool),
            "gt_ogm": (torch.rand(n, 20, 30, generator=g) < 0.2).float()}


def test_loss_terms_match_an_independent_computation():
    torch.manual_seed(0)
    m = DriverSensor(num_classes=7, lstm_hidden=8, enc_channels=8, dec_hidden=16, mi_weight=1.3, entropy_weight=2.0)
    b = _batch()
    beta = 0.25
    out = m.losses(b, beta)
    net = m.net
    feats = net.past_features(b["past"], b["past_mask"])
    p = torch.softmax(net.prior_head(feats), 1)
    q = torch.softmax(net.posterior_logits(feats, b["gt_ogm"]), 1)
    rec = kl = 0.0
    for i in range(16):  # per sample, per class, by the textbook formulas
        for k in range(7):
            logits = net.decode_logits(torch.eye(7)[k:k + 1])[0]
            prob = torch.sigmoid(logits)
            t = b["gt_ogm"][i]
            nll = -(t * torch.log(prob) + (1 - t) * torch.log(1 - prob)).sum()
            rec = rec + q[i, k] * nll / 16
            kl = kl + q[i, k] * (torch.log(q[i, k]) - torch.log(p[i, k])) / 16
    qbar = q.mean(0)
    h_batch = -(qbar * qbar.log()).sum()
    mi = h_batch - (-(q * q.log()).sum(1)).mean()
    assert out["rec"].item() == pytest.approx(rec.item(), rel=1e-4)
    assert out["kl"].item() == pytest.approx(kl.item(), rel=1e-4, abs=1e-6)
    assert out["mi"].item() == pytest.approx(mi.item(), rel=1e-4, abs=1e-6)
    expect = rec + beta * kl - 1.3 * mi - 2.0 * (1 - beta) * h_batch
    assert out["loss"].item() == pytest.approx(expect.item(), rel=1e-4)


def test_prediction_is_the_prior_mixture_or_argmax():
    torch.manual_seed(1)
    b = _batch(6)
    m = DriverSensor(num_classes=5, lstm_hidden=8, enc_channels=8, dec_hidden=16, inference="argmax").eval()
    p = torch.softmax(m.net.prior_logits(b["past"], b["past_mask"]), 1)
    dec = torch.sigmoid(m.net.decode_all())
    torch.testing.assert_close(m.predict_ogm(b["past"], b["past_mask"]), dec[p.argmax(1)])
    m.hparams.inference = "mixture"
    expect = sum(p[:, k, None, None] * dec[k] for k in range(5))
    torch.testing.assert_close(m.predict_ogm(b["past"], b["past_mask"]), expect)


def test_learns_a_planted_cue():
    """Braking (negative ax in the past) <-> a car right ahead: the model must tell them apart."""
    torch.manual_seed(0)
    n = 256
    brake = torch.rand(n) < 0.5
    past = torch.zeros(n, 5, 7)
    past[:, :, 3] = 8.0
    past[:, :, 5] = torch.where(brake, -3.0, 0.0)[:, None]
    ogm = torch.zeros(n, 20, 30)
    ogm[brake, 9:11, 2:7] = 1.0
    mask = torch.ones(n, 5, dtype=torch.bool)
    m = DriverSensor(num_classes=4, lstm_hidden=8, enc_channels=8, dec_hidden=32)  # default loss weights
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    steps = 200
    for it in range(steps):
        opt.zero_grad()
        m.losses({"past": past, "past_mask": mask, "gt_ogm": ogm}, min(1.0, it / (steps / 2)))["loss"].backward()
        opt.step()
    with torch.no_grad():
        pred = m.eval().predict_ogm(past, mask)
    assert pred[brake, 9:11, 2:7].mean() > 0.3 > 0.1 > pred[~brake, 9:11, 2:7].mean()


def test_metrics_by_hand():
    truth = np.array([[1, 0], [0, 0]], np.float32)
    p = np.array([[0.7, 0.5], [0.1, 0.3]], np.float32)
    mask = np.ones((2, 2), bool)
    assert M.accuracy(p, truth, mask) == pytest.approx(0.75)  # 0.5 is undecided: wrong
    assert M.mse(p, truth, mask) == pytest.approx((0.09 + 0.25 + 0.01 + 0.09) / 4)
    # psi: same occupied cell (0); free: the truly free (0, 1) is 1 m from the predicted free cells (1/3)
    assert M.image_similarity(p, truth, mask) == pytest.approx(1 / 3)
    p2 = np.array([[0.1, 0.9], [0.1, 0.1]], np.float32)
    assert M.image_similarity(p2, truth, mask) == pytest.approx(2.0 + 2 / 3)  # occupied 1 m each way
    # reliability: 0.1 and 0.3 free, 0.5 free, 0.7 occupied; bins [0, 0.2), [0.2, 0.6), [0.6, 1]
    bins = M.reliability(p, truth, mask, edges=(0.0, 0.2, 0.6, 1.0))
    assert [b["cells"] for b in bins] == [1, 2, 1]
    assert [b["rate"] for b in bins] == [0.0, 0.0, 1.0]
    assert [b["mean_p"] for b in bins] == pytest.approx([0.1, 0.4, 0.7])
    one = M.reliability(np.ones((2, 2), np.float32), truth, mask, edges=(0.0, 0.5, 1.0))
    assert one[1]["cells"] == 4 and one[1]["rate"] == 0.25 and one[0]["cells"] == 0  # P = 1 in the last bin


def _bivo(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "bivo.cli.main", *args], capture_output=True, text=True, cwd=cwd)


@pytest.fixture(scope="module")
def checkpoint(cache_path, tmp_path_factory):
    """A DriverSensor trained for one short epoch through the command line."""
    work = tmp_path_factory.mktemp("fit")
    r = _bivo("fit", "--model", "driver-sensor", "--data.cache", str(cache_path), "--trainer.max_epochs", "1",
              "--trainer.limit_train_batches", "3", "--trainer.limit_val_batches", "1", "--model.num_classes", "10",
              "--trainer.enable_progress_bar", "false", cwd=work)
    assert r.returncode == 0, r.stderr[-3000:]
    ckpts = list((work / "runs" / "driver-sensor").glob("version_*/checkpoints/best-*.ckpt"))  # and last.ckpt
    assert len(ckpts) == 1 and (ckpts[0].parent / "last.ckpt").is_file()
    assert (ckpts[0].parent.parent / "metrics.csv").exists() or list(ckpts[0].parent.parent.glob("events.*"))
    return ckpts[0]


def test_cli_print_config_and_bad_model(cache_path, tmp_path):
    r = _bivo("fit", "--model", "driver-sensor", "--data.cache", str(cache_path), "--print_config", cwd=tmp_path)
    assert r.returncode == 0 and "DriverSensorDataModule" in r.stdout and "num_classes: 100" in r.stdout
    r = _bivo("fit", "--model", "no-such-model", "--data.cache", str(cache_path), cwd=tmp_path)
    assert r.returncode != 0 and "unknown --model" in r.stderr and "Traceback" not in r.stderr


def test_fuse_writes_resumes_and_guards(cache_path, checkpoint, tmp_path, monkeypatch):
    from bivo.models import fused_cache

    work = tmp_path / "c.zarr"
    shutil.copytree(cache_path, work)
    # An interrupted run: the second block fails.
    calls = {"n": 0}
    real = fused_cache.fuse

    def failing(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(fused_cache, "fuse", failing)
    with pytest.raises(KeyboardInterrupt):
        fused_cache.fuse_cache(work, checkpoint, progress=False)
    assert open_cache(work).fused is None  # nothing published
    done = zarr.open_group(str(work / "fused_partial"), mode="r")["block_done"][:]
    assert done.sum() == 1
    monkeypatch.setattr(fused_cache, "fuse", real)
    attrs = fused_cache.fuse_cache(work, checkpoint, progress=False)
    assert attrs["complete"] and attrs["checkpoint_sha256"] == fused_cache.file_sha256(checkpoint)
    c = open_cache(work)
    _check_rates(c, checkpoint, attrs)
    fused = c.fused["ego_ogm"][:]
    obs = c.frames["obs_ogm"][:]
    assert fused.shape == obs.shape and np.all(fused[obs == 0] == 0) and np.all(fused[obs == 1] == 1)
    occl = fused[obs == 2]
    assert (occl != 0.5).mean() > 0.01 and np.all((occl >= 0) & (occl <= 1))
    # An uninterrupted run gives the same map.
    fresh = tmp_path / "d.zarr"
    shutil.copytree(cache_path, fresh)
    fused_cache.fuse_cache(fresh, checkpoint, progress=False)
    np.testing.assert_array_equal(open_cache(fresh).fused["ego_ogm"][:], fused)
    # Another checkpoint needs --overwrite; the good output stays.
    other = tmp_path / "other.ckpt"
    ck = torch.load(checkpoint, map_location="cpu", weights_only=True)
    ck["state_dict"] = {k: v + 0.01 if v.is_floating_point() else v for k, v in ck["state_dict"].items()}
    torch.save(ck, other)
    r = _bivo("fuse", "--cache", str(work), "--checkpoint", str(other))
    assert r.returncode != 0 and "--overwrite" in r.stderr and "Traceback" not in r.stderr
    np.testing.assert_array_equal(open_cache(work).fused["ego_ogm"][:], fused)
    # Rates given on the command line are used as given (another cache's fusion), not estimated.
    r = _bivo("fuse", "--cache", str(work), "--checkpoint", str(other), "--cell-rate", "1.5")
    assert r.returncode == 2 and "--cell-rate must be in (0, 1)" in r.stderr and "Traceback" not in r.stderr
    r = _bivo("fuse", "--cache", str(work), "--checkpoint", str(other), "--overwrite", "--quiet",
              "--driver-rate", "0.07", "--cell-rate", "0.05")
    assert r.returncode == 0, r.stderr
    given = open_cache(work).fused.attrs
    assert given["checkpoint_name"] == "other.ckpt"  # --overwrite replaced the first checkpoint's map
    assert given["fusion"]["driver_rate"] == given["fusion_requested"]["driver_rate"] == 0.07
    assert given["fusion"]["cell_rate"] == 0.05 and given["complete"]
    # bivo cache verify still passes with the fused group in place.
    r = _bivo("cache", "verify", str(work))
    assert r.returncode == 0, r.stdout + r.stderr


def _check_rates(c, checkpoint, attrs) -> None:
    """The fusion rates bivo fuse estimated, recomputed independently (per frame, dense masses)."""
    from bivo.data.splits import split_scenes
    from bivo.models.fused_cache import load_driver_sensor
    from bivo.models.fusion import FusionConfig, driver_masses_in_ego

    f = attrs["fusion"]
    assert f["mode"] == "relative" and attrs["fusion_requested"]["driver_rate"] is None
    train = split_scenes(c.scene_splits)["train"]
    rows = np.flatnonzero(np.isin(c.frames["scene"][:][c.drivers["frame"][:]], train))
    model = load_driver_sensor(checkpoint)
    with torch.no_grad():
        pred = model.predict_ogm(torch.from_numpy(c.drivers["past"][:][rows]),
                                 torch.from_numpy(c.drivers["past_mask"][:][rows]))
    assert f["driver_rate"] == pytest.approx(float(pred.double().mean()), rel=1e-6)
    fs, fe = c.scenes["frame_start"][:], c.scenes["frame_stop"][:]
    ds, de = c.frames["driver_start"][:], c.frames["driver_stop"][:]
    occ = n = 0
    for fr in (f for sc in train for f in range(fs[sc], fe[sc])):
        if de[fr] == ds[fr]:
            continue
        poses = torch.from_numpy(c.drivers["pose_in_ego"][ds[fr]:de[fr]].astype(np.float64))
        _, _, m_om = driver_masses_in_ego(torch.full((len(poses), 20, 30), 0.5, dtype=torch.float64), poses,
                                          c.ego_grid, c.driver_grid, FusionConfig(mode="absolute"))
        cells = (m_om < 1).any(0).numpy() & (c.frames["obs_ogm"][fr] == 2)
        occ += int(c.frames["gt_ogm"][fr][cells].sum())
        n += int(cells.sum())
    assert n > 1000 and f["cell_rate"] == pytest.approx(occ / n, rel=1e-9)


def test_evaluate_driver_sensor_writes_table_and_figure(cache_path, checkpoint, tmp_path):
    from bivo.evaluation.driver_sensor import REGIONS
    from bivo.models.fused_cache import fuse_cache

    work = tmp_path / "c.zarr"
    shutil.copytree(cache_path, work)
    fuse_cache(work, checkpoint, progress=False)
    r = _bivo("evaluate", "driver-sensor", "--cache", str(work), "--out", str(tmp_path / "ev"), "--split", "val")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "ev" / "driver_sensor.json").read_text())
    m = res["metrics"]
    assert set(m) == {f"{r}/{n}" for r in REGIONS for n in ("fused", "base rate", "raw observation")}
    assert m["occluded/raw observation"]["mse"] == pytest.approx(0.25)
    assert m["occluded/raw observation"]["accuracy"] == 0.0
    # The base rate's MSE is the variance of a Bernoulli at that rate, pooled over the test cells.
    rate = res["occupancy_rate"]["occluded"]
    b = res["base_rate"]
    assert m["occluded/base rate"]["mse"] == pytest.approx(rate * (1 - b) ** 2 + (1 - rate) * b ** 2, rel=1e-4)
    # Near drivers, the base rate is that region's own training rate (the fusion's cell prior).
    rate, b = res["occupancy_rate"]["near drivers"], res["base_rates"]["near drivers"]
    # (not the occluded cells' overall rate: which is larger depends on the data)
    assert b == pytest.approx(res["fusion"]["cell_rate"], rel=1e-9) and b != res["base_rate"]
    assert m["near drivers/base rate"]["mse"] == pytest.approx(rate * (1 - b) ** 2 + (1 - rate) * b ** 2, rel=1e-4)
    assert (tmp_path / "ev" / "driver_sensor.png").stat().st_size > 10_000
    assert (tmp_path / "ev" / "driver_sensor_reliability.png").stat().st_size > 10_000
    assert "fused" in r.stdout and math.isfinite(m["near drivers/fused"]["mse"])
    # The reliability bins partition the near-driver cells, and their occupied cells add up to the rate.
    bins = res["reliability"]["near drivers"]
    cells = res["cells"]["near drivers"]
    assert sum(b["cells"] for b in bins) == cells
    occupied = sum(b["rate"] * b["cells"] for b in bins if b["cells"])
    assert occupied == pytest.approx(res["occupancy_rate"]["near drivers"] * cells, rel=1e-6)
    assert "reliability" in r.stdout


def test_evaluate_without_fuse_is_one_line(cache_path, tmp_path):
    r = _bivo("evaluate", "driver-sensor", "--cache", str(cache_path), "--out", str(tmp_path))
    assert r.returncode != 0 and "bivo fuse" in r.stderr and "Traceback" not in r.stderr
    assert not Path(tmp_path / "driver_sensor.json").exists()
