"""Statistics of the synthetic scenarios: occlusion is common, hazards are witnessed, the cue is real.

The issue-13 statistics (`bivo.synth.statistics`) are asserted on 40 scenes of seed 0
written by `synthesize`, with tolerances for the smaller sample; docs/synthetic-data.md reports
them on 100 scenes (benchmarks/synth_testbed.py).
"""

from __future__ import annotations

import numpy as np
import pytest

from bivo.data.geometry import rasterize_boxes, to_local
from bivo.data.grid import driver_grid, ego_grid
from bivo.data.occlusion import line_of_sight
from bivo.synth.annotate import annotated_keyframes, sensor_view
from bivo.synth.dataset import SynthConfig, _annotation, synthesize
from bivo.synth.mapjson import MAP_NAMES, build_map
from bivo.synth.scenarios import ScenarioConfig, simulate_scene
from bivo.synth.statistics import dataset_statistics

N_SCENES = 30
N_STATS = 40
DT = 0.5


def _simulate(n: int, cfg: ScenarioConfig, stream: int = 1) -> list:
    maps = [build_map(name, 0) for name in MAP_NAMES]
    out = []
    for i in range(n):
        rng = np.random.default_rng([0, i, stream])
        m = maps[i % len(maps)]
        out.append(simulate_scene(m.sites[int(rng.integers(len(m.sites)))], cfg, rng))
    return out


@pytest.fixture(scope="module")
def scenes():
    return _simulate(N_SCENES, ScenarioConfig())


@pytest.fixture(scope="module")
def hazard_scenes():
    """Scenes that all try to plant a hazard (witness share as by default)."""
    return _simulate(16, ScenarioConfig(hazard_fraction=1.0), stream=2)


@pytest.fixture(scope="module")
def stats_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth-stats") / "ds"
    synthesize(root, SynthConfig(scenes=N_STATS, seed=0), workers=2, progress=False)
    return root


@pytest.fixture(scope="module")
def stats(stats_root):
    return dataset_statistics(stats_root)


def _frame_los(scene, k):
    """Visible flags of the agents present at keyframe k (line of sight from the ego)."""
    grid = ego_grid()
    idx = [i for i, a in enumerate(scene.agents) if a.present[k] and a.role != "object"]
    xy = np.array([scene.agents[i].xy[k] for i in idx]).reshape(-1, 2)
    yaw = np.array([scene.agents[i].yaw[k] for i in idx])
    size = np.array([scene.agents[i].size[:2] for i in idx]).reshape(-1, 2)
    local = to_local(xy, scene.ego[k])
    labels = rasterize_boxes(local, yaw - scene.ego[k, 2], size, grid)
    _, visible = line_of_sight(labels, grid, len(idx))
    inside = grid.points_to_cells(local)[2]
    return idx, local, visible, inside


def test_occlusion_is_common_but_relevant_hidden_agents_are_rare(scenes):
    hidden_any, relevant = [], []
    for sc in scenes:
        K = len(sc.times)
        for k in range(0, K - 10, 2):
            idx, local, visible, inside = _frame_los(sc, k)
            hidden = inside & ~visible
            hidden_any.append(hidden.any())
            # Relevant: a hidden road user that comes within 3 m of where the ego will be.
            ego_future = sc.ego[k:k + 11, :2]
            rel = False
            for j in np.flatnonzero(hidden):
                a = sc.agents[idx[j]]
                if a.role not in ("mover", "ped"):
                    continue
                fut = a.xy[k:k + 11]
                ok = a.present[k:k + 11]
                d = np.hypot(*(fut[ok, None, :] - ego_future[None, :, :]).transpose(2, 0, 1))
                if d.size and d.min() < 3.0:
                    rel = True
                    break
            relevant.append(rel)
    frac_hidden, frac_rel = np.mean(hidden_any), np.mean(relevant)
    assert frac_hidden > 0.6, frac_hidden  # something is behind something in most frames
    assert 0.01 < frac_rel < 0.35, frac_rel  # but a hidden agent that matters is the exception


def test_planted_hazards_make_the_ego_brake(scenes, hazard_scenes):
    """Scenes whose planted hazard held (the fixture that plants one in every scene) against the
    ordinary scenes without one: the ego brakes hard (below -2 m/s^2) more often."""
    def hard(sc) -> bool:
        return bool((np.diff(sc.ego_speed) / np.diff(sc.times)).min() < -2.0)

    hard_crit = [hard(sc) for sc in hazard_scenes if sc.hazard]
    hard_other = [hard(sc) for sc in scenes if not sc.hazard]
    assert len(hard_crit) >= 5 and len(hard_other) >= 15
    assert np.mean(hard_crit) > np.mean(hard_other)
    assert np.mean(hard_crit) > 0.4


