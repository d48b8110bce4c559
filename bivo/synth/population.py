"""The ordinary content of a scene: parked vehicles, through traffic, cyclists, pedestrians.

Each function adds one kind of agent to a :class:`~bivo.synth.world.World` around the
ego's route (`near_ego(xy, d)` says whether a point is within d metres of it), drawing from
the scene's random stream in a fixed order. World metres and radians.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .agents import KINDS, MOVING_MIX, PARKED_MIX, PED_MIX, pick
from .layout import Site
from .world import Mover, World

NearEgo = Callable[..., bool]


def sample_route(site: Site, rng: np.random.Generator, cond) -> int | None:
    """A random route satisfying `cond`, through movements three times likelier than turns."""
    cands = [i for i, r in enumerate(site.routes) if cond(r)]
    if not cands:
        return None
    w = np.array([0.6 if site.routes[i].maneuver in ("through", "straight") else 0.2 for i in cands])
    return int(cands[int(rng.choice(len(cands), p=w / w.sum()))])


def at_curb(slot, width: float, strip: float, rng) -> tuple[float, float, float]:
    """Pose of a vehicle parked against the curb (not on the strip's centre line)."""
    out = max(strip / 2 - width / 2 - 0.2, 0.0) + float(rng.uniform(-0.1, 0.1))
    x = slot.pose[0] - slot.inward[0] * out
    y = slot.pose[1] - slot.inward[1] * out
    return (x, y, slot.pose[2] + float(rng.normal(0, 0.02)))


def curb_to_curb(site: Site, slot, ahead: float, gap_m: float = 3.2):
    """Crossing line from the curb just beyond a parked vehicle's bumper to the far curb.

    `ahead` = +1 starts beyond the front bumper, -1 beyond the rear (slot heading frame).
    """
    x, y, yaw = slot.pose
    u = np.array([math.cos(yaw), math.sin(yaw)])
    inward = np.asarray(slot.inward)
    P = site.params
    n = P.lanes_main if slot.arm in "WE" else P.lanes_side
    p_start = np.array([x, y]) + ahead * gap_m * u - inward * (P.parking_width / 2 + 1.0)
    p_end = p_start + inward * (2 * n * P.lane_width + 2 * P.parking_width + 2.0)
    return p_start, p_end


def plan_crossing(W: World, a: np.ndarray, b: np.ndarray, t_go: float, rng, kind: str | None = None,
                  speed: float | None = None, approach: np.ndarray | None = None) -> int:
    """A pedestrian standing at `a` until t_go (s), walking to `b`, then along the far walkway; with
    `approach` (a point on the near walkway), walking from there to `a` first, arriving at t_go."""
    kind = kind or pick(PED_MIX, rng)
    v = speed or float(rng.uniform(*KINDS[kind].speed))
    L = float(np.linalg.norm(b - a))
    along = np.array([-(b - a)[1], (b - a)[0]]) / max(L, 1e-6) * (1 if rng.random() < 0.5 else -1)
    heading = math.atan2((b - a)[1], (b - a)[0])
    t1 = t_go + L / v
    way_t, way_xy = [t_go, t1, t1 + 15.0 / v], [a, b, b + 15.0 * along]
    if approach is not None:
        d = a - approach
        heading = math.atan2(d[1], d[0])
        way_t, way_xy = [t_go - float(np.linalg.norm(d)) / v] + way_t, [approach] + way_xy
    return W.add_ped(kind, way_t, way_xy, heading)


def add_parked(W: World, near_ego: NearEgo, rng) -> None:
    """Runs of bumper-to-bumper vehicles with gaps along the curbs, and cars in car parks."""
    site, cfg = W.site, W.cfg
    P = site.params
    occ = float(rng.uniform(*cfg.parked_occupancy))
    by_curb: dict[tuple, list] = {}
    for slot in site.parking:
        side = 1 if slot.q > 0 else -1
        by_curb.setdefault((slot.arm, side), []).append(slot)
    works = np.array([a.xy[0] for a in W.agents if a.kind in ("barrier", "cone")]).reshape(-1, 2)
    for key in sorted(by_curb):
        slots = sorted(by_curb[key], key=lambda sl: sl.r)
        r_next = slots[0].r + float(rng.uniform(0, 10))
        for sl in slots:
            if sl.r < r_next:
                continue
            if not near_ego(sl.pose):
                continue
            if len(works) and np.hypot(works[:, 0] - sl.pose[0], works[:, 1] - sl.pose[1]).min() < 4.0:
                continue  # closed for road works
            if rng.random() < occ:
                kind = pick(PARKED_MIX, rng)
                i = W.add_static(kind, at_curb(sl, KINDS[kind].size_mean[0], P.parking_width, rng), "parked")
                W.parked_xy.append((i, np.array(sl.pose[:2]), sl))
                r_next = sl.r + W.agents[i].size[1] + float(rng.uniform(0.6, 2.0))
            else:
                r_next = sl.r + float(rng.uniform(3.0, 12.0))
    for pose in site.carpark_slots:
        if near_ego(pose, 80.0) and rng.random() < cfg.carpark_occupancy:
            W.add_static("car", pose, "parked")


def add_stopped_truck(W: World, ego_route: int, near_ego: NearEgo, rng) -> None:
    """A delivery truck stopped in a lane (hazard lights on), cones behind it."""
    site, cfg, R = W.site, W.cfg, W.R
    if rng.random() >= cfg.stopped_truck_prob:
        return
    ego_lanes = set(site.routes[ego_route].lanes)
    cands = [i for i, rt in enumerate(site.routes) if rt.entry_arm in "WE" and rt.lanes[0] not in ego_lanes]
    if not cands:
        return
    ri = cands[int(rng.integers(len(cands)))]
    sr = float(rng.uniform(25.0, max(26.0, site.routes[ri].junction_s[0] - 25.0)))
    x, y, yaw = R.point(ri, sr)
    # Double-parked: straddling the lane edge and the parking strip, so traffic
    # squeezes past it (a swerve) instead of queueing forever.
    out = site.params.lane_width / 2 + 0.1
    curb = -site.params.drive_side
    x, y = x - curb * out * math.sin(yaw), y + curb * out * math.cos(yaw)
    if near_ego((x, y), 70.0):
        W.add_static("truck", (x, y, yaw), "stopped")
        for d in (6.5, 9.0):
            W.add_static("cone", (x - d * math.cos(yaw), y - d * math.sin(yaw), 0.0), "object")


def add_traffic(W: World, rng) -> None:
    """Through traffic on every inbound lane: vehicles already on the road plus Poisson inflow."""
    site, cfg, R = W.site, W.cfg, W.R
    density = float(rng.uniform(*cfg.traffic_density))
    horizon = cfg.duration_s + 0.5
    for ri, rt in enumerate(site.routes):
        side_road = rt.entry_arm in "NS"
        w = 0.6 if rt.maneuver in ("through", "straight") else 0.2
        rate = density * w / (4.5 if not side_road else 10.0)  # vehicles per second on this route
        n_init = rng.poisson(rate * R.length[ri] / 10.0)
        hold = rt.junction_s[0] - 7.0 if side_road else None
        for s in np.sort(rng.uniform(0, R.length[ri] * 0.8, n_init)):
            kind = pick(MOVING_MIX, rng)
            W.add_mover(kind, ri, float(s), float(rng.uniform(4, 11)), -1e9, lat=float(rng.normal(0, 0.15)),
                        hold_s=hold if (hold is not None and s < hold) else None,
                        courteous=bool(rng.random() < cfg.courtesy_prob))
        t_arr = -cfg.warmup_s + float(rng.exponential(1 / max(rate, 1e-6)))
        while t_arr < horizon:
            kind = pick(MOVING_MIX, rng)
            W.add_mover(kind, ri, 0.0, float(rng.uniform(7, 11)), t_arr, lat=float(rng.normal(0, 0.15)), hold_s=hold,
                        courteous=bool(rng.random() < cfg.courtesy_prob))
            t_arr += float(rng.exponential(1 / max(rate, 1e-6)))


def add_cyclists(W: World, rng) -> None:
    """Cyclists on the outermost main-road lanes, near the curb."""
    site, cfg, R = W.site, W.cfg, W.R
    P = site.params
    for _ in range(rng.poisson(cfg.cyclist_mean)):
        ri = sample_route(site, rng, lambda r: r.lane_index == P.lanes_main - 1 and r.entry_arm in "WE"
                          and r.maneuver in ("through", "straight", "left" if P.drive_side < 0 else "right"))
        if ri is None:
            break
        W.add_mover("bicycle", ri, float(rng.uniform(0, R.length[ri] * 0.6)), 4.0, -1e9,
                    lat=-P.drive_side * float(rng.uniform(0.5, 0.8)))


def add_walkers(W: World, near_ego: NearEgo, rng) -> None:
    """Pedestrians walking along the walkways, or standing."""
    site, cfg = W.site, W.cfg
    for _ in range(rng.poisson(cfg.pedestrians_mean)):
        line = site.walk_lines[int(rng.integers(len(site.walk_lines)))]
        a, b = (line[0], line[1]) if rng.random() < 0.5 else (line[1], line[0])
        u = rng.uniform(0, 1)
        p0 = a + u * (b - a) + rng.normal(0, 0.5, 2)
        if not near_ego(p0, 70.0):
            continue
        kind = pick(PED_MIX, rng)
        heading = math.atan2(*(b - a)[::-1])
        if rng.random() < 0.2:
            W.add_ped(kind, [0.0], [p0], heading + rng.normal(0, 1.0))
        else:
            v = float(rng.uniform(*KINDS[kind].speed))
            L = float(np.linalg.norm(b - p0))
            W.add_ped(kind, [-cfg.warmup_s, -cfg.warmup_s + L / v], [p0, b], heading)


def add_crossers(W: World, near_ego: NearEgo, rng) -> None:
    """Pedestrians using the marked crossings, and unplanned crossings from between parked vehicles."""
    site, cfg = W.site, W.cfg
    for cr in site.crossings:
        for _ in range(rng.poisson(cfg.crossers_mean / max(1, len(site.crossings)) * 2)):
            if not near_ego(cr.a, 80.0):
                continue
            a, b = (cr.a, cr.b) if rng.random() < 0.5 else (cr.b, cr.a)
            plan_crossing(W, a, b, float(rng.uniform(-2.0, cfg.duration_s)), rng)
    for _ in range(rng.poisson(cfg.jaywalkers_mean)):
        if not W.parked_xy:
            break
        _, xy, sl = W.parked_xy[int(rng.integers(len(W.parked_xy)))]
        a, b = curb_to_curb(site, sl, ahead=float(rng.choice([-1.0, 1.0])))
        plan_crossing(W, a, b, float(rng.uniform(0.0, cfg.duration_s)), rng)


def road_inward(site: Site, xy) -> np.ndarray:
    """World unit vector from a point beside a road (a walkway, a curb) toward that road's centre line."""
    c, s = math.cos(site.pose[2]), math.sin(site.pose[2])
    dx, dy = xy[0] - site.pose[0], xy[1] - site.pose[1]
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    P = site.params
    beyond_main = abs(ly) > P.lanes_main * P.lane_width + P.parking_width + P.walkway_width + 0.5
    local = (-math.copysign(1.0, lx), 0.0) if P.kind != "straight" and beyond_main else (0.0, -math.copysign(1.0, ly))
    return np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])


