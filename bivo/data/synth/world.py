"""Traffic simulation of one synthetic scene: agents, lane routes and the 10 Hz step.

Vehicles and cyclists (*movers*) follow lane routes with the Intelligent Driver Model (IDM):
each step finds the nearest obstacle in a mover's corridor (vehicles, pedestrians and
cyclists anticipated 1.5 s ahead, stopped vehicles), swerves up to 1 m around road users at
the lane edge, holds at stop lines until a gap or a planted release, and integrates IDM.
Pedestrians follow timed waypoints; parked and stopped vehicles and objects stand still.

All positions are world metres, yaw radians (counter-clockwise from +x), time seconds from
the scene's first keyframe (negative during the warm-up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .agents import KINDS
from .layout import ROUTE_STEP_M, Route, Site

# IDM parameters shared by all drivers (desired speed, accel and decel vary per agent).
IDM_HEADWAY_S = 1.4
IDM_MIN_GAP_M = 2.0
MAX_BRAKE = 8.0  # emergency braking limit, m/s^2
LAT_ACCEL = 2.0  # comfortable lateral acceleration on turns, m/s^2
CORRIDOR_MARGIN_M = 0.2
EGO_SIZE = (1.73, 4.08)  # width, length of the ego (m)


@dataclass
class AgentTrack:
    """One simulated agent. Arrays are over simulation steps (or keyframes, once sampled)."""

    kind: str
    category: str
    size: tuple[float, float, float]  # width, length, height (m)
    role: str  # "parked" | "stopped" | "object" | "mover" | "ped"
    xy: np.ndarray = field(default=None)  # [T, 2]
    yaw: np.ndarray = field(default=None)  # [T]
    speed: np.ndarray = field(default=None)  # [T]
    present: np.ndarray = field(default=None)  # [T] bool


@dataclass
class Mover:
    """IDM state of a vehicle or cyclist on a route (arc length `s`, m; speed `v`, m/s)."""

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

    def __post_init__(self) -> None:
        self._initial = (self.s, self.v, self.hold_s, self.t_spawn)

    def reset(self) -> None:
        """Back to the initial state, so that a second simulation pass starts from it."""
        self.s, self.v, self.hold_s, self.t_spawn = self._initial
        self.lat, self.ended, self.waited = self.lat_base, False, 0.0


class Routes:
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

    def s_of(self, route: int, xy) -> float:
        """Arc length (m) of the route point nearest to xy."""
        o, n = self.offset[route], self.n[route]
        d = np.hypot(self.x[o:o + n] - xy[0], self.y[o:o + n] - xy[1])
        return float(np.argmin(d) * ROUTE_STEP_M)


def ped_track(times: np.ndarray, way_t: list[float], way_xy: list[np.ndarray], yaw0: float):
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


@dataclass
class _Run:
    """Arrays of one simulation pass. Agent slots: the scene's agents, then the ego (slot N)."""

    movers: list[Mover]
    route: np.ndarray  # [M]
    size: np.ndarray  # [M, 2] width, length of each mover
    agent_of: np.ndarray  # [M] agent slot of each mover
    a_size: np.ndarray  # [N+1, 2]
    vulnerable: np.ndarray  # [N+1] pedestrians and cyclists
    parked: np.ndarray
    avoidable: np.ndarray  # road users one may swerve around
    is_mover: np.ndarray
    prio: np.ndarray  # [N+1] lower goes first at crossings (-1: not a mover)
    main_arm: np.ndarray  # [routes] route enters from the main road
    static_idx: list[int]
    SX: Any = None  # [S, T, 2] positions of the non-movers
    SV: Any = None  # [S, T, 2] their velocities
    X: np.ndarray = None  # [N+1, 2] positions at the current step
    V: np.ndarray = None
    present: np.ndarray = None
    H: np.ndarray = None  # headings of the movers' slots
    ego_out: np.ndarray = None  # [T, 4]


