"""The occluded-trajectory generators: the bound, the sampler, the filters, export, Table I."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from bivo.data.grid import ego_grid
from bivo.data.trajectories import VEHICLE_LIMITS, feasible, sample, starts_occluded
from bivo.models.generator import VARIANTS, TrajectoryGenerator


def _batch(b=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"traj": torch.cumsum(torch.randn(b, 11, 2, generator=g), 1) + 10.0,
            "road": (torch.rand(b, 8, 80, 80, generator=g) < 0.3).float(),
            "cond": torch.rand(b, 1, 80, 80, generator=g)}


@pytest.mark.parametrize("likelihood,motion_map", [("laplace", "full"), ("gaussian", "full"), ("laplace", "observed")])
def test_neg_elbo_is_start_cell_plus_class_plus_motion_nll_plus_the_code_prior(likelihood, motion_map):
    torch.manual_seed(0)
    m = TrajectoryGenerator("fused", codes=8, code_dim=4, hidden=32, feat=32, motion_likelihood=likelihood,
                            motion_map=motion_map).eval()
    net = m.net
    with torch.no_grad():  # the start head starts uniform (zeros): give it weights to check
        for conv in (net.start.start_local, *net.start.start_maps):
            conv.weight.normal_(0.0, 0.05)
            conv.bias.normal_(0.0, 0.05)
    b = _batch()
    b["cond"][:, :, :40] = (b["cond"][:, :, :40] > 0.5).float()  # the top half seen by the ego (0 or 1)
    b["cls"] = torch.tensor([0, 1, 2, 0, 2])  # vehicle, cyclist, pedestrian, ...
    terms = m.losses(b)
    got = terms["per_sample"]
    g = ego_grid()
    x_all = b["traj"]

    def channels(cond):
        unknown = ((cond > 0) & (cond < 1)).float()
        covered = unknown * (cond != 0.5).float()
        log_odds = unknown * torch.log(cond.clamp(1e-3, 1 - 1e-3) / (1 - cond.clamp(1e-3, 1 - 1e-3)))
        return torch.cat([cond, unknown, covered, log_odds], 1)

    for i in range(len(got)):
        road, cond = b["road"][i:i + 1], b["cond"][i:i + 1]
        # "where" reads the whole map; "how" the whole map too ("full") or only what the ego itself
        # sees, unknown cells as 0.5 ("observed").
        inp = torch.cat([road, channels(cond)], 1)
        seen = torch.where((cond > 0) & (cond < 1), torch.full_like(cond, 0.5), cond)
        inp_how = inp if motion_map == "full" else torch.cat([road, channels(seen)], 1)
        f1 = torch.relu(net.context.down[0](inp_how))
        f2 = torch.relu(net.context.down[1](f1))
        c, _ = net.context(inp_how)
        w1 = torch.relu(net.start.down[0](inp))
        w2 = torch.relu(net.start.down[1](w1))
        x = x_all[i]
        # The start cell by hand: row from the top (y_max), column from the left (x_min), 1 m cells.
        row, col = int((g.y_max - x[0, 1].item()) // 1.0), int((x[0, 0].item() - g.x_min) // 1.0)
        # One logit map per class (vehicle, cyclist, pedestrian): a softmax over (class, cell) jointly.
        logit_map = (net.start.start_local(inp)[0]
                     + net.start.start_maps[0](w1)[0].repeat_interleave(2, 1).repeat_interleave(2, 2)
                     + net.start.start_maps[1](w2)[0].repeat_interleave(4, 1).repeat_interleave(4, 2))
        log_joint = torch.log_softmax(30.0 * logit_map.flatten(), 0).view(3, 6400)
        y = int(b["cls"][i])
        log_cell = torch.logsumexp(log_joint[:, row * 80 + col], 0)
        log_class = log_joint[y, row * 80 + col] - log_cell
        assert terms["per_sample_start"][i].item() == pytest.approx(-log_cell.item(), rel=1e-5)
        assert terms["per_sample_class"][i].item() == pytest.approx(-log_class.item(), rel=1e-5, abs=1e-6)
        hs = torch.cat([f1[0, :, row // 2, col // 2], f2[0, :, row // 4, col // 4]])
        onehot = torch.eye(3)[y]
        local = torch.cat([hs, x[0] / 20.0, onehot])
        # First layers over the plain concatenation [local parts, c].
        z_e = net.encoder.rest(torch.relu(torch.cat([x.flatten() / 20.0, hs, onehot]) @ net.encoder.local.weight.T
                                          + net.encoder.local.bias + c[0] @ net.encoder.context.weight.T))
        k = int(((z_e - net.codebook) ** 2).sum(1).argmin())
        out = net.decoder.rest(torch.relu(torch.cat([net.codebook[k], local]) @ net.decoder.local.weight.T
                                          + net.decoder.local.bias + c[0] @ net.decoder.context.weight.T))
        out = out.view(10, 2, 2)
        steps = torch.tanh(0.1 * out[..., 0]) * 7.0
        sigma = out[..., 1].clamp(math.log(0.2), math.log(20.0)).exp()
        dx = x[1:] - x[:-1]
        if likelihood == "laplace":
            nll = ((dx - steps).abs() / sigma + torch.log(2 * sigma)).sum()
        else:
            nll = (((dx - steps) ** 2) / (2 * sigma**2) + torch.log(sigma * math.sqrt(2 * math.pi))).sum()
        logits = net.prior.rest(torch.relu(local @ net.prior.local.weight.T + net.prior.local.bias
                                           + c[0] @ net.prior.context.weight.T))
        log_prior = torch.log_softmax(logits, -1)[k]
        assert got[i].item() == pytest.approx((-log_cell - log_class + nll - log_prior).item(), rel=1e-5)


def test_sampler_draws_start_cells_from_the_start_distribution():
    torch.manual_seed(0)
    m = TrajectoryGenerator("obs", codes=4, hidden=16, feat=16).eval()
    with torch.no_grad():
        for conv in (m.net.start.start_local, *m.net.start.start_maps):
            conv.weight.zero_()
            conv.bias.zero_()
    b = _batch(1)
    g = ego_grid()
    # Zero weights: uniform over the 3 classes x 6400 cells (class-major). u_0 = (j + 0.5) / 19200 must
    # pick class j // 6400 and cell j % 6400, at offset u_1, u_2.
    j = torch.tensor([0, 6400 + 81, 3 * 6400 - 1])
    u = torch.stack([(j + 0.5) / 19200, torch.tensor([0.5, 0.25, 0.0]), torch.tensor([0.5, 0.75, 0.0]),
                     torch.full((3,), 0.3)], -1)[None]
    with torch.no_grad():
        traj, log_prob, cls = m.sampler()(b["road"], b["cond"], u)
    assert cls[0].tolist() == [0, 1, 2]
    rows, cols = (j % 6400) // 80, (j % 6400) % 80
    want_x = g.x_min + (cols + u[0, :, 1]) * g.resolution_m
    want_y = g.y_max - (rows + u[0, :, 2]) * g.resolution_m
    torch.testing.assert_close(traj[0, :, 0, 0], want_x.float())
    torch.testing.assert_close(traj[0, :, 0, 1], want_y.float())
    assert (log_prob[0] <= -math.log(19200) + 1e-4).all()


def test_simple_cvae_ignores_the_map_and_the_others_do_not():
    torch.manual_seed(0)
    b = _batch()
    b["cond"] = (b["cond"] > 0.5).float()  # seen cells (0 or 1): the motion reads them too
    b2 = dict(b, cond=(torch.rand_like(b["cond"]) > 0.5).float())
    s = TrajectoryGenerator("none", hidden=32, feat=32).eval()
    torch.testing.assert_close(s.neg_elbo(b), s.neg_elbo(b2))
    t = TrajectoryGenerator("obs", hidden=32, feat=32).eval()
    assert not torch.allclose(t.neg_elbo(b), t.neg_elbo(b2))


def test_the_drivers_evidence_reaches_the_start_and_not_the_motion():
    torch.manual_seed(0)
    b = _batch()
    b["cond"][:, :, :40] = (b["cond"][:, :, :40] > 0.5).float()  # seen cells: 0 or 1; the rest unknown
    for motion_map in ("observed", "full"):
        m = TrajectoryGenerator("fused", hidden=32, feat=32, motion_map=motion_map).eval()
        with torch.no_grad():
            for conv in (m.net.start.start_local, *m.net.start.start_maps):
                conv.weight.normal_(0.0, 0.05)
        cond = b["cond"].clone().requires_grad_(True)
        out = m.losses(dict(b, cond=cond))
        unknown = (b["cond"] > 0) & (b["cond"] < 1)
        g_start, = torch.autograd.grad(out["start_nll"], cond, retain_graph=True)
        g_how, = torch.autograd.grad(out["motion_nll"] + out["prior_nll"], cond)
        assert g_start[unknown].abs().max() > 0
        if motion_map == "observed":
            assert torch.count_nonzero(g_how[unknown]) == 0  # fused values in unknown cells: "where" only
        else:
            assert g_how[unknown].abs().max() > 0


def test_bivo_and_the_trajectory_cvae_learn_the_same_motion_from_the_same_seed():
    """With `motion_map="observed"`: M_ego and M_obs differ only in unknown cells, which then reach
    only the start head; with the same seed and batches, the two models' "how" levels stay bit for
    bit equal through training."""
    batches = []
    for s in range(4):
        b = _batch(16, seed=s)
        seen = b["cond"] < 0.7
        b["cond"] = torch.where(seen, (b["cond"] > 0.35).float(), b["cond"])  # M_ego: fused values in unknown cells
        b["obs"] = torch.where(seen, b["cond"], torch.full_like(b["cond"], 0.5))  # M_obs: 0.5 there
        batches.append(b)
    models = {}
    for conditioning, key in (("fused", "cond"), ("obs", "obs")):
        torch.manual_seed(0)
        # The option; the default "full" reads M_ego in the motion level too.
        m = TrajectoryGenerator(conditioning, codes=8, hidden=32, feat=32, motion_map="observed")
        opt = torch.optim.Adam(m.parameters(), lr=1e-3)
        for b in batches * 3:
            opt.zero_grad()
            m.losses(dict(b, cond=b[key]))["loss"].backward()
            opt.step()
        models[key] = m
    bivo, traj = (dict(models[k].net.named_parameters()) for k in ("cond", "obs"))
    how = [n for n in bivo if not n.startswith("start.")]
    assert how and all(torch.equal(bivo[n], traj[n]) for n in how)
    assert not torch.equal(bivo["start.start_local.weight"], traj["start.start_local.weight"])


def test_training_lowers_the_bound():
    torch.manual_seed(0)
    m = TrajectoryGenerator("fused", codes=8, hidden=64, feat=32)
    b = _batch(64)
    # Two kinds of agent: each starts in its own cell and drives at its own constant velocity.
    kind = torch.arange(64) % 2
    start = torch.where(kind[:, None] == 0, torch.tensor([10.5, 5.5]), torch.tensor([30.5, -10.5]))
    vel = torch.where(kind[:, None] == 0, torch.tensor([2.5, 0.0]), torch.tensor([0.0, 1.5]))
    b["traj"] = start[:, None] + torch.arange(11.0)[None, :, None] * vel[:, None]
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    before = m.neg_elbo(b).mean().item()
    for _ in range(60):
        opt.zero_grad()
        m.losses(b)["loss"].backward()
        opt.step()
    assert m.neg_elbo(b).mean().item() < before - 10


def test_filters_drop_starts_in_seen_cells_and_impossible_motion():
    g = ego_grid()
    c2f = torch.tensor(g.cell_to_frame(), dtype=torch.float32)
    traj = torch.zeros(1, 3, 11, 2)
    traj[0, :, :, 0] = torch.arange(11) * 0.5 * 10.0  # 10 m/s straight ahead
    traj[0, 1, :, 0] += 30.0  # starts 30 m ahead
    traj[0, 2, :, 0] = torch.arange(11) * 0.5 * 40.0  # 40 m/s: too fast
    obs = torch.zeros(1, 80, 80, dtype=torch.long)
    r, c, _ = g.points_to_cells(np.array([[30.0, 0.0]]))
    obs[0, r[0], c[0]] = 2  # only the cell at (30, 0) is occluded
    occ = starts_occluded(traj, obs, c2f)
    assert occ.tolist() == [[False, True, False]]
    ok = feasible(traj, VEHICLE_LIMITS)
    assert ok.tolist() == [[True, True, False]]
    obs_p = torch.where(obs == 2, 0.5, obs.float())  # probabilities {0, 1, 0.5} work too
    assert starts_occluded(traj, obs_p, c2f).tolist() == [[False, True, False]]


def test_each_sample_is_held_to_its_own_class_limits():
    from bivo.data.trajectories import ROAD_USER_CLASSES, accept, class_codes, road_user_categories

    g = ego_grid()
    c2f = torch.tensor(g.cell_to_frame(), dtype=torch.float32)
    traj = torch.zeros(1, 3, 11, 2)
    traj[0, :, :, 0] = 10.0 + torch.arange(11) * 0.5 * 5.0  # 5 m/s: a car's or a cyclist's, not a pedestrian's
    obs = torch.full((1, 80, 80), 2)
    cls = torch.tensor([[0, 1, 2]])  # vehicle, cyclist, pedestrian
    ok, prob, _ = accept(traj, obs, c2f, cls=cls)
    assert ok.tolist() == [[True, True, False]] and prob[0, :2].tolist() == [0.5, 0.5]
    assert ROAD_USER_CLASSES == ("vehicle", "cyclist", "pedestrian")
    names = ["human.pedestrian.adult", "animal", "vehicle.car", "vehicle.motorcycle", "vehicle.bicycle",
             "movable_object.barrier", "human.pedestrian.stroller"]
    assert class_codes(names).tolist() == [2, -1, 0, 1, 1, -1, 2]
    assert road_user_categories(names) == [n for i, n in enumerate(names) if i not in (1, 5)]


def test_sample_reports_acceptance_and_probabilities():
    torch.manual_seed(0)
    m = TrajectoryGenerator("obs", codes=8, hidden=32, feat=32).eval()
    b = _batch(2)
    c2f = torch.tensor(ego_grid().cell_to_frame(), dtype=torch.float32)
    all_occ = torch.full((2, 80, 80), 2)
    traj, ok, prob, rate, cls = m.sample({**b, "obs": all_occ}, 200, c2f, generator=torch.Generator().manual_seed(0))
    assert traj.shape == (2, 200, 11, 2) and 0 <= rate <= 1 and cls.shape == (2, 200)
    assert set(cls.unique().tolist()) <= {0, 1, 2}
    for i in range(2):
        if ok[i].any():
            assert prob[i][ok[i]].sum().item() == pytest.approx(1.0)
    none_occ = torch.zeros(2, 80, 80, dtype=torch.long)
    _, ok0, _, rate0, _ = m.sample({**b, "obs": none_occ}, 200, c2f)
    assert rate0 == 0.0 and not ok0.any()
    _, ok1, _, _, _ = sample(m.sampler(), b["road"], b["cond"], all_occ, c2f, 200,
                             generator=torch.Generator().manual_seed(0))
    assert torch.equal(ok1, ok)


def _bivo(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "bivo.cli.main", *args], capture_output=True, text=True, cwd=cwd)


def test_fit_traj_cvae_then_export_matches(cache_path, tmp_path):
    r = _bivo("fit", "--model", "traj-cvae", "--data.cache", str(cache_path), "--trainer.max_epochs", "1",
              "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1",
              "--trainer.enable_progress_bar", "false", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    ck = next((tmp_path / "runs" / "traj-cvae").glob("version_*/checkpoints/*.ckpt"))
    cfg = (ck.parent.parent / "config.yaml").read_text()
    assert "conditioning: obs" in cfg  # the model's DataModule conditioning was filled in
    out = tmp_path / "art"
    r = _bivo("export", "--checkpoint", str(ck), "--out", str(out), "--cache", str(cache_path))
    assert r.returncode == 0, r.stderr
    meta = json.loads((out / "model.json").read_text())
    assert meta["kind"] == "traj-cvae" and meta["conditioning"] == "obs"
    from bivo.plan.artifacts import load_artifact

    art = load_artifact(out)
    model = TrajectoryGenerator.load_from_checkpoint(str(ck), map_location="cpu").eval()
    b = _batch(3)
    u = torch.rand(3, 50, 4, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        want = model.sampler()(b["road"], b["cond"], u)
    got = art(b["road"], b["cond"], u)
    for w, g_ in zip(want, got):
        torch.testing.assert_close(g_, w, atol=1e-5, rtol=1e-5)
    # One class; the conditioning, ego grid and road channels came from the DataModule (LightningCLI's links).
    from bivo.data.cache import open_cache
    from bivo.models.generator import grid_dict

    hp = torch.load(ck, map_location="cpu", weights_only=True)["hyper_parameters"]
    c = open_cache(cache_path)
    assert hp["_class_path"] == "bivo.models.generator.TrajectoryGenerator" and hp["conditioning"] == "obs"
    assert hp["ego_grid"] == grid_dict(c.ego_grid) and hp["road_channels"] == len(c.attrs["road_channels"])

    # A checkpoint of the former classes (TrajectoryCVAE, ...: no conditioning recorded) still exports, as its kind
    # (in this process: the command line's export is checked above).
    from bivo.models.export import export_checkpoint

    ckpt = torch.load(ck, map_location="cpu", weights_only=True)
    for former, kind in (("TrajectoryCVAE", "traj-cvae"), ("BiVOGenerator", "generator")):
        old_hp = {k: v for k, v in ckpt["hyper_parameters"].items() if k != "conditioning"}
        old = tmp_path / f"{former}.ckpt"
        torch.save({**ckpt, "hyper_parameters": {**old_hp, "_class_path": f"bivo.models.generator.{former}"}}, old)
        export_checkpoint(old, tmp_path / former, cache=cache_path)
        meta = json.loads((tmp_path / former / "model.json").read_text())
        assert meta["kind"] == kind and meta["conditioning"] == VARIANTS[kind]
    got = load_artifact(tmp_path / "TrajectoryCVAE")(b["road"], b["cond"], u)
    for w, g_ in zip(want, got):
        torch.testing.assert_close(g_, w, atol=1e-5, rtol=1e-5)


def test_a_datamodule_of_another_conditioning_is_refused(cache_path):
    import lightning as L

    from bivo.data.datamodules import GeneratorDataModule
    from bivo.errors import BivoError

    trainer = L.Trainer(max_steps=1, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False)
    with pytest.raises(BivoError, match="conditioning 'obs' differs from the model's 'fused'"):
        trainer.fit(TrajectoryGenerator("fused", hidden=16, feat=16),
                    datamodule=GeneratorDataModule(str(cache_path), conditioning="obs"))


def test_evaluate_elbo_writes_table_i(cache_path, tmp_path):
    import lightning as L

    from bivo.evaluation.elbo import evaluate_elbo, format_table
    from bivo.models.driver_sensor import DriverSensor
    from bivo.models.fused_cache import fuse_cache

    work = tmp_path / "c.zarr"
    shutil.copytree(cache_path, work)
    ds = DriverSensor(num_classes=4, lstm_hidden=8, enc_channels=8, dec_hidden=16)
    trainer = L.Trainer(max_steps=0, logger=False, enable_checkpointing=False)
    trainer.strategy.connect(ds)
    trainer.save_checkpoint(str(tmp_path / "ds.ckpt"))
    fuse_cache(work, tmp_path / "ds.ckpt", progress=False)
    # The 6-scene cache has one val scene and no test scene: evaluate on val.
    res = evaluate_elbo(work, tmp_path / "ev", seeds=(0, 1), max_epochs=1, batch_size=64, progress=False,
                        eval_split="val", motion_maps=("observed", "full"))
    table = res["table"]
    assert set(table) == {"generator", "traj-cvae", "simple-cvae", "generator@full"}
    assert "BiVO (motion map full)" in format_table(res) and "generator@full - generator" in res["gaps"]
    # The default map's checkpoints are untagged, the other map's tagged with it.
    assert (tmp_path / "ev" / "checkpoints" / "generator-seed1.ckpt").is_file()
    assert (tmp_path / "ev" / "checkpoints" / "generator-observed-seed1.ckpt").is_file()
    assert set(res["training"]["generator"]["trained_seeds"]) == {0, 1}
    for row in table.values():
        v = np.array(row["test"]["per_seed"])
        assert len(v) == 2 and np.isfinite(v).all()
        assert row["test"]["se"] == pytest.approx(v.std(ddof=1) / np.sqrt(2))
    # Same seed, same motion: BiVO and the Trajectory CVAE differ only in the "where" level (start and class).
    bivo, traj = (np.subtract(table[m]["test"]["per_seed"], np.add(table[m]["test_start"]["per_seed"],
                                                                   table[m]["test_class"]["per_seed"]))
                  for m in ("generator", "traj-cvae"))
    np.testing.assert_allclose(bivo, traj, rtol=0, atol=1e-4)
    gap = res["gaps"]["generator - traj-cvae"]
    d = np.subtract(table["generator"]["test"]["per_seed"], table["traj-cvae"]["test"]["per_seed"])
    assert gap["test"]["mean"] == pytest.approx(d.mean()) and gap["test"]["se"] == pytest.approx(d.std(ddof=1) / 2**0.5)
    # The interval over seeds and scenes is centred on the same gap (trajectory-weighted scenes).
    assert gap["interval"]["mean"] == pytest.approx(d.mean()) and gap["interval"]["seeds"] == 2
    assert gap["interval"]["lo"] <= gap["interval"]["mean"] <= gap["interval"]["hi"]
    assert "BiVO (motion map observed) - Trajectory CVAE" in format_table(res)
    # Every road user is a subject: the class term is part of the bound and a proper log-probability.
    for row in table.values():
        assert all(v >= 0 for v in row["test_class"]["per_seed"])
    assert (tmp_path / "ev" / "elbo.png").stat().st_size > 10_000
    assert "BiVO" in format_table(res)
    # The "where" column, independently: -log softmax(start logits)[start cell] over the split.
    from bivo.data.datamodules import GeneratorDataModule

    m = TrajectoryGenerator.load_from_checkpoint(str(tmp_path / "ev" / "checkpoints" / "traj-cvae-seed0.ckpt")).eval()
    dm = GeneratorDataModule(str(work), batch_size=256, conditioning="obs", seed=0)
    dm.setup("fit")
    nll = []
    with torch.no_grad():
        for b in dm.loader("val"):
            _, _, logits = m.net.features(b["road"], b["cond"])
            x0 = b["traj"][:, 0]
            cell = ((40.0 - x0[:, 1]) // 1).long() * 80 + ((x0[:, 0] + 20.0) // 1).long()
            # p(cell): the joint (class, cell) distribution summed over the 3 classes.
            log_cell = torch.logsumexp(torch.log_softmax(logits, -1).view(len(x0), 3, 6400), 1)
            nll.append(-log_cell.gather(1, cell[:, None])[:, 0])
    want = torch.cat(nll).mean().item()
    assert table["traj-cvae"]["test_start"]["per_seed"][0] == pytest.approx(want, rel=1e-4)
    # A second call loads the checkpoints instead of training, and gives the same numbers.
    again = evaluate_elbo(work, tmp_path / "ev", seeds=(0, 1), max_epochs=1, batch_size=64, progress=False,
                          eval_split="val", motion_maps=("observed", "full"))
    assert again["table"] == table and again["training"]["generator"]["loaded_seeds"] == [0, 1]


def test_map_channels_by_hand():
    from bivo.models.generator import map_channels

    m = torch.tensor([0.0, 1.0, 0.5, 0.2, 0.9]).view(1, 1, 1, 5)
    out = map_channels(m)[0, :, 0]
    torch.testing.assert_close(out[0], m.flatten())
    assert out[1].tolist() == [0, 0, 1, 1, 1]  # unknown: not seen by the ego
    assert out[2].tolist() == [0, 0, 0, 1, 1]  # covered: a driver informs it (fusion leaves others at 0.5)
    want = [0.0, 0.0, 0.0, math.log(0.2 / 0.8), math.log(0.9 / 0.1)]
    torch.testing.assert_close(out[3], torch.tensor(want), atol=1e-5, rtol=1e-5)


def test_cosine_lr_schedule_follows_the_formula_per_step():
    import lightning as L

    class LRs(L.Callback):
        def __init__(self):
            self.lrs = []

        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            self.lrs.append(trainer.optimizers[0].param_groups[0]["lr"])

    batches = [_batch(4, seed=s) for s in range(3)]
    m = TrajectoryGenerator("none", codes=4, hidden=16, feat=16, lr=1e-3, lr_schedule="cosine")
    rec = LRs()
    trainer = L.Trainer(max_epochs=2, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, callbacks=[rec])
    trainer.fit(m, torch.utils.data.DataLoader(batches, batch_size=None))
    total = 2 * len(batches)
    want = [1e-3 * 0.5 * (1 + math.cos(math.pi * s / total)) for s in range(total)]
    np.testing.assert_allclose(rec.lrs, want, rtol=1e-6)
    assert rec.lrs[0] == 1e-3 and rec.lrs[-1] < 0.1e-3
    with pytest.raises(ValueError, match="lr_schedule"):
        TrajectoryGenerator("none", lr_schedule="step")


def _train_alone(seed, cache, cond, epochs, batch_size=32, **kw):
    """What a training of one seed alone gives: Lightning's Trainer.fit, as `bivo fit` trains."""
    import lightning as L

    from bivo.data.datamodules import GeneratorDataModule

    L.seed_everything(seed, workers=True, verbose=False)
    model = TrajectoryGenerator(cond, **kw)
    trainer = L.Trainer(max_epochs=epochs, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, deterministic=True,
                        num_sanity_val_steps=0, limit_val_batches=0)
    dm = GeneratorDataModule(str(cache), batch_size=batch_size, conditioning=cond, seed=seed)
    trainer.fit(model, datamodule=dm)
    return model


