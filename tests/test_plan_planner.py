"""The planner end to end: choices, fallbacks, batching, hindsight cost, standalone imports."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from dataclasses import replace

import pytest
import torch

from bivo.plan import Planner, PlannerConfig, agent_set, brake_trajectory, hindsight_cost

F64 = torch.float64
K = 11
P = 40
CFG = PlannerConfig()
LANE_SLOT_CENTRE_A0 = 1 * 8 + 4  # offset 0 m (index 1), a = 0 (index 4) on row 0


def rows(*specs, n_rows=3):
    """Lane rows [1, n_rows, P, 3]: ('straight', y) along +x, or ('arc', radius) turning left."""
    lanes = torch.zeros(1, n_rows, P, 3, dtype=F64)
    mask = torch.zeros(1, n_rows, P, dtype=torch.bool)
    s = torch.arange(P, dtype=F64) * 2.0 - 10.0
    for i, (kind, v) in enumerate(specs):
        if kind == "straight":
            lanes[0, i, :, 0], lanes[0, i, :, 1] = s, v
        else:
            th = s / v
            lanes[0, i, :, 0], lanes[0, i, :, 1], lanes[0, i, :, 2] = v * torch.sin(th), v * (1 - torch.cos(th)), th
        mask[0, i] = True
    return lanes, mask


def ego(v0=10.0):
    return torch.tensor([[0.0, 0.0, 0.0, v0, 0.0, 0.0, 0.0]], dtype=F64)


def agents(*trajs, n=3):
    """Agents [1, n, K, 2] from [K, 2] tensors, the rest masked out; weight 1."""
    xy = torch.zeros(1, n, K, 2, dtype=F64)
    mask = torch.zeros(1, n, K, dtype=torch.bool)
    for i, t in enumerate(trajs):
        xy[0, i], mask[0, i] = t, True
    return xy, mask, torch.ones(1, n, dtype=F64)


def test_straight_lane_goal_ahead_picks_constant_speed_centre_plan():
    lanes, mask = rows(("straight", 0.0))
    res = Planner().plan(ego(10.0), torch.tensor([[50.0, 0.0, 0.0]], dtype=F64), lanes, mask)
    assert res.slot.item() == LANE_SLOT_CENTRE_A0 and not res.fallback.item()
    i = res.index.item()
    assert res.candidates.accel_mps2[0, i] == 0.0 and res.candidates.offset_m[0, i] == 0.0
    assert res.candidates.lane[0, i] == 0
    t = torch.arange(K, dtype=F64) * 0.5
    torch.testing.assert_close(res.traj[0, :, 0], 10.0 * t)
    torch.testing.assert_close(res.traj[0, :, 1:3], torch.zeros(K, 2, dtype=F64))
    assert res.cost.item() < 1e-12
    assert (res.costs[0, res.candidates.valid[0]] > res.cost).sum() == res.candidates.valid.sum() - 1


def test_agent_on_the_path_changes_the_plan():
    lanes, mask = rows(("straight", 0.0))
    goal = torch.tensor([[50.0, 0.0, 0.0]], dtype=F64)
    planner = Planner()
    free = planner.plan(ego(10.0), goal, lanes, mask)
    blocker = agents(free.traj[0, :, :2].clone())  # drives exactly where the free plan goes
    res = planner.plan(ego(10.0), goal, lanes, mask, *blocker)
    assert res.slot.item() != LANE_SLOT_CENTRE_A0
    i = res.index.item()
    # a = -1 and a = +1 tie exactly here (the blocker is passed or trailed symmetrically); float
    # rounding picks one of them.
    assert res.candidates.accel_mps2[0, i] != 0 or res.candidates.offset_m[0, i] != 0
    old = res.slot[0].new_tensor(LANE_SLOT_CENTRE_A0)
    old_cost = res.costs[0, (res.candidates.slot[0] == old).nonzero().item()]
    assert old_cost > 20.0 * 9  # nearly phi = 1 at all 10 future states
    assert res.cost.item() < old_cost.item()
    assert res.terms.collision.item() < old_cost.item()


def _frames():
    """Four different frames, padded to the same rows and agents."""
    t = torch.arange(K, dtype=F64) * 0.5
    f = []
    lanes, mask = rows(("straight", 0.0), ("straight", 3.5))
    f.append(
        (
            ego(10.0),
            torch.tensor([[50.0, 0.0, 0.0]], dtype=F64),
            lanes,
            mask,
            agents(torch.stack([30.0 + 2.0 * t, torch.zeros(K, dtype=F64)], -1)),
        )
    )
    lanes, mask = rows(("arc", 40.0))
    f.append(
        (
            ego(6.0),
            torch.tensor([[40 * math.sin(0.75), 40 * (1 - math.cos(0.75)), 0.75]], dtype=F64),
            lanes,
            mask,
            agents(),
        )
    )
    lanes, mask = rows()  # no lanes at all: the grid
    f.append(
        (
            ego(8.0),
            torch.tensor([[40.0, 1.0, 0.0]], dtype=F64),
            lanes,
            mask,
            agents(torch.stack([20.0 + 0 * t, torch.full((K,), 0.5, dtype=F64)], -1)),
        )
    )
    lanes, mask = rows(("straight", 0.0), ("straight", -3.5), ("straight", 3.5))
    xy, am, _ = agents(
        torch.stack([5.0 + 10.0 * t, torch.full((K,), -3.5, dtype=F64)], -1),
        torch.stack([60.0 - 8.0 * t, torch.full((K,), 3.5, dtype=F64)], -1),
        torch.stack([25.0 + 0 * t, torch.full((K,), 0.3, dtype=F64)], -1),
    )
    w = torch.tensor([[1.0, 0.5, 0.5]], dtype=F64)
    f.append((ego(12.0), torch.tensor([[55.0, -3.5, 0.0]], dtype=F64), lanes, mask, (xy, am, w)))
    return f


def test_batched_equals_per_frame():
    frames = _frames()
    planner = Planner()
    singles = [planner.plan(e, g, ln, lm, *ag) for e, g, ln, lm, ag in frames]
    cat = lambda i: torch.cat([fr[i] for fr in frames])  # noqa: E731
    agents_b = [torch.cat([fr[4][i] for fr in frames]) for i in range(3)]
    batch = planner.plan(cat(0), cat(1), cat(2), cat(3), *agents_b)
    assert batch.candidates.uses_lanes.tolist() == [True, True, False, True]
    for b, one in enumerate(singles):
        assert batch.slot[b] == one.slot[0] and batch.fallback[b] == one.fallback[0]
        torch.testing.assert_close(batch.traj[b], one.traj[0])
        torch.testing.assert_close(batch.cost[b], one.cost[0])
        for name, v in batch.terms.as_dict().items():
            torch.testing.assert_close(v[b], one.terms.as_dict()[name][0])
        # Same costs for every valid candidate, matched by slot.
        vb = batch.candidates.valid[b]
        vo = one.candidates.valid[0]
        assert batch.candidates.slot[b, vb].tolist() == one.candidates.slot[0, vo].tolist()
        torch.testing.assert_close(batch.costs[b, vb], one.costs[0, vo])


def test_compaction_does_not_change_the_plan():
    frames = _frames()
    cat = lambda i: torch.cat([fr[i] for fr in frames])  # noqa: E731
    agents_b = [torch.cat([fr[4][i] for fr in frames]) for i in range(3)]
    a = Planner().plan(cat(0), cat(1), cat(2), cat(3), *agents_b)
    full = Planner(replace(CFG, compact=False)).plan(cat(0), cat(1), cat(2), cat(3), *agents_b)
    assert full.candidates.num == 3 * 24 + 360 and a.candidates.num < full.candidates.num
    assert a.slot.tolist() == full.slot.tolist() and (full.index == full.slot).all()
    torch.testing.assert_close(a.cost, full.cost)


def test_no_lane_fallback_plan():
    masked, masked_mask = rows()
    empty = torch.zeros(1, 0, P, 3, dtype=F64)  # no rows at all
    for lanes, mask in ((masked, masked_mask), (empty, torch.zeros(1, 0, P, dtype=torch.bool))):
        res = Planner().plan(ego(10.0), torch.tensor([[50.0, 0.0, 0.0]], dtype=F64), lanes, mask)
        assert res.candidates.uses_lanes.tolist() == [False] and not res.fallback.item()
        # Grid slot dx = 0, dy = 0, a = 0, dyaw = 0: straight on at 10 m/s, exactly the goal.
        assert res.slot.item() == lanes.shape[1] * 24 + ((1 * 5 + 2) * 8 + 4) * 3 + 1
        torch.testing.assert_close(res.traj[0, -1, :5], torch.tensor([50.0, 0.0, 0.0, 10.0, 0.0], dtype=F64))
        assert res.cost.item() < 1e-12


def test_no_feasible_candidate_brakes_and_flags():
    lanes, mask = rows(("straight", 0.0))
    e = torch.cat([ego(35.0), ego(10.0)])  # 35 m/s is beyond the 30 m/s limit at state 0
    goal = torch.tensor([[175.0, 0.0, 0.0], [50.0, 0.0, 0.0]], dtype=F64)
    res = Planner().plan(e, goal, lanes.expand(2, -1, -1, -1), mask.expand(2, -1, -1))
    assert res.fallback.tolist() == [True, False]
    assert res.index[0] == -1 and res.slot[0] == -1 and res.slot[1] == LANE_SLOT_CENTRE_A0
    torch.testing.assert_close(res.traj[0], brake_trajectory(e, CFG)[0])
    assert torch.isfinite(res.cost).all()


def test_hindsight_cost_uses_every_true_future():
    lanes, mask = rows(("straight", 0.0))
    goal = torch.tensor([[50.0, 0.0, 0.0]], dtype=F64)
    t = torch.arange(K, dtype=F64) * 0.5
    visible = torch.stack([40.0 + 10.0 * t, torch.full((K,), 3.5, dtype=F64)], -1)
    occluded = torch.stack([25.0 + 0 * t, torch.zeros(K, dtype=F64)], -1)  # stopped on the lane
    planner = Planner()
    res = planner.plan(ego(10.0), goal, lanes, mask, *agents(visible, n=1))
    h_vis = planner.hindsight_cost(res.traj, goal, lanes, mask, *agents(visible, n=1)[:2])
    torch.testing.assert_close(h_vis.total, res.cost)  # same agents, same weights: same cost
    all_xy, all_mask, _ = agents(visible, occluded, n=2)
    h_all = hindsight_cost(res.traj, goal, lanes, mask, all_xy, all_mask)
    assert h_all.collision.item() > res.terms.collision.item() + 1.0
    torch.testing.assert_close(h_all.lane, res.terms.lane)
    oracle = planner.plan(ego(10.0), goal, lanes, mask, all_xy, all_mask, torch.ones(1, 2, dtype=F64))
    assert oracle.cost.item() <= h_all.total.item()  # the oracle's plan is best in hindsight


def test_agent_set_weights():
    vis = torch.zeros(2, 3, K, 2)
    vis_mask = torch.ones(2, 3, K, dtype=torch.bool)
    samp = torch.zeros(2, 4, K, 2)
    samp_mask = torch.ones(2, 4, K, dtype=torch.bool)
    samp_mask[1, 2:] = False  # frame 1 has 2 samples
    xy, mask, w = agent_set(vis, vis_mask, samp, samp_mask, pi_e=0.6)
    assert xy.shape == (2, 7, K, 2) and mask.shape == (2, 7, K)
    torch.testing.assert_close(w, torch.tensor([[1, 1, 1, 0.15, 0.15, 0.15, 0.15], [1, 1, 1, 0.3, 0.3, 0, 0]]))
    _, _, w0 = agent_set(vis, vis_mask, samp, samp_mask, pi_e=0.0)  # occlusion-agnostic
    assert (w0[:, 3:] == 0).all()


def test_bad_inputs_raise_one_line_errors():
    lanes, mask = rows(("straight", 0.0))
    planner = Planner()
    goal = torch.tensor([[50.0, 0.0, 0.0]], dtype=F64)
    with pytest.raises(ValueError, match="ego_state"):
        planner.plan(ego()[:, :4], goal, lanes, mask)
    with pytest.raises(ValueError, match="goal"):
        planner.plan(ego(), goal[:, :2], lanes, mask)
    with pytest.raises(ValueError, match="frames \\[0\\]"):
        planner.plan(ego(float("nan")), goal, lanes, mask)
    with pytest.raises(ValueError, match="agents_xy"):
        planner.plan(ego(), goal, lanes, mask, torch.zeros(1, 2, 5, 2), torch.ones(1, 2, 5), torch.ones(1, 2))


def test_float32_and_device_agnostic():
    frames = _frames()
    e, g, ln, lm, ag = frames[0]
    ref = Planner().plan(e, g, ln, lm, *ag)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for dev in devices:

        def f32(x, dev=dev):
            return x.to(dev, torch.float32) if x.is_floating_point() else x.to(dev)

        res = Planner().plan(f32(e), f32(g), f32(ln), f32(lm), *(f32(a) for a in ag))
        assert res.traj.dtype == torch.float32 and res.traj.device.type == dev
        assert res.slot.item() == ref.slot.item()
        torch.testing.assert_close(res.cost.cpu().double(), ref.cost, rtol=1e-4, atol=1e-4)


BLOCKED = ("lightning", "pytorch_lightning", "bivo.models", "bivo.evaluation", "bivo.data.cache", "zarr")


def test_plan_is_standalone_without_lightning_models_or_the_cache():
    code = textwrap.dedent(
        f"""
        import importlib, importlib.abc, pkgutil, sys
        BLOCKED = {BLOCKED!r}

        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if any(name == b or name.startswith(b + ".") for b in BLOCKED):
                    raise ImportError("blocked import: " + name)
                return None

        sys.meta_path.insert(0, Block())
        import torch
        import bivo.plan
        names = sorted(m.name for m in pkgutil.iter_modules(bivo.plan.__path__, "bivo.plan."))
        for name in names:
            importlib.import_module(name)
        from bivo.plan import Planner, agent_set
        lanes = torch.zeros(2, 1, 40, 3)
        lanes[:, 0, :, 0] = torch.arange(40) * 2.0 - 10.0
        mask = torch.ones(2, 1, 40, dtype=torch.bool)
        mask[1] = False
        ego = torch.tensor([[0.0, 0, 0, 10, 0, 0, 0]] * 2)
        goal = torch.tensor([[50.0, 0, 0]] * 2)
        xy, m, w = agent_set(torch.zeros(2, 1, 11, 2), torch.ones(2, 1, 11, dtype=torch.bool),
                             torch.rand(2, 5, 11, 2) * 40, None, pi_e=0.5)
        res = Planner().plan(ego, goal, lanes, mask, xy, m, w)
        assert res.traj.shape == (2, 11, 7) and not res.fallback.any()
        loaded = [k for k in sys.modules if any(k == b or k.startswith(b + ".") for b in BLOCKED)]
        assert not loaded, loaded
        ours = sorted(k for k in sys.modules if k.startswith("bivo"))
        allowed = {{"bivo", "bivo.plan", "bivo.errors"}}
        extra = [k for k in ours if k not in allowed and not k.startswith("bivo.plan.")]
        assert not extra, extra
        print("standalone", len(names), "modules")
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "standalone" in out.stdout


