"""Planning cost terms against hand computations."""

from __future__ import annotations

import math
from dataclasses import replace

import torch

from bivo.plan.config import PlannerConfig
from bivo.plan.cost import collision_term, control_terms, trajectory_cost
from bivo.plan.lanes import LaneRows, nearest_lane

F64 = torch.float64
CFG = PlannerConfig()
K = 11
P = 40


def straight_lane(y=0.0, yaw=0.0, b=1):
    s = torch.arange(P, dtype=F64) * 2.0
    lanes = torch.zeros(b, 1, P, 3, dtype=F64)
    lanes[..., 0] = -10.0 + s if yaw == 0.0 else 68.0 - s
    lanes[..., 1] = y
    lanes[..., 2] = yaw
    return lanes, torch.ones(b, 1, P, dtype=torch.bool)


def line_traj(v=10.0, y=0.0, yaw=0.0, a=0.0):
    """States [1, 1, K, 7]: x = v t + a t^2 / 2 at constant y, heading ``yaw`` (not the motion's)."""
    t = torch.arange(K, dtype=F64) * 0.5
    traj = torch.zeros(1, 1, K, 7, dtype=F64)
    traj[..., 0] = v * t + 0.5 * a * t * t
    traj[..., 1] = y
    traj[..., 2] = yaw
    traj[..., 3] = v + a * t
    traj[..., 5] = a
    return traj


def no_agents(b=1):
    return torch.zeros(b, 0, K, 2, dtype=F64), torch.zeros(b, 0, K, dtype=torch.bool), torch.zeros(b, 0, dtype=F64)


def test_collision_term_hand_case():
    traj = line_traj(v=10.0)  # x_k = 5 k, y = 0
    agents = torch.zeros(1, 3, K, 2, dtype=F64)
    agents[0, 0] = torch.tensor([10.0, 1.0])  # parked beside the path
    agents[0, 1, :, 0] = torch.arange(K, dtype=F64) * 5.0 + 1.0  # 1 m ahead of the ego throughout
    agents[0, 2] = torch.tensor([0.0, 0.0])  # on the ego at t only (state 0 is excluded)
    mask = torch.ones(1, 3, K, dtype=torch.bool)
    mask[0, 1] = False
    mask[0, 1, 2:5] = True  # agent 1 seen at states 2..4 only
    mask[0, 2, 1:] = False
    weight = torch.tensor([[1.0, 0.25, 1.0]], dtype=F64)
    expected = 0.0
    for k in range(1, K):
        d2 = (5.0 * k - 10.0) ** 2 + 1.0
        expected += math.exp(-d2 / (2 * 2.0))
        if 2 <= k <= 4:
            expected += 0.25 * math.exp(-1.0 / (2 * 2.0))
    got = collision_term(traj[..., :2], agents, mask, weight, CFG)
    assert got.shape == (1, 1)
    assert expected > 0.5 and abs(got.item() - expected) < 1e-12
    lanes, lmask = straight_lane()
    terms = trajectory_cost(traj, torch.tensor([[50.0, 0.0]], dtype=F64), lanes, lmask, agents, mask, weight, CFG)
    assert abs(terms.collision.item() - 20.0 * expected) < 1e-10


def test_collision_ignores_missing_states_and_chunks_consistently():
    g = torch.Generator().manual_seed(0)
    b, j, n = 3, 7, 50
    ego = torch.randn(b, j, K, 2, generator=g, dtype=F64) * 5
    agents = torch.randn(b, n, K, 2, generator=g, dtype=F64) * 5
    mask = torch.rand(b, n, K, generator=g) > 0.2
    weight = torch.rand(b, n, generator=g, dtype=F64)
    agents_nan = agents.clone()
    agents_nan[~mask] = float("nan")  # missing states may also be NaN
    d2 = ((ego[:, :, None, 1:] - agents[:, None, :, 1:]) ** 2).sum(-1)  # [B, J, N, K-1]
    ref = (weight[:, None, :, None] * mask[:, None, :, 1:] * torch.exp(-d2 / 4.0)).sum((-1, -2))
    for cfg in (CFG, replace(CFG, max_chunk_elems=3 * j * n)):  # chunks of 3 (frame, step) pairs
        got = collision_term(ego, agents_nan, mask, weight, cfg)
        torch.testing.assert_close(got, ref)


def test_lane_and_heading_terms_hand_case():
    lanes, lmask = straight_lane()
    # 1 m left of the lane, heading 0.1 rad off it; x = 5 k falls between the 2 m lane points
    # (x = 5 is 1 m from the nearest vertex), so only the exact foot point gives d = 1.
    traj = line_traj(v=10.0, y=1.0, yaw=0.1)
    terms = trajectory_cost(traj, torch.tensor([[50.0, 1.0]], dtype=F64), lanes, lmask, *no_agents(), CFG)
    assert abs(terms.lane.item() - 0.3 * K * 1.0) < 1e-9
    assert abs(terms.heading.item() - 0.3 * K * 0.01) < 1e-9
    assert terms.goal.item() == 0.0
    mean = trajectory_cost(
        traj, torch.tensor([[50.0, 1.0]], dtype=F64), lanes, lmask, *no_agents(), replace(CFG, step_reduction="mean")
    )
    assert abs(mean.lane.item() - 0.3 * 1.0) < 1e-9 and abs(mean.total.item() - terms.total.item() / K) < 1e-9


