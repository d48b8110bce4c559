"""Cue events: a pedestrian crossing ahead of another driver near the ego, so that driver yields.

The people-as-sensors cue for drivers other than the ego: the driver is in the ego's line of
sight when it reacts; the pedestrian walks along the walkway to the curb and crosses, in the
ego's view at some moment before (so that the ego's sensors saw it and it is annotated) and
hidden from it for most of its last 2.5 s to the driver's lane (behind parked vehicles, the
driver itself or other traffic); the crossing is not a hazard for the
ego: it crosses the ego's path behind the ego, or leaves it `CUE_CLEAR_S` before the ego gets
there, or not at all (a side road), or in front of the ego's leader (the ego queues behind it).
Timed against a first simulation pass (`ego_sim` [T, 4]). World metres, radians, seconds.
"""

from __future__ import annotations

import math

import numpy as np

from .planting import ego_sees, hidden_share, lane_offset
from .population import plan_crossing
from .world import World

CUE_TRIES = 30  # candidate drivers tried per cue event
CUE_CLEAR_S = 6.0  # a crossing ahead of the ego leaves its path this long before the ego arrives
CUE_PATH_M = 3.5  # the ego's path: its first-pass positions, this wide on either side
CUE_HIDDEN = 0.5  # the pedestrian is hidden from the ego over at least this share of its last 2.5 s to the lane
CUE_LEAD_M = (8.0, 40.0)  # or it crosses ahead of the ego's leader, this far ahead of the ego
CUE_APPROACH_S = (3.0, 8.0)  # it first walks along the walkway to its crossing point this long


def plant_cue(W: World, ego_sim: np.ndarray, rng) -> bool:
    """Plants one cue crossing (module docstring); False where no candidate driver qualifies."""
    t = W.t
    cands = []
    for m in W.movers:
        a = W.agents[m.agent]
        if a.kind == "bicycle" or a.tag or m.leave_t is not None:
            continue
        ok = a.present & (t > 1.0) & (t < W.cfg.duration_s - 3.0) & (a.speed > 4.0)
        d = np.hypot(a.xy[:, 0] - ego_sim[:, 0], a.xy[:, 1] - ego_sim[:, 1])
        ks = np.nonzero(ok & (d < 45.0))[0]
        if len(ks):
            cands.append((m, ks))
    for _ in range(CUE_TRIES):
        if not cands:
            return False
        m, ks = cands[int(rng.integers(len(cands)))]
        k = int(ks[int(rng.integers(len(ks)))])
        plan = _cue_plan(W, ego_sim, m, k, rng)
        if plan is not None:
            a_pt, b_pt, t_go, v, frm = plan
            W.agents[plan_crossing(W, a_pt, b_pt, t_go, rng, speed=v, approach=frm)].tag = "cue"
            W.agents[m.agent].tag = "cue driver"
            return True
    return False


