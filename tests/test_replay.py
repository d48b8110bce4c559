"""Replay evaluation: methods, open loop, critical scenes, closed loop, files (bivo.evaluation).

Runs on the session's 6-scene synthetic cache (``cache_path`` in conftest). The DriverSensor
heuristic needs ``fused/ego_ogm``; the tests write a stand-in (derived from ``gt_ogm``) into a
temporary copy of the cache, only to exercise the code: it is not a DriverSensor output.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch

from bivo.data.grid import GridSpec
from bivo.data.splits import split_scene_rows
from bivo.evaluation.closed_loop import run_closed_loop, scene_keyframes
from bivo.evaluation.config import ReplayConfig
from bivo.evaluation.driver_sensor_heuristic import DriverSensorHeuristic
from bivo.evaluation.estimators import (
    estimate_heuristic_threshold,
    estimate_pi_e,
    estimate_typical_speed,
    lift_threshold,
    pi_e_statistics,
)
from bivo.evaluation.frames import FrameBatch, collate
from bivo.evaluation.generator_model import generator_grids
from bivo.evaluation.geometry import (
    boxes_overlap,
    fused_at_pose,
    relative_pose,
    resample_grid,
    states_to_world,
    step_ego,
)
from bivo.evaluation.logged import LoggedScenes
from bivo.evaluation.methods import OcclusionAgnostic, OcclusionModel, Oracle, SampledMethod
from bivo.evaluation.open_loop import critical_scenes, run_open_loop
from bivo.evaluation.table2 import evaluate
from bivo.evaluation.truth_replay import ReplayOcclusionModel
from bivo.plan import Planner, PlannerConfig

TOL = 1e-9
#: A smaller candidate grid (12 per lane instead of 24) keeps the tests fast; every property
#: checked here holds for any grid.
CFG = PlannerConfig(accelerations=(-3.0, -1.0, 0.0, 1.0))


@pytest.fixture(scope="module")
def fused_cache(stand_in_fused_path):
    """The session cache with a stand-in fused/ego_ogm (conftest.py), opened."""
    from bivo.data.cache import open_cache

    return open_cache(stand_in_fused_path)


def _methods(cache):
    pi_e = estimate_pi_e(cache, "train")
    return [
        Oracle(),
        OcclusionAgnostic(),
        SampledMethod("DriverSensor heuristic", DriverSensorHeuristic.from_cache(cache), pi_e, start_filter=False),
        SampledMethod("Replay", ReplayOcclusionModel(), 1.0, start_filter=False),
    ]


@pytest.fixture(scope="module")
def logged(fused_cache):
    # 2 scenes (60 frames) keep the tests fast; scene 4 of the session cache is critical under CFG
    scenes = split_scene_rows(fused_cache.scene_splits)["all"][3:5]
    return LoggedScenes(fused_cache, scenes, read_fused=True)


@pytest.fixture(scope="module")
def open_loop(fused_cache, logged):
    torch.manual_seed(0)
    with torch.no_grad():
        return run_open_loop(logged, _methods(fused_cache), Planner(CFG), ReplayConfig())


# --------------------------------------------------------------------------------------------
# splits, statistics


def test_split_rows_match_the_datamodules(fused_cache):
    from bivo.data.datamodules import split_scenes

    for policy in ("official", "holdout"):
        ours = split_scene_rows(fused_cache.scene_splits, policy)
        ref = split_scenes(fused_cache.scene_splits, policy)
        for k in ("train", "val", "test"):
            np.testing.assert_array_equal(ours[k], ref[k])


def test_pi_e_and_typical_speed_by_hand(fused_cache):
    c = fused_cache
    names = list(c.attrs["category_names"])
    # Generator subjects: every road user (vehicles, cyclists, pedestrians); the heuristic's speed: cars.
    subject = {i for i, n in enumerate(names) if n.startswith(("vehicle.", "human.pedestrian."))}
    cars = {i for i, n in enumerate(names) if n.startswith("vehicle.") and n not in ("vehicle.bicycle",
                                                                                     "vehicle.motorcycle")}
    train = split_scene_rows(c.scene_splits)["train"]
    ego_full = c.frames["ego_future_mask"][:].all(1)
    frames = [f for s in train for f in c.scene_frames(int(s)) if ego_full[f]]
    with_subject = with_any = n_subject = 0
    speeds = []
    for f in frames:
        occ = c.occluded_trajectories([f])
        keep = np.isin(occ["category"], list(subject))
        with_any += len(occ["agent"]) > 0
        with_subject += bool((keep & occ["future_mask"].all(1)).any())
        n_subject += int((keep & occ["future_mask"].all(1)).sum())
    for s in train:
        occ = c.occluded_trajectories(c.scene_frames(int(s)))
        keep = np.isin(occ["category"], list(cars))
        speeds += list(np.hypot(occ["state"][keep, 3], occ["state"][keep, 4]))
    assert estimate_pi_e(c, "train", "generator") == pytest.approx(with_subject / len(frames))
    assert estimate_pi_e(c, "train") == estimate_pi_e(c, "train", "generator")  # the default: the paper's prior
    assert estimate_pi_e(c, "train", "count") == pytest.approx(n_subject / len(frames))
    assert n_subject > with_subject  # frames hide several vehicles: the count exceeds the probability
    assert estimate_pi_e(c, "train", "any") == pytest.approx(with_any / len(frames))
    st = pi_e_statistics(c, "train")
    assert st["frames"] == len(frames) and 0 < st["generator"] <= st["any"] <= 1
    assert sum(st["count_by_class"].values()) == pytest.approx(st["count"])
    assert st["count_by_class"]["pedestrian"] > 0  # the synthetic scenes hide pedestrians too
    speeds = np.array(speeds)
    sp = estimate_typical_speed(c, "train")
    assert sp["occluded_vehicles"] == len(speeds)
    assert sp["speed_mps"] == pytest.approx(np.median(speeds[speeds >= 1.0]))
    assert sp["median_all_mps"] == pytest.approx(np.median(speeds))


def test_current_ego_state_matches_the_past_window(logged):
    """ego_now (finite differences of the world poses) against the cache's ego_past / ego_future."""
    ep = logged.cache.frames["ego_past"][:][logged.frame_rows]
    epm = logged.cache.frames["ego_past_mask"][:][logged.frame_rows]
    ts = logged.timestamp_us / 1e6
    has = epm[:, -1]
    dt = np.zeros(len(ts))
    dt[1:] = ts[1:] - ts[:-1]
    v = -ep[has, -1, :2] / dt[has, None]  # backward difference in the ego frame at t
    np.testing.assert_allclose(logged.ego_now[has, 3:5], v, atol=2e-3)
    assert (logged.ego_now[:, :3] == 0).all()


