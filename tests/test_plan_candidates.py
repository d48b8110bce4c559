"""Candidate generation: splines, kinematics, feasibility, goal lanes, terminal points, grid."""

from __future__ import annotations

import math

import pytest
import torch

from bivo.plan.candidates import brake_trajectory, generate_candidates, goal_lanes, start_speed
from bivo.plan.config import PlannerConfig
from bivo.plan.lanes import LaneRows, interpolate_rows, project_onto_rows
from bivo.plan.spline import feasible, kinematics, spline_trajectories

F64 = torch.float64
CFG = PlannerConfig()
P = 40


def straight_lanes(ys, yaws=None, b=1, x0=-10.0):
    """Rows along +x (or ``yaws``) at lateral offsets ``ys``, 2 m spacing from ``x0``."""
    yaws = yaws or [0.0] * len(ys)
    s = torch.arange(P, dtype=F64) * 2.0
    lanes = torch.zeros(b, len(ys), P, 3, dtype=F64)
    for i, (y, yaw) in enumerate(zip(ys, yaws)):
        if abs(yaw) < 1e-9:
            lanes[:, i, :, 0], lanes[:, i, :, 1] = x0 + s, y
        else:  # opposite direction, running -x
            lanes[:, i, :, 0], lanes[:, i, :, 1] = x0 + 2.0 * (P - 1) - s, y
        lanes[:, i, :, 2] = yaw
    return lanes, torch.ones(b, len(ys), P, dtype=torch.bool)


def ego(v0=10.0, y=0.0, yaw=0.0):
    return torch.tensor([[0.0, y, yaw, v0 * math.cos(yaw), v0 * math.sin(yaw), 0.0, 0.0]], dtype=F64)


def one_spline(p0, v0, pf, vf, yaw0=0.0, cfg=CFG):
    t = lambda v: torch.tensor(v, dtype=F64)  # noqa: E731
    return spline_trajectories(t(p0), t(v0), t(yaw0), t(pf), t(vf), cfg)


def test_spline_matches_ends_and_hand_midpoint():
    traj = one_spline([0.0, 0.0], [10.0, 0.0], [50.0, 2.0], [10.0, 1.0])
    assert traj.shape == (11, 7)
    torch.testing.assert_close(traj[0, :2], torch.tensor([0.0, 0.0], dtype=F64))
    torch.testing.assert_close(traj[0, 3:5], torch.tensor([10.0, 0.0], dtype=F64))
    torch.testing.assert_close(traj[-1, :2], torch.tensor([50.0, 2.0], dtype=F64))
    torch.testing.assert_close(traj[-1, 3:5], torch.tensor([10.0, 1.0], dtype=F64))
    # By hand: x(t) = 10 t; y(t) = 0.04 t^2 + 0.008 t^3, so y(2.5) = 0.375, y'(2.5) = 0.35.
    torch.testing.assert_close(traj[5, :2], torch.tensor([25.0, 0.375], dtype=F64))
    torch.testing.assert_close(traj[5, 3:7], torch.tensor([10.0, 0.35, 0.0, 0.08 + 0.048 * 2.5], dtype=F64))
    assert traj[5, 2].item() == pytest.approx(math.atan2(0.35, 10.0))


def test_kinematics_of_a_circle():
    # Uniform circular motion: speed v, yaw rate v / R, no tangential acceleration.
    v, r_m = 5.0, 20.0
    t = torch.arange(11, dtype=F64) * 0.5
    th = v / r_m * t
    traj = torch.stack(
        [
            r_m * torch.sin(th),
            r_m * (1 - torch.cos(th)),
            th,
            v * torch.cos(th),
            v * torch.sin(th),
            -v * v / r_m * torch.sin(th),
            v * v / r_m * torch.cos(th),
        ],
        -1,
    )
    speed, accel, yaw_rate = kinematics(traj, CFG.standstill_speed_mps)
    torch.testing.assert_close(speed, torch.full_like(speed, v))
    torch.testing.assert_close(accel, torch.zeros_like(accel), atol=1e-12, rtol=0)
    torch.testing.assert_close(yaw_rate, torch.full_like(yaw_rate, v / r_m))
    assert bool(feasible(traj, CFG))