def test_an_ensemble_member_equals_its_seed_trained_alone(cache_path):
    """Member s of the ensemble does the arithmetic of seed s trained alone by Lightning (same initial
    weights, batches, restarts and Adam steps): bit for bit, when the members are evaluated one after
    the other (the default). Vectorized (vmap), the motion level ("how") agrees to float rounding; the
    start head's first convolutions get gradients that nearly cancel (a softmax over 19200 (class,
    cell) logits, behind heads that start at zero), and Adam turns rounding-sized differences of such
    gradients into steps of up to lr, so there the trainings drift apart by a small amount, checked
    on the bound's start terms."""
    from bivo.data.datamodules import GeneratorDataModule
    from bivo.models.ensemble import train_ensemble

    kw = dict(codes=8, code_dim=4, hidden=32, feat=32, lr=1e-3)
    members, rec = train_ensemble([0, 1], str(cache_path), "obs", max_epochs=1, batch_size=64,
                                  progress=False, **kw)
    assert rec["steps"] > 4 and len(members) == 2
    for seed, member in zip((0, 1), members):
        alone = _train_alone(seed, cache_path, "obs", 1, batch_size=64, **kw).eval()
        got, want = member.state_dict(), alone.state_dict()
        assert set(got) == set(want) and all(torch.equal(got[n], want[n]) for n in want)
    # The two members are different trainings (seeds: weights and batch order).
    assert not torch.allclose(members[0].net.decoder.local.weight, members[1].net.decoder.local.weight)
    vec, _ = train_ensemble([0, 1], str(cache_path), "obs", max_epochs=1, batch_size=64,
                            progress=False, vectorize=True, **kw)
    dm = GeneratorDataModule(str(cache_path), batch_size=256, conditioning="obs")
    dm.setup("fit")
    batch = next(iter(dm.loader("train")))
    for v, m in zip(vec, members):
        got, want = v.state_dict(), m.state_dict()
        for name in (n for n in want if not n.startswith("net.start.")):
            # Grouped convolutions sum in another order than a member's own; after a few dozen Adam
            # steps (lr 1e-3) that leaves the context CNN's weights up to 5.4e-5 apart on the
            # 6-scene fixture of 2026-12-25 (1e-5 held on the one before): rounding, far below a step.
            torch.testing.assert_close(got[name], want[name], atol=2e-4, rtol=1e-3)
        with torch.no_grad():
            a, b = v.losses(batch), m.losses(batch)
        where = (a["per_sample_start"] + a["per_sample_class"]) - (b["per_sample_start"] + b["per_sample_class"])
        assert where.abs().max() < 0.1  # nats, of about 6.5