# --------------------------------------------------------------------------------------------
# methods, by hand


def _grid():
    return GridSpec(resolution_m=1.0, x_min=-10.0, x_max=30.0, y_min=-10.0, y_max=10.0)


def _hand_batch(grid: GridSpec, fused: np.ndarray, obs: np.ndarray) -> FrameBatch:
    h, w = grid.shape
    lanes = torch.zeros(1, 2, 40, 3, dtype=torch.float64)
    lanes[0, 0, :, 0] = torch.arange(40) * 2.0 - 10.0  # along +x at y = 0
    lanes[0, 1, :, 0] = 30.0 - torch.arange(40) * 2.0  # the opposite lane at y = 5, heading -x
    lanes[0, 1, :, 1] = 5.0
    lanes[0, 1, :, 2] = math.pi
    z = torch.zeros
    return FrameBatch(
        ego_state=torch.tensor([[0.0, 0, 0, 5, 0, 0, 0]], dtype=torch.float64),
        goal=torch.tensor([[25.0, 0, 0, 5, 0, 0, 0]], dtype=torch.float64),
        lanes=lanes,
        lanes_mask=torch.ones(1, 2, 40, dtype=torch.bool),
        agents_xy=z(1, 0, 11, 2, dtype=torch.float64),
        agents_mask=z(1, 0, 11, dtype=torch.bool),
        agents_state=z(1, 0, 7, dtype=torch.float64),
        agents_size=z(1, 0, 2, dtype=torch.float64),
        agents_category=z(1, 0, dtype=torch.long),
        agents_visible=z(1, 0, dtype=torch.bool),
        agents_valid=z(1, 0, dtype=torch.bool),
        agents_instance=z(1, 0, dtype=torch.long),
        obs_ogm=torch.as_tensor(obs[None]),
        road=z(1, 1, h, w, dtype=torch.uint8),
        fused=torch.as_tensor(fused[None], dtype=torch.float32),
        frame=torch.zeros(1, dtype=torch.long),
        scene=torch.zeros(1, dtype=torch.long),
    )