def test_feasibility_rejects_known_infeasible_cases():
    gentle = one_spline([0.0, 0.0], [10.0, 0.0], [50.0, 0.5], [10.0, 0.0])
    too_fast_accel = one_spline([0.0, 0.0], [0.0, 0.0], [100.0, 0.0], [0.0, 0.0])  # 100 m from rest in 5 s
    too_sharp = one_spline([0.0, 0.0], [20.0, 0.0], [100.0, 40.0], [20.0, 0.0])  # 40 m sideways at 20 m/s
    sideways = one_spline([0.0, 0.0], [0.0, 0.0], [0.0, 4.0], [0.0, 0.0])  # slides 4 m left from rest
    over_speed = one_spline([0.0, 0.0], [29.0, 0.0], [160.0, 0.0], [35.0, 0.0])
    reverses = one_spline([0.0, 0.0], [10.0, 0.0], [0.0, 0.0], [-10.0, 0.0])  # x = 10 t - 2 t^2: back home
    assert bool(feasible(gentle, CFG))
    for traj in (too_fast_accel, too_sharp, sideways, over_speed, reverses):
        assert not bool(feasible(traj, CFG))
    speed, _, r = kinematics(too_sharp, CFG.standstill_speed_mps)
    assert (r * speed).abs().max() > 8.0  # lateral acceleration 9.6 m/s^2 at the start
    # Reversing on a straight line: |a| = 4, no yaw rate; only the heading-continuity check
    # sees the heading flip by pi where the speed passes through 0.
    _, accel, r = kinematics(reverses, CFG.standstill_speed_mps)
    assert r.abs().max() < 1e-9 and accel.abs().max() <= 4.0 + 1e-9
    assert reverses[4, 2].item() == 0.0 and abs(reverses[6, 2].item()) == pytest.approx(math.pi)


def test_stopped_ego_can_plan():
    lanes, mask = straight_lanes([0.0])
    goal = torch.tensor([[10.0, 0.0, 0.0]], dtype=F64)
    for v0 in (0.0, 0.01):  # at rest, and creeping (finite-difference noise), 0.3 m off the centre
        c = generate_candidates(ego(v0, y=0.3), goal, lanes, mask, CFG)
        lane_valid = c.valid[0, :24].reshape(3, 8)
        assert lane_valid[1].all() and lane_valid[2].all()  # offsets 0 and +0.5 m, every acceleration
        assert not lane_valid[0].any()  # 0.8 m sideways from rest needs too much lateral acceleration
        # With DiffStack's vanishing speed floor nothing would be feasible.
        strict = generate_candidates(ego(v0, y=0.3), goal, lanes, mask, PlannerConfig(standstill_speed_mps=1e-4))
        assert not strict.valid.any()


def test_goal_lane_selection():
    # Rows: own lane, +3.5 m, +5 m (too far sideways), opposite direction at -3.5 m, a row
    # that ends 30 m before the goal, and a masked-out row.
    lanes, mask = straight_lanes([0.0, 3.5, 5.0, -3.5, 0.0, 0.0], yaws=[0.0, 0.0, 0.0, math.pi, 0.0, 0.0])
    mask[0, 4, 11:] = False  # row 4 covers x in [-10, 10]; the goal at x = 50 is 40 m away
    mask[0, 5] = False
    rows = LaneRows.build(lanes, mask)
    goal = torch.tensor([[50.0, 0.4, 0.1]], dtype=F64)
    assert goal_lanes(rows, goal, CFG)[0].tolist() == [True, True, False, False, False, False]
    # A goal heading more than pi/4 off the lanes selects none.
    goal_turned = torch.tensor([[50.0, 0.4, 0.9]], dtype=F64)
    assert not goal_lanes(rows, goal_turned, CFG).any()