def test_drivers_slow_for_what_is_ahead_of_them(scenes):
    """The people-as-sensors cue: braking drivers have an agent ahead far more often."""
    ahead_when_braking, ahead_when_cruising = [], []
    for sc in scenes:
        for i, a in enumerate(sc.agents):
            if a.role != "mover" or a.kind == "bicycle":
                continue
            for k in range(1, len(sc.times) - 1):
                if not (a.present[k - 1] and a.present[k + 1]):
                    continue
                acc = (a.speed[k + 1] - a.speed[k - 1]) / (sc.times[k + 1] - sc.times[k - 1])
                others = [b for j, b in enumerate(sc.agents) if j != i and b.present[k] and b.role != "parked"]
                if others:
                    loc = to_local(np.array([b.xy[k] for b in others]), np.array([*a.xy[k], a.yaw[k]]))
                    # Within the 20 x 30 m driver grid ahead, near the lane.
                    ahead = bool(np.any((loc[:, 0] > 0) & (loc[:, 0] < 30 + a.size[1] / 2) & (np.abs(loc[:, 1]) < 3)))
                else:
                    ahead = False
                if acc < -1.0:
                    ahead_when_braking.append(ahead)
                elif abs(acc) < 0.2 and a.speed[k] > 6.0:
                    ahead_when_cruising.append(ahead)
    assert len(ahead_when_braking) > 50 and len(ahead_when_cruising) > 50
    p_b, p_c = np.mean(ahead_when_braking), np.mean(ahead_when_cruising)
    assert p_b > 0.6, p_b
    assert p_b > 1.5 * p_c, (p_b, p_c)


def test_motion_is_physically_plausible(scenes):
    for sc in scenes:
        for a in sc.agents:
            ok = a.present
            if ok.sum() < 3:
                continue
            t = sc.times[ok]
            v = a.speed[ok]
            acc = np.diff(v) / np.diff(t)
            yaw_rate = np.diff(np.unwrap(a.yaw[ok])) / np.diff(t)
            if a.role == "mover":
                assert v.max() < 20.0 and np.abs(acc).max() < 8.5
                if a.kind != "bicycle":
                    assert np.abs(yaw_rate[v[1:] > 1.0]).max(initial=0) < 1.3
            elif a.role == "ped":  # scripted: pedestrians, and cyclists crossing the road
                assert v.max() < (2.5 if a.category.startswith("human.") else 6.5)
            else:
                assert v.max() == 0.0
        ego_acc = np.diff(sc.ego_speed) / np.diff(sc.times)
        assert sc.ego_speed.max() < 16.0 and ego_acc.min() > -8.5 and ego_acc.max() < 3.0


def test_sizes_and_categories_are_realistic(scenes):
    sizes: dict[str, list] = {}
    for sc in scenes:
        for a in sc.agents:
            sizes.setdefault(a.category, []).append(a.size)
    car = np.array(sizes["vehicle.car"])
    assert 1.6 < np.median(car[:, 0]) < 2.2 and 4.0 < np.median(car[:, 1]) < 5.5
    ped = np.array(sizes["human.pedestrian.adult"])
    assert 0.5 < np.median(ped[:, 0]) < 0.9 and 1.5 < np.median(ped[:, 2]) < 2.0
    assert np.median(np.array(sizes["vehicle.truck"])[:, 1]) > 6.0
    assert {"vehicle.car", "vehicle.truck", "human.pedestrian.adult"} <= set(sizes)


def test_tracks_have_gaps_and_agents_come_and_go(nusc):
    gaps = appear = 0
    for inst in nusc.instance:
        ks, tok = [], inst["first_annotation_token"]
        while tok:
            ann = nusc.get("sample_annotation", tok)
            ks.append(nusc.get("sample", ann["sample_token"])["timestamp"])
            tok = ann["next"]
        dt = np.diff(ks) / 1e6
        gaps += bool(np.any(dt > 0.75))
        appear += len(ks) < 40
    assert gaps > 0 and appear > len(nusc.instance) * 0.3
    per_sample = [len(s["anns"]) for s in nusc.sample]
    assert 15 < np.mean(per_sample) < 70  # tens of agents per keyframe, as in nuScenes (34 on average)


# --------------------------------------------------------------------------------------------
# Issue 13: witnessed hazards, reacting traffic, annotation, statistics


