"""The DriverSensor evaluation: metrics against independent computations, driver states, the table."""

from __future__ import annotations

import csv
import itertools
import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from bivo.evaluation import ogm_metrics as M
from bivo.evaluation.driver_state import STATES, DriverStateRule, classify, coverage_by_state, driver_states


def _auc_pairs(p, y, w=None):
    """Brute force: over every (occupied, free) pair, 1 if the occupied cell's P is higher, 1/2 if tied."""
    w = np.ones(len(p)) if w is None else w
    num = den = 0.0
    for i, j in itertools.product(np.flatnonzero(y), np.flatnonzero(~y)):
        num += w[i] * w[j] * (1.0 if p[i] > p[j] else 0.5 if p[i] == p[j] else 0.0)
        den += w[i] * w[j]
    return num / den


def test_brier_and_log_loss_by_hand():
    truth = np.array([[1, 0], [0, 1]], np.float32)
    p = np.array([[0.8, 0.1], [0.5, 0.4]], np.float32)
    mask = np.array([[True, True], [True, False]])
    assert M.mse(p, truth, mask) == pytest.approx((0.04 + 0.01 + 0.25) / 3)
    assert M.log_loss(p, truth, mask) == pytest.approx(-(math.log(0.8) + math.log(0.9) + math.log(0.5)) / 3)
    # Exact 0 and 1 are clipped to LOG_EPS: a confident miss costs -log(1e-6), not infinity.
    hard = np.array([[0.0, 0.0], [0.0, 0.0]], np.float32)
    assert M.log_loss(hard, truth, mask) == pytest.approx(-math.log(M.LOG_EPS) / 3 - math.log1p(-M.LOG_EPS) * 2 / 3)
    assert math.isnan(M.log_loss(p, truth, np.zeros((2, 2), bool)))


def test_roc_auc_hand_case_and_brute_force():
    # 2 occupied (0.9, 0.3) x 3 free (0.3, 0.2, 0.1): pairs won 3 + (1 tie = 0.5) + 2 = 5.5 of 6.
    p = np.array([0.9, 0.3, 0.3, 0.2, 0.1])
    y = np.array([1, 1, 0, 0, 0])
    assert M.roc_auc(p, y, np.ones(5, bool)) == pytest.approx(5.5 / 6)
    assert M.roc_auc(np.full(5, 0.04), y, np.ones(5, bool)) == 0.5  # a constant map cannot rank
    assert math.isnan(M.roc_auc(p, np.zeros(5), np.ones(5, bool)))  # one class only
    rng = np.random.default_rng(0)
    for _ in range(5):
        n = 60
        p = np.round(rng.random(n), 1)  # many ties
        y = rng.random(n) < 0.3
        mask = rng.random(n) < 0.8
        assert M.roc_auc(p, y, mask) == pytest.approx(_auc_pairs(p[mask], y[mask]), abs=1e-12)
        w = rng.integers(0, 4, n).astype(float)  # bootstrap weights
        g, k = M.auc_groups(p)
        assert M.roc_auc_grouped(g, k, y, w) == pytest.approx(_auc_pairs(p, y, w), abs=1e-12)


def _psi_pairs(a: np.ndarray, b: np.ndarray) -> float:
    """d(a, b) + d(b, a) by brute force over all cell pairs (Manhattan, cells)."""
    pa, pb = np.argwhere(a), np.argwhere(b)
    d = np.abs(pa[:, None] - pb[None]).sum(-1)
    return d.min(1).mean() + d.min(0).mean()


