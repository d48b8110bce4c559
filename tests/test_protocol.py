"""Table II over seeds (bivo.evaluation.protocol): grouping, means over seeds, paired intervals by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bivo.evaluation.intervals import paired_interval
from bivo.evaluation.protocol import format_seed_summary, groups, seed_name, seed_summary, split_seed_name


def _results():
    # Two scenes, the first with 2 frames and critical, the second with 1 frame; open loop only.
    per = {"Oracle": [[2.0, 1.0], [1.0]], "Occlusion agnostic": [[4.0, 3.0], [1.0]],
           "BiVO [seed 0]": [[3.0, 2.0], [2.0]], "BiVO [seed 1]": [[3.0, 3.0], [1.0]]}
    open_loop = {m: {"sum": [sum(v[0]), sum(v[1])], "n": [2, 1]} for m, v in per.items()}
    table = [{"method": m, "open_loop_all": float(np.mean(v[0] + v[1])), "open_loop_critical": float(np.mean(v[0]))}
             for m, v in per.items()]
    return {"table": table, "per_scene": {"scenes": [3, 7], "critical": [True, False], "open_loop": open_loop,
                                          "closed_loop": {}}}


def test_seed_names_round_trip_and_group():
    assert seed_name("BiVO (pi_e generator)", 2) == "BiVO (pi_e generator) [seed 2]"
    assert split_seed_name("BiVO (pi_e generator) [seed 2]") == ("BiVO (pi_e generator)", 2)
    assert split_seed_name("Oracle") == ("Oracle", None) and seed_name("Oracle", None) == "Oracle"
    assert groups(["Oracle", "BiVO [seed 0]", "BiVO [seed 1]"]) == {
        "Oracle": {None: "Oracle"}, "BiVO": {0: "BiVO [seed 0]", 1: "BiVO [seed 1]"}}


def test_means_over_seeds_and_paired_intervals_by_hand():
    s = seed_summary(_results())
    rows = {r["method"]: r for r in s["table"]}
    assert s["seeds"] == [0, 1] and list(rows) == ["Oracle", "Occlusion agnostic", "BiVO"]
    # BiVO's open loop (all): seed 0 (3 + 2 + 2) / 3, seed 1 (3 + 3 + 1) / 3: both 7/3.
    assert rows["BiVO"]["open_loop_all"] == pytest.approx(7 / 3) and rows["BiVO"]["open_loop_all_se"] == 0.0
    # Critical scenes only (scene 3): seed 0 2.5, seed 1 3.0 -> 2.75 +- 0.25.
    assert rows["BiVO"]["open_loop_critical"] == pytest.approx(2.75)
    assert rows["BiVO"]["open_loop_critical_se"] == pytest.approx(0.25)
    assert rows["BiVO"]["open_loop_critical_pct"] == pytest.approx(100 * (2.75 - 1.5) / 1.5)
    d = {x["pair"]: x for x in s["differences"]}
    assert list(d) == ["BiVO - Occlusion agnostic"]  # no Trajectory CVAE here
    # BiVO - Agnostic per seed and scene (scene means): seed 0: 2.5 - 3.5, 2 - 1; seed 1: 3 - 3.5, 1 - 1.
    want = paired_interval(np.array([[-1.0, 1.0], [-0.5, 0.0]]), np.array([2, 1]))
    got = d["BiVO - Occlusion agnostic"]["open_loop_all"]
    assert got["mean"] == pytest.approx(want["mean"]) and got["se"] == pytest.approx(want["se"])
    # By hand: per-seed gaps (2 (-1) + 1) / 3 = -1/3 and (2 (-0.5) + 0) / 3 = -1/3: mean -1/3, no seed spread.
    assert got["mean"] == pytest.approx(-1 / 3) and got["var_seed"] == pytest.approx(0.0)
    # Scenes: seed-averaged gaps -0.75 and 0.5, weights 2/3, 1/3: V = 2 * ((4/9) (5/12)^2 + (1/9) (5/6)^2).
    assert got["var_scene"] == pytest.approx(2 * (4 / 9 * (5 / 12) ** 2 + 1 / 9 * (5 / 6) ** 2))
    crit = d["BiVO - Occlusion agnostic"]["open_loop_critical"]
    assert crit["scenes"] == 1 and crit["mean"] == pytest.approx(-0.75)
    text = format_seed_summary(s)
    assert "BiVO (2 seeds)" in text and "BiVO - Occlusion agnostic" in text
    assert not math.isnan(got["lo"])