def test_statistics_of_the_test_bed(stats):
    """Item 5 on 40 scenes of seed 0 (docs/synthetic-data.md, "Statistics": 100 scenes, targets).

    Bounds: the 2.5 % / 97.5 % quantiles of each statistic over 40-scene samples drawn with
    replacement from the 100-scene set (300 scene-bootstrap draws), rounded outward; this
    fixture (the first 40 of those scenes) measures lift 2.47, witnessed 0.33 of 21 hazards,
    31.4 annotations, 4.6 hidden agents per keyframe, 58 % standing drivers.
    """
    assert stats["hazards"] >= 9  # 100 scenes: 45; 40-scene samples 9..29
    # 18 hazards in 40 scenes pin the share loosely: samples 0.13..0.76 around 0.42 (100 scenes).
    assert stats["hazard_witnessed_share"] >= 0.13, stats["hazard_witnessed_share"]
    assert stats["lift"] >= 1.4, stats["lift"]  # samples 1.41..2.82 around 1.89 (100 scenes)
    # Braking drivers have a moving hidden agent in their grid more often than cruising ones
    # (samples 0.38..0.55 against 0.16..0.32).
    assert stats["p_moving_hidden_braking"] > stats["p_moving_hidden_cruising"] + 0.1
    # nuScenes trainval's 34 +- 25 % (the target); samples 28.9..36.0 around 32.3.
    assert 34 * 0.75 <= stats["annotations_per_keyframe"] <= 34 * 1.25, stats["annotations_per_keyframe"]
    assert stats["standing_driver_share"] < 0.64  # samples 0.51..0.63; 64 % before issue 13
    assert 1.0 < stats["hidden_per_keyframe"] < 6.5  # samples 4.3..6.3; 8.6 before: unseen agents are not annotated
    assert stats["braking_samples"] > 200 and stats["cruising_samples"] > 200
    # Every unwitnessed hazard has exactly one reason (`statistics.UNWITNESSED`).
    why = stats["unwitnessed_hazards"]
    assert sum(why.values()) == stats["hazards"] - stats["hazards_witnessed"], why


def test_scene_bootstrap_equals_summaries_of_resampled_scenes(stats_root, stats):
    """The vectorized bootstrap against `summarize` of each resampled scene list (same draws)."""
    from bivo.synth.statistics import BOOTSTRAPPED, StatsConfig, scene_bootstrap, scene_table, summarize

    per_scene, ann, kf = scene_table(stats_root)
    draws = 40
    got = scene_bootstrap(per_scene, ann, kf, draws=draws, level=0.8, seed=3)
    idx = np.random.default_rng(3).integers(0, len(per_scene), (draws, len(per_scene)))
    summaries = [summarize([per_scene[i] for i in row], sum(ann[i] for i in row), sum(kf[i] for i in row),
                           StatsConfig()) for row in idx]
    for key in BOOTSTRAPPED:
        v = np.array([s[key] for s in summaries], float)
        want = np.quantile(v[np.isfinite(v)], [0.1, 0.9])
        np.testing.assert_allclose(got[key], want, rtol=1e-12, err_msg=key)
    # The full statistics carry 95 % intervals that hold their own point estimates.
    for key in BOOTSTRAPPED:
        lo, hi = stats["intervals"][key]
        assert lo <= stats[key] <= hi, (key, lo, stats[key], hi)


def _visible(scene, k):
    idx, _, visible, _ = _frame_los(scene, k)
    return dict(zip(idx, visible, strict=True))


