"""One simulation pass of a scene's agents (`Simulation`, run by `World.simulate`): the 10 Hz step.

Each step records every live mover, finds the nearest obstacle in its corridor (`_leaders`:
vehicles, pedestrians and cyclists anticipated 1.5 s ahead, stopped vehicles, a swerve of up
to 1 m around road users at the lane edge), holds at stop lines (`_stop_lines`) and zebra
crossings (`_crossings`), lets parked cars leave (`_leave_parking`) and integrates IDM (`_idm`).
The IDM parameters and the drivers' caution are the module's constants. No random draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .agent_records import Mover
from .routes import ped_track
from .sight import box_points, segment_blocked

if TYPE_CHECKING:
    from .world import World

# IDM parameters shared by all drivers (desired speed, accel and decel vary per agent).
IDM_HEADWAY_S = 1.4
IDM_MIN_GAP_M = 2.0
MAX_BRAKE = 8.0  # emergency braking limit, m/s^2
CORRIDOR_MARGIN_M = 0.2
EGO_SIZE = (1.73, 4.08)  # width, length of the ego (m)
CAUTION_S = 3.0  # drivers slow for a pedestrian walking into their corridor this soon...
CAUTION_REACH_S = 4.0  # ...where they would be this soon
CAUTION_SPEED = 5.0  # ...to this speed (m/s)
YIELD_BEFORE_M = 3.0  # vehicles stop this far before a zebra crossing's centre line
YIELD_DECEL = 4.0  # a driver stops for a zebra only if it can at this deceleration (m/s^2)


@dataclass
class _Run:
    """Arrays of one simulation pass. Agent slots: the scene's agents, then the ego (slot N)."""

    movers: list[Mover]
    route: np.ndarray  # [M]
    size: np.ndarray  # [M, 2] width, length of each mover
    agent_of: np.ndarray  # [M] agent slot of each mover
    a_size: np.ndarray  # [N+1, 2]
    vulnerable: np.ndarray  # [N+1] pedestrians and cyclists
    is_ped: np.ndarray
    anticipated: np.ndarray  # [N+1] whose motion drivers project 1.5 s ahead
    parked: np.ndarray
    avoidable: np.ndarray  # road users one may swerve around
    is_mover: np.ndarray
    prio: np.ndarray  # [N+1] lower goes first at crossings (-1: not a mover)
    bold: np.ndarray  # [M]
    courteous: np.ndarray  # [M]
    main_arm: np.ndarray  # [routes] route enters from the main road
    static_idx: list[int]
    SX: Any = None  # [S, T, 2] positions of the non-movers
    SV: Any = None  # [S, T, 2] their velocities
    X: np.ndarray = None  # [N+1, 2] positions at the current step
    V: np.ndarray = None
    present: np.ndarray = None
    H: np.ndarray = None  # headings of the movers' slots
    rec: np.ndarray = None  # [M, T, 4] x, y, yaw, v of every mover (the ego first)
    rec_present: np.ndarray = None  # [M, T]
    lat_rate: np.ndarray = None  # [M] lateral speed limit times dt (m per step)
    SYAW: Any = None  # [S, T] headings of the non-movers
    hazard_slots: np.ndarray = None  # slots of the planted hazards...
    unseen: np.ndarray = None  # ...that the ego has not seen yet (it does not react to them)


