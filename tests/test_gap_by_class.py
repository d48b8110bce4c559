"""Where Table II's gap comes from (bivo.evaluation.gap_by_class), on the session's 6-scene cache."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from bivo.data.splits import split_scene_rows
from bivo.evaluation.config import ReplayConfig
from bivo.evaluation.frames import collate
from bivo.evaluation.gap_by_class import CLASSES, MOVING_UNION, ClassReplayModel, class_codes, class_methods, decompose
from bivo.evaluation.logged import LoggedScenes
from bivo.evaluation.methods import OcclusionAgnostic, Oracle, SampledMethod
from bivo.evaluation.open_loop import ordered_methods, run_open_loop
from bivo.evaluation.table2 import evaluate
from bivo.plan import Planner, PlannerConfig

CFG = PlannerConfig(accelerations=(-3.0, -1.0, 0.0, 1.0))  # a smaller candidate grid keeps it fast


@pytest.fixture(scope="module")
def cache(cache_path):
    from bivo.data.cache import open_cache

    return open_cache(cache_path)


@pytest.fixture(scope="module")
def batch(cache):
    logged = LoggedScenes(cache, split_scene_rows(cache.scene_splits)["all"][3:5], read_fused=False)
    return collate([logged.frame_data(i) for i in range(len(logged.frame_rows))], torch.float64, "cpu")


def test_classes_partition_the_hidden_agents(cache, batch):
    names = list(cache.attrs["category_names"])
    inputs = batch.model_inputs()
    hidden = (batch.agents_valid & ~batch.agents_visible).numpy()
    masks = {}
    for name, (kind, motion) in CLASSES.items():
        xy, mask, mass = ClassReplayModel(class_codes(names, kind), motion).sample(inputs)
        keep = mask.any(-1).numpy()
        assert np.array_equal(keep, mass.numpy() > 0)  # weight 1 exactly where a sample is kept
        masks[name] = keep
    stack = np.stack(list(masks.values()))
    assert np.array_equal(stack.sum(0), hidden.astype(int))  # every hidden agent in exactly one class
    # Independently: categories by name, motion from the state and the known future.
    cat = np.array(names)[batch.agents_category.numpy()]
    speed = np.hypot(batch.agents_state[..., 3].numpy(), batch.agents_state[..., 4].numpy())
    xy = batch.agents_xy.numpy()
    known = batch.agents_mask.numpy()
    disp = np.where(known, np.hypot(*(xy - xy[:, :, :1]).transpose(3, 0, 1, 2)), 0.0).max(-1)
    moving = (speed >= 0.5) | (disp >= 1.0)
    ped = np.char.startswith(cat, "human.pedestrian.")
    bike = (cat == "vehicle.bicycle") | (cat == "vehicle.motorcycle")  # the generator's cyclist class
    veh = np.char.startswith(cat, "vehicle.") & ~bike
    assert np.array_equal(masks["pedestrians"], hidden & ped)
    assert np.array_equal(masks["cyclists"], hidden & bike)
    assert np.array_equal(masks["moving vehicles"], hidden & veh & moving)
    assert np.array_equal(masks["stationary vehicles"], hidden & veh & ~moving)
    assert masks["stationary vehicles"].any() and masks["pedestrians"].any()  # the data holds both


def test_all_classes_together_are_the_oracle(cache):
    """Perfect samples of every class at weight 1 give the Oracle's agent set, so its plans and costs."""
    names = list(cache.attrs["category_names"])
    parts = [ClassReplayModel(class_codes(names, k), m) for k, m in CLASSES.values()]
    every = class_methods(names)[-1].model  # the union model's machinery, with all four parts
    every.parts = parts
    logged = LoggedScenes(cache, split_scene_rows(cache.scene_splits)["all"][3:5], read_fused=False)
    methods = [Oracle(), OcclusionAgnostic(), SampledMethod("all classes", every, 1.0, start_filter=False)]
    with torch.no_grad():
        ol = run_open_loop(logged, methods, Planner(CFG), ReplayConfig())
    np.testing.assert_allclose(ol.hindsight["all classes"], ol.hindsight["Oracle"], atol=1e-9)
    assert np.array_equal(ol.slot["all classes"], ol.slot["Oracle"])
    assert (ol.hindsight["Occlusion agnostic"] > ol.hindsight["Oracle"] + 1e-6).any()  # there is a gap


def test_decompose_by_hand():
    f = 4
    hs = {"Oracle": np.full(f, 10.0), "Occlusion agnostic": np.full(f, 12.0)}
    for name, h in zip([*CLASSES, MOVING_UNION], [11.0, 12.0, 11.5, 11.8, 10.2], strict=True):
        hs[f"perfect {name}"] = np.full(f, h)
    d = decompose(hs, "Oracle", "Occlusion agnostic")
    assert d["gap"] == pytest.approx(2.0) and d["gap_pct_over_oracle"] == pytest.approx(20.0)
    assert d["classes"]["pedestrians"]["share"] == pytest.approx(0.5)
    assert d["classes"]["stationary vehicles"]["share"] == pytest.approx(0.1)
    assert d["moving_share"] == pytest.approx(0.9)
    assert d["sum_of_class_shares"] == pytest.approx(0.5 + 0.0 + 0.25 + 0.1)


def test_evaluate_writes_the_decomposition(cache, tmp_path):
    res = evaluate(cache, ordered_methods([]), tmp_path, split="all", closed_loop=False, figures=False,
                   skip_scenes=3, max_scenes=2, planner_config=CFG)  # scene 4 is critical under CFG
    js = json.loads((tmp_path / "plan_results.json").read_text())
    g = js["gap_by_class"]
    assert g["scenes"] == len(js["critical_scenes"]) > 0
    table = {r["method"]: r for r in js["table"]}
    # Same planner, same frames: its Oracle and Agnostic costs are Table II's critical column.
    assert g["oracle"] == pytest.approx(table["Oracle"]["open_loop_critical"], rel=1e-12)
    assert g["agnostic"] == pytest.approx(table["Occlusion agnostic"]["open_loop_critical"], rel=1e-12)
    assert set(g["classes"]) == {*CLASSES, MOVING_UNION}
    for row in g["classes"].values():
        assert math.isclose(row["gap_closed"], g["agnostic"] - row["hindsight"], rel_tol=1e-9, abs_tol=1e-12)
    assert res["gap_by_class"]["frames"] == g["frames"] == js["counts"]["critical_scene_frames"]