def test_witnesses_react_in_view_before_the_hazard_reaches_the_ego_lane(hazard_scenes):
    planted = [sc for sc in hazard_scenes if sc.hazard]
    witnessed = [sc for sc in planted if sc.hazard.endswith("+witness")]
    # Enough planted hazards to check the witnesses on (9 of the fixture's scenes hold one with
    # the cache's ray line of sight, 10 with the centre rule the synth branch was measured on).
    assert len(planted) >= 8 and len(witnessed) >= 5, [sc.hazard for sc in hazard_scenes]
    dg = driver_grid()
    shown = []
    for sc in witnessed:
        info = sc.hazard_info
        lead = info["t_enter_ego_lane"] - info["t_react"]
        assert 1.0 - 0.05 <= lead <= 3.0 + 0.05, lead  # it reacts 1-3 s before the hazard reaches the ego's lane
        h = next(i for i, a in enumerate(sc.agents) if a.tag == "hazard")
        w = next(i for i, a in enumerate(sc.agents) if a.tag == "witness")
        win = np.flatnonzero((sc.times >= info["t_react"]) & (sc.times <= info["t_enter_ego_lane"] + 0.25))
        seen = False
        for k in win:
            vis = _visible(sc, k)
            a = sc.agents[w]
            front = np.array([*(a.xy[k] + a.size[1] / 2 * np.array([np.cos(a.yaw[k]), np.sin(a.yaw[k])])), a.yaw[k]])
            in_grid = dg.points_to_cells(to_local(sc.agents[h].xy[k][None], front))[2][0]
            slowed = a.speed[max(k - 4, 0)] - a.speed[k] > 0.5
            seen |= bool(vis.get(w) and not vis.get(h, False) and in_grid and slowed)
        shown.append(seen)
    # The ego sees the witness slow down with the hidden hazard ahead of it, at some keyframe of
    # the window, for every witnessed hazard: the planter's check (hazards.hazard_holds) asks for
    # it over a run of simulation steps that a keyframe cannot miss. (Checked at 0.5 s steps, it
    # accepted one of the fixture's six whose witness reacted between two keyframes, just before
    # the hazard came into the ego's view.)
    assert all(shown), shown


def test_planted_hazards_are_annotated_while_hidden(hazard_scenes):
    """A planted hazard is in the data while it is hidden: the lidar saw it (walking to where it
    crosses) before it went out of the ego's line of sight, so nuScenes' rule (boxes from the
    first sighting on, annotate.py) gives it a box at a keyframe where the ego cannot see it."""
    planted = [sc for sc in hazard_scenes if sc.hazard]
    assert planted
    for sc in planted:
        _, keep = _annotation(sc, ScenarioConfig(), np.random.default_rng(0))
        h = next(i for i, a in enumerate(sc.agents) if a.tag == "hazard")
        t_c = sc.hazard_info["t_enter_ego_lane"]
        win = np.flatnonzero((sc.times >= t_c - 2.5) & (sc.times <= t_c))
        hidden_boxes = [k for k in win if keep[h, k] and not _visible(sc, k).get(h, True)]
        assert hidden_boxes, (sc.hazard, t_c)


def test_cue_drivers_yield_to_a_pedestrian_the_ego_does_not_see_in_time(scenes):
    """Cue events (cues.py): the driver slows with the pedestrian in its driver grid, in the ego's
    line of sight, while the pedestrian is hidden from the ego at some of those keyframes."""
    dg = driver_grid()
    events = reacted = hidden_then = 0
    for sc in scenes:
        peds = [i for i, a in enumerate(sc.agents) if a.tag == "cue"]
        drivers = [i for i, a in enumerate(sc.agents) if a.tag == "cue driver"]
        assert len(peds) == len(drivers) == sc.cue_events
        for p in peds:
            events += 1
            ok = hid = False
            for d in drivers:
                a = sc.agents[d]
                for k in range(4, len(sc.times)):
                    if not (a.present[k] and sc.agents[p].present[k]):
                        continue
                    front = np.array([*(a.xy[k] + a.size[1] / 2 * np.array([np.cos(a.yaw[k]), np.sin(a.yaw[k])])),
                                      a.yaw[k]])
                    if not dg.points_to_cells(to_local(sc.agents[p].xy[k][None], front))[2][0]:
                        continue
                    if a.speed[k - 4] - a.speed[k] > 1.0:  # slowed by more than 1 m/s over 2 s
                        vis = _visible(sc, k)
                        ok |= bool(vis.get(d))
                        hid |= bool(vis.get(d) and not vis.get(p, False))
            reacted += ok
            hidden_then += hid
    assert events >= 10, events
    assert reacted >= 0.7 * events, (reacted, events)
    assert hidden_then >= 0.3 * events, (hidden_then, events)


def test_witness_share_sets_the_share_of_witnessed_hazards():
    none = _simulate(6, ScenarioConfig(hazard_fraction=1.0, witness_share=0.0), stream=3)
    every = _simulate(6, ScenarioConfig(hazard_fraction=1.0, witness_share=1.0), stream=3)
    assert sum(bool(sc.hazard) for sc in none) >= 4 and sum(bool(sc.hazard) for sc in every) >= 3
    assert not any("+witness" in sc.hazard or any(a.tag == "witness" for a in sc.agents) for sc in none)
    assert all(sc.hazard.endswith("+witness") for sc in every if sc.hazard)