def test_driver_sensor_heuristic_by_hand():
    grid = _grid()
    h, w = grid.shape
    obs = np.full((h, w), 2, np.uint8)
    fused = np.full((h, w), 0.5, np.float32)

    def cell(x, y):
        r, c, _ = grid.points_to_cells(np.array([x, y]))
        return int(r), int(c)

    # A blob of three cells along the lane at y = 0 (x = 10..12, peak 11), one at the opposite
    # lane (x = 20, y = 5), one far from any lane (x = 0, y = -9), one below threshold, and a
    # high cell in free space (not occluded: ignored).
    for x, p in ((10.5, 0.8), (11.5, 0.9), (12.5, 0.8)):
        fused[cell(x, 0.5)] = p
    fused[cell(20.5, 5.5)] = 0.7
    fused[cell(0.5, -8.5)] = 0.65
    fused[cell(5.5, 0.5)] = 0.55
    fused[cell(25.5, -5.5)] = 0.99
    obs[cell(25.5, -5.5)] = 0
    model = DriverSensorHeuristic(grid, speed_mps=4.0, max_agents=5, threshold=0.6)
    xy, mask = model.sample(_hand_batch(grid, fused, obs).model_inputs())
    assert xy.shape == (1, 5, 11, 2) and mask.shape == (1, 5, 11)
    alive = mask[0].all(-1)
    assert alive.tolist() == [True, True, True, False, False]  # NMS removed x = 10.5 and 12.5
    start = xy[0, :3, 0].numpy()
    np.testing.assert_allclose(start, [[11.5, 0.5], [20.5, 5.5], [0.5, -8.5]])
    # Along the +x lane at 4 m/s, keeping the 0.5 m offset; the opposite lane runs towards -x;
    # the far cell (8.5 m from any lane > lane_snap_m) stands still.
    np.testing.assert_allclose(xy[0, 0, -1].numpy(), [11.5 + 20.0, 0.5], atol=1e-9)
    np.testing.assert_allclose(xy[0, 1, -1].numpy(), [20.5 - 20.0, 5.5], atol=1e-9)
    np.testing.assert_allclose(xy[0, 2].numpy(), np.tile([0.5, -8.5], (11, 1)))
    # As a sampled method: visible agents (none) + 3 samples at pi_e / 3.
    aset = SampledMethod("ds", model, 0.6, start_filter=True, grid=grid).agent_set(_hand_batch(grid, fused, obs))
    np.testing.assert_allclose(aset.weight[0].numpy(), [0.2, 0.2, 0.2, 0, 0])
    with pytest.raises(ValueError, match="fused"):
        b = _hand_batch(grid, fused, obs)
        b.fused = None
        model.sample(b.model_inputs())


def test_driver_sensor_heuristic_needs_evidence_and_fires_below_one_half():
    """Cells at 0.5 (no driver sees them) never get a vehicle; driver evidence below 0.5 does."""
    grid = _grid()
    h, w = grid.shape
    obs = np.full((h, w), 2, np.uint8)
    fused = np.full((h, w), 0.5, np.float32)  # ignorance everywhere ...
    r, c, _ = grid.points_to_cells(np.array([15.5, 0.5]))
    fused[int(r), int(c)] = 0.2  # ... but one cell a driver rates 0.2
    r2, c2, _ = grid.points_to_cells(np.array([5.5, -5.5]))
    fused[int(r2), int(c2)] = 0.05  # and one below the threshold
    batch = _hand_batch(grid, fused, obs)
    model = DriverSensorHeuristic(grid, speed_mps=0.0, max_agents=3, threshold=0.1)
    xy, mask = model.sample(batch.model_inputs())
    assert mask[0].all(-1).tolist() == [True, False, False]
    np.testing.assert_allclose(xy[0, 0, 0].numpy(), [15.5, 0.5])
    # Threshold 0: the 0.05 cell fires too, the 0.5 cells still do not (no evidence).
    xy, mask = DriverSensorHeuristic(grid, speed_mps=0.0, max_agents=3, threshold=0.0).sample(batch.model_inputs())
    assert mask[0].all(-1).tolist() == [True, True, False]
    np.testing.assert_allclose(xy[0, 1, 0].numpy(), [5.5, -5.5])
    assert DriverSensorHeuristic(grid, speed_mps=1.0).config.threshold == 0.6  # built directly: the fixed level


def test_lift_threshold_by_hand():
    values = np.array([0.9, 0.8, 0.8, 0.5, 0.3, 0.1])
    occupied = np.array([1, 0, 1, 0, 1, 0], bool)
    # Top sets (ties kept): {0.9} 1/1, {.., 0.8, 0.8} 2/3, {.., 0.5} 2/4, {.., 0.3} 3/5, all 3/6.
    assert lift_threshold(values, occupied, 0.6) == (0.3, pytest.approx(0.6), 5)
    assert lift_threshold(values, occupied, 0.65) == (0.8, pytest.approx(2 / 3), 3)
    assert lift_threshold(values, occupied, 0.5)[0] == 0.1
    thr, rate, n = lift_threshold(values, occupied, 1.5)
    assert thr == math.inf and n == 0 and math.isnan(rate)


