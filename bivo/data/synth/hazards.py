"""Planted events: hazards for the ego (most with a witness) and cue crossings for other drivers.

A *hazard* is the paper's occlusion-critical situation: a road user hidden from the ego that
enters the ego's lane shortly before the ego gets there. Two kinds, timed against a first
simulation pass (the ego's free motion `ego_sim` [T, 4] x, y, yaw, v); the scene is the second
pass:

- ``ped``: a pedestrian crossing the road (on a zebra crossing, or mid-block from behind a
  parked or stopped van or truck) toward the ego's lane;
- ``pullout``: a car pulling out of a side street past a truck at the corner (a driver who
  misjudges the gap: it yields to no one on the main road, and everyone yields to it).

With probability ``ScenarioConfig.witness_share`` a *witness* is planted: a vehicle in the lane
next to the ego's on the hazard's side (the same direction on a two-lane road: the "multiple
threat"; else the oncoming lane) that the hazard crosses first, timed to reach the conflict
line just after the hazard enters its lane, so that it brakes or stops for it 1-3 s before the
hazard reaches the ego's lane, in the ego's view. Without one, only ordinary traffic may see it.
World metres, radians, seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bivo.data.geometry import rasterize_boxes, to_local
from bivo.data.grid import ego_grid
from bivo.data.occlusion import line_of_sight

from .agents import KINDS, PED_MIX, pick
from .layout import ROUTE_STEP_M
from .population import at_curb, plan_crossing
from .world import Mover, World

WITNESS_MIX = [("car", 0.8), ("van", 0.12), ("truck", 0.08)]
WITNESS_KINDS = ("car", "van", "pickup", "truck", "police")


def _frame(yaw: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])


def _route_through(W: World, p: np.ndarray, yaw: float, exclude: int) -> tuple[int, float] | None:
    """A route (and its arc length, m) passing within 1 m of point p with heading yaw, through movements first."""
    best = None
    for ri, rt in enumerate(W.site.routes):
        if ri == exclude:
            continue
        s = W.R.s_of(ri, p)
        x, y, h = W.R.point(ri, s)
        if math.hypot(p[0] - x, p[1] - y) > 1.0 or abs(math.remainder(h - yaw, 2 * math.pi)) > 0.3:
            continue
        key = (rt.maneuver not in ("through", "straight"), math.hypot(p[0] - x, p[1] - y))
        if s > 5.0 and (best is None or key < best[0]):
            best = (key, ri, s)
    return None if best is None else (best[1], best[2])


def _clear(W: World, steps: np.ndarray, xy: np.ndarray, yaw: np.ndarray, ahead: np.ndarray, behind: float) -> None:
    """Takes out of the scene the first-pass vehicles (untagged) that are, at any of ``steps``, in the
    lane of the reference poses (xy [S, 2], yaw [S]) from ``behind`` m behind to ``ahead`` [S] m ahead
    of them: traffic happens to leave the planted agents room."""
    c, sn = np.cos(yaw), np.sin(yaw)
    for m in W.movers:
        a = W.agents[m.agent]
        if a.tag or a.present is None:
            continue
        on = a.present[steps]
        if not on.any():
            continue
        dx, dy = a.xy[steps, 0] - xy[:, 0], a.xy[steps, 1] - xy[:, 1]
        along, across = dx * c + dy * sn, -dx * sn + dy * c
        if np.any(on & (along > -behind) & (along < ahead) & (np.abs(across) < 1.6)):
            m.reset()
            m.t_spawn = math.inf
            m.__post_init__()


def _add_arriving(W: World, kind: str, route: int, s_at: float, t_at: float, **behaviour) -> int:
    """A mover that, driving freely at its desired speed, passes arc length s_at at time t_at.

    Vehicles of the first pass in its lane from 30 m behind to 50 m ahead of it, from its start
    to t_at + 1 s, are taken out of the scene (nothing delays it, nothing hides it from the ego).
    """
    i = W.add_mover(kind, route, 0.0, 30.0, -1e9, **behaviour)
    W.agents[i].tag = "witness"
    m = W.movers[-1]
    s0 = s_at - m.v_des * (t_at + W.cfg.warmup_s)
    m.v = m.v_des
    if s0 >= 0.0:
        m.s = s0
    else:
        m.t_spawn = t_at - s_at / m.v_des
    m.__post_init__()
    steps = np.flatnonzero((W.t >= m.t_spawn) & (W.t < t_at + 1.0))
    s_plan = np.maximum(s_at + m.v_des * (W.t[steps] - t_at), 0.0)
    x, y, yaw, _ = W.R.lookup(np.full(len(steps), route), s_plan)
    _clear(W, steps, np.stack([x, y], 1), yaw, np.full(len(steps), 50.0), 30.0)
    return i


def _occluder(W: World, xy: np.ndarray, yaw: float, rng, mix=(("van", 0.5), ("truck", 0.35), ("bus", 0.15))) -> None:
    """A tall vehicle standing at xy with heading yaw (parked where the curb allows it, else stopped);
    the parked or stopped vehicles it would overlap are taken out of the scene."""
    kind = pick(list(mix), rng)
    half = KINDS[kind].size_mean[1] / 2 + 3.0
    c, s = math.cos(yaw), math.sin(yaw)
    for a in W.agents:
        if a.role in ("parked", "stopped") and not a.tag:
            dx, dy = a.xy[0, 0] - xy[0], a.xy[0, 1] - xy[1]
            if abs(dx * c + dy * s) < half and abs(-dx * s + dy * c) < 2.0:
                a.role, a.present = "removed", np.zeros_like(a.present)
    W.parked_xy[:] = [e for e in W.parked_xy if W.agents[e[0]].role != "removed"]
    slot = min(W.site.parking, key=lambda sl: math.hypot(sl.pose[0] - xy[0], sl.pose[1] - xy[1]), default=None)
    if slot is not None and math.hypot(slot.pose[0] - xy[0], slot.pose[1] - xy[1]) < 2.0:
        i = W.add_static(kind, at_curb(slot, KINDS[kind].size_mean[0], W.site.params.parking_width, rng), "parked")
        W.parked_xy.append((i, np.array(slot.pose[:2]), slot))
    else:
        i = W.add_static(kind, (xy[0], xy[1], yaw), "stopped")
    W.agents[i].tag = "occluder"


def hazard_holds(W: World, ego_sim: np.ndarray) -> bool:
    """Whether the planted hazard, as simulated (the last pass, `ego_sim` [T, 4]), is hidden from the
    ego at some moment of its last 2.5 s before entering the ego's lane and, when it has a witness,
    the witness then has it in its driver grid (20 x 30 m ahead of its front bumper), is in the ego's
    line of sight and has slowed by more than 1 m/s over the last second."""
    info = W.hazard_info
    hz = [i for i, a in enumerate(W.agents) if a.tag == "hazard"]
    wit = [i for i, a in enumerate(W.agents) if a.tag == "witness"]
    if not info or not hz:
        return False
    h = hz[-1]
    t_c = info["t_enter_ego_lane"]
    grid = ego_grid()
    hidden_any = witnessed = False
    for t in np.arange(t_c - 2.5, t_c - 0.3 + 1e-9, 0.5):
        k = int(np.argmin(np.abs(W.t - t)))
        idx = [i for i, a in enumerate(W.agents) if a.present[k] and a.role not in ("object", "removed")]
        xy = np.array([W.agents[i].xy[k] for i in idx])
        yaw = np.array([W.agents[i].yaw[k] for i in idx])
        size = np.array([W.agents[i].size[:2] for i in idx])
        labels = rasterize_boxes(to_local(xy, ego_sim[k, :3]), yaw - ego_sim[k, 2], size, grid)
        _, visible = line_of_sight(labels, grid, len(idx))
        if h not in idx or visible[idx.index(h)]:
            continue
        hidden_any = True
        for w in wit:
            a = W.agents[w]
            if w not in idx or not visible[idx.index(w)] or a.speed[max(k - 10, 0)] - a.speed[k] < 1.0:
                continue
            front = a.xy[k] + a.size[1] / 2 * np.array([math.cos(a.yaw[k]), math.sin(a.yaw[k])])
            d = to_local(W.agents[h].xy[k][None], np.array([*front, a.yaw[k]]))[0]
            witnessed |= bool(0.0 <= d[0] < 30.0 and abs(d[1]) < 10.0)
    W.hazard_check = (hidden_any, witnessed, bool(wit))
    return hidden_any and (witnessed or not wit)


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
    ok = (t[idx] > 4.0) & (t[idx] < W.cfg.duration_s - 3.0) & (fast > 4.0)
    zebra = W.crossings.s[ego.route]
    zebra = zebra[np.isfinite(zebra)]
    at_zebra = ok & (np.abs(s_ego[:, None] - zebra[None]).min(1) < 1.0) if len(zebra) else np.zeros(len(idx), bool)
    mid = ok & ((s_ego < rt.junction_s[0] - 12.0) | (s_ego > rt.junction_s[1] + 12.0))
    order = list(rng.permutation(np.flatnonzero(mid)))
    if at_zebra.any() and rng.random() < 0.4:
        order = [int(np.flatnonzero(at_zebra)[0])] + order
    return [int(idx[i]) for i in order[:12] if _lane_free(W, ego_sim, int(idx[i]), 1.5)][:5]


def _lane_free(W: World, ego_sim: np.ndarray, k: int, before_s: float = 5.0) -> bool:
    """Whether no vehicle of the first pass is between the ego and where it is at step k, over the
    `before_s` seconds up to it (a hazard there meets the ego, not a vehicle ahead of it)."""
    steps = np.flatnonzero((W.t >= W.t[k] - before_s) & (W.t <= W.t[k]))
    e = ego_sim[steps]
    c, s = np.cos(e[:, 2]), np.sin(e[:, 2])
    reach = (ego_sim[k, 0] - e[:, 0]) * c + (ego_sim[k, 1] - e[:, 1]) * s + 6.0
    for m in W.movers:
        a = W.agents[m.agent]
        on = a.present[steps]
        if not on.any():
            continue
        dx, dy = a.xy[steps, 0] - e[:, 0], a.xy[steps, 1] - e[:, 1]
        along, across = dx * c + dy * s, -dx * s + dy * c
        if np.any(on & (along > 0) & (along < reach) & (np.abs(across) < 1.6)):
            return False
    return True


class _Section:
    """The road's cross-section where the ego meets the hazard (lateral offsets m, left of the ego positive)."""

    def __init__(self, W: World, ego: Mover, xy, yaw: float):
        P = W.site.params
        self.u, self.nrm = _frame(yaw)
        self.yaw = yaw
        self.w = P.lane_width
        self.o_e = lane_offset(W, ego.route, W.R.s_of(ego.route, xy))  # ego lane centre from the road centre
        self.centre = np.asarray(xy, float) - self.o_e * self.nrm
        self.lanes = P.lanes_main
        self.half = P.lanes_main * P.lane_width + P.parking_width  # road centre to curb
        self.parking_width = P.parking_width
        self.near = math.copysign(1.0, self.o_e)  # the side of the ego's own curb

    def point(self, lat: float, along: float = 0.0) -> np.ndarray:
        return self.centre + lat * self.nrm + along * self.u

    def same_direction(self, lat: float) -> bool:
        return math.copysign(1.0, lat) == self.near

    def lane_yaw(self, lat: float) -> float:
        return self.yaw if self.same_direction(lat) else self.yaw + math.pi

    def is_lane(self, lat: float) -> bool:
        return abs(lat) < self.half - self.parking_width

    def lane_between(self, side: float) -> float | None:
        """Centre of the lane next to the ego's on `side`, if a hazard from that curb crosses it first."""
        lat = self.o_e + side * self.w
        if not self.is_lane(lat):
            return None
        return lat if (side == self.near or self.same_direction(lat)) else None


