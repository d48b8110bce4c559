"""A synthetic scene's traffic: `World`, the scene's agents and their simulation.

`World` adds the agents (the random draws of their sizes and desired speeds) and simulates
them: vehicles and cyclists (*movers*) follow lane routes with the Intelligent Driver Model
(the 10 Hz step is `bivo.synth.simulation`), pedestrians follow timed waypoints, parked and
stopped vehicles and objects stand still. Their records, `AgentTrack` and `Mover`, are
`bivo.synth.agent_records` (imported here too).

All positions are world metres, yaw radians (counter-clockwise from +x), time seconds from
the scene's first keyframe (negative during the warm-up).
"""

from __future__ import annotations

import numpy as np

from .agent_records import AgentTrack, Mover
from .agents import KINDS
from .crossings import CrossingTable
from .layout import Site
from .routes import Routes
from .simulation import Simulation

__all__ = ["AgentTrack", "Mover", "World"]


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
        self.crossings = CrossingTable(site, self.R)
        self.hazard_info: dict = {}  # times of the planted hazard (hazards.py), recorded in the Scene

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
                  hold_s: float | None = None, release_t: float | None = None, **behaviour) -> int:
        """A vehicle or cyclist on `route` at arc length s (m), speed v (m/s) from t_spawn (s).

        ``behaviour``: further :class:`Mover` fields (dwell_s, lat0, leave_t, bold, priority, courteous).
        """
        k = KINDS[kind]
        size = k.sample_size(self.rng)
        v_des = float(self.rng.uniform(*k.speed))
        T = len(self.t)
        a = AgentTrack(kind, k.category, size, "mover", xy=np.zeros((T, 2)), yaw=np.zeros(T),
                       speed=np.zeros(T), present=np.zeros(T, bool))
        self.agents.append(a)
        self.movers.append(Mover(route, s, min(v, v_des), v_des, k.accel, k.decel, lat, lat, t_spawn,
                                 hold_s, release_t, agent=len(self.agents) - 1, **behaviour))
        return len(self.agents) - 1

    def add_ped(self, kind: str, way_t: list[float], way_xy: list[np.ndarray], yaw0: float) -> int:
        k = KINDS[kind]
        size = k.sample_size(self.rng)
        self.agents.append(AgentTrack(kind, k.category, size, "ped"))
        idx = len(self.agents) - 1
        self.ped_plans.append((idx, way_t, way_xy, yaw0))
        return idx

    def checkpoint(self) -> tuple:
        """The agents' set-up (not their tracks), for :meth:`rollback` after a planted event that failed."""
        agents = [(a.role, a.tag, a.present.copy() if a.role != "mover" and a.present is not None else None)
                  for a in self.agents]
        movers = [dict(m.__dict__) for m in self.movers]
        return (len(self.agents), len(self.movers), len(self.ped_plans), list(self.parked_xy), agents, movers)

    def rollback(self, snap: tuple) -> None:
        """Back to a :meth:`checkpoint`: added agents dropped, changed ones restored."""
        n_agents, n_movers, n_peds, parked, agents, movers = snap
        del self.agents[n_agents:], self.movers[n_movers:], self.ped_plans[n_peds:]
        self.parked_xy[:] = parked
        for a, (role, tag, present) in zip(self.agents, agents, strict=True):
            a.role, a.tag = role, tag
            if present is not None:
                a.present = present
        for m, d in zip(self.movers, movers, strict=True):
            m.__dict__.update(d)
        self.hazard_info = {}

    # -- simulation ---------------------------------------------------------------------
    def simulate(self, ego: Mover) -> np.ndarray:
        """Runs IDM for the ego and all movers; fills agent tracks. Returns ego [T, 4] x, y, yaw, v."""
        return Simulation(self).simulate(ego)