def test_heuristic_threshold_from_the_training_split(fused_cache):
    """Against a direct computation over every candidate threshold on the split's frames."""
    c = fused_cache
    st = estimate_heuristic_threshold(c, "train", lift=2.0, max_frames=10_000)
    train = split_scene_rows(c.scene_splits)["train"]
    frames = np.concatenate([c.scene_frames(int(s)) for s in train])
    obs = c.frames["obs_ogm"][:][frames]
    gt = c.frames["gt_ogm"][:][frames] > 0
    m = c.fused["ego_ogm"][:][frames]
    occ = obs == 2
    base = gt[occ].mean()
    ev = occ & (np.abs(m - 0.5) > 1e-3)
    v, g = m[ev].astype(np.float64), gt[ev]
    assert st["frames"] == len(frames) and st["base_rate"] == pytest.approx(base)
    order = np.argsort(v, kind="stable")
    vs, gs = v[order], g[order]
    u = np.unique(vs)
    first = np.searchsorted(vs, u, "left")  # cells >= u[i] are vs[first[i]:]
    occ_above = np.r_[np.cumsum(gs[::-1])[::-1], 0][first]
    rate = occ_above / (len(vs) - first)
    ok = u[rate >= 2.0 * base]
    assert len(ok) and st["threshold"] == pytest.approx(ok.min())
    assert st["precision_at_threshold"] >= 2.0 * base
    model = DriverSensorHeuristic.from_cache(c, lift=2.0)
    assert model.config.threshold == pytest.approx(estimate_heuristic_threshold(c, "train", lift=2.0)["threshold"])
    assert model.describe()["statistics"]["threshold"]["lift"] == 2.0


def _right_half_occluded(grid):
    """A hand batch on `grid` whose cells at x >= 10 m are occluded (M = 0.5 everywhere)."""
    h, w = grid.shape
    obs = np.zeros((h, w), np.uint8)
    obs[:, 20:] = 2  # occluded for x >= 10 m
    return _hand_batch(grid, np.full((h, w), 0.5, np.float32), obs)


def test_sample_quality_by_hand():
    grid = _grid()
    batch = _right_half_occluded(grid)
    t = torch.arange(11, dtype=torch.float64) * 0.5
    n = 4  # A: hidden car in occluded space; B: hidden car in free space; C: hidden pedestrian; D: visible car
    xy = torch.zeros(1, n, 11, 2, dtype=torch.float64)
    for i, (x0, y0) in enumerate(((15.0, 0.0), (5.0, 3.0), (20.0, -3.0), (25.0, 5.0))):
        xy[0, i, :, 0] = x0 + 2.0 * t
        xy[0, i, :, 1] = y0
    batch.agents_xy, batch.agents_mask = xy, torch.ones(1, n, 11, dtype=torch.bool)
    batch.agents_category = torch.tensor([[0, 0, 1, 0]])
    batch.agents_valid = torch.ones(1, n, dtype=torch.bool)
    batch.agents_visible = torch.tensor([[False, False, False, True]])
    # Samples: A shifted 1 m sideways (ADE 1), one 10 m off every start, one of weight 0 on A.
    sx = torch.stack([xy[0, 0] + torch.tensor([0.0, 1.0], dtype=torch.float64), xy[0, 0] + 10.0, xy[0, 0]])[None]
    sm = torch.ones(1, 3, 11, dtype=torch.bool)
    sw = torch.tensor([[0.3, 0.1, 0.0]], dtype=torch.float64)
    from bivo.evaluation.sample_quality import sample_quality

    q = sample_quality(batch, sx, sm, sw, grid, category_codes=[0], radius_m=2.0)
    assert q["truth_agents"].tolist() == [1.0]  # only A: B starts in free space, C is not a subject, D is seen
    # With category 1 among the subjects (every road user), C counts too.
    assert sample_quality(batch, sx, sm, sw, grid, category_codes=[0, 1])["truth_agents"].tolist() == [2.0]
    assert q["start_precision"].item() == pytest.approx(0.75)  # 0.3 of 0.4 within 2 m of A
    assert q["start_recall"].item() == 1.0 and q["min_ade_m"].item() == pytest.approx(1.0)
    q = sample_quality(batch, sx[:, 1:2], sm[:, 1:2], sw[:, 1:2], grid, category_codes=[0], radius_m=2.0)
    assert q["start_precision"].item() == 0.0 and q["start_recall"].item() == 0.0
    assert q["min_ade_m"].item() == pytest.approx(float(np.hypot(10.0, 10.0)))
    q = sample_quality(batch, sx[:, :0], sm[:, :0], sw[:, :0], grid, category_codes=[0])
    assert all(math.isnan(q[k].item()) for k in ("start_precision", "start_recall", "min_ade_m"))


class _Fixed(OcclusionModel):
    def __init__(self, xy, mask, mass=None):
        self.xy, self.mask, self.mass = xy, mask, mass

    def sample(self, frames_batch):
        return (self.xy, self.mask) if self.mass is None else (self.xy, self.mask, self.mass)


