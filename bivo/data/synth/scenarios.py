"""Scenario simulation for the synthetic dataset: who is where, at every keyframe.

One scene = one site, an ego route through it and the agents around it, simulated at
`sim_dt_s` (10 Hz) and sampled at jittered 2 Hz keyframes. Vehicles and cyclists follow
lane routes with the Intelligent Driver Model (IDM), yield to pedestrians in their path,
swerve around cyclists and pedestrians at the lane edge, and wait at stop lines for a gap.
This makes the people-as-sensors cue real: a visible driver slows, stops or swerves
because of an agent ahead of it, which the ego often cannot see.

Occlusion-critical situations are planted on top (`ScenarioConfig.critical_fraction`):
pedestrians stepping out from between parked vehicles in front of the ego, cars pulling out
of a side street hidden by a truck parked at the corner. "Cue events" plant pedestrians
crossing ahead of other drivers. Planting uses a first simulation pass to time events
against the ego's and the other driver's free motion; the second pass is the scene.

All positions are world metres, yaw radians (counter-clockwise from +x), time seconds
from the scene's first keyframe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .agents import KINDS, MOVING_MIX, PARKED_MIX, PED_MIX, pick
from .layout import ROUTE_STEP_M, Route, Site


@dataclass
class ScenarioConfig:
    """Parameters of the scenario generator (defaults reproduce the documented statistics)."""

    duration_s: float = 20.0  # scene length; nuScenes scenes are ~20 s (40 keyframes at 2 Hz)
    warmup_s: float = 4.0  # simulated before the first keyframe so that traffic has settled
    sim_dt_s: float = 0.1
    keyframe_dt_s: float = 0.5
    keyframe_jitter_s: float = 0.02  # real keyframes are not exactly 0.5 s apart
    annotation_range_m: float = 65.0  # agents farther from the ego are not annotated
    dropout_range_m: float = 40.0  # beyond this, annotations drop out at random (track gaps)
    dropout_prob: float = 0.08
    critical_fraction: float = 0.35  # scenes with a planted occlusion-critical event for the ego
    cue_events_mean: float = 1.2  # planted pedestrians crossing ahead of another driver
    traffic_density: tuple[float, float] = (0.5, 1.3)  # multiplies vehicle inflow, per scene
    parked_occupancy: tuple[float, float] = (0.2, 0.7)  # fraction of curb taken by parked vehicles
    pedestrians_mean: float = 9.0  # walkway pedestrians near the ego's path
    crossers_mean: float = 2.0  # pedestrians using marked crossings
    jaywalkers_mean: float = 0.8  # unplanned crossings away from crossings
    stopped_truck_prob: float = 0.3  # a delivery truck stopped in a lane
    cyclist_mean: float = 1.0
    ego_speed: tuple[float, float] = (8.0, 12.5)  # desired ego speed, m/s (29-45 km/h)

    @property
    def n_keyframes(self) -> int:
        return int(round(self.duration_s / self.keyframe_dt_s))


# IDM parameters shared by all drivers (desired speed, accel and decel vary per agent).
IDM_HEADWAY_S = 1.4
IDM_MIN_GAP_M = 2.0
MAX_BRAKE = 8.0  # emergency braking limit, m/s^2
LAT_ACCEL = 2.0  # comfortable lateral acceleration on turns, m/s^2
CORRIDOR_MARGIN_M = 0.2


@dataclass
class AgentTrack:
    """One simulated agent. Arrays are over simulation steps."""

    kind: str
    category: str
    size: tuple[float, float, float]  # width, length, height (m)
    role: str  # "parked" | "stopped" | "object" | "mover" | "ped"
    xy: np.ndarray = field(default=None)  # [T, 2]
    yaw: np.ndarray = field(default=None)  # [T]
    speed: np.ndarray = field(default=None)  # [T]
    present: np.ndarray = field(default=None)  # [T] bool


@dataclass
class Scene:
    """A simulated scene: the ego and agents sampled at the keyframes."""

    site: Site
    times: np.ndarray  # [K] keyframe times (s), jittered
    ego: np.ndarray  # [K, 3] x, y, yaw
    ego_speed: np.ndarray  # [K]
    agents: list[AgentTrack]  # arrays sampled at keyframes
    critical: str  # "" or the kind of planted event
    cue_events: int


@dataclass
class _Mover:
    route: int
    s: float
    v: float
    v_des: float
    accel: float
    decel: float
    lat: float = 0.0  # lateral offset from the lane centre, left positive (m)
    lat_base: float = 0.0
    t_spawn: float = -1e9
    hold_s: float | None = None  # stop line position along the route (m)
    release_t: float | None = None  # planted release time; None = gap acceptance
    waited: float = 0.0
    agent: int = -1  # index into the agent list (-1 = ego)
    ended: bool = False


class _Routes:
    """Route centrelines resampled every ROUTE_STEP_M, concatenated for vectorised lookup."""

    def __init__(self, routes: list[Route]):
        xs, ys, yaws, vlim, self.offset, self.n = [], [], [], [], [], []
        off = 0
        for r in routes:
            p = r.poses
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))])
            grid = np.arange(0.0, s[-1], ROUTE_STEP_M)
            yaw = np.unwrap(p[:, 2])
            x, y, h = np.interp(grid, s, p[:, 0]), np.interp(grid, s, p[:, 1]), np.interp(grid, s, yaw)
            kappa = np.abs(np.gradient(h, ROUTE_STEP_M))
            lim = np.sqrt(LAT_ACCEL / np.maximum(kappa, 1e-4))
            # Slow down before curves: v(s)^2 <= min_{s' >= s} (vlim(s')^2 + 2 b (s' - s)), b = 1.5.
            q = lim**2 + 3.0 * grid
            ant = np.sqrt(np.maximum(np.minimum.accumulate(q[::-1])[::-1] - 3.0 * grid, 0.0))
            xs.append(x)
            ys.append(y)
            yaws.append(h)
            vlim.append(ant)
            self.offset.append(off)
            self.n.append(len(grid))
            off += len(grid)
        self.x, self.y, self.yaw, self.vlim = (np.concatenate(a) for a in (xs, ys, yaws, vlim))
        self.offset = np.array(self.offset)
        self.n = np.array(self.n)
        self.length = (self.n - 1) * ROUTE_STEP_M

    def lookup(self, route: np.ndarray, s: np.ndarray):
        """World x, y, yaw and curve speed limit at arc length s (m) on each route."""
        f = np.clip(s / ROUTE_STEP_M, 0.0, self.n[route] - 1.001)
        i = np.floor(f).astype(int)
        t = f - i
        j = self.offset[route] + i
        x = self.x[j] * (1 - t) + self.x[j + 1] * t
        y = self.y[j] * (1 - t) + self.y[j + 1] * t
        yaw = self.yaw[j] * (1 - t) + self.yaw[j + 1] * t
        return x, y, yaw, self.vlim[j]

    def point(self, route: int, s: float) -> tuple[float, float, float]:
        x, y, yaw, _ = self.lookup(np.array([route]), np.array([s]))
        return float(x[0]), float(y[0]), float(yaw[0])


def _ped_track(times: np.ndarray, way_t: list[float], way_xy: list[np.ndarray], yaw0: float):
    """Piecewise-linear pedestrian motion through timed waypoints; stands before/after."""
    wt = np.asarray(way_t, float)
    wxy = np.asarray(way_xy, float)
    x = np.interp(times, wt, wxy[:, 0])
    y = np.interp(times, wt, wxy[:, 1])
    vx = np.gradient(x, times)
    vy = np.gradient(y, times)
    speed = np.hypot(vx, vy)
    yaw = np.where(speed > 0.2, np.arctan2(vy, vx), np.nan)
    # Standing pedestrians keep the heading they last walked with (or face yaw0).
    if np.isnan(yaw[0]):
        yaw[0] = yaw0
    idx = np.where(~np.isnan(yaw), np.arange(len(yaw)), 0)
    np.maximum.accumulate(idx, out=idx)
    return np.stack([x, y], 1), yaw[idx], speed


class _World:
    """Builds the agents of one scene and simulates them."""

    def __init__(self, site: Site, cfg: ScenarioConfig, rng: np.random.Generator):
        self.site = site
        self.cfg = cfg
        self.rng = rng
        self.R = _Routes(site.routes)
        self.t = np.arange(-cfg.warmup_s, cfg.duration_s + 0.5 + 1e-9, cfg.sim_dt_s)
        self.agents: list[AgentTrack] = []
        self.movers: list[_Mover] = []
        self.ped_plans: list[tuple[int, list[float], list[np.ndarray], float]] = []
        self.parked_xy: list[tuple[int, np.ndarray]] = []  # (agent index, xy) of parked vehicles

    # -- agent construction -------------------------------------------------------------
    def add_static(self, kind: str, pose, role: str) -> int:
        k = KINDS[kind]
        size = k.sample_size(self.rng)
        T = len(self.t)
        a = AgentTrack(kind, k.category, size, role,
                       xy=np.tile(np.asarray(pose[:2], float), (T, 1)), yaw=np.full(T, float(pose[2])),
                       speed=np.zeros(T), present=np.ones(T, bool))
        self.agents.append(a)
        return len(self.agents) - 1

    def add_mover(self, kind: str, route: int, s: float, v: float, t_spawn: float, lat: float = 0.0,
                  hold_s: float | None = None, release_t: float | None = None) -> int:
        k = KINDS[kind]
        size = k.sample_size(self.rng)
        v_des = float(self.rng.uniform(*k.speed))
        T = len(self.t)
        a = AgentTrack(kind, k.category, size, "mover", xy=np.zeros((T, 2)), yaw=np.zeros(T),
                       speed=np.zeros(T), present=np.zeros(T, bool))
        self.agents.append(a)
        self.movers.append(_Mover(route, s, min(v, v_des), v_des, k.accel, k.decel, lat, lat, t_spawn,
                                  hold_s, release_t, agent=len(self.agents) - 1))
        _init_mover_state(self.movers[-1])
        return len(self.agents) - 1

    def add_ped(self, kind: str, way_t: list[float], way_xy: list[np.ndarray], yaw0: float) -> int:
        k = KINDS[kind]
        size = k.sample_size(self.rng)
        self.agents.append(AgentTrack(kind, k.category, size, "ped"))
        idx = len(self.agents) - 1
        self.ped_plans.append((idx, way_t, way_xy, yaw0))
        return idx

    # -- simulation ---------------------------------------------------------------------
    def simulate(self, ego: _Mover) -> np.ndarray:
        """Runs IDM for the ego and all movers; fills agent tracks. Returns ego [T, 4] x, y, yaw, v."""
        cfg, R, t = self.cfg, self.R, self.t
        T, dt = len(t), cfg.sim_dt_s
        for idx, wt, wxy, yaw0 in self.ped_plans:
            a = self.agents[idx]
            a.xy, a.yaw, a.speed = _ped_track(t, wt, wxy, yaw0)
            a.present = np.ones(T, bool)
        movers = [ego] + self.movers
        for m in movers:  # fresh state: simulate() may run twice
            m.s, m.v, m.lat, m.ended, m.waited = m._s0, m._v0, m.lat_base, False, 0.0
            m.hold_s, m.t_spawn = m._hold0, m._spawn0
        M = len(movers)
        N = len(self.agents)
        route = np.array([m.route for m in movers])
        size = np.array([(1.73, 4.08)] + [self.agents[m.agent].size[:2] for m in movers[1:]])
        vulnerable = np.array([a.role == "ped" or a.kind in ("bicycle",) for a in self.agents] + [False])
        parked = np.array([a.role == "parked" for a in self.agents] + [False])
        avoidable = vulnerable | np.array([a.role == "stopped" for a in self.agents] + [False])
        a_size = np.array([a.size[:2] for a in self.agents] + [(1.73, 4.08)]).reshape(-1, 2)
        agent_of = np.array([N] + [m.agent for m in movers[1:]])  # ego occupies slot N
        ego_out = np.zeros((T, 4))
        self.debug_ego_lead = []
        X = np.zeros((N + 1, 2))
        V = np.zeros((N + 1, 2))
        present = np.zeros(N + 1, bool)
        static_idx = [i for i, a in enumerate(self.agents) if a.role != "mover"]
        is_mover = np.zeros(N + 1, bool)
        is_mover[agent_of] = True
        prio = np.full(N + 1, -1.0)
        prio[agent_of] = [0.0] + [(1 + mi) + (1e4 if self.site.routes[m.route].entry_arm in "NS" else 0.0)
                                  for mi, m in enumerate(movers[1:])]
        H = np.zeros(N + 1)
        js = self.site.routes
        main_arm = np.array([r.entry_arm in "WE" for r in js])
        if static_idx:
            SX = np.stack([self.agents[i].xy for i in static_idx])  # [S, T, 2]
            SV = np.stack([self.agents[i].speed[:, None] * np.stack(
                [np.cos(self.agents[i].yaw), np.sin(self.agents[i].yaw)], 1) for i in static_idx])
            present[static_idx] = True
        for k in range(T):
            tk = t[k]
            if static_idx:
                X[static_idx] = SX[:, k]
                V[static_idx] = SV[:, k]
            s = np.array([m.s for m in movers])
            v = np.array([m.v for m in movers])
            lat = np.array([m.lat for m in movers])
            alive = np.array([(tk >= m.t_spawn) and not m.ended for m in movers])
            x, y, yaw, vlim = R.lookup(route, s)
            nx, ny = -np.sin(yaw), np.cos(yaw)
            px, py = x + lat * nx, y + lat * ny
            X[agent_of, 0], X[agent_of, 1] = px, py
            V[agent_of, 0], V[agent_of, 1] = v * np.cos(yaw), v * np.sin(yaw)
            present[agent_of] = alive
            # Record this step.
            ego_out[k] = (px[0], py[0], yaw[0], v[0])
            for mi in range(1, M):
                a = self.agents[movers[mi].agent]
                a.xy[k] = (px[mi], py[mi])
                a.yaw[k] = yaw[mi]
                a.speed[k] = v[mi]
                a.present[k] = alive[mi]
            # Obstacles in each mover's path, in the mover's heading frame.
            c, sn = np.cos(yaw), np.sin(yaw)
            DX = X[None, :, 0] - px[:, None]
            DY = X[None, :, 1] - py[:, None]
            dx = c[:, None] * DX + sn[:, None] * DY
            dy = -sn[:, None] * DX + c[:, None] * DY
            # Pedestrians and cyclists: anticipate 1.5 s ahead (drivers see them coming).
            DXp = DX + 1.5 * V[None, :, 0] * vulnerable[None, :]
            DYp = DY + 1.5 * V[None, :, 1] * vulnerable[None, :]
            dyp = -sn[:, None] * DXp + c[:, None] * DYp
            hw = (size[:, None, 0] + a_size[None, :, 0]) / 2 + CORRIDOR_MARGIN_M
            gap = dx - (size[:, None, 1] + a_size[None, :, 1]) / 2
            # Crossing movers: only the lower-priority one yields (main road first, then
            # earlier-listed; the ego first of all), so junctions never deadlock.
            H[agent_of] = yaw
            cross = is_mover[None, :] & (np.abs(np.angle(np.exp(1j * (H[None, :] - yaw[:, None])))) > math.pi / 4)
            yields = ~cross | (prio[None, :] < prio[agent_of][:, None])
            # Parked vehicles stand off the lanes by construction: they never block.
            valid = present[None, :] & (dx > 0) & (gap > -1.0) & yields & ~parked[None, :]
            valid[np.arange(M), agent_of] = False
            near_vru = valid & avoidable[None, :] & (gap < 25.0) & (np.abs(dy) > 0.4) & (np.abs(dy) < hw + 1.1)
            # Swerve: shift up to 1 m away from a pedestrian or cyclist at the lane edge.
            need = np.where(near_vru, hw + 0.15 - np.abs(dy), 0.0)
            ok = near_vru & (need <= 1.0) & (need > 0)
            shift = np.where(ok, -np.sign(dy) * need, 0.0)
            pick_ = np.argmax(np.abs(shift), axis=1)
            target = np.array([m.lat_base for m in movers]) + shift[np.arange(M), pick_]
            corridor = (np.abs(dy) < hw) | (vulnerable[None, :] & (np.abs(dyp) < hw) & (np.abs(dy) < hw + 3.0))
            # A swerved-around road user no longer blocks.
            corridor &= ~(ok & (np.abs(dy) >= hw - 1.05))
            block = valid & corridor
            gap_b = np.where(block, gap, np.inf)
            lead = np.argmin(gap_b, axis=1)
            g = gap_b[np.arange(M), lead]
            self.debug_ego_lead.append((tk, int(lead[0]), float(g[0]), float(v[0])))
            v_lead = np.where(np.isfinite(g), np.maximum(
                V[lead, 0] * c + V[lead, 1] * sn, 0.0), v)
            # Stop lines and planted releases.
            for mi, m in enumerate(movers):
                if m.hold_s is None or not alive[mi]:
                    continue
                if m.release_t is not None:
                    released = tk >= m.release_t
                else:
                    released = m.waited >= 1.0 and self._gap_clear(mi, movers, s, v, alive, main_arm, route)
                if released:
                    m.hold_s = None
                    continue
                hg = m.hold_s - s[mi] - size[mi, 1] / 2
                if hg > -0.5 and hg < g[mi]:
                    g[mi] = max(hg, 0.05)
                    v_lead[mi] = 0.0
                if hg < 3.0 and v[mi] < 0.5:
                    m.waited += dt
            # IDM.
            v_des = np.minimum([m.v_des for m in movers], vlim)
            acc = np.array([m.accel for m in movers])
            dec = np.array([m.decel for m in movers])
            s_star = IDM_MIN_GAP_M + v * IDM_HEADWAY_S + v * (v - v_lead) / (2 * np.sqrt(acc * dec))
            a_idm = acc * (1 - (v / np.maximum(v_des, 0.1)) ** 4
                           - np.where(np.isfinite(g), (np.maximum(s_star, 0) / np.maximum(g, 0.05)) ** 2, 0.0))
            a_idm = np.clip(a_idm, -MAX_BRAKE, acc)
            v_new = np.maximum(v + a_idm * dt, 0.0)
            s_new = s + (v + v_new) / 2 * dt
            lat_new = lat + np.clip(target - lat, -0.6 * dt, 0.6 * dt)
            for mi, m in enumerate(movers):
                if not alive[mi]:
                    if tk >= m.t_spawn and not m.ended and mi > 0:
                        # Spawn only into a clear entry; otherwise try again later.
                        busy = present & is_mover
                        d = np.hypot(X[busy, 0] - px[mi], X[busy, 1] - py[mi])
                        if d.size and d.min() < 12.0:
                            m.t_spawn = tk + 0.5
                    continue
                m.s, m.v, m.lat = float(s_new[mi]), float(v_new[mi]), float(lat_new[mi])
                if m.s >= R.length[m.route] - 1.0:
                    m.ended = True
        return ego_out

    def _gap_clear(self, mi: int, movers: list, s, v, alive, main_arm, route) -> bool:
        """A side-road driver at the stop line goes when no main-road vehicle is near the junction."""
        for j in range(len(movers)):
            if j == mi or not alive[j] or not main_arm[route[j]]:
                continue
            j0, j1 = self.site.routes[route[j]].junction_s
            if j0 - 6.0 < s[j] < j1 + 2.0:
                return False  # inside or at the junction
            dist = j0 - s[j]
            if 0 < dist < max(v[j], 3.0) * 4.5 + 6.0:
                return False
        return True


def _init_mover_state(m: _Mover) -> None:
    """Remembers the initial state, so that a second simulation pass starts from it."""
    m._s0, m._v0, m._hold0, m._spawn0 = m.s, m.v, m.hold_s, m.t_spawn


def _sample_route(site: Site, rng: np.random.Generator, cond) -> int | None:
    cands = [i for i, r in enumerate(site.routes) if cond(r)]
    if not cands:
        return None
    w = np.array([0.6 if site.routes[i].maneuver in ("through", "straight") else 0.2 for i in cands])
    return int(cands[int(rng.choice(len(cands), p=w / w.sum()))])


def simulate_scene(site: Site, cfg: ScenarioConfig, rng: np.random.Generator) -> Scene:
    """Builds and simulates one scene at `site`, deterministic for the generator's state."""
    W = _World(site, cfg, rng)
    R = W.R
    P = site.params

    # The ego: a main-road route, reaching the junction (or the site centre) mid-scene.
    ego_route = _sample_route(site, rng, lambda r: r.entry_arm in "WE")
    r = site.routes[ego_route]
    v_des = float(rng.uniform(*cfg.ego_speed))
    t_mid = float(rng.uniform(6.0, 13.0))
    s0 = max(5.0, r.junction_s[0] - v_des * (t_mid + cfg.warmup_s) - 10.0)
    ego = _Mover(ego_route, s0, v_des * float(rng.uniform(0.6, 1.0)), v_des, 1.5, 2.5)
    _init_mover_state(ego)
    ego_path = R.lookup(np.full(400, ego_route), np.linspace(s0, min(s0 + v_des * 30, R.length[ego_route]), 400))
    ego_xy = np.stack(ego_path[:2], 1)

    def near_ego(xy, d=95.0) -> bool:
        return float(np.min(np.hypot(ego_xy[:, 0] - xy[0], ego_xy[:, 1] - xy[1]))) < d

    # Parked vehicles along the curbs: runs of bumper-to-bumper cars with gaps.
    occ = float(rng.uniform(*cfg.parked_occupancy))
    by_curb: dict[tuple, list] = {}
    for slot in site.parking:
        side = 1 if slot.q > 0 else -1
        by_curb.setdefault((slot.arm, side), []).append(slot)
    for key in sorted(by_curb):
        slots = sorted(by_curb[key], key=lambda sl: sl.r)
        r_next = slots[0].r + float(rng.uniform(0, 10))
        for sl in slots:
            if sl.r < r_next:
                continue
            if not near_ego(sl.pose):
                continue
            if rng.random() < occ:
                kind = pick(PARKED_MIX, rng)
                i = W.add_static(kind, _at_curb(sl, KINDS[kind].size_mean[0], P.parking_width, rng), "parked")
                W.parked_xy.append((i, np.array(sl.pose[:2]), sl))
                r_next = sl.r + W.agents[i].size[1] + float(rng.uniform(0.6, 2.0))
            else:
                r_next = sl.r + float(rng.uniform(3.0, 12.0))
    for pose in site.carpark_slots:
        if near_ego(pose, 80.0) and rng.random() < 0.6:
            W.add_static("car", pose, "parked")

    # A delivery truck stopped in a lane (hazard lights on), cones behind it.
    if rng.random() < cfg.stopped_truck_prob:
        ego_lanes = set(site.routes[ego_route].lanes)
        cands = [i for i, rt in enumerate(site.routes)
                 if rt.entry_arm in "WE" and rt.lanes[0] not in ego_lanes]
        if cands:
            ri = cands[int(rng.integers(len(cands)))]
            sr = float(rng.uniform(25.0, max(26.0, site.routes[ri].junction_s[0] - 25.0)))
            x, y, yaw = R.point(ri, sr)
            # Double-parked: straddling the lane edge and the parking strip, so traffic
            # squeezes past it (a swerve) instead of queueing forever.
            out = site.params.lane_width / 2 + 0.1
            curb = -P.drive_side
            x, y = x - curb * out * math.sin(yaw), y + curb * out * math.cos(yaw)
            if near_ego((x, y), 70.0):
                W.add_static("truck", (x, y, yaw), "stopped")
                for d in (6.5, 9.0):
                    W.add_static("cone", (x - d * math.cos(yaw), y - d * math.sin(yaw), 0.0), "object")

    # Through traffic on every inbound lane: vehicles already on the road plus inflow.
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
                        hold_s=hold if (hold is not None and s < hold) else None)
        t_arr = -cfg.warmup_s + float(rng.exponential(1 / max(rate, 1e-6)))
        while t_arr < horizon:
            kind = pick(MOVING_MIX, rng)
            W.add_mover(kind, ri, 0.0, float(rng.uniform(7, 11)), t_arr, lat=float(rng.normal(0, 0.15)), hold_s=hold)
            t_arr += float(rng.exponential(1 / max(rate, 1e-6)))

    # Cyclists on the outermost lanes, near the curb.
    for _ in range(rng.poisson(cfg.cyclist_mean)):
        ri = _sample_route(site, rng, lambda r: r.lane_index == P.lanes_main - 1 and r.entry_arm in "WE"
                           and r.maneuver in ("through", "straight", "left" if P.drive_side < 0 else "right"))
        if ri is None:
            break
        W.add_mover("bicycle", ri, float(rng.uniform(0, R.length[ri] * 0.6)), 4.0, -1e9,
                    lat=-P.drive_side * float(rng.uniform(0.5, 0.8)))

    # Pedestrians walking along the walkways, or standing.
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

    # Pedestrians using marked crossings.
    for cr in site.crossings:
        for _ in range(rng.poisson(cfg.crossers_mean / max(1, len(site.crossings)) * 2)):
            if not near_ego(cr.a, 80.0):
                continue
            a, b = (cr.a, cr.b) if rng.random() < 0.5 else (cr.b, cr.a)
            _plan_crossing(W, a, b, float(rng.uniform(-2.0, cfg.duration_s)), rng)

    # Unplanned jaywalking from between parked vehicles.
    for _ in range(rng.poisson(cfg.jaywalkers_mean)):
        if not W.parked_xy:
            break
        _, xy, sl = W.parked_xy[int(rng.integers(len(W.parked_xy)))]
        a, b = _curb_to_curb(site, sl, ahead=float(rng.choice([-1.0, 1.0])))
        _plan_crossing(W, a, b, float(rng.uniform(0.0, cfg.duration_s)), rng)

    # First pass: free motion, to time the planted events.
    critical = ""
    cue_events = 0
    want_critical = rng.random() < cfg.critical_fraction
    n_cues = int(rng.poisson(cfg.cue_events_mean))
    if want_critical or n_cues:
        ego_first = W.simulate(ego)
        if want_critical:
            critical = _plant_critical(W, ego, ego_first, rng)
        for _ in range(n_cues):
            cue_events += int(_plant_cue(W, ego_first, rng))
    ego_sim = W.simulate(ego)
    return _sample_keyframes(W, ego_sim, critical, cue_events)


