"""Planted hazards for the ego, most with a witness who reacts to them in the ego's view.

A *hazard* is the paper's occlusion-critical situation: a road user hidden from the ego that
enters the ego's lane shortly before the ego gets there. Kinds, timed against a first
simulation pass (`ego_sim` [T, 4]: the ego's x, y, yaw, v):

- ``ped`` / ``cyclist``: crossing the road toward the ego's lane, in front of a vehicle that
  stopped for it in the next lane (the "multiple threat"), or from the ego's curb in front of a
  stopped truck, van or bus (the paper's Fig. 1);
- ``pullout``: a car rolling out of a side street, behind the vehicle that stops for it or a
  truck at the corner.

With probability ``ScenarioConfig.witness_share`` the hazard has a *witness*: a driver whom the
ego can see, in the lane the hazard crosses first (else the next lane toward the road centre),
who stops for it 1-3 s before it reaches the ego's lane. The ego does not react to the hazard
before it sees it (:mod:`.world`). A planted hazard is kept only if the simulation shows it as
planned (:func:`hazard_holds`). World metres, radians, seconds.
"""

from __future__ import annotations

import math

import numpy as np

from bivo.data.geometry import rasterize_boxes, to_local
from bivo.data.grid import ego_grid
from bivo.data.occlusion import line_of_sight

from .agents import KINDS, PED_MIX, pick
from .annotate import sensor_view
from .planting import (
    Box,
    Section,
    add_occluder,
    add_witness,
    clear_lane,
    crossing_point,
    hidden_share,
    lane_free,
    natural_witness,
    route_through,
)
from .population import plan_crossing
from .world import Mover, World

#: A planted hazard's check holds over a run of simulation steps at least this long (s), so that
#: the 2 Hz keyframes (0.5 s apart, jittered by `keyframe_jitter_s`) sample it at least once.
HOLD_RUN_S = 0.6
#: The witness has braked: its speed fell by at least this much (m/s) over the last
#: `WITNESS_LOOKBACK_S`, so that the keyframes' finite differences (0.5 s apart; the
#: statistics' braking looks at the accelerations of the 2 s past) show a deceleration of
#: 1 m/s^2 or more. A witness that has just come to a stop still counts, as it does there.
WITNESS_DROP_MPS = 1.0
WITNESS_LOOKBACK_S = 1.5
#: The statistics' hazard horizon (s): a keyframe counts only with this much future in the scene
#: (`bivo.synth.statistics.StatsConfig.horizon_steps` keyframes), so a planted hazard is
#: timed for the keyframes before the scene's last `HORIZON_S`.
HORIZON_S = 5.0
#: A planted pedestrian walks this far (m) along its walkway to its crossing point (a cyclist
#: twice as far), from ahead of it or from behind, at random.
APPROACH_M = (10.0, 25.0)


def last_hazard_time(cfg) -> float:
    """The latest time (s) at which a planted hazard may still be hidden and witnessed: the last
    keyframe with a full `HORIZON_S` of future, less the keyframes' jitter."""
    return (cfg.n_keyframes - 1) * cfg.keyframe_dt_s - HORIZON_S - cfg.keyframe_jitter_s