def _random_frames(b: int, n_samples: int, seed: int):
    """Frames as benchmarks/planner.py makes them (float32, lanes, 20 visible agents, samples)."""
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parents[1] / "benchmarks"))
    from planner import make_frames

    return make_frames(b, 20, n_samples, 1.0, seed=seed)


def test_plans_equal_a_dense_reference_on_random_frames():
    """Candidates costed as the previous implementation did (every agent, every pair, float64)."""
    from bivo.plan.cost import trajectory_cost

    for seed in (0, 1):
        ego_, goal, lanes, mask, xy, am, w = _random_frames(6, 1000, seed)
        planner = Planner()
        res = planner.plan(ego_, goal, lanes, mask, xy, am, w)
        cand = planner.candidates(ego_, goal, lanes, mask)
        traj = cand.traj.double()
        base = trajectory_cost(traj, goal.double(), lanes.double(), mask, xy[:, :0].double(), am[:, :0],
                               w[:, :0].double(), CFG).total
        d2 = ((traj[:, :, None, 1:, :2] - xy[:, None, :, 1:].double()) ** 2).sum(-1)
        col = (w[:, None, :, None].double() * am[:, None, :, 1:] * torch.exp(-d2 / 4.0)).sum((-1, -2))
        total = torch.where(cand.valid, base + CFG.w_collision * col, torch.inf)
        assert res.slot.tolist() == cand.slot.gather(1, total.argmin(1, keepdim=True))[:, 0].tolist()
        # float32 planning against float64: the RBF's |e|^2 + |a|^2 - 2 e.a expansion rounds (as before).
        torch.testing.assert_close(res.cost.double(), total.min(1).values, rtol=1e-4, atol=1e-3)
        # Every valid candidate's cost, matched by slot.
        for i in range(6):
            v = res.candidates.valid[i]
            torch.testing.assert_close(res.costs[i, v].double(), total[i, res.candidates.slot[i, v]], rtol=1e-4,
                                       atol=1e-3)


