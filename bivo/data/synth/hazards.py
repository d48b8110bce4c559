"""Planted events: occlusion-critical situations for the ego and cue crossings for other drivers.

Planting is timed against a first simulation pass (the ego's and other drivers' free motion,
`ego_sim` [T, 4] x, y, yaw, v); the scene is the second pass. World metres, radians, seconds.
"""

from __future__ import annotations

import math

import numpy as np

from .agents import KINDS, PED_MIX, pick
from .population import at_curb, curb_to_curb, plan_crossing
from .world import Mover, World


def plant_critical(W: World, ego: Mover, ego_sim: np.ndarray, rng) -> str:
    site, R, t = W.site, W.R, W.t
    cfg = W.cfg
    ego_route = site.routes[ego.route]
    if site.params.kind != "straight" and ego_route.maneuver == "through" and rng.random() < 0.5:
        # A car pulls out of the side street, hidden by a truck parked at the corner.
        cands = [i for i, r in enumerate(site.routes) if r.entry_arm in "NS"]
        if cands:
            ri = cands[int(rng.integers(len(cands)))]
            side_arm = site.routes[ri].entry_arm
            j0 = ego_route.junction_s[0]
            # When is the ego ~20-30 m before the junction?
            s_ego = np.array([R.s_of(ego.route, p) for p in ego_sim[:, :2]])
            target = j0 - float(rng.uniform(18.0, 30.0))
            k = int(np.argmin(np.abs(s_ego - target) + (t < 1.0) * 1e3))
            t_cross = float(t[k])
            if 1.0 < t_cross < cfg.duration_s - 2.0:
                hold = site.routes[ri].junction_s[0] - 7.0
                W.add_mover("car", ri, max(0.0, hold - 12.0), 6.0, -1e9, hold_s=hold, release_t=t_cross - 1.2)
                corner = [sl for sl in site.parking if sl.arm == ego_route.entry_arm and sl.r < sl.r_min + 8.0
                          and np.sign(sl.local_xy[1]) == (1 if side_arm == "N" else -1)]
                if corner:
                    sl = corner[int(rng.integers(len(corner)))]
                    kind = pick([("truck", 0.6), ("van", 0.3), ("bus", 0.1)], rng)
                    W.add_static(kind, at_curb(sl, KINDS[kind].size_mean[0], site.params.parking_width, rng),
                                 "parked")
                return "pullout_behind_truck"
    # A pedestrian steps out between parked vehicles in front of the ego.
    t_hit = float(rng.uniform(4.0, cfg.duration_s - 4.0))
    k = int(np.argmin(np.abs(t - t_hit)))
    ex, ey, eyaw, ev = ego_sim[k]
    lead = float(rng.uniform(6.0, 14.0)) + ev * 0.8
    target = np.array([ex + lead * math.cos(eyaw), ey + lead * math.sin(eyaw)])
    slots = [sl for sl in site.parking if np.hypot(*(np.array(sl.pose[:2]) - target)) < 12.0
             and abs(math.cos(sl.pose[2] - eyaw)) > 0.9]
    if not slots:
        return ""
    sl = min(slots, key=lambda q: np.hypot(*(np.array(q.pose[:2]) - target)))
    # Make sure a vehicle hides the pedestrian: park a van there unless one is already.
    if not any(np.hypot(*(xy - np.array(sl.pose[:2]))) < 4.0 for _, xy, _ in W.parked_xy):
        kind = pick([("van", 0.5), ("truck", 0.3), ("car", 0.2)], rng)
        i = W.add_static(kind, at_curb(sl, KINDS[kind].size_mean[0], site.params.parking_width, rng), "parked")
        W.parked_xy.append((i, np.array(sl.pose[:2]), sl))
    # "ahead" = beyond the vehicle in the ego's direction of travel.
    direction = 1.0 if math.cos(sl.pose[2] - eyaw) > 0 else -1.0
    a, b = curb_to_curb(site, sl, ahead=direction)
    kind = pick(PED_MIX, rng)
    v = float(rng.uniform(1.2, 1.9))  # hurrying
    # Time it to reach the ego's lane centre at t_hit.
    d_lane = dist_to_line(a, b, np.array([ex, ey]), eyaw)
    plan_crossing(W, a, b, t_hit - d_lane / v, rng, kind=kind, speed=v)
    return "ped_behind_parked"