def hazard_holds(W: World, ego_sim: np.ndarray) -> bool:
    """Whether the planted hazard, as simulated (the last pass, `ego_sim` [T, 4]), shows as planned
    at the keyframes: in its last 2.5 s before entering the ego's lane it is hidden from the ego
    over a run of at least `HOLD_RUN_S` and, when it has a witness, over such a run the witness
    also has it in its driver grid (20 x 30 m ahead of its front bumper), is in the ego's line of
    sight and has braked (`WITNESS_DROP_MPS` over the last `WITNESS_LOOKBACK_S`), at times
    before `last_hazard_time` (keyframes with a full horizon). Checked at every simulation
    step: a check at 0.5 s steps accepted hazards whose witness reacted between two keyframes,
    just before the hazard came into the ego's view, which no keyframe showed."""
    info = W.hazard_info
    hz = [i for i, a in enumerate(W.agents) if a.tag == "hazard"]
    wit = [i for i, a in enumerate(W.agents) if a.tag == "witness"]
    if not info or not hz:
        return False
    h = hz[-1]
    t_c = info["t_enter_ego_lane"]
    grid = ego_grid()
    dt = W.cfg.sim_dt_s
    lag = int(round(WITNESS_LOOKBACK_S / dt))
    steps = np.flatnonzero((W.t >= t_c - 2.5 - 1e-9) & (W.t <= min(t_c - 0.3, last_hazard_time(W.cfg)) + 1e-9))
    hidden = np.zeros(len(steps), bool)
    witnessed = np.zeros(len(steps), bool)
    for j, k in enumerate(steps):
        idx = [i for i, a in enumerate(W.agents) if a.present[k] and a.role not in ("object", "removed")]
        if h not in idx:
            continue
        xy = np.array([W.agents[i].xy[k] for i in idx])
        yaw = np.array([W.agents[i].yaw[k] for i in idx])
        size = np.array([W.agents[i].size[:2] for i in idx])
        labels = rasterize_boxes(to_local(xy, ego_sim[k, :3]), yaw - ego_sim[k, 2], size, grid)
        _, visible = line_of_sight(labels, grid, len(idx))
        if visible[idx.index(h)]:
            continue
        hidden[j] = True
        for w in wit:
            a = W.agents[w]
            if w not in idx or not visible[idx.index(w)] or k < lag or a.speed[k - lag] - a.speed[k] < WITNESS_DROP_MPS:
                continue
            front = a.xy[k] + a.size[1] / 2 * np.array([math.cos(a.yaw[k]), math.sin(a.yaw[k])])
            d = to_local(W.agents[h].xy[k][None], np.array([*front, a.yaw[k]]))[0]
            witnessed[j] |= bool(0.0 <= d[0] < 30.0 and abs(d[1]) < 10.0)
    need = int(round(HOLD_RUN_S / dt)) + 1  # steps in a run that spans HOLD_RUN_S
    # Only the part of a run after the lidar first saw the hazard is annotated (annotate.py).
    t_seen = _first_sighting(W, ego_sim, h, float(W.t[steps[-1]]) if len(steps) else -np.inf)
    after = W.t[steps] >= t_seen
    hidden_run = _longest_run(hidden & after) >= need
    witnessed_run = _longest_run(witnessed & after) >= need
    W.hazard_check = (hidden_run, witnessed_run, bool(wit))
    return hidden_run and (witnessed_run or not wit)


def _first_sighting(W: World, ego_sim: np.ndarray, h: int, t_end: float) -> float:
    """When the ego's lidar first sees agent h (s; inf if not by t_end): the annotation's 2.5-D cast
    (:func:`~.annotate.sensor_view`), every 0.5 s from the first keyframe on."""
    ks = np.flatnonzero((W.t >= -1e-9) & (W.t <= t_end + 1e-9))[:: int(round(0.5 / W.cfg.sim_dt_s))]
    if not len(ks):
        return np.inf
    agents = [a for a in W.agents if a.present is not None]
    order = [i for i, a in enumerate(W.agents) if a.present is not None]
    xy = np.stack([a.xy[ks] for a in agents])
    yaw = np.stack([a.yaw[ks] for a in agents])
    present = np.stack([a.present[ks] for a in agents]) & np.array([a.role != "removed" for a in agents])[:, None]
    size = np.array([a.size for a in agents], float)
    view = sensor_view(ego_sim[ks, :3], xy, yaw, size, present, W.cfg.annotation_range_m)
    seen = np.flatnonzero(view.sighted[order.index(h)])
    return float(W.t[ks[seen[0]]]) if len(seen) else np.inf


def _longest_run(flags: np.ndarray) -> int:
    """Length of the longest run of True in a bool vector."""
    best = run = 0
    for f in flags:
        run = run + 1 if f else 0
        best = max(best, run)
    return best


def plant_hazard(W: World, ego: Mover, ego_sim: np.ndarray, rng, witness: bool) -> str:
    """Plants one hazard for the ego, with a witness or not; returns its kind ("ped", "cyclist" or
    "pullout", "+witness" when witnessed), or "" where the scene offers no place for one."""
    site = W.site
    rt = site.routes[ego.route]
    if site.params.kind != "straight" and rt.maneuver == "through" and rng.random() < 0.3:
        kind = plant_pullout(W, ego, ego_sim, rng, witness)
        if kind:
            return kind
    return plant_crossing_hazard(W, ego, ego_sim, rng, witness)