class World:
    """The agents of one scene and their simulation."""

    def __init__(self, site: Site, cfg, rng: np.random.Generator):
        self.site = site
        self.cfg = cfg
        self.rng = rng
        self.R = Routes(site.routes)
        self.t = np.arange(-cfg.warmup_s, cfg.duration_s + 0.5 + 1e-9, cfg.sim_dt_s)
        self.agents: list[AgentTrack] = []
        self.movers: list[Mover] = []
        self.ped_plans: list[tuple[int, list[float], list[np.ndarray], float]] = []
        self.parked_xy: list[tuple] = []  # (agent index, xy, slot) of parked vehicles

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
        self.movers.append(Mover(route, s, min(v, v_des), v_des, k.accel, k.decel, lat, lat, t_spawn,
                                 hold_s, release_t, agent=len(self.agents) - 1))
        return len(self.agents) - 1

    def add_ped(self, kind: str, way_t: list[float], way_xy: list[np.ndarray], yaw0: float) -> int:
        k = KINDS[kind]
        size = k.sample_size(self.rng)
        self.agents.append(AgentTrack(kind, k.category, size, "ped"))
        idx = len(self.agents) - 1
        self.ped_plans.append((idx, way_t, way_xy, yaw0))
        return idx

    # -- simulation ---------------------------------------------------------------------
    def simulate(self, ego: Mover) -> np.ndarray:
        """Runs IDM for the ego and all movers; fills agent tracks. Returns ego [T, 4] x, y, yaw, v."""
        run = self._begin(ego)
        for k in range(len(self.t)):
            self._step(run, k)
        return run.ego_out

    def _begin(self, ego: Mover) -> _Run:
        """Pedestrian tracks, fresh mover states and the per-agent tables of one pass."""
        t = self.t
        T = len(t)
        for idx, wt, wxy, yaw0 in self.ped_plans:
            a = self.agents[idx]
            a.xy, a.yaw, a.speed = ped_track(t, wt, wxy, yaw0)
            a.present = np.ones(T, bool)
        movers = [ego] + self.movers
        for m in movers:  # fresh state: simulate() may run twice
            m.reset()
        N = len(self.agents)
        agents = self.agents

        def flag(cond) -> np.ndarray:
            return np.array([cond(a) for a in agents] + [False], bool)

        vulnerable = flag(lambda a: a.role == "ped" or a.kind in ("bicycle",))
        agent_of = np.array([N] + [m.agent for m in movers[1:]])  # ego occupies slot N
        is_mover = np.zeros(N + 1, bool)
        is_mover[agent_of] = True
        prio = np.full(N + 1, -1.0)
        prio[agent_of] = [0.0] + [(1 + mi) + (1e4 if self.site.routes[m.route].entry_arm in "NS" else 0.0)
                                  for mi, m in enumerate(movers[1:])]
        run = _Run(
            movers=movers, route=np.array([m.route for m in movers]),
            size=np.array([EGO_SIZE] + [agents[m.agent].size[:2] for m in movers[1:]]),
            agent_of=agent_of, a_size=np.array([a.size[:2] for a in agents] + [EGO_SIZE]).reshape(-1, 2),
            vulnerable=vulnerable, parked=flag(lambda a: a.role == "parked"),
            avoidable=vulnerable | flag(lambda a: a.role == "stopped"), is_mover=is_mover, prio=prio,
            main_arm=np.array([r.entry_arm in "WE" for r in self.site.routes]),
            static_idx=[i for i, a in enumerate(agents) if a.role != "mover"],
            X=np.zeros((N + 1, 2)), V=np.zeros((N + 1, 2)), present=np.zeros(N + 1, bool), H=np.zeros(N + 1),
            ego_out=np.zeros((T, 4)),
        )
        if run.static_idx:
            run.SX = np.stack([agents[i].xy for i in run.static_idx])  # [S, T, 2]
            run.SV = np.stack([agents[i].speed[:, None] * np.stack(
                [np.cos(agents[i].yaw), np.sin(agents[i].yaw)], 1) for i in run.static_idx])
            run.present[run.static_idx] = True
        return run

    def _step(self, run: _Run, k: int) -> None:
        """One simulation step: record the state at t[k], then advance every mover by dt."""
        tk = self.t[k]
        movers = run.movers
        if run.static_idx:
            run.X[run.static_idx] = run.SX[:, k]
            run.V[run.static_idx] = run.SV[:, k]
        s = np.array([m.s for m in movers])
        v = np.array([m.v for m in movers])
        lat = np.array([m.lat for m in movers])
        alive = np.array([(tk >= m.t_spawn) and not m.ended for m in movers])
        x, y, yaw, vlim = self.R.lookup(run.route, s)
        px, py = x - lat * np.sin(yaw), y + lat * np.cos(yaw)
        run.X[run.agent_of, 0], run.X[run.agent_of, 1] = px, py
        run.V[run.agent_of, 0], run.V[run.agent_of, 1] = v * np.cos(yaw), v * np.sin(yaw)
        run.present[run.agent_of] = alive
        self._record(run, k, px, py, yaw, v, alive)
        g, v_lead, target = self._leaders(run, px, py, yaw, v)
        self._stop_lines(run, tk, s, v, alive, g, v_lead)
        s_new, v_new = self._idm(run, s, v, vlim, g, v_lead)
        lat_new = lat + np.clip(target - lat, -0.6 * self.cfg.sim_dt_s, 0.6 * self.cfg.sim_dt_s)
        self._advance(run, tk, alive, px, py, s_new, v_new, lat_new)

    def _record(self, run: _Run, k: int, px, py, yaw, v, alive) -> None:
        run.ego_out[k] = (px[0], py[0], yaw[0], v[0])
        for mi in range(1, len(run.movers)):
            a = self.agents[run.movers[mi].agent]
            a.xy[k] = (px[mi], py[mi])
            a.yaw[k] = yaw[mi]
            a.speed[k] = v[mi]
            a.present[k] = alive[mi]

    def _leaders(self, run: _Run, px, py, yaw, v):
        """Gap (m) to the nearest obstacle in each mover's corridor, its speed along the mover, the swerve target."""
        M = len(run.movers)
        X, V, size, a_size, vulnerable = run.X, run.V, run.size, run.a_size, run.vulnerable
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
        run.H[run.agent_of] = yaw
        cross = run.is_mover[None, :] & (np.abs(np.angle(np.exp(1j * (run.H[None, :] - yaw[:, None])))) > math.pi / 4)
        yields = ~cross | (run.prio[None, :] < run.prio[run.agent_of][:, None])
        # Parked vehicles stand off the lanes by construction: they never block.
        valid = run.present[None, :] & (dx > 0) & (gap > -1.0) & yields & ~run.parked[None, :]
        valid[np.arange(M), run.agent_of] = False
        near_vru = valid & run.avoidable[None, :] & (gap < 25.0) & (np.abs(dy) > 0.4) & (np.abs(dy) < hw + 1.1)
        # Swerve: shift up to 1 m away from a pedestrian or cyclist at the lane edge.
        need = np.where(near_vru, hw + 0.15 - np.abs(dy), 0.0)
        ok = near_vru & (need <= 1.0) & (need > 0)
        shift = np.where(ok, -np.sign(dy) * need, 0.0)
        pick_ = np.argmax(np.abs(shift), axis=1)
        target = np.array([m.lat_base for m in run.movers]) + shift[np.arange(M), pick_]
        corridor = (np.abs(dy) < hw) | (vulnerable[None, :] & (np.abs(dyp) < hw) & (np.abs(dy) < hw + 3.0))
        # A swerved-around road user no longer blocks.
        corridor &= ~(ok & (np.abs(dy) >= hw - 1.05))
        block = valid & corridor
        gap_b = np.where(block, gap, np.inf)
        lead = np.argmin(gap_b, axis=1)
        g = gap_b[np.arange(M), lead]
        v_lead = np.where(np.isfinite(g), np.maximum(V[lead, 0] * c + V[lead, 1] * sn, 0.0), v)
        return g, v_lead, target

    def _stop_lines(self, run: _Run, tk: float, s, v, alive, g, v_lead) -> None:
        """Holds at stop lines (in place on g and v_lead) until a gap or the planted release."""
        for mi, m in enumerate(run.movers):
            if m.hold_s is None or not alive[mi]:
                continue
            if m.release_t is not None:
                released = tk >= m.release_t
            else:
                released = m.waited >= 1.0 and self._gap_clear(mi, run.movers, s, v, alive, run.main_arm, run.route)
            if released:
                m.hold_s = None
                continue
            hg = m.hold_s - s[mi] - run.size[mi, 1] / 2
            if hg > -0.5 and hg < g[mi]:
                g[mi] = max(hg, 0.05)
                v_lead[mi] = 0.0
            if hg < 3.0 and v[mi] < 0.5:
                m.waited += self.cfg.sim_dt_s

    def _idm(self, run: _Run, s, v, vlim, g, v_lead):
        """IDM acceleration and the integrated arc length and speed after one step."""
        movers, dt = run.movers, self.cfg.sim_dt_s
        v_des = np.minimum([m.v_des for m in movers], vlim)
        acc = np.array([m.accel for m in movers])
        dec = np.array([m.decel for m in movers])
        s_star = IDM_MIN_GAP_M + v * IDM_HEADWAY_S + v * (v - v_lead) / (2 * np.sqrt(acc * dec))
        a_idm = acc * (1 - (v / np.maximum(v_des, 0.1)) ** 4
                       - np.where(np.isfinite(g), (np.maximum(s_star, 0) / np.maximum(g, 0.05)) ** 2, 0.0))
        a_idm = np.clip(a_idm, -MAX_BRAKE, acc)
        v_new = np.maximum(v + a_idm * dt, 0.0)
        return s + (v + v_new) / 2 * dt, v_new

    def _advance(self, run: _Run, tk: float, alive, px, py, s_new, v_new, lat_new) -> None:
        busy = run.present & run.is_mover
        for mi, m in enumerate(run.movers):
            if not alive[mi]:
                if tk >= m.t_spawn and not m.ended and mi > 0:
                    # Spawn only into a clear entry; otherwise try again later.
                    d = np.hypot(run.X[busy, 0] - px[mi], run.X[busy, 1] - py[mi])
                    if d.size and d.min() < 12.0:
                        m.t_spawn = tk + 0.5
                continue
            m.s, m.v, m.lat = float(s_new[mi]), float(v_new[mi]), float(lat_new[mi])
            if m.s >= self.R.length[m.route] - 1.0:
                m.ended = True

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