def test_lane_terminal_points_and_layout():
    lanes, mask = straight_lanes([0.0, 3.5, 9.0])
    v0 = 8.0
    goal = torch.tensor([[40.0, 0.0, 0.0]], dtype=F64)
    c = generate_candidates(ego(v0, y=0.2), goal, lanes, mask, CFG)
    n_l, n_g = 3 * 24, 360
    assert c.num == n_l + n_g and c.traj.shape == (1, n_l + n_g, 11, 7)
    assert c.uses_lanes.tolist() == [True]
    assert c.lane[0, :n_l].tolist() == [i for i in range(3) for _ in range(24)]
    assert (c.lane[0, n_l:] == -1).all() and not c.valid[0, n_l:].any()
    assert not c.valid[0, 48:72].any()  # the row at 9 m is not a goal lane
    accs = torch.tensor(CFG.accelerations, dtype=F64)
    for li, y in ((0, 0.0), (1, 3.5)):
        for oi, off in enumerate(CFG.lane_offsets_m):
            sl = slice(li * 24 + oi * 8, li * 24 + oi * 8 + 8)
            vf = (v0 + accs * 5.0).clamp_min(0.0)
            torch.testing.assert_close(c.traj[0, sl, -1, 0], (v0 + vf) / 2 * 5.0)  # arc length from the ego's foot
            torch.testing.assert_close(c.traj[0, sl, -1, 1], torch.full((8,), y + off, dtype=F64))
            torch.testing.assert_close(c.traj[0, sl, -1, 3], vf)
            torch.testing.assert_close(c.accel_mps2[0, sl], accs)
            assert (c.offset_m[0, sl] == off).all()
    torch.testing.assert_close(c.traj[0, :, 0, :2], torch.tensor([[0.0, 0.2]], dtype=F64).expand(c.num, 2))


def test_terminal_points_follow_a_curved_lane():
    # A left arc of radius 40 m through the ego, starting 10 m behind it.
    radius = 40.0
    s = torch.arange(P, dtype=F64) * 2.0 - 10.0
    th = s / radius
    lanes = torch.stack([radius * torch.sin(th), radius * (1 - torch.cos(th)), th], -1)[None, None]
    mask = torch.ones(1, 1, P, dtype=torch.bool)
    v0 = 6.0
    goal = torch.tensor([[radius * math.sin(0.75), radius * (1 - math.cos(0.75)), 0.75]], dtype=F64)
    c = generate_candidates(ego(v0), goal, lanes, mask, CFG)
    term = c.traj[0, 8 + 4, -1]  # offset 0, a = 0: 30 m along the row from the ego's foot point
    rows = LaneRows.build(lanes, mask)
    s0 = project_onto_rows(rows, torch.zeros(1, 1, 2, dtype=F64)).s
    xy, yaw, inside = interpolate_rows(rows, s0 + 30.0)
    torch.testing.assert_close(term[:2], xy[0, 0, 0])
    assert inside.all()
    assert math.hypot(term[0], term[1] - radius) == pytest.approx(radius, abs=0.02)  # chord sag of 2 m steps
    assert math.atan2(term[4], term[3]) == pytest.approx(yaw.item(), abs=1e-9)
    left = c.traj[0, 16 + 4, -1]  # offset +0.5 m: towards the centre of a left turn
    assert math.hypot(left[0], left[1] - radius) == pytest.approx(radius - 0.5, abs=0.02)


def test_projection_extends_end_segments():
    lanes, mask = straight_lanes([0.0], x0=5.0)  # the row starts 5 m ahead of the ego
    rows = LaneRows.build(lanes, mask)
    proj = project_onto_rows(rows, torch.tensor([[[0.0, 1.0], [100.0, -2.0]]], dtype=F64))
    torch.testing.assert_close(proj.s[0, 0], torch.tensor([-5.0, 95.0], dtype=F64))
    torch.testing.assert_close(proj.lateral[0, 0], torch.tensor([1.0, 2.0], dtype=F64))
    torch.testing.assert_close(proj.dist[0, 0], torch.tensor([math.hypot(5, 1), math.hypot(17, 2)], dtype=F64))
    xy, _, inside = interpolate_rows(rows, torch.tensor([[[-5.0, 100.0]]], dtype=F64))
    torch.testing.assert_close(xy[0, 0], torch.tensor([[0.0, 0.0], [105.0, 0.0]], dtype=F64))
    assert inside.tolist() == [[[False, False]]]
    xy, _, _ = interpolate_rows(rows, torch.tensor([[[100.0]]], dtype=F64), extrapolate=False)
    assert torch.isnan(xy).all()