def test_nearest_lane_follows_heading_and_wraps():
    own, _ = straight_lane(y=0.0)
    oncoming, _ = straight_lane(y=2.0, yaw=math.pi)
    lanes = torch.cat([own, oncoming], 1)
    rows = LaneRows.build(lanes, torch.ones(1, 2, P, dtype=torch.bool))
    pts = torch.tensor([[[3.0, 1.5], [3.0, 1.5], [3.0, 1.9]]], dtype=F64)
    yaw = torch.tensor([[0.05, math.pi - 0.1, -math.pi + 0.1]], dtype=F64)
    d2, dyaw, has = nearest_lane(rows, pts, yaw, CFG.lane_heading_gate_rad, CFG.max_chunk_elems)
    # Driving +x, the own lane 1.5 m away wins over the oncoming one 0.5 m away.
    torch.testing.assert_close(d2[0], torch.tensor([2.25, 0.25, 0.01], dtype=F64))
    torch.testing.assert_close(dyaw[0], torch.tensor([0.05, -0.1, 0.1], dtype=F64))  # wrapped across +-pi
    assert has.tolist() == [True]
    # Heading 90 deg off both: no point passes the gate, so the nearest of all is used (also
    # in float32, where the gate's penalty must not swamp the distances).
    for dt in (F64, torch.float32):
        r = LaneRows.build(lanes.to(dt), torch.ones(1, 2, P, dtype=torch.bool))
        d2, dyaw, _ = nearest_lane(
            r,
            pts[:, :1].to(dt),
            torch.tensor([[math.pi / 2]], dtype=dt),
            CFG.lane_heading_gate_rad,
            CFG.max_chunk_elems,
        )
        assert abs(d2.item() - 0.25) < 1e-5 and abs(abs(dyaw.item()) - math.pi / 2) < 1e-5


def test_goal_and_control_terms_hand_case():
    lanes, lmask = straight_lane()
    traj = line_traj(v=10.0, a=1.0)  # x(5) = 62.5, a = 1, no yaw rate
    goal = torch.tensor([[60.0, 1.5, 0.0, 10.0, 0.0, 0.0, 0.0]], dtype=F64)
    terms = trajectory_cost(traj, goal, lanes, lmask, *no_agents(), CFG)
    assert abs(terms.goal.item() - 0.5 * 0.1 * (2.5**2 + 1.5**2)) < 1e-12
    assert abs(terms.control.item() - 1.0 * K * 1.0) < 1e-12
    assert terms.lane.item() < 1e-18 and terms.heading.item() == 0.0 and terms.collision.item() == 0.0
    total = terms.lane + terms.heading + terms.goal + terms.control + terms.collision
    torch.testing.assert_close(terms.total, total)


def test_control_uses_step_means():
    # The tangential acceleration jumps from 0 to 2 m/s^2 at state 5; DiffStack's step controls
    # are the means of consecutive states, so state 4 counts 1 and states 5..10 count 2.
    traj = line_traj(v=10.0)
    traj[..., 5:, 5] = 2.0
    u2 = control_terms(traj, CFG)
    torch.testing.assert_close(u2[0, 0], torch.tensor([0.0] * 4 + [1.0] + [4.0] * 6, dtype=F64))


def test_no_lane_frame_has_no_lane_terms():
    lanes, lmask = straight_lane()
    lmask[:] = False
    traj = line_traj(v=10.0, y=3.0, yaw=0.2)
    terms = trajectory_cost(traj, torch.tensor([[50.0, 3.0]], dtype=F64), lanes, lmask, *no_agents(), CFG)
    assert terms.lane.item() == 0.0 and terms.heading.item() == 0.0


def test_pruned_agents_change_nothing_and_reach_is_exact():
    """Agents far from every candidate are left out; the sum equals the dense one over all pairs."""
    g = torch.Generator().manual_seed(1)
    b, j, n = 2, 9, 300
    ego = torch.randn(b, j, K, 2, generator=g, dtype=F64) * 3 + torch.arange(K, dtype=F64)[:, None] * 4.0
    ego[1, 3] = float("nan")  # an unused slot: must not widen the reach box
    agents = torch.rand(b, n, K, 2, generator=g, dtype=F64) * 160 - 60  # most far away
    mask = torch.rand(b, n, K, generator=g) > 0.1
    weight = torch.rand(b, n, generator=g, dtype=F64)
    weight[:, :5] = 0.0
    d2 = ((ego[:, :, None, 1:] - agents[:, None, :, 1:]) ** 2).sum(-1)
    ref = (weight[:, None, :, None] * mask[:, None, :, 1:] * torch.exp(-d2 / 4.0)).sum((-1, -2))
    got = collision_term(ego, agents, mask, weight, CFG)
    fin = torch.isfinite(ref)
    assert (~fin).sum() == 1 and torch.isnan(got[1, 3])
    torch.testing.assert_close(got[fin], ref[fin], rtol=1e-12, atol=1e-15)
    # Some agents are pruned, and a single one within reach of a candidate is not.
    from bivo.plan.cost import PRUNE_EXPONENT, _near_agents

    ok = mask[:, :, 1:]
    near = _near_agents(ego[:, :, 1:], agents[:, :, 1:], ok, 2 * CFG.rbf_sigma2_m2 * PRUNE_EXPONENT)
    assert 0 < near.float().mean() < 0.6
    reach = (2 * CFG.rbf_sigma2_m2 * PRUNE_EXPONENT) ** 0.5
    close = ego[0, 0, 1:] + torch.tensor([reach - 0.01, 0.0], dtype=F64)  # just inside the reach of slot 0
    far = ego[0, :, 1:].amax(0) + torch.tensor([reach + 0.01, 0.0], dtype=F64)  # outside the box's reach
    two = torch.stack([close, far])[None]
    near2 = _near_agents(ego[:1, :, 1:], two, torch.ones(1, 2, K - 1, dtype=torch.bool), reach**2)
    assert near2[0, :, 0].all() and not near2[0, :, 1].any()