def _witness(W: World, sec: _Section, lat: float, t_react: float, t_release: float, rng,
             found: tuple[int, float] | None = None) -> bool:
    """An added vehicle in the lane at `lat` (or on route `found` = (route, arc length of the conflict))
    that, from t_react, stops just before the conflict line until t_release."""
    found = found or _route_through(W, sec.point(lat), sec.lane_yaw(lat), -1)
    if found is None:
        return False
    ri, s_line = found
    stop = s_line - 2.5
    # At t_react it is 1.2-2 s (at its speed) from its stop: near enough to see the hazard, far enough to stop.
    _add_arriving(W, pick(WITNESS_MIX, rng), ri, stop, t_react + float(rng.uniform(1.2, 2.0)),
                  hold_s=stop, hold_from=t_react, release_t=t_release)
    return True


@dataclass
class _Box:
    """A vehicle box for the visibility checks (world metres, radians)."""

    xy: np.ndarray
    yaw: float
    size: tuple[float, float]  # width, length


def _natural_witness(W: World, ego_sim: np.ndarray, sec: _Section, lat: float, t_react: float):
    """A first-pass vehicle in the lane at `lat` that, at t_react, drives (> 3 m/s) 0.8-3 s short of its
    stop point before the conflict line, in the ego's line of sight: (mover, stop point's arc length)."""
    yaw = sec.lane_yaw(lat)
    line = sec.point(lat)
    c, s = math.cos(yaw), math.sin(yaw)
    kr = int(np.argmin(np.abs(W.t - t_react)))
    best = None
    for m in W.movers:
        a = W.agents[m.agent]
        if a.tag or a.kind not in WITNESS_KINDS or m.hold_s is not None or m.leave_t is not None:
            continue
        if not a.present[kr] or a.speed[kr] < 3.0:
            continue
        dx, dy = a.xy[kr, 0] - line[0], a.xy[kr, 1] - line[1]
        along, across = dx * c + dy * s, -dx * s + dy * c
        to_stop = -(2.5 + a.size[1] / 2) - along
        if abs(across) > 1.6 or abs(math.remainder(a.yaw[kr] - yaw, 2 * math.pi)) > 0.3:
            continue
        if not (0.8 * a.speed[kr] <= to_stop <= 3.0 * a.speed[kr]):
            continue
        if not _sees(W, ego_sim, kr, a.xy[kr], [], exclude=m.agent):
            continue
        score = abs(to_stop / a.speed[kr] - 1.6)
        if best is None or score < best[0]:
            best = (score, m, W.R.s_of(m.route, line) - 2.5)  # where its front bumper stops
    return None if best is None else best[1:]