class Simulation:
    """One pass over a :class:`~bivo.synth.world.World`'s agents: its tables, the step and the drivers' rules."""

    def __init__(self, world: World):
        self.site, self.cfg, self.R, self.crossings, self.t = world.site, world.cfg, world.R, world.crossings, world.t
        self.agents, self.movers, self.ped_plans = world.agents, world.movers, world.ped_plans

    def simulate(self, ego: Mover) -> np.ndarray:
        """Runs IDM for the ego and all movers; fills agent tracks. Returns ego [T, 4] x, y, yaw, v."""
        run = self._begin(ego)
        for k in range(len(self.t)):
            self._step(run, k)
        for mi in range(1, len(run.movers)):
            a = self.agents[run.movers[mi].agent]
            a.xy, a.yaw, a.speed, a.present = run.rec[mi, :, :2].copy(), run.rec[mi, :, 2].copy(), \
                run.rec[mi, :, 3].copy(), run.rec_present[mi].copy()
        return run.rec[0].copy()

    def _priority(self, m: Mover, mi: int) -> float:
        """Crossing priority: the ego, then main-road through traffic, turns across traffic, side roads."""
        if m.priority is not None:
            return m.priority
        rt = self.site.routes[m.route]
        across = "left" if self.site.params.drive_side > 0 else "right"
        return (1 + mi) + (1e4 if rt.entry_arm in "NS" else 5e3 if rt.maneuver == across else 0.0)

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
        prio[agent_of] = [0.0] + [self._priority(m, mi) for mi, m in enumerate(movers[1:])]
        bold = np.array([m.bold for m in movers])
        anticipated = vulnerable.copy()
        anticipated[agent_of[bold]] = True
        run = _Run(
            movers=movers, route=np.array([m.route for m in movers]),
            size=np.array([EGO_SIZE] + [agents[m.agent].size[:2] for m in movers[1:]]),
            agent_of=agent_of, a_size=np.array([a.size[:2] for a in agents] + [EGO_SIZE]).reshape(-1, 2),
            vulnerable=vulnerable, is_ped=flag(lambda a: a.role == "ped"), anticipated=anticipated,
            parked=flag(lambda a: a.role == "parked"),
            avoidable=vulnerable | flag(lambda a: a.role == "stopped"), is_mover=is_mover, prio=prio, bold=bold,
            courteous=np.array([m.courteous for m in movers]),
            main_arm=np.array([r.entry_arm in "WE" for r in self.site.routes]),
            static_idx=[i for i, a in enumerate(agents) if a.role not in ("mover", "removed")],
            X=np.zeros((N + 1, 2)), V=np.zeros((N + 1, 2)), present=np.zeros(N + 1, bool), H=np.zeros(N + 1),
            rec=np.zeros((len(movers), T, 4)), rec_present=np.zeros((len(movers), T), bool),
            lat_rate=np.array([1.0 if m.lat0 is not None else 0.6 for m in movers]) * self.cfg.sim_dt_s,
        )
        if run.static_idx:
            run.SX = np.stack([agents[i].xy for i in run.static_idx])  # [S, T, 2]
            run.SV = np.stack([agents[i].speed[:, None] * np.stack(
                [np.cos(agents[i].yaw), np.sin(agents[i].yaw)], 1) for i in run.static_idx])
            run.SYAW = np.stack([agents[i].yaw for i in run.static_idx])
            run.present[run.static_idx] = True
        run.hazard_slots = np.array([i for i, a in enumerate(agents) if a.tag == "hazard"], int)
        run.unseen = np.ones(len(run.hazard_slots), bool)
        return run

    def _step(self, run: _Run, k: int) -> None:
        """One simulation step: record the state at t[k], then advance every live mover by dt."""
        tk = self.t[k]
        movers = run.movers
        if run.static_idx:
            run.X[run.static_idx] = run.SX[:, k]
            run.V[run.static_idx] = run.SV[:, k]
            run.H[run.static_idx] = run.SYAW[:, k]
        alive = np.array([(tk >= m.t_spawn) and not m.ended for m in movers])
        run.present[run.agent_of] = alive
        ia = np.flatnonzero(alive)
        act = _Active(run, ia, [movers[i] for i in ia])
        x, y, yaw, vlim = self.R.lookup(act.route, act.s)
        px, py = x - act.lat * np.sin(yaw), y + act.lat * np.cos(yaw)
        run.X[act.slot, 0], run.X[act.slot, 1] = px, py
        run.V[act.slot, 0], run.V[act.slot, 1] = act.v * np.cos(yaw), act.v * np.sin(yaw)
        run.rec[ia, k] = np.stack([px, py, yaw, act.v], 1)
        run.rec_present[ia, k] = True
        self._spawn(run, tk, alive)
        rel = _Relative(run, act, px, py, yaw)
        if alive[0] and run.unseen.any():
            self._ego_sight(run, rel, px[0], py[0])
        g, v_lead, target = self._leaders(run, act, rel)
        self._stop_lines(run, act, tk, g, v_lead)
        self._crossings(run, act, rel, g, v_lead)
        self._leave_parking(run, act, rel, tk, g, v_lead, target)
        s_new, v_new = self._idm(act, np.minimum(vlim, act.v_cap), g, v_lead)
        lat_new = act.lat + np.clip(target - act.lat, -run.lat_rate[ia], run.lat_rate[ia])
        for j, m in enumerate(act.movers):
            if m.parked:
                continue
            m.s, m.v, m.lat = float(s_new[j]), float(v_new[j]), float(lat_new[j])
            if m.s >= self.R.length[m.route] - 1.0:
                m.ended = True

    def _ego_sight(self, run: _Run, rel: _Relative, ex: float, ey: float) -> None:
        """Marks planted hazards the ego now sees (2-D line of sight to their centre or a corner); the
        rest are hidden from the ego's own driving (``rel.blind``): it reacts to a hazard once it sees it."""
        present = np.flatnonzero(run.present)
        for j, h in enumerate(run.hazard_slots):
            if not run.unseen[j] or not run.present[h]:
                continue
            others = present[(present != h) & (present != run.agent_of[0])]
            pts = box_points(run.X[h], run.H[h], run.a_size[h])
            if not all(segment_blocked((ex, ey), p, run.X[others], run.H[others], run.a_size[others]) for p in pts):
                run.unseen[j] = False
        blind = run.hazard_slots[run.unseen]
        rel.blind = np.isin(rel.cols, blind)

    def _spawn(self, run: _Run, tk: float, alive) -> None:
        """Movers due to appear enter only into a clear entry; otherwise they try again later."""
        busy = run.present & run.is_mover
        for mi, m in enumerate(run.movers):
            if alive[mi] or m.ended or mi == 0 or tk < m.t_spawn - self.cfg.sim_dt_s - 1e-9:
                continue
            x, y, _, _ = self.R.lookup(np.array([m.route]), np.array([m.s]))
            d = np.hypot(run.X[busy, 0] - x[0], run.X[busy, 1] - y[0])
            if tk + self.cfg.sim_dt_s >= m.t_spawn and d.size and d.min() < 12.0:
                m.t_spawn = tk + 0.5

    def _leaders(self, run: _Run, act: _Active, rel: _Relative):
        """Gap (m) to the nearest obstacle in each live mover's corridor, its speed along the mover, the swerve target.

        Also sets ``act.v_cap``: drivers slow to CAUTION_SPEED for a pedestrian walking into their
        corridor within CAUTION_S when they would reach it within CAUTION_REACH_S, and a car
        leaving its parking place creeps until it is out.
        """
        M = len(act.movers)
        dx, dy, hw, gap, col = rel.dx, rel.dy, rel.hw, rel.gap, rel.cols
        antic = run.anticipated[col][None, :]
        # Pedestrians, cyclists and drivers pulling out: anticipate 1.5 s ahead (drivers see them coming).
        dyp = dy + 1.5 * rel.vy * antic
        # Crossing movers: only the lower-priority one yields (main road, then turns across
        # traffic, then side roads; the ego first of all), so junctions never deadlock.
        turn = np.remainder(run.H[col][None, :] - rel.yaw[:, None] + math.pi, 2 * math.pi) - math.pi
        cross = run.is_mover[col][None, :] & (np.abs(turn) > math.pi / 4)
        yields = ~cross | ((run.prio[col][None, :] < run.prio[act.slot][:, None]) & ~act.bold[:, None])
        # Parked vehicles stand off the lanes by construction: they never block.
        valid = (dx > 0) & (gap > -1.0) & yields & ~run.parked[col][None, :]
        valid[np.arange(M), rel.own] = False
        if rel.blind is not None and M:
            valid[0] &= ~rel.blind  # the ego (row 0) does not react to hazards it has not seen
        near_vru = valid & run.avoidable[col][None, :] & (gap < 25.0) & (np.abs(dy) > 0.4) & (np.abs(dy) < hw + 1.1)
        # Swerve: shift up to 1 m away from a pedestrian or cyclist at the lane edge.
        need = np.where(near_vru, hw + 0.15 - np.abs(dy), 0.0)
        ok = near_vru & (need <= 1.0) & (need > 0)
        shift = np.where(ok, -np.sign(dy) * need, 0.0)
        pick_ = np.argmax(np.abs(shift), axis=1) if M else np.zeros(0, int)
        target = act.lat_base + shift[np.arange(M), pick_]
        corridor = (np.abs(dy) < hw) | (antic & (np.abs(dyp) < hw) & (np.abs(dy) < hw + 3.0))
        # A swerved-around road user no longer blocks.
        corridor &= ~(ok & (np.abs(dy) >= hw - 1.05))
        gap_b = np.where(valid & corridor, gap, np.inf)
        lead = np.argmin(gap_b, axis=1) if gap_b.shape[1] else np.zeros(M, int)
        g = gap_b[np.arange(M), lead] if gap_b.shape[1] else np.full(M, np.inf)
        c, sn = np.cos(rel.yaw), np.sin(rel.yaw)
        Vc = run.V[col]
        v_lead = np.where(np.isfinite(g), np.maximum(Vc[lead, 0] * c + Vc[lead, 1] * sn, 0.0), act.v) if len(col) \
            else act.v.copy()
        # Caution: a pedestrian walking into the corridor ahead soon, where the mover soon is.
        walking = run.is_ped[col][None, :] & (np.abs(rel.vy) > 0.4)
        coming = walking & (dx > 0) & (gap < np.maximum(act.v[:, None], 2.0) * CAUTION_REACH_S) & (
            np.abs(dy) >= hw) & (np.abs(dy + CAUTION_S * rel.vy) < hw) & (dy * rel.vy < 0)
        if rel.blind is not None and M:
            coming[0] &= ~rel.blind
        act.v_cap = np.where(coming.any(1), CAUTION_SPEED, np.inf)
        merging = np.array([m.lat0 is not None and abs(m.lat - m.lat_base) > 0.8 for m in act.movers], bool)
        act.v_cap = np.where(merging, np.minimum(act.v_cap, 2.5), act.v_cap)
        return g, v_lead, target

    def _stop_lines(self, run: _Run, act: _Active, tk: float, g, v_lead) -> None:
        """Holds at stop lines and stops (in place on g and v_lead) until a gap, a dwell or the planted release."""
        for j, m in enumerate(act.movers):
            if m.hold_s is None or (m.hold_from is not None and tk < m.hold_from):
                continue
            if m.release_t is not None:
                released = tk >= m.release_t
            elif m.dwell_s is not None:
                released = m.waited >= m.dwell_s
            else:
                released = m.waited >= 1.0 and self._gap_clear(run, act, j)
            if released:
                m.hold_s = None
                continue
            hg = m.hold_s - act.s[j] - act.size[j, 1] / 2
            if hg > -0.5 and hg < g[j]:
                g[j] = max(hg, 0.05)
                v_lead[j] = 0.0
            if hg < 3.0 and act.v[j] < 0.5:
                m.waited += self.cfg.sim_dt_s

    def _crossings(self, run: _Run, act: _Active, rel: _Relative, g, v_lead) -> None:
        """Stop before a zebra crossing while a pedestrian on it has yet to pass the mover's lane."""
        ct = self.crossings
        if not ct.n or not len(act.movers):
            return
        peds = np.flatnonzero(run.is_ped & run.present)
        conflict = ct.conflicts(run.X[peds], run.V[peds])[act.route]  # [M, C]
        if rel.blind is not None and rel.blind.any():
            seen = peds[~np.isin(peds, rel.cols[rel.blind])]
            conflict[0] = ct.conflicts(run.X[seen], run.V[seen])[act.route[0]]
        cs = ct.s[act.route]  # [M, C]
        ahead = cs - YIELD_BEFORE_M - act.s[:, None] - act.size[:, 1:2] / 2
        stop_ok = (ahead > -0.5) & (ahead < 40.0) & (act.v[:, None] ** 2 < 2 * YIELD_DECEL * np.maximum(ahead, 0.1))
        hold = conflict & stop_ok & np.isfinite(cs)
        hg = np.where(hold, np.maximum(ahead, 0.05), np.inf).min(1)
        closer = hg < g
        g[closer] = hg[closer]
        v_lead[closer] = 0.0

    def _leave_parking(self, run: _Run, act: _Active, rel: _Relative, tk: float, g, v_lead, target) -> None:
        """Cars at the curb wait (in place) until their time and a gap in the lane or a courteous driver.

        A courteous driver behind a waiting car whose time has come stops a few metres short of it.
        """
        waiting = [j for j, m in enumerate(act.movers) if m.parked]
        row_of_slot = {int(s_): j for j, s_ in enumerate(act.slot)} if waiting else {}
        for j in waiting:
            m = act.movers[j]
            g[j], v_lead[j], target[j] = 0.05, 0.0, m.lat
            if tk < m.leave_t:
                continue
            # Others in the lane it merges into, in its frame: the lane centre is at -lat.
            slots = rel.cols
            lane = (np.abs(rel.dy[j] + m.lat) < 2.0) & run.is_mover[slots]
            lane[rel.own[j]] = False
            dxj = rel.dx[j]
            behind = lane & (dxj < 6.0) & (dxj > -(np.maximum(rel.speed, 3.0) * 4.0 + 8.0))
            waiting_for_it = behind & (dxj < -3.0) & (rel.speed < 1.0)
            rows = [row_of_slot.get(int(slots[c])) for c in np.flatnonzero(waiting_for_it)]
            if not behind.any() or any(r is not None and act.courteous[r] for r in rows):
                m.parked = False
                continue
            # Courteous drivers coming up behind it stop and wait.
            for c in np.flatnonzero(behind & ~waiting_for_it):
                r = row_of_slot.get(int(slots[c]))
                if r is not None and act.courteous[r]:
                    stop = -dxj[c] - (act.size[j, 1] + act.size[r, 1]) / 2 - 3.0
                    if 0 < stop < g[r]:
                        g[r], v_lead[r] = stop, 0.0

    def _idm(self, act: _Active, vlim, g, v_lead):
        """IDM acceleration and the integrated arc length and speed after one step."""
        dt, v = self.cfg.sim_dt_s, act.v
        v_des = np.minimum(act.v_des, vlim)
        s_star = IDM_MIN_GAP_M + v * IDM_HEADWAY_S + v * (v - v_lead) / (2 * np.sqrt(act.accel * act.decel))
        # The free-road term slows to a lower desired speed (a curve, caution) at no more than the
        # comfortable deceleration; only the gap term brakes harder.
        a_free = np.maximum(act.accel * (1 - (v / np.maximum(v_des, 0.1)) ** 4), -act.decel)
        a_gap = act.accel * np.where(np.isfinite(g), (np.maximum(s_star, 0) / np.maximum(g, 0.05)) ** 2, 0.0)
        a_idm = np.clip(a_free - a_gap, -MAX_BRAKE, act.accel)
        v_new = np.maximum(v + a_idm * dt, 0.0)
        return act.s + (v + v_new) / 2 * dt, v_new

    def _gap_clear(self, run: _Run, act: _Active, j: int) -> bool:
        """A side-road driver at the stop line goes when no main-road vehicle is near the junction."""
        for i, m in enumerate(act.movers):
            if i == j or not run.main_arm[m.route]:
                continue
            j0, j1 = self.site.routes[m.route].junction_s
            if j0 - 6.0 < act.s[i] < j1 + 2.0:
                return False  # inside or at the junction
            dist = j0 - act.s[i]
            if 0 < dist < max(act.v[i], 3.0) * 4.5 + 6.0:
                return False
        return True