def test_no_lane_fallback_grid():
    lanes, mask = straight_lanes([0.0])
    mask[:] = False
    v0 = 10.0
    goal = torch.tensor([[50.0, 0.0, 0.0]], dtype=F64)
    c = generate_candidates(ego(v0, yaw=0.0), goal, lanes, mask, CFG)
    assert c.uses_lanes.tolist() == [False]
    assert not c.valid[0, :24].any() and c.valid[0, 24:].sum() > 100
    # DiffStack's order: ((dx * 5 + dy) * 8 + a) * 3 + dyaw; dx = 0, dy = 0, a = 0, dyaw = 0.
    j = 24 + ((1 * 5 + 2) * 8 + 4) * 3 + 1
    torch.testing.assert_close(c.traj[0, j, -1, :5], torch.tensor([50.0, 0.0, 0.0, 10.0, 0.0], dtype=F64))
    assert c.lane[0, j] == -1 and c.offset_m[0, j] == 0 and c.accel_mps2[0, j] == 0
    # dx = +4, dy = -2, a = -3 (stops), dyaw = +pi/12: heading frame of a turned ego.
    yaw0 = 0.3
    c = generate_candidates(ego(v0, yaw=yaw0), goal, lanes, mask, CFG)
    j = 24 + ((2 * 5 + 1) * 8 + 0) * 3 + 2
    lon, lat = 4.0 + (10.0 + 0.0) / 2 * 5.0, -2.0
    exp_xy = [lon * math.cos(yaw0) - lat * math.sin(yaw0), lon * math.sin(yaw0) + lat * math.cos(yaw0)]
    torch.testing.assert_close(c.traj[0, j, -1, :2], torch.tensor(exp_xy, dtype=F64))
    torch.testing.assert_close(c.traj[0, j, -1, 3:5], torch.zeros(2, dtype=F64), atol=1e-12, rtol=0)


def test_compact_keeps_valid_in_order():
    lanes, mask = straight_lanes([0.0, 3.5])
    goal = torch.tensor([[50.0, 0.0, 0.0], [200.0, 0.0, 0.0]], dtype=F64)  # frame 1: no goal lane
    e = torch.cat([ego(10.0), ego(10.0)])
    c = generate_candidates(e, goal, lanes.expand(2, -1, -1, -1), mask.expand(2, -1, -1), CFG)
    k = c.compact()
    n = c.valid.sum(1)
    assert k.num == int(n.max())
    for b in range(2):
        assert k.valid[b, : n[b]].all() and not k.valid[b, n[b] :].any()
        assert k.slot[b, : n[b]].tolist() == c.valid[b].nonzero().flatten().tolist()
        torch.testing.assert_close(k.traj[b, : n[b]], c.traj[b, c.valid[b]])


def test_brake_trajectory():
    e = torch.cat([ego(6.0, yaw=0.5), ego(0.0)])
    traj = brake_trajectory(e, CFG)  # 3 m/s^2: stops after 2 s and 6 m
    dist = torch.linalg.vector_norm(traj[..., :2], dim=-1)
    torch.testing.assert_close(dist[0, :5], torch.tensor([0.0, 2.625, 4.5, 5.625, 6.0], dtype=F64))
    torch.testing.assert_close(dist[0, 4:], torch.full((7,), 6.0, dtype=F64))
    torch.testing.assert_close(traj[0, 4:, 3:], torch.zeros(7, 4, dtype=F64), atol=1e-12, rtol=0)
    assert (traj[1] == 0).all()
    assert torch.allclose(traj[0, :, 2], torch.tensor(0.5, dtype=F64))
    assert start_speed(torch.tensor([[0, 0, 0, -3.0, 0, 0, 0]], dtype=F64)).item() == 0.0  # reversing clamped