def _conflict_steps(W: World, ego: Mover, ego_sim: np.ndarray, rng) -> list[int]:
    """Steps of the first pass where the ego may meet a crossing hazard (shuffled; zebra crossings first
    with probability 0.4): moving, mid-block or at a crossing, with no vehicle between it and there."""
    t, R = W.t, W.R
    rt = W.site.routes[ego.route]
    idx = np.arange(0, len(t), 5)
    s_ego = np.array([R.s_of(ego.route, p) for p in ego_sim[idx, :2]])
    fast = np.array([ego_sim[max(i - 20, 0):i + 1, 3].min() for i in idx])  # over the 2 s up to it
    ok = (t[idx] > 4.0) & (t[idx] < last_hazard_time(W.cfg) + 1.0) & (fast > 4.0)
    zebra = W.crossings.s[ego.route]
    zebra = zebra[np.isfinite(zebra)]
    at_zebra = ok & (np.abs(s_ego[:, None] - zebra[None]).min(1) < 1.0) if len(zebra) else np.zeros(len(idx), bool)
    mid = ok & ((s_ego < rt.junction_s[0] - 12.0) | (s_ego > rt.junction_s[1] + 12.0))
    order = list(rng.permutation(np.flatnonzero(mid)))
    if at_zebra.any() and rng.random() < 0.4:
        order = [int(np.flatnonzero(at_zebra)[0])] + order
    return [int(idx[i]) for i in order[:12] if lane_free(W, ego_sim, int(idx[i]), 1.5)][:5]


def plant_crossing_hazard(W: World, ego: Mover, ego_sim: np.ndarray, rng, witness: bool) -> str:
    """A pedestrian or cyclist crossing toward the ego's lane, entering it 0.8-2.2 s before the ego arrives.

    Multiple threat (a same-direction lane between its curb and the ego's): it crosses in front
    of the witness, which stops for it and hides it (unwitnessed: a van stopped in that lane).
    Otherwise it steps out from the ego's curb in front of a stopped truck, van or bus, and the
    witness is the driver in the next lane toward the road centre (oncoming on a one-lane road),
    who yields: a vehicle of the first pass that happens to be there, when one is (its motion is
    unchanged until it reacts), else one added for it. A candidate where the
    hazard would be hidden from the ego for less than half of its last 2.5 s before entering the
    ego's lane is dropped; up to five places are tried.
    """
    for k in _conflict_steps(W, ego, ego_sim, rng):
        plan = _crossing_plan(W, ego, ego_sim, k, rng, witness)
        if plan is not None:
            return plan()
    return ""