def _at_curb(slot, width: float, strip: float, rng) -> tuple[float, float, float]:
    """Pose of a vehicle parked against the curb (not on the strip's centre line)."""
    out = max(strip / 2 - width / 2 - 0.2, 0.0) + float(rng.uniform(-0.1, 0.1))
    x = slot.pose[0] - slot.inward[0] * out
    y = slot.pose[1] - slot.inward[1] * out
    return (x, y, slot.pose[2] + float(rng.normal(0, 0.02)))


def _curb_to_curb(site: Site, slot, ahead: float, gap_m: float = 3.2):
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


def _plan_crossing(W: _World, a: np.ndarray, b: np.ndarray, t_go: float, rng, kind: str | None = None,
                   speed: float | None = None) -> int:
    kind = kind or pick(PED_MIX, rng)
    v = speed or float(rng.uniform(*KINDS[kind].speed))
    L = float(np.linalg.norm(b - a))
    along = np.array([-(b - a)[1], (b - a)[0]]) / max(L, 1e-6) * (1 if rng.random() < 0.5 else -1)
    heading = math.atan2((b - a)[1], (b - a)[0])
    t1 = t_go + L / v
    return W.add_ped(kind, [t_go, t1, t1 + 15.0 / v], [a, b, b + 15.0 * along], heading)


