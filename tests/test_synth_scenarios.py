"""Statistics of the synthetic scenarios: occlusion is common, hazards are rare, the cue is real."""

from __future__ import annotations

import numpy as np
import pytest

from bivo.data.geometry import rasterize_boxes, to_local
from bivo.data.grid import ego_grid
from bivo.data.occlusion import line_of_sight
from bivo.data.synth.mapjson import MAP_NAMES, build_map
from bivo.data.synth.scenarios import ScenarioConfig, simulate_scene

N_SCENES = 30
DT = 0.5


@pytest.fixture(scope="module")
def scenes():
    maps = [build_map(name, 0) for name in MAP_NAMES]
    out = []
    for i in range(N_SCENES):
        rng = np.random.default_rng([0, i, 1])
        m = maps[i % len(maps)]
        out.append(simulate_scene(m.sites[int(rng.integers(len(m.sites)))], ScenarioConfig(), rng))
    return out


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


def test_planted_hazards_make_the_ego_brake(scenes):
    hard_crit, hard_other = [], []
    for sc in scenes:
        acc = np.diff(sc.ego_speed) / np.diff(sc.times)
        (hard_crit if sc.hazard else hard_other).append(acc.min() < -2.0)
    assert sum(1 for sc in scenes if sc.hazard) >= 5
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