def test_image_similarity_against_brute_force():
    truth = np.zeros((6, 8), np.float32)
    truth[1, 2] = truth[4, 6] = 1
    mask = np.ones((6, 8), bool)
    mask[:, 0] = False
    p = np.full((6, 8), 0.1, np.float32)
    p[1, 3] = 0.9  # 1 cell right of the first occupied cell
    p[2:4, 4] = 0.5  # undecided: in no class
    # occupied: pred {(1,3)} -> truth nearest 1; truth (1,2) -> 1, (4,6) -> 3 + 3 = 6: 1 + 3.5.
    occ = 1 + (1 + 6) / 2
    free_pred = (p <= 0.4) & mask
    free_true = (truth < 0.5) & mask
    assert M.image_similarity(p, truth, mask, res=0.5) == pytest.approx(0.5 * (occ + _psi_pairs(free_pred, free_true)))
    # Undefined (NaN) where the prediction calls no cell occupied: no worst-case constant.
    assert math.isnan(M.image_similarity(np.full((6, 8), 0.04, np.float32), truth, mask))
    rng = np.random.default_rng(1)
    for _ in range(5):
        p = rng.random((6, 8)).astype(np.float32)
        t = (rng.random((6, 8)) < 0.2).astype(np.float32)
        m = rng.random((6, 8)) < 0.7
        d = M.decide(p)
        want = _psi_pairs((d == 1) & m, (t > 0.5) & m) + _psi_pairs((d == 0) & m, (t < 0.5) & m)
        assert M.image_similarity(p, t, m) == pytest.approx(want)


def test_image_similarity_at_rate():
    truth = np.zeros((5, 5), np.float32)
    truth[0, 0] = truth[4, 4] = 1
    mask = np.ones((5, 5), bool)
    p = np.full((5, 5), 0.02, np.float32)
    p[0, 0] = p[4, 4] = 0.3  # the two most probable cells are the occupied ones
    assert M.image_similarity_at_rate(p, truth, mask) == 0.0
    p2 = p.copy()
    p2[4, 4], p2[2, 2] = 0.02, 0.3  # one right, one 4 cells off
    assert M.image_similarity_at_rate(p2, truth, mask, res=2.0) == pytest.approx(2.0 * (4 / 2 + 4 / 2))
    # A constant map ties everywhere: n cells at random (fixed by the seed), always in the mask.
    const = np.full((5, 5), 0.04, np.float32)
    mask[0, :] = False
    picks = [M.top_cells(const, mask, 3, seed) for seed in range(20)]
    assert all(pk.sum() == 3 and not (pk & ~mask).any() for pk in picks)
    assert len({pk.tobytes() for pk in picks}) > 1 and np.array_equal(picks[0], M.top_cells(const, mask, 3, 0))
    # (4, 4) is the only occupied cell left in the mask: n = 1.
    assert M.image_similarity_at_rate(const, truth, mask, seed=4) == pytest.approx(
        _psi_pairs(M.top_cells(const, mask, 1, 4), (truth > 0.5) & mask))
    # Distinct values: the n largest, whatever the seed.
    ranked = np.arange(25, dtype=np.float32).reshape(5, 5)
    assert np.array_equal(M.top_cells(ranked, mask, 4, 7), (ranked >= 21) & mask)
    assert math.isnan(M.image_similarity_at_rate(p, np.zeros((5, 5)), mask))


def test_classify_states_by_hand():
    s = np.zeros((6, 7))
    s[0, 3] = 0.2  # creeping: standing
    s[1, [3, 5]] = 0.3, -3.0  # stopping hard below 0.5 m/s: standing wins
    s[2, [3, 5]] = 8.0, -1.0  # braking at the threshold
    s[3, [3, 5]] = 8.0, -0.9  # slowing gently: cruising
    s[4, [3, 5]] = 8.0, 2.0  # speeding up: cruising
    # Heading +90 deg, moving along +y and decelerating along -y: braking (longitudinal, not ax).
    s[5, [2, 4, 5, 6]] = math.pi / 2, 6.0, 3.0, -2.0
    names = [STATES[c] for c in classify(s)]
    assert names == ["standing", "standing", "braking", "cruising", "cruising", "braking"]
    strict = DriverStateRule(standing_speed_mps=0.1, braking_accel_mps2=-2.5)
    assert [STATES[c] for c in classify(s, strict)] == ["cruising", "braking", "cruising", "cruising",
                                                        "cruising", "cruising"]