def _cue_plan(W: World, ego_sim: np.ndarray, m, k: int, rng):
    """A crossing ahead of mover m seen at step k: (curb start, far end, time it steps off the curb (s),
    walking speed (m/s), where its walk along the walkway starts), or None where none qualifies."""
    t = W.t
    a = W.agents[m.agent]
    ahead = float(rng.uniform(14.0, 24.0))
    s_hit = W.R.s_of(m.route, tuple(a.xy[k])) + ahead
    if s_hit > W.R.length[m.route] - 5:
        return None
    hx, hy, hyaw = W.R.point(m.route, s_hit)
    rt = W.site.routes[m.route]
    if rt.junction_s[0] - 8 < s_hit < rt.junction_s[1] + 8:
        return None
    P = W.site.params
    arm = rt.entry_arm if s_hit < rt.junction_s[0] else rt.exit_arm
    lanes = P.lanes_main if arm in "WE" else P.lanes_side
    half = lanes * P.lane_width + P.parking_width + 1.0
    nrm = np.array([-math.sin(hyaw), math.cos(hyaw)])
    centre = np.array([hx, hy]) - nrm * lane_offset(W, m.route, s_hit)
    v = float(rng.uniform(1.1, 1.7))
    t_arrive = float(t[k]) + ahead / max(a.speed[k], 1.0)
    lead = float(rng.uniform(0.5, 1.5))
    u = np.array([math.cos(hyaw), math.sin(hyaw)])
    walk = float(rng.uniform(*CUE_APPROACH_S)) * v * (1.0 if rng.random() < 0.5 else -1.0)
    for side in rng.permutation([1.0, -1.0]):
        a_pt, b_pt = centre + side * half * nrm, centre - side * half * nrm
        frm = a_pt + walk * u
        d_lane = float(np.linalg.norm(np.array([hx, hy]) - a_pt))
        t_go = t_arrive - d_lane / v - lead
        t_lane = t_go + d_lane / v
        kr = int(np.argmin(np.abs(t - t_lane)))
        if not ego_sees(W, ego_sim, kr, a.xy[kr], [], exclude=m.agent, target_size=a.size[:2],
                        target_yaw=float(a.yaw[kr])):
            continue  # the ego must see the driver react
        t0 = t_go - abs(walk) / v
        way_t = np.array([t0, t_go, t_go + 2 * half / v])
        way = np.stack([frm, a_pt, b_pt])

        def path(tt, way_t=way_t, way=way):
            return np.array([np.interp(tt, way_t, way[:, 0]), np.interp(tt, way_t, way[:, 1])])

        if hidden_share(W, ego_sim, t_lane - 2.5, t_lane, path, lambda tt: []) < CUE_HIDDEN:
            continue
        if hidden_share(W, ego_sim, t0 - 2.0, t_go - 1.0, path, lambda tt: []) == 1.0:
            continue  # never seen before it crosses: it would not be annotated while hidden
        if not (_leads_ego(ego_sim, a, kr) or _clear_of_ego(W, ego_sim, a_pt, b_pt, t_go, v)):
            continue
        return a_pt, b_pt, t_go, v, frm
    return None


def _leads_ego(ego_sim: np.ndarray, a, k: int) -> bool:
    """Whether agent a drives ahead of the ego in its lane at step k (the ego queues behind it)."""
    x, y, yaw = ego_sim[k, :3]
    dx, dy = a.xy[k, 0] - x, a.xy[k, 1] - y
    along, across = dx * math.cos(yaw) + dy * math.sin(yaw), -dx * math.sin(yaw) + dy * math.cos(yaw)
    return bool(CUE_LEAD_M[0] < along < CUE_LEAD_M[1] and abs(across) < 1.5
                and abs(math.remainder(a.yaw[k] - yaw, 2 * math.pi)) < 0.3)


def _clear_of_ego(W: World, ego_sim: np.ndarray, a_pt, b_pt, t_go: float, v: float) -> bool:
    """Whether a pedestrian walking a -> b from t_go at v stays off the ego's first-pass path while
    the ego has yet to pass (crossing behind it, or gone `CUE_CLEAR_S` before it arrives)."""
    L = float(np.linalg.norm(b_pt - a_pt))
    ts = np.arange(t_go, t_go + L / v + 1e-9, 0.25)
    ped = a_pt[None] + ((ts - t_go) * v / max(L, 1e-6))[:, None] * (b_pt - a_pt)[None]
    ex = ego_sim[::2, :2]
    te = W.t[::2]
    d = np.hypot(ped[:, None, 0] - ex[None, :, 0], ped[:, None, 1] - ex[None, :, 1])  # [J, E]
    near = d < CUE_PATH_M
    if not near.any():
        return True
    j, e = np.nonzero(near)
    # Each contact: the pedestrian at ts[j] on the point the ego passes at te[e].
    behind = te[e] < ts[j] - 1.0
    long_before = ts[j] < te[e] - CUE_CLEAR_S
    return bool(np.all(behind | long_before))