def test_evaluate_elbo_workers_train_in_processes_as_one_thread_would(cache_path, tmp_path):
    """--workers 2: the (model, seed) pairs train in two spawned processes, one torch thread each;
    a checkpoint equals a training of that seed in this process on one thread, bit for bit."""
    from bivo.evaluation.elbo import evaluate_elbo, train_or_load

    res = evaluate_elbo(cache_path, tmp_path / "par", seeds=(0, 1), max_epochs=1, batch_size=64, progress=False,
                        eval_split="val", models=("traj-cvae",), workers=2)
    assert res["workers"] == 2 and sorted(res["training"]["traj-cvae"]["trained_seeds"]) == [0, 1]
    assert res["training"]["traj-cvae"]["loaded_seeds"] == []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        solo, info = train_or_load("traj-cvae", str(cache_path), (1,), tmp_path / "solo", 1, 64, False)
    finally:
        torch.set_num_threads(threads)
    assert info["trained_seeds"] == [1]
    for seed, model in zip((1,), solo):
        par = TrajectoryGenerator.load_from_checkpoint(
            str(tmp_path / "par" / "checkpoints" / f"traj-cvae-seed{seed}.ckpt"), map_location="cpu")
        for (k, a), b in zip(model.state_dict().items(), par.state_dict().values()):
            assert torch.equal(a, b), (seed, k)