def add_leavers(W: World, near_ego: NearEgo, rng) -> None:
    """Parked cars that pull out of their place during the scene (drivers behind may let them out)."""
    cfg = W.cfg
    cands = [e for e in W.parked_xy if W.agents[e[0]].kind in ("car", "van") and near_ego(e[1], 60.0)]
    for _ in range(rng.poisson(cfg.leavers_mean)):
        if not cands:
            return
        entry = cands.pop(int(rng.integers(len(cands))))
        leave_t = float(rng.uniform(-1.0, cfg.duration_s - 4.0))
        if convert_to_leaver(W, entry, leave_t) is not None:
            W.parked_xy.remove(entry)


def convert_to_leaver(W: World, entry, leave_t: float, **behaviour) -> int | None:
    """Turns a parked vehicle (an entry of ``W.parked_xy``) into a mover that leaves at leave_t (s).

    Its route is the lane next to its curb in its own heading; returns the mover's agent index
    (None where no route runs beside it).
    """
    i, xy, sl = entry
    a = W.agents[i]
    pose = (a.xy[0, 0], a.xy[0, 1], a.yaw[0])
    best, best_d = None, 5.0
    for ri in range(len(W.site.routes)):
        s = W.R.s_of(ri, pose[:2])
        x, y, yaw = W.R.point(ri, s)
        if abs(math.remainder(yaw - pose[2], 2 * math.pi)) > 0.3 or s < 2.0 or s > W.R.length[ri] - 30.0:
            continue
        d = math.hypot(pose[0] - x, pose[1] - y)
        through = W.site.routes[ri].maneuver in ("through", "straight")
        if d < best_d - 0.2 or (abs(d - best_d) <= 0.2 and through):
            best, best_d = (ri, s, x, y, yaw), d
    if best is None:
        return None
    ri, s, x, y, yaw = best
    lat0 = -math.sin(yaw) * (pose[0] - x) + math.cos(yaw) * (pose[1] - y)
    k = KINDS[a.kind]
    T = len(W.t)
    a.role = "mover"
    a.xy, a.yaw, a.speed, a.present = np.zeros((T, 2)), np.zeros(T), np.zeros(T), np.zeros(T, bool)
    W.movers.append(Mover(ri, s, 0.0, float(W.rng.uniform(*k.speed)), k.accel, k.decel, 0.0, 0.0, -1e9, agent=i,
                           lat0=lat0, leave_t=leave_t, **behaviour))
    return i