def dist_to_line(a, b, p, yaw) -> float:
    """Distance along a->b from a to where it crosses the line through p with heading yaw."""
    u = (b - a) / np.linalg.norm(b - a)
    n = np.array([-math.sin(yaw), math.cos(yaw)])
    denom = float(np.dot(u, n))
    if abs(denom) < 1e-3:
        return float(np.linalg.norm(b - a)) / 2
    return float(np.clip(np.dot(p - a, n) / denom, 0.0, np.linalg.norm(b - a)))


def plant_cue(W: World, ego_sim: np.ndarray, rng) -> bool:
    """A pedestrian crosses ahead of another driver near the ego, so that driver must yield."""
    t = W.t
    cands = []
    for m in W.movers:
        a = W.agents[m.agent]
        if a.kind == "bicycle":
            continue
        ok = a.present & (t > 1.0) & (t < W.cfg.duration_s - 3.0) & (a.speed > 4.0)
        d = np.hypot(a.xy[:, 0] - ego_sim[:, 0], a.xy[:, 1] - ego_sim[:, 1])
        ks = np.nonzero(ok & (d < 45.0))[0]
        if len(ks):
            cands.append((m, ks))
    if not cands:
        return False
    m, ks = cands[int(rng.integers(len(cands)))]
    k = int(ks[int(rng.integers(len(ks)))])
    a = W.agents[m.agent]
    ahead = float(rng.uniform(14.0, 24.0))
    x, y = a.xy[k]
    # The crossing point on that driver's path, then the curbs on either side of the road.
    s_hit = W.R.s_of(m.route, (x, y)) + ahead
    if s_hit > W.R.length[m.route] - 5:
        return False
    hx, hy, hyaw = W.R.point(m.route, s_hit)
    rt = W.site.routes[m.route]
    if rt.junction_s[0] - 8 < s_hit < rt.junction_s[1] + 8:
        return False
    P = W.site.params
    half = 2 * P.lanes_main * P.lane_width / 2 + P.parking_width + 1.0
    nrm = np.array([-math.sin(hyaw), math.cos(hyaw)])
    centre = np.array([hx, hy]) - nrm * lane_offset(W, m.route, s_hit)
    side = 1.0 if rng.random() < 0.5 else -1.0
    a_pt = centre + side * half * nrm
    b_pt = centre - side * half * nrm
    v = float(rng.uniform(1.1, 1.7))
    t_arrive = float(t[k]) + ahead / max(a.speed[k], 1.0)
    d_lane = float(np.linalg.norm(np.array([hx, hy]) - a_pt))
    plan_crossing(W, a_pt, b_pt, t_arrive - d_lane / v - float(rng.uniform(0.5, 1.5)), rng, speed=v)
    return True


def lane_offset(W: World, route: int, s: float) -> float:
    """Signed lateral offset (m, left positive) of the route's lane centre from the road's centre line."""
    x, y, yaw = W.R.point(route, s)
    site = W.site
    # Site-local coordinates: the road centre lines are the site axes.
    c, sn = math.cos(site.pose[2]), math.sin(site.pose[2])
    dx, dy = x - site.pose[0], y - site.pose[1]
    lx, ly = c * dx + sn * dy, -sn * dx + c * dy
    lyaw = yaw - site.pose[2]
    if abs(math.cos(lyaw)) > abs(math.sin(lyaw)):  # along the main road (site x axis)
        return ly * math.cos(lyaw) / abs(math.cos(lyaw))
    return -lx * math.sin(lyaw) / abs(math.sin(lyaw))