def test_the_lidar_cast_by_hand():
    """Boxes as prisms, rays from LIDAR_TOP (1.84 m up): a truck hides a car behind it; a car hides
    most of a car behind it but not its roof, nor a person's head; a truck shows over a car."""
    ego = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    # Keyframe 0: truck at 10 m, car behind it. Keyframe 1: car at 10 m, then car, truck, pedestrian.
    xy = np.zeros((5, 2, 2))
    xy[:, 0, 0] = [10.0, 17.0, 100.0, 100.0, 100.0]
    xy[:, 1, 0] = [10.0, 16.0, 30.0, 13.5, 100.0]
    size = np.array([[2.5, 8.0, 3.5], [1.9, 4.6, 1.5], [2.5, 8.0, 3.5], [0.6, 0.6, 1.8], [1.9, 4.6, 1.5]])
    present = np.array([[True, True], [True, True], [False, True], [False, True], [False, False]])
    size1 = size.copy()
    size1[0] = [1.9, 4.6, 1.5]  # at keyframe 1 the first box is a car: one size per agent, so two casts
    v0 = sensor_view(ego[:1], xy[:, :1], np.zeros((5, 1)), size, present[:, :1], range_m=65.0)
    v1 = sensor_view(ego[1:], xy[:, 1:], np.zeros((5, 1)), size1, present[:, 1:], range_m=65.0)
    assert v0.visible_fraction[0, 0] == 1.0 and v0.visible_fraction[1, 0] == 0.0  # hidden behind the truck
    assert v0.num_lidar_pts[1, 0] == 0 and v0.visibility[1, 0] == 1 and not v0.sighted[1, 0]
    f = v1.visible_fraction[:, 0]
    assert 0.0 < f[1] < 0.4 and v1.visibility[1, 0] == 1  # the second car's roof only
    assert 0.2 < f[2] < 1.0  # the truck's upper part shows over the car
    assert f[3] > 0.0 and v1.sighted[3, 0]  # and the pedestrian's head
    assert v1.visibility[0, 0] == 4 and v1.num_lidar_pts[0, 0] > v1.num_lidar_pts[2, 0] > 0  # nearer, more points
    # Never seen: never annotated; the window runs from the first to the last sighting.
    keep = annotated_keyframes(v0, present[:, :1], 65.0, 40.0, 0.0, np.random.default_rng(0))
    assert keep[:, 0].tolist() == [True, False, False, False, False]
    assert not v0.sighted[4].any() and not v1.sighted[4].any()  # absent boxes are never sighted


def test_annotation_spans_first_to_last_sighting(scenes):
    cfg = ScenarioConfig()
    for sc in scenes[:8]:
        view, keep = _annotation(sc, cfg, np.random.default_rng(0))
        for a in range(len(sc.agents)):
            seen = np.flatnonzero(view.sighted[a])
            if not len(seen):
                assert not keep[a].any()  # nothing the sensors never saw
                continue
            ks = np.flatnonzero(keep[a])
            if not len(ks):  # seen only at far keyframes that the annotators happened to miss
                assert np.all(view.distance[a, seen] > cfg.dropout_range_m)
                continue
            assert ks.min() >= seen[0] and ks.max() <= seen[-1]
            assert keep[a, seen].sum() >= len(seen) - np.sum(view.distance[a, seen] > cfg.dropout_range_m)
        # Boxes without lidar points exist (followed through occlusion), as in nuScenes.
        assert (view.num_lidar_pts[keep] == 0).any() or not keep.any()


def test_reacting_traffic_stops_for_pedestrians_on_zebra_crossings():
    """Drivers hold before a zebra crossing while a pedestrian on it has yet to pass their lane."""
    from bivo.synth.crossings import CrossingTable
    from bivo.synth.routes import Routes

    site = build_map("boston-seaport", 0).sites[0]
    R = Routes(site.routes)
    ct = CrossingTable(site, R)
    assert ct.n >= 2 and np.isfinite(ct.s).any()
    c = 0
    r = int(np.flatnonzero(np.isfinite(ct.q[:, c]))[0])
    q_lane = ct.q[r, c]
    start = ct.a[c] + 0.5 * ct.u[c]  # on the crossing, just off the curb
    walking = ct.u[c] * 1.4
    assert ct.conflicts(start[None], walking[None])[r, c] == (q_lane - 0.5 < 1.4 * 4.0 or q_lane < 3.5)
    past = ct.a[c] + (q_lane + 3.5) * ct.u[c]  # it has crossed that lane and walks on
    assert not ct.conflicts(past[None], walking[None])[r, c]
    on_lane = ct.a[c] + q_lane * ct.u[c]
    assert ct.conflicts(on_lane[None], np.zeros((1, 2)))[r, c]  # standing in the lane