class _Active:
    """The live movers of one step (their rows in the run's tables, and their states)."""

    def __init__(self, run: _Run, ia: np.ndarray, movers: list[Mover]):
        self.movers = movers
        self.slot = run.agent_of[ia]
        self.route = run.route[ia]
        self.size = run.size[ia]
        self.bold = run.bold[ia]
        self.courteous = run.courteous[ia]
        self.s = np.array([m.s for m in movers], float)
        self.v = np.array([m.v for m in movers], float)
        self.lat = np.array([m.lat for m in movers], float)
        self.lat_base = np.array([m.lat_base for m in movers], float)
        self.v_des = np.array([m.v_des for m in movers], float)
        self.accel = np.array([m.accel for m in movers], float)
        self.decel = np.array([m.decel for m in movers], float)
        self.v_cap = np.full(len(movers), np.inf)


class _Relative:
    """Every present agent slot in every live mover's heading frame ([M, P] arrays, m and m/s)."""

    def __init__(self, run: _Run, act: _Active, px, py, yaw):
        run.H[act.slot] = yaw
        self.cols = np.flatnonzero(run.present)
        self.own = np.searchsorted(self.cols, act.slot)
        self.yaw = yaw
        c, sn = np.cos(yaw), np.sin(yaw)
        X, V = run.X[self.cols], run.V[self.cols]
        DX = X[None, :, 0] - px[:, None]
        DY = X[None, :, 1] - py[:, None]
        self.dx = c[:, None] * DX + sn[:, None] * DY
        self.dy = -sn[:, None] * DX + c[:, None] * DY
        self.vy = -sn[:, None] * V[None, :, 0] + c[:, None] * V[None, :, 1]
        self.speed = np.hypot(V[:, 0], V[:, 1])
        self.hw = (act.size[:, None, 0] + run.a_size[self.cols][None, :, 0]) / 2 + CORRIDOR_MARGIN_M
        self.gap = self.dx - (act.size[:, None, 1] + run.a_size[self.cols][None, :, 1]) / 2
        self.blind: np.ndarray | None = None  # [P]: columns the ego (row 0) has not seen (planted hazards)
