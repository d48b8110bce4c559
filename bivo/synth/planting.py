"""Tools for planting events into a simulated scene: where, who, hidden from whom.

The planted events (:mod:`.hazards`) are timed against a first simulation pass (`ego_sim`
[T, 4] the ego's x, y, yaw, v; the agents' tracks as that pass left them). Here: the road's
cross-section where the ego meets an event (:class:`Section`), added vehicles timed to pass a
point (:func:`add_arriving`, :func:`add_witness`), lanes cleared for them (:func:`clear_lane`),
occluding vehicles (:func:`add_occluder`) and the ego's line of sight by the cache's own rule
(:func:`ego_sees`, :func:`hidden_share`). World metres, radians, seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bivo.data.geometry import rasterize_boxes, to_local
from bivo.data.grid import ego_grid
from bivo.data.occlusion import line_of_sight

from .agents import KINDS, pick
from .layout import ROUTE_STEP_M
from .population import at_curb
from .world import Mover, World

WITNESS_MIX = [("car", 0.8), ("van", 0.12), ("truck", 0.08)]
WITNESS_KINDS = ("car", "van", "pickup", "truck", "police")


def lane_frame(yaw: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])


def route_through(W: World, p: np.ndarray, yaw: float, exclude: int) -> tuple[int, float] | None:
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


def clear_lane(W: World, steps: np.ndarray, xy: np.ndarray, yaw: np.ndarray, ahead: np.ndarray, behind: float) -> None:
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


def add_arriving(W: World, kind: str, route: int, s_at: float, t_at: float, **behaviour) -> int:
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
    clear_lane(W, steps, np.stack([x, y], 1), yaw, np.full(len(steps), 50.0), 30.0)
    return i


def add_occluder(W: World, xy: np.ndarray, yaw: float, rng, mix=(("van", 0.5), ("truck", 0.35), ("bus", 0.15))) -> None:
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


def lane_free(W: World, ego_sim: np.ndarray, k: int, before_s: float = 5.0) -> bool:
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


class Section:
    """The road's cross-section where the ego meets the hazard (lateral offsets m, left of the ego positive)."""

    def __init__(self, W: World, ego: Mover, xy, yaw: float):
        P = W.site.params
        self.u, self.nrm = lane_frame(yaw)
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


def add_witness(W: World, sec: Section, lat: float, t_react: float, t_release: float, rng,
             found: tuple[int, float] | None = None) -> bool:
    """An added vehicle in the lane at `lat` (or on route `found` = (route, arc length of the conflict))
    that, from t_react, stops just before the conflict line until t_release."""
    found = found or route_through(W, sec.point(lat), sec.lane_yaw(lat), -1)
    if found is None:
        return False
    ri, s_line = found
    stop = s_line - 2.5
    # At t_react it is 1.2-2 s (at its speed) from its stop: near enough to see the hazard, far enough to stop.
    add_arriving(W, pick(WITNESS_MIX, rng), ri, stop, t_react + float(rng.uniform(1.2, 2.0)),
                  hold_s=stop, hold_from=t_react, release_t=t_release)
    return True


@dataclass
class Box:
    """A vehicle box for the visibility checks (world metres, radians)."""

    xy: np.ndarray
    yaw: float
    size: tuple[float, float]  # width, length


def natural_witness(W: World, ego_sim: np.ndarray, sec: Section, lat: float, t_react: float):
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
        if not ego_sees(W, ego_sim, kr, a.xy[kr], [], exclude=m.agent):
            continue
        score = abs(to_stop / a.speed[kr] - 1.6)
        if best is None or score < best[0]:
            best = (score, m, W.R.s_of(m.route, line) - 2.5)  # where its front bumper stops
    return None if best is None else best[1:]


def boxes_at(W: World, k: int, exclude: tuple[int, ...] = ()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres, yaws and sizes of the first-pass agents present at step k (objects and `exclude` left out)."""
    idx = [i for i, a in enumerate(W.agents) if a.present is not None and a.present[k] and a.role != "object"
           and i not in exclude]
    xy = np.array([W.agents[i].xy[k] for i in idx]).reshape(-1, 2)
    yaw = np.array([W.agents[i].yaw[k] for i in idx])
    size = np.array([W.agents[i].size[:2] for i in idx]).reshape(-1, 2)
    return xy, yaw, size


def ego_sees(W: World, ego_sim: np.ndarray, k: int, target, extra: list[Box], exclude: int = -1,
          target_size=(0.7, 0.7), target_yaw: float = 0.0) -> bool:
    """Whether the ego (first pass, step k) sees a box at `target` past the first-pass agents and the
    `extra` boxes, by the cache's own rule (`bivo.data.occlusion.line_of_sight` on the ego grid)."""
    xy, yaw, size = boxes_at(W, k, (exclude,))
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


def hidden_share(W: World, ego_sim: np.ndarray, t0: float, t1: float, path, extra, size=(0.7, 0.7)) -> float:
    """Share of the steps every 0.5 s in [t0, t1] at which a box at path(t) is hidden from the ego;
    `extra(t)` gives the planted boxes standing then."""
    ts = np.arange(t0, t1 + 1e-9, 0.5)
    if not len(ts):
        return 0.0
    hidden = 0
    for t in ts:
        k = int(np.argmin(np.abs(W.t - t)))
        hidden += not ego_sees(W, ego_sim, k, path(t), extra(t), target_size=size)
    return hidden / len(ts)


def crossing_point(W: World, ra: int, rb: int) -> tuple[float, float] | None:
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