def test_driver_states_and_coverage_on_the_cache(cache_path):
    """States come from the driver's agent row; a cell takes the first state of its drivers."""
    from bivo.data.cache import open_cache
    from bivo.models.fusion import driver_coverage

    c = open_cache(cache_path)
    agent = c.drivers["agent"][:]
    states = c.agents["state"][:]
    codes = driver_states(c, np.arange(c.n_drivers))
    assert np.array_equal(codes, classify(states[agent]))
    assert len(set(codes.tolist())) == 3  # the test bed has all three
    frames = np.arange(0, c.n_frames, 7)
    covered, state = coverage_by_state(c, frames, block=5)
    ds, de = c.frames["driver_start"][:], c.frames["driver_stop"][:]
    for i, f in enumerate(frames):
        want = np.full(c.ego_grid.shape, -1)
        for r in range(ds[f], de[f]):  # one driver at a time, keeping the higher-priority state
            cov = driver_coverage(torch.from_numpy(c.drivers["pose_in_ego"][r:r + 1].astype(np.float32)),
                                  torch.zeros(1, dtype=torch.long), 1, c.ego_grid, c.driver_grid)[0].numpy()
            want[cov & ((want < 0) | (want > codes[r]))] = codes[r]
        assert np.array_equal(state[i], want)
        assert np.array_equal(covered[i], want >= 0)
    assert (state == STATES.index("braking")).any()


def _bivo(*args):
    return subprocess.run([sys.executable, "-m", "bivo.cli.main", *args], capture_output=True, text=True)