def _crossing_plan(W: World, ego: Mover, ego_sim: np.ndarray, k: int, rng, witness: bool):
    """A checked crossing hazard at step k, as a function that plants it (None if it would not be hidden)."""
    P = W.site.params
    ex, ey, eyaw, _ = ego_sim[k]
    t_e = float(W.t[k])
    sec = Section(W, ego, (ex, ey), float(eyaw))
    sides = [sd for sd in (sec.near, -sec.near) if sec.lane_between(sd) is not None]
    threat = bool(sides) and rng.random() < 0.7
    side = sides[int(rng.integers(len(sides)))] if threat else sec.near
    cyclist = rng.random() < 0.25
    kind = "bicycle" if cyclist else pick(PED_MIX, rng)
    v = float(rng.uniform(3.0, 4.5)) if cyclist else float(rng.uniform(1.2, 1.7))
    lat_a = side * (sec.half + 1.0)
    t_c = t_e - float(rng.uniform(0.8, 2.2))  # it enters the ego's lane
    t_go = t_c - abs(lat_a - (sec.o_e + side * sec.w / 2)) / v
    if t_go < -1.0:
        return None

    def t_at(lat: float) -> float:  # when it reaches lateral offset lat (s)
        return t_go + abs(lat_a - lat) / v

    # It walks (rides) along its walkway to where it crosses, from APPROACH_M ahead or behind,
    # arriving at t_go: road users do not appear behind occluders, and one that the ego's lidar
    # never saw before it steps out is not annotated while hidden (annotate.py).
    approach = -float(rng.uniform(*APPROACH_M)) * (2.0 if cyclist else 1.0)

    def path(t: float) -> np.ndarray:
        if t < t_go:
            return sec.point(lat_a, approach * min((t_go - t) * v / abs(approach), 1.0))
        return sec.point(lat_a - side * (t - t_go) * v)

    lat_w = sec.lane_between(side) if threat else sec.o_e - side * sec.w
    t_react = t_at(lat_w + side * sec.w / 2) - float(rng.uniform(0.5, 1.5)) if threat else \
        t_c - float(rng.uniform(1.5, 3.0))
    t_react = max(t_react, t_c - 3.0)  # 1-3 s before the hazard reaches the ego's lane
    t_release = t_at(lat_w - side * sec.w / 2) + 0.5
    has_w = witness and sec.is_lane(lat_w)
    natural = natural_witness(W, ego_sim, sec, lat_w, t_react) if has_w else None
    w_len = W.agents[natural[0].agent].size[1] if natural is not None else 4.6
    stop_box = Box(sec.point(lat_w, -math.copysign(1.0, math.cos(sec.lane_yaw(lat_w) - sec.yaw)) * (2.5 + w_len / 2)),
                    sec.lane_yaw(lat_w), (2.0, w_len))
    if threat:
        occ = None if has_w else Box(stop_box.xy, stop_box.yaw, (2.1, 5.6))  # a van stopped in that lane
    else:
        occ = Box(sec.point(side * (sec.half - P.parking_width / 2), -float(rng.uniform(4.0, 6.5))), sec.yaw,
                   (2.5, 7.8))

    def extra(t: float) -> list[Box]:
        out = [occ] if occ is not None else []
        if has_w and threat and t >= t_react + 1.0:
            out.append(stop_box)
        return out

    size = KINDS[kind].size_mean[:2]
    if hidden_share(W, ego_sim, t_c - 2.5, t_c - 0.3, path, extra, size=size) < 0.5:
        return None

    def plant() -> str:
        hz = plan_crossing(W, sec.point(lat_a), sec.point(-lat_a), t_go, rng, kind=kind, speed=v,
                           approach=sec.point(lat_a, approach))
        W.agents[hz].tag = "hazard"
        W.hazard_info = {"t_enter_ego_lane": t_c, "t_ego": t_e, "t_react": t_react if has_w else None}
        name = "cyclist" if cyclist else "ped"
        if occ is not None:
            mix = (("van", 0.6), ("truck", 0.4)) if threat else (("truck", 0.45), ("van", 0.4), ("bus", 0.15))
            add_occluder(W, occ.xy, occ.yaw, rng, mix=mix)
        if natural is not None:  # a driver of the first pass who happens to be there (unchanged until it reacts)
            m, s_stop = natural
            m.reset()  # back to its initial state (it ran the first pass), then the reaction
            m.hold_s, m.hold_from, m.release_t = s_stop, t_react, t_release
            m.__post_init__()
            W.agents[m.agent].tag = "witness"
            return name + "+witness"
        if has_w and add_witness(W, sec, lat_w, t_react, t_release, rng):
            return name + "+witness"
        return name

    return plant