def test_frame_cache_reuses_candidates_only_for_the_same_unchanged_frames():
    ego_, goal, lanes, mask, xy, am, w = _random_frames(3, 200, 2)
    planner, fresh = Planner(), Planner(replace(CFG, frame_cache=0))
    first = planner.plan(ego_, goal, lanes, mask, xy, am, w)
    other_agents = (xy.flip(1), am, w.flip(1))
    again = planner.plan(ego_, goal, lanes, mask, *other_agents)
    assert again.candidates is first.candidates  # reused
    ref = fresh.plan(ego_, goal, lanes, mask, *other_agents)
    assert again.slot.tolist() == ref.slot.tolist()
    torch.testing.assert_close(again.costs, ref.costs)
    torch.testing.assert_close(again.all_terms.collision, ref.all_terms.collision)
    # Changed in place (same object): recomputed, as a fresh planner would.
    goal[:, 1] += 3.5
    moved = planner.plan(ego_, goal, lanes, mask, xy, am, w)
    assert moved.candidates is not first.candidates
    ref = fresh.plan(ego_, goal, lanes, mask, xy, am, w)
    assert moved.slot.tolist() == ref.slot.tolist()
    torch.testing.assert_close(moved.costs, ref.costs)
    # Equal values in another tensor are not the same frames: recomputed (and equal).
    copy = planner.plan(ego_.clone(), goal, lanes, mask, xy, am, w)
    assert copy.candidates is not moved.candidates
    torch.testing.assert_close(copy.costs, moved.costs)


def test_gradients_still_flow_when_an_input_needs_them():
    """Inference mode only when nothing needs a gradient; with one, the same plan and a backward."""
    e, g, ln, lm, (xy, am, w) = _frames()[0]
    planner = Planner()
    ref = planner.plan(e, g, ln, lm, xy, am, w)
    assert ref.cost.is_inference()
    xy_g = xy.clone().requires_grad_(True)
    res = planner.plan(e, g, ln, lm, xy_g, am, w)
    assert not res.cost.is_inference() and res.slot.tolist() == ref.slot.tolist()
    torch.testing.assert_close(res.cost.detach(), ref.cost)
    res.cost.sum().backward()
    assert xy_g.grad is not None and torch.isfinite(xy_g.grad).all()