def test_evaluate_against_independent_recomputation(stand_in_fused_path, tmp_path):
    from bivo.data.cache import open_cache
    from bivo.data.splits import split_scenes
    from bivo.evaluation.driver_sensor import REGIONS

    out = tmp_path / "ev"
    r = _bivo("evaluate", "driver-sensor", "--cache", str(stand_in_fused_path), "--out", str(out), "--split", "val")
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "driver_sensor.json").read_text())
    assert "Brier skill" in r.stdout and "near braking drivers" in r.stdout
    c = open_cache(stand_in_fused_path)
    sets = split_scenes(c.scene_splits)
    fs, fe = c.scenes["frame_start"][:], c.scenes["frame_stop"][:]
    ds, de = c.frames["driver_start"][:], c.frames["driver_stop"][:]
    codes = classify(c.agents["state"][:][c.drivers["agent"][:]])

    def cells(split):
        """Per region, (P, truth, scene) of its cells, one frame and one driver at a time."""
        acc = {k: ([], [], []) for k in REGIONS}
        for sc in sets[split]:
            for f in range(fs[sc], fe[sc]):
                occl = c.frames["obs_ogm"][f] == 2
                best = np.full(occl.shape, 9)
                for d in range(ds[f], de[f]):
                    cov = driver_coverage(torch.from_numpy(c.drivers["pose_in_ego"][d:d + 1].astype(np.float32)),
                                          torch.zeros(1, dtype=torch.long), 1, c.ego_grid, c.driver_grid)[0].numpy()
                    best[cov] = np.minimum(best[cov], codes[d])
                sel = {"occluded": occl, "near drivers": occl & (best < 9)}
                sel.update({f"near {s} drivers": occl & (best == i) for i, s in enumerate(STATES)})
                for k, m in sel.items():
                    acc[k][0].append(c.fused["ego_ogm"][f][m])
                    acc[k][1].append(c.frames["gt_ogm"][f][m])
                    acc[k][2].append(np.full(int(m.sum()), sc))
        return {k: tuple(np.concatenate(v) for v in vals) for k, vals in acc.items()}

    from bivo.models.fusion import driver_coverage

    train, test = cells("train"), cells("val")
    for region in REGIONS:
        base = train[region][1].mean()
        assert res["base_rates"][region] == pytest.approx(base, rel=1e-9)
        p, y, _ = test[region]
        y = y.astype(bool)
        m = res["metrics"]
        assert m[f"{region}/fused"]["cells"] == len(p)
        assert m[f"{region}/fused"]["mse"] == pytest.approx(((p - y) ** 2).mean(), rel=1e-5)
        q = np.clip(p.astype(np.float64), 1e-6, 1 - 1e-6)
        assert m[f"{region}/fused"]["log_loss"] == pytest.approx(-np.where(y, np.log(q), np.log1p(-q)).mean(),
                                                                 rel=1e-5)
        assert m[f"{region}/base rate"]["mse"] == pytest.approx(((base - y) ** 2).mean(), rel=1e-5)
        assert m[f"{region}/raw observation"]["log_loss"] == pytest.approx(math.log(2))
        assert m[f"{region}/raw observation"]["auc"] == m[f"{region}/base rate"]["auc"] == 0.5
        # AUC by counting: for each occupied cell, the free cells below it (ties one half).
        srt = np.sort(p[~y])
        wins = np.searchsorted(srt, p[y], "left") + 0.5 * (np.searchsorted(srt, p[y], "right")
                                                            - np.searchsorted(srt, p[y], "left"))
        assert m[f"{region}/fused"]["auc"] == pytest.approx(wins.sum() / (y.sum() * (~y).sum()), rel=1e-9)
        if region == "occluded":
            continue
        b = res["fused_vs_base_rate"][region]
        skill = 1 - ((p - y) ** 2).sum() / ((base - y) ** 2).sum()
        assert b["brier_skill"] == pytest.approx(skill, rel=1e-6)
        if b["scenes"] > 1:
            assert b["brier_skill_ci95"][0] <= b["brier_skill_ci95"][1]
        else:  # one scene: nothing to resample
            assert math.isnan(b["brier_skill_ci95"][0]) and math.isnan(b["auc_ci95"][1])
        assert b["auc"] == pytest.approx(m[f"{region}/fused"]["auc"])
    # The informative stand-in map ranks cells: psi is not one value for every method.
    near = res["metrics"]
    assert near["near drivers/fused"]["image_similarity_frames"] > 0
    assert near["near drivers/fused"]["image_similarity_at_rate_m"] < near["near drivers/base rate"][
        "image_similarity_at_rate_m"]
    with open(out / "driver_sensor.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(REGIONS) * 3 and float(rows[0]["mse"]) == pytest.approx(near["occluded/fused"]["mse"])
    for name in ("driver_sensor.png", "driver_sensor_reliability.png", "driver_sensor_states.png"):
        assert (out / name).stat().st_size > 10_000


def test_scene_bootstrap_weights_equal_duplicated_scenes():
    """One resample's Brier skill and AUC equal those of the resampled scenes' cells, duplicated."""
    from bivo.evaluation.driver_sensor import _bootstrap

    rng = np.random.default_rng(3)
    f, h, w = 8, 4, 5
    fused = np.round(rng.random((f, h, w)), 2).astype(np.float32)
    gt = (rng.random((f, h, w)) < fused).astype(np.float32)
    mask = rng.random((f, h, w)) < 0.7
    scene = np.array([3, 3, 5, 5, 5, 8, 9, 9])  # 4 scenes
    for seed in range(3):
        out = _bootstrap(fused, gt, mask, 0.3, scene, resamples=1, seed=seed)
        draw = np.random.default_rng(seed).integers(0, 4, 4)  # the scenes drawn (as indices of 3, 5, 8, 9)
        p = np.concatenate([fused[scene == [3, 5, 8, 9][d]][mask[scene == [3, 5, 8, 9][d]]] for d in draw])
        y = np.concatenate([gt[scene == [3, 5, 8, 9][d]][mask[scene == [3, 5, 8, 9][d]]] for d in draw]) > 0.5
        skill = 1 - ((p - y) ** 2).sum() / ((0.3 - y) ** 2).sum()
        assert out["brier_skill_ci95"] == pytest.approx([skill, skill])
        assert out["auc_ci95"] == pytest.approx([_auc_pairs(p, y)] * 2)
        assert out["scenes"] == 4