def plant_pullout(W: World, ego: Mover, ego_sim: np.ndarray, rng, witness: bool) -> str:
    """A car rolling out of a side street into the ego's way, behind an occluder.

    The driver does not stop at the stop line (it yields to no one, and everyone yields to it);
    it reaches the ego's path 0.8-2 s before the ego. Where a lane lies between the side street
    and the ego's (the far side, or a two-lane road), the vehicle in it that stops for the car
    hides it: the witness, or (unwitnessed) a truck there waiting to turn. Otherwise a truck at
    the corner of the ego's arm hides it, and the witness is the driver in the next lane toward
    the road centre, who yields.
    """
    site, R, t = W.site, W.R, W.t
    P = site.params
    ego_rt = site.routes[ego.route]
    s_j = ego_rt.junction_s[0]
    ex, ey, eyaw = R.point(ego.route, s_j)
    sec = Section(W, ego, (ex, ey), eyaw)
    s_start = R.s_of(ego.route, ego_sim[0, :2])
    cands = []
    for ri, r in enumerate(site.routes):
        if r.entry_arm in "NS":
            hit = crossing_point(W, ri, ego.route)
            if hit is not None and hit[1] > s_start + 10.0:
                side = 1.0 if float(np.dot(np.array(R.point(ri, 0.0)[:2]) - site.junction_xy, sec.nrm)) > 0 else -1.0
                cands.append((ri, side, hit))
    if not cands:
        return ""
    ri, side, (s_car, s_egoc) = cands[int(rng.integers(len(cands)))]
    s_ego = np.array([R.s_of(ego.route, p) for p in ego_sim[::5, :2]])
    ks = np.flatnonzero(s_ego >= s_egoc - 2.0)
    if not len(ks):
        return ""
    t_e = float(t[ks[0] * 5])
    v_c = float(rng.uniform(5.0, 7.0))
    t_c = t_e - float(rng.uniform(0.8, 2.0))  # the car reaches the ego's path
    t_spawn = max(-W.cfg.warmup_s, t_c - s_car / v_c)
    s0 = s_car - v_c * (t_c - t_spawn)
    if not 2.0 < t_c < last_hazard_time(W.cfg) + 0.5:
        return ""
    lat_adj = sec.o_e + side * sec.w
    between = sec.is_lane(lat_adj)  # a lane between the side street and the ego's
    lat_w = lat_adj if between else sec.o_e - side * sec.w
    found = route_through(W, sec.point(lat_w), sec.lane_yaw(lat_w), ego.route) if sec.is_lane(lat_w) else None
    hit_w = crossing_point(W, ri, found[0]) if found is not None else None
    if between and hit_w is None:
        return ""
    t_w = t_c - (s_car - hit_w[0]) / v_c if hit_w is not None else t_c  # the car reaches that lane
    t_react = t_w - float(rng.uniform(1.0, 2.0))
    boxes = []
    if between:  # whoever stands in that lane before the car's path hides it
        stop_xy = np.array(R.point(found[0], hit_w[1] - 2.5 - 2.3)[:2])
        boxes.append(Box(stop_xy, sec.lane_yaw(lat_w), (2.0, 4.6) if witness else (2.5, 7.8)))
    else:  # a truck at the corner of the ego's arm
        boxes.append(Box(sec.point(side * (sec.half - P.parking_width / 2), -float(rng.uniform(9.0, 13.0))),
                          sec.lane_yaw(side * sec.half), (2.5, 7.8)))

    def path(tt: float) -> np.ndarray:
        return np.array(R.point(ri, max(s_car - v_c * (t_c - tt), 0.0))[:2])

    def extra(tt: float) -> list[Box]:
        return boxes if (not between or not witness or tt >= t_react + 1.0) else []

    if hidden_share(W, ego_sim, t_c - 2.5, t_c - 0.5, path, extra, size=(1.9, 4.6)) < 0.5:
        return ""
    hz = W.add_mover("car", ri, s0, v_c, t_spawn, bold=True, priority=-1.0)
    W.movers[-1].v_des = v_c
    W.movers[-1].__post_init__()
    W.agents[hz].tag = "hazard"
    W.hazard_info = {"t_enter_ego_lane": t_c, "t_ego": t_e, "t_react": t_react if witness else None}
    steps = np.flatnonzero((t >= t_spawn) & (t <= t_c + 1.0))
    x, y, yaw, _ = R.lookup(np.full(len(steps), ri), np.maximum(s_car - v_c * (t_c - t[steps]), 0.0))
    clear_lane(W, steps, np.stack([x, y], 1), yaw, np.full(len(steps), 30.0), 8.0)
    if not between or not witness:
        add_occluder(W, boxes[0].xy, boxes[0].yaw, rng, mix=(("truck", 0.6), ("van", 0.25), ("bus", 0.15)))
    if witness and found is not None and hit_w is not None and \
            add_witness(W, sec, lat_w, t_react, t_w + 2.5, rng, found=(found[0], hit_w[1])):
        return "pullout+witness"
    return "pullout"


