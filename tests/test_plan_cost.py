"""Planning cost terms against hand computations."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch

from bivo.plan.config import PlannerConfig
from bivo.plan.cost import collision_term, control_terms, trajectory_cost
from bivo.plan.lanes import LaneRows, nearest_lane, wrap_angle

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


def _lane_frames():
    """Four frames [4, 16, 40, 3] (float64): the benchmark's rows with ragged prefixes (its
    turning branches repeat the straight rows' points exactly: ties), the same rows bent and
    shifted, no lane at all, and sparse short rows (vertices 5-8 m apart, so that the nearest
    vertex often lies just outside a point's 3 x 3 grid cells)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    from planner import lane_rows

    g = torch.Generator().manual_seed(3)
    lanes, mask = lane_rows()
    lanes = lanes.double()[None].repeat(4, 1, 1, 1)
    mask = mask[None].repeat(4, 1, 1)
    mask[0] = torch.arange(P) < torch.randint(0, P + 1, (16, 1), generator=g)
    lanes[1, ..., :2] += torch.randn(16, P, 2, generator=g, dtype=F64) * 0.4 + torch.tensor([3.0, -1.0], dtype=F64)
    lanes[1, ..., 2] += torch.randn(16, P, generator=g, dtype=F64) * 0.2
    mask[2] = False
    lanes[3, :, :, :2] = torch.rand(16, 1, 2, generator=g, dtype=F64) * 60 - 20 + torch.cumsum(
        torch.rand(16, P, 2, generator=g, dtype=F64) * 6 - 1.5, 1)
    lanes[3, :, :, 2] = (torch.rand(16, P, generator=g, dtype=F64) * 2 - 1) * math.pi
    mask[3] = torch.arange(P) < 3
    return lanes, mask


def _lane_points(lanes, n):
    """Per frame n points [B, n, 2] and headings [B, n]: a third near lane points (heading along
    the lane), a third anywhere (most far from every lane), a third midway between consecutive
    points of frame 0's rows (two nearest vertices at exactly equal distance)."""
    g = torch.Generator().manual_seed(4)
    b = lanes.shape[0]
    k = n // 3
    pick = torch.randint(0, 16 * P, (b, k), generator=g)
    flat = lanes.reshape(b, -1, 3)
    near = flat.gather(1, pick[..., None].expand(-1, -1, 3))
    near_xy = near[..., :2] + torch.randn(b, k, 2, generator=g, dtype=F64) * 1.2
    near_yaw = near[..., 2] + torch.randn(b, k, generator=g, dtype=F64) * 0.3
    far_xy = torch.rand(b, k, 2, generator=g, dtype=F64) * torch.tensor([140.0, 90.0], dtype=F64) - torch.tensor(
        [30.0, 45.0], dtype=F64)
    far_yaw = (torch.rand(b, k, generator=g, dtype=F64) * 2 - 1) * math.pi
    i = torch.randint(0, P - 1, (b, n - 2 * k), generator=g)
    r = torch.randint(0, 5, (b, n - 2 * k), generator=g)  # the five straight rows
    mid = (lanes[0, r, i, :2] + lanes[0, r, i + 1, :2]) / 2 + torch.tensor([0.0, 0.7], dtype=F64)
    mid_yaw = lanes[0, r, i, 2]
    return torch.cat([near_xy, far_xy, mid], 1), torch.cat([near_yaw, far_yaw, mid_yaw], 1)


def test_nearest_lane_equals_a_dense_reference():
    """The grid search (and its fallback) against a point-by-point float64 reference."""
    import plan_reference as ref

    import bivo.plan.lanes as lanes_mod

    lanes, mask = _lane_frames()
    pts, yaw = _lane_points(lanes, 300)
    exp = [ref.nearest_lane(lanes[b].numpy(), mask[b].numpy(), pts[b].numpy(), yaw[b].numpy()) for b in range(4)]
    exp_d2 = torch.tensor(np.stack([e[0] for e in exp]))
    exp_dyaw = torch.tensor(np.stack([e[1] for e in exp]))
    default = lanes_mod.GRID_CELL_M
    # The default grid; a tiny one (nearly every point searched over all vertices); a huge one
    # (every point certified by its cells): the same answers.
    for cell in (default, 0.2, 60.0):
        lanes_mod.GRID_CELL_M = cell
        try:
            rows = LaneRows.build(lanes, mask)
            d2, dyaw, has = nearest_lane(rows, pts, yaw, CFG.lane_heading_gate_rad, CFG.max_chunk_elems)
        finally:
            lanes_mod.GRID_CELL_M = default
        torch.testing.assert_close(d2, exp_d2, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(wrap_angle(dyaw - exp_dyaw), torch.zeros_like(dyaw), rtol=0, atol=1e-9)
        assert has.tolist() == [True, True, False, True]
    # float32: squared distances to float rounding; a heading may come from another vertex
    # where two are equally near to within rounding.
    d2, dyaw, _ = nearest_lane(LaneRows.build(lanes.float(), mask), pts.float(), yaw.float(),
                               CFG.lane_heading_gate_rad, CFG.max_chunk_elems)
    near = exp_d2 < 100.0
    torch.testing.assert_close(d2.double()[near], exp_d2[near], rtol=1e-4, atol=2e-3)
    agree = wrap_angle(dyaw.double() - exp_dyaw).abs() < 1e-4
    assert agree.float().mean() > 0.99


def test_nearest_lane_of_non_finite_points_is_defined():
    """NaN or infinite states (a padded candidate slot) give a result, not an index error."""
    lanes, mask = _lane_frames()
    pts = torch.tensor([[[math.nan, 0.0], [math.inf, 2.0], [1e30, -1e30], [5.0, 0.0]]], dtype=F64).expand(4, -1, -1)
    yaw = torch.zeros(4, 4, dtype=F64)
    d2, dyaw, _ = nearest_lane(LaneRows.build(lanes, mask), pts, yaw, CFG.lane_heading_gate_rad, CFG.max_chunk_elems)
    assert torch.isfinite(d2[1, 3]) and d2.shape == (4, 4)


def test_nearest_lane_never_reads_another_frames_vertices():
    """Hand case: frame 0's lane ends at x = 0, frame 1's begins at x = 4 (both along y = 0, 1 m
    apart, heading 0). A frame-0 point at (3.5, 0.2) lies 0.54 m from frame 1's first vertex and
    3.5 m from its own lane's end: its answer is that end, 3.5^2 + 0.2^2 m^2."""
    lanes = torch.zeros(2, 1, 31, 3, dtype=F64)
    lanes[0, 0, :, 0] = torch.arange(-30.0, 1.0, dtype=F64)
    lanes[1, 0, :27, 0] = torch.arange(4.0, 31.0, dtype=F64)
    mask = torch.ones(2, 1, 31, dtype=torch.bool)
    mask[1, 0, 27:] = False
    pts = torch.tensor([[[3.5, 0.2]], [[3.5, 0.2]]], dtype=F64)
    d2, dyaw, has = nearest_lane(LaneRows.build(lanes, mask), pts, torch.zeros(2, 1, dtype=F64),
                                 CFG.lane_heading_gate_rad, CFG.max_chunk_elems)
    torch.testing.assert_close(d2, torch.tensor([[3.5**2 + 0.2**2], [0.5**2 + 0.2**2]], dtype=F64),
                               rtol=1e-12, atol=1e-12)
    assert has.tolist() == [True, True] and dyaw.abs().max() < 1e-12
