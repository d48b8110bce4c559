"""Cue events: a pedestrian crossing ahead of another driver near the ego, so that driver yields.

Timed against a first simulation pass (`ego_sim` [T, 4]); the people-as-sensors cue for drivers
other than the ego. World metres, radians, seconds.
"""

from __future__ import annotations

import math

import numpy as np

from .planting import lane_offset
from .population import plan_crossing
from .world import World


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