def add_bus_stop(W: World, ego_route: int, near_ego: NearEgo, rng) -> None:
    """A bus that stops in the curb lane for 8-15 s; traffic behind it queues."""
    site, cfg, R = W.site, W.cfg, W.R
    if rng.random() >= cfg.bus_stop_prob:
        return
    P = site.params
    ri = sample_route(site, rng, lambda r: r.entry_arm in "WE" and r.lane_index == P.lanes_main - 1
                      and r.maneuver in ("through", "straight"))
    if ri is None:
        return
    rt = site.routes[ri]
    lo, hi = 30.0, max(31.0, rt.junction_s[0] - 20.0)
    if rng.random() < 0.5 and rt.junction_s[1] + 25.0 < R.length[ri] - 40.0:
        lo, hi = rt.junction_s[1] + 25.0, R.length[ri] - 40.0
    s_stop = float(rng.uniform(lo, hi))
    if not near_ego(R.point(ri, s_stop)[:2], 70.0):
        return
    v = 8.0
    t_arrive = float(rng.uniform(-3.0, cfg.duration_s - 6.0))
    s0 = s_stop - v * (t_arrive + cfg.warmup_s)
    spawn = -1e9 if s0 >= 0 else t_arrive - s_stop / v
    W.add_mover("bus", ri, max(s0, 0.0), v, spawn, hold_s=s_stop, dwell_s=float(rng.uniform(8.0, 15.0)))


