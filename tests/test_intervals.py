"""Paired intervals over seeds and scenes (bivo.evaluation.intervals), against hand-worked cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from bivo.evaluation.intervals import format_interval, paired_interval, scene_means


def test_two_seeds_three_scenes_by_hand():
    # d[s, j]: seed 0 gains 1, 2, 3 in scenes 0..2; seed 1 gains 3, 4, 5 (equal scene weights).
    r = paired_interval(np.array([[1.0, 2.0, 3.0], [3.0, 4.0, 5.0]]))
    # Per-seed gaps 2 and 4: D = 3, V_seed = var([2, 4]) / 2 = 1.
    # Seed-averaged scene gaps 2, 3, 4: V_scene = 3/2 * sum (1/3)^2 (e - 3)^2 = 3/2 * 2/9 = 1/3.
    assert r["mean"] == pytest.approx(3.0)
    assert r["var_seed"] == pytest.approx(1.0) and r["var_scene"] == pytest.approx(1 / 3)
    assert r["se"] == pytest.approx(math.sqrt(4 / 3))
    # Satterthwaite: (4/3)^2 / (1^2 / 1 + (1/3)^2 / 2) = 32 / 19.
    assert r["df"] == pytest.approx(32 / 19)
    half = stats.t.ppf(0.975, 32 / 19) * math.sqrt(4 / 3)
    assert (r["lo"], r["hi"]) == pytest.approx((3 - half, 3 + half))
    assert r["seeds"] == 2 and r["scenes"] == 3


def test_scene_weights_by_hand():
    # Scene 2 holds twice the items of scenes 0 and 1: weights 0.25, 0.25, 0.5.
    r = paired_interval(np.array([[1.0, 2.0, 3.0], [3.0, 4.0, 5.0]]), weights=np.array([10, 10, 20]))
    assert r["mean"] == pytest.approx((2.25 + 4.25) / 2)  # per-seed weighted gaps 2.25, 4.25
    assert r["var_seed"] == pytest.approx(1.0)
    want = 1.5 * (0.0625 * 1.25**2 + 0.0625 * 0.25**2 + 0.25 * 0.75**2)
    assert r["var_scene"] == pytest.approx(want)


def test_one_seed_is_a_clustered_t_interval_and_empty_scenes_are_left_out():
    d = np.array([[0.5, 1.5, np.nan, 1.0]])  # scene 2 has no items
    r = paired_interval(d)
    assert r["scenes"] == 3 and r["var_seed"] == 0.0
    # One seed, equal weights: V = var_j(d) / J, df = J - 1, the plain t-interval over scenes.
    v = np.var([0.5, 1.5, 1.0], ddof=1) / 3
    assert r["se"] == pytest.approx(math.sqrt(v)) and r["df"] == pytest.approx(2.0)
    assert r["hi"] - r["mean"] == pytest.approx(stats.t.ppf(0.975, 2) * math.sqrt(v))
    assert format_interval(r, "{:+.2f}") == f"+1.00 [{r['lo']:+.2f}, {r['hi']:+.2f}]"


def test_scene_means_by_hand():
    values = np.array([[1.0, 3.0, 5.0, 7.0], [0.0, 0.0, 2.0, 2.0]])
    means, counts = scene_means(values, np.array([4, 4, 9, 4]), np.array([4, 7, 9]))
    assert counts.tolist() == [3, 0, 1]
    np.testing.assert_allclose(means[:, [0, 2]], [[11 / 3, 5.0], [2 / 3, 2.0]])
    assert np.isnan(means[:, 1]).all()