def _boxes_at(W: World, k: int, exclude: tuple[int, ...] = ()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres, yaws and sizes of the first-pass agents present at step k (objects and `exclude` left out)."""
    idx = [i for i, a in enumerate(W.agents) if a.present is not None and a.present[k] and a.role != "object"
           and i not in exclude]
    xy = np.array([W.agents[i].xy[k] for i in idx]).reshape(-1, 2)
    yaw = np.array([W.agents[i].yaw[k] for i in idx])
    size = np.array([W.agents[i].size[:2] for i in idx]).reshape(-1, 2)
    return xy, yaw, size


def _sees(W: World, ego_sim: np.ndarray, k: int, target, extra: list[_Box], exclude: int = -1,
          target_size=(0.7, 0.7), target_yaw: float = 0.0) -> bool:
    """Whether the ego (first pass, step k) sees a box at `target` past the first-pass agents and the
    `extra` boxes, by the cache's own rule (`bivo.data.occlusion.line_of_sight` on the ego grid)."""
    xy, yaw, size = _boxes_at(W, k, (exclude,))
    if extra:
        xy = np.concatenate([xy, [b.xy for b in extra]])
        yaw = np.concatenate([yaw, [b.yaw for b in extra]])
        size = np.concatenate([size, [b.size for b in extra]])
    far = np.hypot(xy[:, 0] - target[0], xy[:, 1] - target[1]) > 0.5
    xy = np.concatenate([[target], xy[far]])
    yaw = np.concatenate([[target_yaw], yaw[far]])
    size = np.concatenate([[target_size], size[far]])
    grid = ego_grid()
    local = to_local(xy, ego_sim[k, :3])
    labels = rasterize_boxes(local, yaw - ego_sim[k, 2], size, grid)
    _, visible = line_of_sight(labels, grid, len(xy))
    return bool(visible[0])


def _hidden_share(W: World, ego_sim: np.ndarray, t0: float, t1: float, path, extra, size=(0.7, 0.7)) -> float:
    """Share of the steps every 0.5 s in [t0, t1] at which a box at path(t) is hidden from the ego;
    `extra(t)` gives the planted boxes standing then."""
    ts = np.arange(t0, t1 + 1e-9, 0.5)
    if not len(ts):
        return 0.0
    hidden = 0
    for t in ts:
        k = int(np.argmin(np.abs(W.t - t)))
        hidden += not _sees(W, ego_sim, k, path(t), extra(t), target_size=size)
    return hidden / len(ts)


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
    sec = _Section(W, ego, (ex, ey), float(eyaw))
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

    def path(t: float) -> np.ndarray:
        return sec.point(lat_a - side * max(0.0, t - t_go) * v)

    lat_w = sec.lane_between(side) if threat else sec.o_e - side * sec.w
    t_react = t_at(lat_w + side * sec.w / 2) - float(rng.uniform(0.5, 1.5)) if threat else \
        t_c - float(rng.uniform(1.0, 3.0))
    t_release = t_at(lat_w - side * sec.w / 2) + 0.5
    has_w = witness and sec.is_lane(lat_w)
    natural = _natural_witness(W, ego_sim, sec, lat_w, t_react) if has_w else None
    w_len = W.agents[natural[0].agent].size[1] if natural is not None else 4.6
    stop_box = _Box(sec.point(lat_w, -math.copysign(1.0, math.cos(sec.lane_yaw(lat_w) - sec.yaw)) * (2.5 + w_len / 2)),
                    sec.lane_yaw(lat_w), (2.0, w_len))
    if threat:
        occ = None if has_w else _Box(stop_box.xy, stop_box.yaw, (2.1, 5.6))  # a van stopped in that lane
    else:
        occ = _Box(sec.point(side * (sec.half - P.parking_width / 2), -float(rng.uniform(4.0, 6.5))), sec.yaw,
                   (2.5, 7.8))

    def extra(t: float) -> list[_Box]:
        out = [occ] if occ is not None else []
        if has_w and threat and t >= t_react + 1.0:
            out.append(stop_box)
        return out

    size = KINDS[kind].size_mean[:2]
    if _hidden_share(W, ego_sim, t_c - 2.5, t_c - 0.3, path, extra, size=size) < 0.5:
        return None

    def plant() -> str:
        hz = plan_crossing(W, sec.point(lat_a), sec.point(-lat_a), t_go, rng, kind=kind, speed=v)
        W.agents[hz].tag = "hazard"
        W.hazard_info = {"t_enter_ego_lane": t_c, "t_ego": t_e, "t_react": t_react if has_w else None}
        name = "cyclist" if cyclist else "ped"
        if occ is not None:
            mix = (("van", 0.6), ("truck", 0.4)) if threat else (("truck", 0.45), ("van", 0.4), ("bus", 0.15))
            _occluder(W, occ.xy, occ.yaw, rng, mix=mix)
        if natural is not None:  # a driver of the first pass who happens to be there (unchanged until it reacts)
            m, s_stop = natural
            m.reset()  # back to its initial state (it ran the first pass), then the reaction
            m.hold_s, m.hold_from, m.release_t = s_stop, t_react, t_release
            m.__post_init__()
            W.agents[m.agent].tag = "witness"
            return name + "+witness"
        if has_w and _witness(W, sec, lat_w, t_react, t_release, rng):
            return name + "+witness"
        return name

    return plant


def _crossing_point(W: World, ra: int, rb: int) -> tuple[float, float] | None:
    """Arc lengths (m) where routes ra and rb come within 1 m of each other first along ra (None: never)."""
    R = W.R
    oa, na, ob, nb = R.offset[ra], R.n[ra], R.offset[rb], R.n[rb]
    pa = np.stack([R.x[oa:oa + na:4], R.y[oa:oa + na:4]], 1)
    pb = np.stack([R.x[ob:ob + nb:4], R.y[ob:ob + nb:4]], 1)
    d = np.hypot(pa[:, None, 0] - pb[None, :, 0], pa[:, None, 1] - pb[None, :, 1])
    hit = np.argwhere(d < 1.0)
    if not len(hit):
        return None
    i, j = hit[0]
    return float(i * 4 * ROUTE_STEP_M), float(j * 4 * ROUTE_STEP_M)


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
    sec = _Section(W, ego, (ex, ey), eyaw)
    s_start = R.s_of(ego.route, ego_sim[0, :2])
    cands = []
    for ri, r in enumerate(site.routes):
        if r.entry_arm in "NS":
            hit = _crossing_point(W, ri, ego.route)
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
    if not 2.0 < t_c < W.cfg.duration_s - 2.0:
        return ""
    lat_adj = sec.o_e + side * sec.w
    between = sec.is_lane(lat_adj)  # a lane between the side street and the ego's
    lat_w = lat_adj if between else sec.o_e - side * sec.w
    found = _route_through(W, sec.point(lat_w), sec.lane_yaw(lat_w), ego.route) if sec.is_lane(lat_w) else None
    hit_w = _crossing_point(W, ri, found[0]) if found is not None else None
    if between and hit_w is None:
        return ""
    t_w = t_c - (s_car - hit_w[0]) / v_c if hit_w is not None else t_c  # the car reaches that lane
    t_react = t_w - float(rng.uniform(1.0, 2.0))
    boxes = []
    if between:  # whoever stands in that lane before the car's path hides it
        stop_xy = np.array(R.point(found[0], hit_w[1] - 2.5 - 2.3)[:2])
        boxes.append(_Box(stop_xy, sec.lane_yaw(lat_w), (2.0, 4.6) if witness else (2.5, 7.8)))
    else:  # a truck at the corner of the ego's arm
        boxes.append(_Box(sec.point(side * (sec.half - P.parking_width / 2), -float(rng.uniform(9.0, 13.0))),
                          sec.lane_yaw(side * sec.half), (2.5, 7.8)))

    def path(tt: float) -> np.ndarray:
        return np.array(R.point(ri, max(s_car - v_c * (t_c - tt), 0.0))[:2])

    def extra(tt: float) -> list[_Box]:
        return boxes if (not between or not witness or tt >= t_react + 1.0) else []

    if _hidden_share(W, ego_sim, t_c - 2.5, t_c - 0.5, path, extra, size=(1.9, 4.6)) < 0.5:
        return ""
    hz = W.add_mover("car", ri, s0, v_c, t_spawn, bold=True, priority=-1.0)
    W.movers[-1].v_des = v_c
    W.movers[-1].__post_init__()
    W.agents[hz].tag = "hazard"
    W.hazard_info = {"t_enter_ego_lane": t_c, "t_ego": t_e, "t_react": t_react if witness else None}
    steps = np.flatnonzero((t >= t_spawn) & (t <= t_c + 1.0))
    x, y, yaw, _ = R.lookup(np.full(len(steps), ri), np.maximum(s_car - v_c * (t_c - t[steps]), 0.0))
    _clear(W, steps, np.stack([x, y], 1), yaw, np.full(len(steps), 30.0), 8.0)
    if not between or not witness:
        _occluder(W, boxes[0].xy, boxes[0].yaw, rng, mix=(("truck", 0.6), ("van", 0.25), ("bus", 0.15)))
    if witness and found is not None and hit_w is not None and \
            _witness(W, sec, lat_w, t_react, t_w + 2.5, rng, found=(found[0], hit_w[1])):
        return "pullout+witness"
    return "pullout"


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