def _ego_time_at(ego_sim: np.ndarray, t: np.ndarray, xy: np.ndarray) -> tuple[float, float]:
    """Time (s) the ego passes closest to xy, and that distance (m)."""
    d = np.hypot(ego_sim[:, 0] - xy[0], ego_sim[:, 1] - xy[1])
    k = int(np.argmin(d))
    return float(t[k]), float(d[k])


def _plant_critical(W: _World, ego: _Mover, ego_sim: np.ndarray, rng) -> str:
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
            s_ego = np.array([_s_of(R, ego.route, p) for p in ego_sim[:, :2]])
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
                    W.add_static(kind, _at_curb(sl, KINDS[kind].size_mean[0], site.params.parking_width, rng),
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
        i = W.add_static(kind, _at_curb(sl, KINDS[kind].size_mean[0], site.params.parking_width, rng), "parked")
        W.parked_xy.append((i, np.array(sl.pose[:2]), sl))
    # "ahead" = beyond the vehicle in the ego's direction of travel.
    direction = 1.0 if math.cos(sl.pose[2] - eyaw) > 0 else -1.0
    a, b = _curb_to_curb(site, sl, ahead=direction)
    kind = pick(PED_MIX, rng)
    v = float(rng.uniform(1.2, 1.9))  # hurrying
    # Time it to reach the ego's lane centre at t_hit.
    d_lane = _dist_to_line(a, b, np.array([ex, ey]), eyaw)
    _plan_crossing(W, a, b, t_hit - d_lane / v, rng, kind=kind, speed=v)
    return "ped_behind_parked"


def _dist_to_line(a, b, p, yaw) -> float:
    """Distance along a->b from a to where it crosses the line through p with heading yaw."""
    u = (b - a) / np.linalg.norm(b - a)
    n = np.array([-math.sin(yaw), math.cos(yaw)])
    denom = float(np.dot(u, n))
    if abs(denom) < 1e-3:
        return float(np.linalg.norm(b - a)) / 2
    return float(np.clip(np.dot(p - a, n) / denom, 0.0, np.linalg.norm(b - a)))


def _s_of(R: _Routes, route: int, xy) -> float:
    o, n = R.offset[route], R.n[route]
    d = np.hypot(R.x[o:o + n] - xy[0], R.y[o:o + n] - xy[1])
    return float(np.argmin(d) * ROUTE_STEP_M)


def _plant_cue(W: _World, ego_sim: np.ndarray, rng) -> bool:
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
    s_hit = _s_of(W.R, m.route, (x, y)) + ahead
    if s_hit > W.R.length[m.route] - 5:
        return False
    hx, hy, hyaw = W.R.point(m.route, s_hit)
    rt = W.site.routes[m.route]
    if rt.junction_s[0] - 8 < s_hit < rt.junction_s[1] + 8:
        return False
    P = W.site.params
    half = 2 * P.lanes_main * P.lane_width / 2 + P.parking_width + 1.0
    nrm = np.array([-math.sin(hyaw), math.cos(hyaw)])
    centre = np.array([hx, hy]) - nrm * _lane_offset(W, m.route, s_hit)
    side = 1.0 if rng.random() < 0.5 else -1.0
    a_pt = centre + side * half * nrm
    b_pt = centre - side * half * nrm
    v = float(rng.uniform(1.1, 1.7))
    t_arrive = float(t[k]) + ahead / max(a.speed[k], 1.0)
    d_lane = float(np.linalg.norm(np.array([hx, hy]) - a_pt))
    _plan_crossing(W, a_pt, b_pt, t_arrive - d_lane / v - float(rng.uniform(0.5, 1.5)), rng, speed=v)
    return True


def _lane_offset(W: _World, route: int, s: float) -> float:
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


def _sample_keyframes(W: _World, ego_sim: np.ndarray, critical: str, cue_events: int) -> Scene:
    cfg, rng, t = W.cfg, W.rng, W.t
    K = cfg.n_keyframes
    times = np.arange(K) * cfg.keyframe_dt_s + rng.uniform(-cfg.keyframe_jitter_s, cfg.keyframe_jitter_s, K)
    times[0] = 0.0

    def interp(arr):
        return np.stack([np.interp(times, t, arr[:, j]) for j in range(arr.shape[1])], 1)

    ego = interp(np.column_stack([ego_sim[:, 0], ego_sim[:, 1], np.unwrap(ego_sim[:, 2]), ego_sim[:, 3]]))
    out = []
    for a in W.agents:
        f = np.interp(times, t, a.present.astype(float))
        present = f > 0.999
        if not present.any():
            continue
        xy = interp(a.xy)
        yaw = np.interp(times, t, np.unwrap(a.yaw))
        speed = np.interp(times, t, a.speed)
        out.append(AgentTrack(a.kind, a.category, a.size, a.role, xy=xy, yaw=yaw, speed=speed, present=present))
    return Scene(W.site, times, ego[:, :3], ego[:, 3], out, critical, cue_events)