def add_roadworks(W: World, near_ego: NearEgo, rng) -> None:
    """Road works: a curb strip closed by a line of barriers with cones, where no one parks; and
    bins and other pushable objects on the walkways."""
    site, cfg = W.site, W.cfg
    P = site.params
    if rng.random() < cfg.roadworks_prob:
        lines = [ln for ln in site.walk_lines if near_ego(ln[0] + 0.5 * (ln[1] - ln[0]), 90.0)]
        line = lines[int(rng.integers(len(lines)))] if lines else site.walk_lines[0]
        a, b = line[0], line[1]
        L = float(np.linalg.norm(b - a))
        u = (b - a) / max(L, 1e-6)
        n = int(rng.integers(*cfg.roadworks_barriers))
        heading = math.atan2(u[1], u[0])
        for _ in range(8):  # a stretch near the ego's route
            start = float(rng.uniform(0.0, max(L - n * 2.6, 1.0)))
            inward = road_inward(site, a + start * u)
            p0 = a + start * u + inward * (P.walkway_width / 2 + P.parking_width - 0.6)
            if near_ego(p0, 40.0):
                break
        if near_ego(p0, 60.0):
            for j in range(n):
                W.add_static("barrier", (*(p0 + j * 2.6 * u), heading + math.pi / 2), "object")
            for j in range(0, n + 1, cfg.roadworks_cone_every):
                W.add_static("cone", (*(p0 + (j * 2.6 - 1.3) * u + 0.8 * inward), 0.0), "object")
    for _ in range(rng.poisson(cfg.street_objects_mean)):
        line = site.walk_lines[int(rng.integers(len(site.walk_lines)))]
        p = line[0] + float(rng.uniform(0, 1)) * (line[1] - line[0])
        p = p - road_inward(site, p) * (P.walkway_width / 2 - 0.4)
        if near_ego(p, 70.0):
            W.add_static("bin", (p[0], p[1], float(rng.uniform(-math.pi, math.pi))), "object")