def test_sampled_method_weights_and_start_filter():
    grid = _grid()
    batch = _right_half_occluded(grid)
    xy = torch.zeros(1, 4, 11, 2, dtype=torch.float64)
    xy[0, :, 0, 0] = torch.tensor([15.0, 12.0, 5.0, 20.0])  # the third starts in free space
    mask = torch.ones(1, 4, 11, dtype=torch.bool)
    mask[0, 3] = False  # no sample
    aset = SampledMethod("m", _Fixed(xy, mask), 0.9, grid=grid).agent_set(batch)
    np.testing.assert_allclose(aset.weight[0].numpy(), [0.45, 0.45, 0.0, 0.0])
    aset = SampledMethod("m", _Fixed(xy, mask), 0.9, start_filter=False).agent_set(batch)
    np.testing.assert_allclose(aset.weight[0].numpy(), [0.3, 0.3, 0.3, 0.0])
    mass = torch.tensor([[1.0, 1.0, 1.0, 1.0]], dtype=torch.float64)
    aset = SampledMethod("m", _Fixed(xy, mask, mass), 1.0, start_filter=False).agent_set(batch)
    np.testing.assert_allclose(aset.weight[0].numpy(), [1.0, 1.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="grid"):
        SampledMethod("m", _Fixed(xy, mask), 0.5)


# --------------------------------------------------------------------------------------------
# open loop


def test_oracle_is_the_per_frame_lower_bound(open_loop):
    """Every method picks from the same candidates; the Oracle's cost is the hindsight cost.

    So its hindsight cost is <= any other method's in every frame, exactly up to float rounding
    (the planning cost batches all candidates, the hindsight cost one plan: the sums over agents
    may round differently, ~1e-14 in float64).
    """
    o = open_loop.hindsight["Oracle"]
    assert len(o) >= 50
    np.testing.assert_allclose(open_loop.plan_cost["Oracle"], o, rtol=0, atol=TOL)
    for m, hs in open_loop.hindsight.items():
        assert (o <= hs + TOL).all(), m
    agn = open_loop.hindsight["Occlusion agnostic"]
    assert (agn > o + 1e-6).any()  # the synthetic scenes do hide agents that matter


def test_replay_double_reproduces_the_oracle(open_loop, fused_cache, logged):
    np.testing.assert_allclose(open_loop.hindsight["Replay"], open_loop.hindsight["Oracle"], rtol=0, atol=TOL)
    assert (open_loop.slot["Replay"] == open_loop.slot["Oracle"]).mean() > 0.99
    # With the paper's uniform weights (pi_e / K) it equals the Oracle where a frame hides one agent.
    local = np.arange(len(logged.frame_rows))[logged.ego_future_mask.all(1)][:32]
    batch = collate([logged.frame_data(int(i)) for i in local], torch.float64, "cpu")
    planner = Planner(CFG)
    uni = SampledMethod("u", ReplayOcclusionModel("uniform"), 1.0, start_filter=False).agent_set(batch)
    ora = Oracle().agent_set(batch)
    one = (batch.hidden & batch.agents_mask[:, :, 1:].any(-1)).sum(1) == 1
    w_hidden = uni.weight[:, batch.agents_xy.shape[1]:]
    k = (w_hidden > 0).sum(1)
    np.testing.assert_allclose(w_hidden.sum(1)[k > 0].numpy(), 1.0)
    if one.any():
        a = planner.plan(batch.ego_state, batch.goal, batch.lanes, batch.lanes_mask, uni.xy, uni.mask, uni.weight)
        b = planner.plan(batch.ego_state, batch.goal, batch.lanes, batch.lanes_mask, ora.xy, ora.mask, ora.weight)
        assert (a.slot[one] == b.slot[one]).all()


def test_replay_generator_subject_keeps_hidden_road_users_with_full_futures(fused_cache, logged):
    names = list(fused_cache.attrs["category_names"])
    local = np.arange(len(logged.frame_rows))[logged.ego_future_mask.all(1)][:16]
    batch = collate([logged.frame_data(int(i)) for i in local], torch.float64, "cpu")
    model = ReplayOcclusionModel.generator_subject(names)
    xy, mask = model.sample(batch.model_inputs())
    veh = np.array([n.startswith(("vehicle.", "human.pedestrian.")) for n in names])  # every road user
    cat = batch.agents_category.numpy()
    want = batch.hidden.numpy() & veh[cat] & batch.agents_mask.all(-1).numpy()
    assert want.any() and (~want & batch.hidden.numpy()).any()  # some hidden agents are left out
    np.testing.assert_array_equal(mask.any(-1).numpy(), want)
    np.testing.assert_array_equal(mask.numpy(), want[..., None] & batch.agents_mask.numpy())
    assert torch.equal(xy, batch.agents_xy)
    # Uniform mass: with pi_e = 2 the kept ones share 2 (those that start in occluded cells).
    aset = SampledMethod("b", model, 2.0, grid=fused_cache.ego_grid).agent_set(batch)
    w = aset.weight[:, batch.agents_xy.shape[1]:].numpy()
    has = (w > 0).any(1)
    np.testing.assert_allclose(w[has].sum(1), 2.0)
    assert set(np.flatnonzero((w > 0).ravel())) <= set(np.flatnonzero(want.ravel()))
    assert model.describe()["full_future"] and len(model.describe()["categories"]) == int(veh.sum())


def test_agnostic_equals_oracle_without_hidden_agents(logged):
    """Frames of the cache with their hidden agents removed (every synthetic frame hides some)."""
    local = np.arange(len(logged.frame_rows))[logged.ego_future_mask.all(1)][:32]
    batch = collate([logged.frame_data(int(i)) for i in local], torch.float64, "cpu")
    assert batch.hidden.any()
    batch.agents_valid = batch.agents_valid & batch.agents_visible
    batch.agents_mask = batch.agents_mask & batch.agents_visible[..., None]
    planner = Planner(CFG)
    res = {}
    for m in (Oracle(), OcclusionAgnostic()):
        s = m.agent_set(batch)
        res[m.name] = planner.plan(batch.ego_state, batch.goal, batch.lanes, batch.lanes_mask, s.xy, s.mask, s.weight)
    assert torch.equal(res["Oracle"].slot, res["Occlusion agnostic"].slot)
    assert torch.equal(res["Oracle"].cost, res["Occlusion agnostic"].cost)


def test_critical_scenes_by_independent_recomputation(open_loop, fused_cache, logged):
    """Per scene, agent sets built straight from the cache's rows (cache.frame_agents), batch = one scene."""
    c = fused_cache
    planner = Planner(CFG)
    ego_full = c.frames["ego_future_mask"][:].all(1)
    expected = []
    for s in logged.scenes.tolist():
        frames = [f for f in c.scene_frames(s) if ego_full[f]]
        rows = [c.frame_agents(f) for f in frames]
        n = max(len(r["row"]) for r in rows)
        b = len(frames)
        xy = torch.zeros(b, n, 11, 2, dtype=torch.float64)
        mask = torch.zeros(b, n, 11, dtype=torch.bool)
        vis = torch.zeros(b, n, dtype=torch.bool)
        for j, r in enumerate(rows):
            m = len(r["row"])
            xy[j, :m, 0] = torch.as_tensor(r["state"][:, :2], dtype=torch.float64)
            xy[j, :m, 1:] = torch.as_tensor(r["future"][..., :2], dtype=torch.float64)
            mask[j, :m, 0] = True
            mask[j, :m, 1:] = torch.as_tensor(r["future_mask"])
            vis[j, :m] = torch.as_tensor(r["visible"])
        ego = torch.as_tensor(logged.ego_now[[logged.local(f) for f in frames]])
        goal = torch.as_tensor(c.frames["ego_future"][:][frames, -1], dtype=torch.float64)
        lanes = torch.as_tensor(c.frames["lanes"][:][frames], dtype=torch.float64)
        lmask = torch.as_tensor(c.frames["lanes_mask"][:][frames])
        hs = {}
        for name, m_, w_ in (("oracle", mask, torch.ones(b, n)), ("agnostic", mask & vis[..., None], vis.double())):
            p = planner.plan(ego, goal, lanes, lmask, xy, m_, w_.double())
            hs[name] = planner.hindsight_cost(p.traj, goal, lanes, lmask, xy, mask).total.numpy()
        if (np.abs(hs["agnostic"] - hs["oracle"]) > 1e-6).any():
            expected.append(s)
    got = critical_scenes(open_loop, 1e-6)
    assert got.tolist() == expected
    assert 0 < len(expected) <= len(logged.scenes)


# --------------------------------------------------------------------------------------------
# closed loop


def test_frame_transforms_by_hand():
    # Ego at (10, 5) heading north; the plan moves 2 m ahead at 4 m/s, turning by 0.1 rad.
    pose = np.array([10.0, 5.0, math.pi / 2])
    plan_state = np.array([2.0, 0.0, 0.1, 4.0, 0.0, 1.0, 0.0])
    new_pose, local = step_ego(plan_state, pose)
    np.testing.assert_allclose(new_pose, [10.0, 7.0, math.pi / 2 + 0.1], atol=1e-12)
    np.testing.assert_allclose(local, [0, 0, 0, 4 * math.cos(0.1), -4 * math.sin(0.1), math.cos(0.1),
                                       -math.sin(0.1)], atol=1e-12)
    # A point 3 m ahead of the logged ego is 1 m ahead of the new ego (same heading, 2 m on).
    logged_pose = np.array([10.0, 5.0, math.pi / 2])
    rel = relative_pose(np.array([10.0, 7.0, math.pi / 2]), logged_pose)
    np.testing.assert_allclose(rel, [2.0, 0.0, 0.0], atol=1e-12)
    from bivo.data.geometry import transform_states

    agent = np.array([3.0, 1.0, 0.0, 5.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(transform_states(agent, rel), [1.0, 1.0, 0, 5.0, 0, 0, 0], atol=1e-12)
    world = states_to_world(agent, logged_pose)
    np.testing.assert_allclose(world[:5], [9.0, 8.0, math.pi / 2, 0.0, 5.0], atol=1e-12)
    np.testing.assert_allclose(transform_states(world, logged_pose), agent, atol=1e-12)
    # Grids: a 1-cell shift moves the content one column to the left.
    grid = _grid()
    g = np.zeros(grid.shape, np.uint8)
    g[3, 15] = 7
    out = resample_grid(g, np.array([1.0, 0.0, 0.0]), grid, 0)
    assert out[3, 14] == 7 and out.sum() == 7 and (out[:, -1] == 0).all()
    np.testing.assert_array_equal(resample_grid(g, np.zeros(3), grid, 0), g)
    # M_ego at a new pose: observed cells carry the new observation, cells occluded from both
    # poses the logged M_ego, cells the logged pose saw but the new one does not 0.5.
    fused = np.full(grid.shape, 0.5, np.float32)
    obs_log = np.full(grid.shape, 2, np.uint8)
    obs_log[:, :5] = 0
    fused[:, :5] = 0.0
    fused[2, 8] = 0.9  # driver evidence in occluded space
    obs_new = np.full(grid.shape, 2, np.uint8)
    obs_new[:, 30:] = 1
    m = fused_at_pose(fused, obs_log, obs_new, np.array([-1.0, 0.0, 0.0]), grid)
    assert m[2, 9] == np.float32(0.9) and (m[:, 30:] == 1).all()
    assert (m[:, :6] == 0.5).all() and m[3, 12] == 0.5
    np.testing.assert_array_equal(fused_at_pose(fused, obs_log, obs_log, np.zeros(3), grid), fused)
    # Boxes: the ego (1.73 x 4.084) and cars beside / ahead / diagonal.
    ego = np.array([1.73, 4.084])
    cars = np.array([[0.0, 1.9], [0.0, 1.7], [4.5, 0.0], [4.0, 0.0], [3.5, 2.2]])
    hit = boxes_overlap((0, 0), 0.0, ego, cars, np.array([0, 0, 0, 0, math.pi / 4]), np.tile([1.9, 4.0], (5, 1)))
    assert hit.tolist() == [False, True, False, True, True]


def test_closed_loop_mechanics(fused_cache, logged, open_loop):
    cfg = ReplayConfig(closed_loop_keyframes=13, batch_size=8)
    scenes = logged.scenes[:2]
    sub = LoggedScenes(fused_cache, scenes, read_fused=True)
    planner = Planner(CFG)
    ego_size = np.asarray(fused_cache.attrs["config"]["ego_size_m"])
    with torch.no_grad():
        log = run_closed_loop(sub, None, planner, cfg, policy="log")
        ora = run_closed_loop(sub, Oracle(), planner, cfg)
    for j, s in enumerate(scenes):
        a, _ = sub.scene_span[int(s)]
        n = scene_keyframes(sub, int(s), 13)
        assert log.keyframes[j] == ora.keyframes[j] == n
        assert len(ora.window_cost[j]) == n - 10
        # Following the log reproduces the logged poses; at a logged pose the recomputed line of
        # sight is the cache's own.
        np.testing.assert_allclose(log.executed_world[j][:, :3], sub.ego_pose[a : a + n], atol=1e-9)
        for i in range(n):
            fd = sub.frame_data(a + i, sub.ego_pose[a + i], sub.ego_now[a + i])
            np.testing.assert_array_equal(fd["obs_ogm"], sub.obs_ogm[a + i])
            np.testing.assert_array_equal(fd["fused"], sub.fused[a + i])
            np.testing.assert_array_equal(fd["road"], sub.road[a + i])
            np.testing.assert_array_equal(fd["agents_visible"], sub.a_visible[sub.agents(a + i)])
        # Collisions, recomputed through the world frame from the cache's rows.
        for res in (log, ora):
            ex = res.executed_world[j]
            hits, dmin = set(), math.inf
            for i in range(1, n):
                r = fused_cache.frame_agents(int(sub.frame_rows[a + i]))
                w = states_to_world(r["state"].astype(np.float64), sub.ego_pose[a + i])
                from bivo.data.geometry import transform_states

                loc = transform_states(w, ex[i, :3])
                hit = boxes_overlap((0, 0), 0.0, ego_size, loc[:, :2], loc[:, 2], r["size"])
                hits |= {int(x) for x in r["instance"][hit]}
                dmin = min(dmin, float(np.hypot(loc[:, 0], loc[:, 1]).min()))
            assert res.collisions[j] == hits
            assert res.min_distance_m[j] == pytest.approx(dmin)
        # The first closed-loop step is the open-loop plan of the scene's first frame.
        f0 = int(sub.frame_rows[a])
        k = int(np.flatnonzero(open_loop.frames == f0)[0])
        step1 = states_to_world(open_loop.traj["Oracle"][k, 1], sub.ego_pose[a])
        np.testing.assert_allclose(ora.executed_world[j][1], step1, atol=1e-6)
    assert np.isfinite(ora.mean_window_cost) and ora.n_windows == sum(len(w) for w in ora.window_cost)


# --------------------------------------------------------------------------------------------
# evaluate: files


def test_evaluate_writes_table_json_csv_and_figures(fused_cache, tmp_path):
    out = tmp_path / "plan"
    res = evaluate(
        fused_cache, _methods(fused_cache), out, split="all", closed_loop_keyframes=11, skip_scenes=3, max_scenes=2,
        planner_config=CFG,
    )  # scenes 3 and 4 of the session cache: scene 4 is critical under CFG (its figure is drawn)
    names = ["Oracle", "Occlusion agnostic", "DriverSensor heuristic", "Replay"]
    assert [r["method"] for r in res["table"]] == names
    js = json.loads((out / "plan_results.json").read_text())
    assert js["counts"]["scenes"] == 2 and js["counts"]["critical_scenes"] == len(js["critical_scenes"])
    oracle = js["table"][0]
    assert oracle["open_loop_all_pct"] == 0.0 and oracle["collisions"] >= 0
    for r in js["table"]:
        assert r["open_loop_all"] >= oracle["open_loop_all"] - TOL
        assert math.isfinite(r["closed_loop_all"])
    assert js["training_split"]["pi_e"]["generator"] == pytest.approx(estimate_pi_e(fused_cache))
    assert js["training_split"]["pi_e"]["default_definition"] == "generator"
    with (out / "plan_results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == names
    with (out / "plan_frames.csv").open() as f:
        frames = list(csv.DictReader(f))
    assert len(frames) == 4 * js["counts"]["open_loop_frames"]
    pngs = sorted((out / "figures").glob("*.png"))
    assert len(pngs) == js["counts"]["critical_scenes"] == len(js["figures"]) > 0
    assert all(p.stat().st_size > 10_000 for p in pngs)
    assert "Oracle" in res["text"] and "(+" in res["text"]
    assert "Replay: not a method of the paper" in res["text"]  # the replay row is labelled in the table
    rep = next(r for r in js["table"] if r["method"] == "Replay")
    # Its samples are every hidden agent: each true occluded vehicle is one (recall 1, minADE 0), but
    # pedestrians and agents starting outside occluded space are samples too (precision < 1).
    assert rep["sample_start_recall"] == 1.0 and rep["sample_min_ade_m"] == pytest.approx(0.0, abs=1e-9)
    assert 0.0 < rep["sample_start_precision"] < 1.0
    assert "sample_start_recall" not in js["table"][0] and "samples against the true occluded" in res["text"]
    assert "DriverSensor heuristic" not in [
        line.split(":")[0] for line in res["text"].splitlines() if "not a method" in line
    ]
    assert (out / "plan_text.txt").read_text().startswith("Average hindsight cost")


def test_evaluate_refuses_heuristic_without_fused(cache_path, tmp_path):
    from bivo.data.cache import open_cache

    cache = open_cache(cache_path)
    m = SampledMethod("ds", DriverSensorHeuristic(cache.ego_grid, speed_mps=5.0), 0.5, start_filter=False)
    with pytest.raises(ValueError, match="fused/ego_ogm"):
        evaluate(cache, [m], tmp_path, split="all", closed_loop=False, max_scenes=1)



def test_generator_grids_follow_the_datamodule_conventions():
    grid = _grid()
    h, w = grid.shape
    obs = np.zeros((h, w), np.uint8)
    obs[0, 0], obs[0, 1] = 1, 2
    b = _hand_batch(grid, np.full((h, w), 0.25, np.float32), obs)
    b.road[0, 0, 2, 2] = 3
    g = generator_grids(b.model_inputs(), "fused")
    assert g["obs"][0, 0, :3].tolist() == [1.0, 0.5, 0.0] and g["road"].max() == 1.0
    assert g["cond"].shape == (1, 1, h, w) and float(g["cond"][0, 0, 5, 5]) == 0.25
    assert torch.equal(generator_grids(b.model_inputs(), "obs")["cond"][:, 0], g["obs"])


def test_evaluate_plan_without_artifacts_is_one_line(tmp_path):
    import subprocess
    import sys

    from bivo.synth.dataset import SynthConfig  # noqa: F401  (the CLI must fail before any work)

    r = subprocess.run([sys.executable, "-m", "bivo.cli.main", "evaluate", "plan", "--cache", str(tmp_path / "none"),
                        "--artifacts", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode != 0 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
