"""The records of a synthetic scene's agents: `AgentTrack` (one agent's kind, size, role and
track over the simulation steps) and `Mover` (the IDM state of a vehicle or cyclist on a lane
route). `bivo.synth.world.World` makes them; `bivo.synth.simulation` moves them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class AgentTrack:
    """One simulated agent. Arrays are over simulation steps (or keyframes, once sampled)."""

    kind: str
    category: str
    size: tuple[float, float, float]  # width, length, height (m)
    role: str  # "parked" | "stopped" | "object" | "mover" | "ped" | "removed" (taken out by a planted event)
    xy: np.ndarray = field(default=None)  # [T, 2]
    yaw: np.ndarray = field(default=None)  # [T]
    speed: np.ndarray = field(default=None)  # [T]
    present: np.ndarray = field(default=None)  # [T] bool
    tag: str = ""  # planted role: "hazard", "witness", "occluder" (hazards.py), else ""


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
    dwell_s: float | None = None  # release after standing this long at the hold (a bus at its stop)
    lat0: float | None = None  # initial lateral offset if not lat_base (a car parked at the curb)
    leave_t: float | None = None  # parked at lat0 until this time and a gap (or a courteous driver)
    bold: bool = False  # yields to no crossing mover (a driver pulling out); others anticipate it
    priority: float | None = None  # crossing priority (lower goes first); None: by road and turn
    courteous: bool = False  # stops to let a car leave its parking place
    hold_from: float | None = None  # the hold applies from this time on (a driver who notices a hazard)

    def __post_init__(self) -> None:
        self._initial = (self.s, self.v, self.hold_s, self.t_spawn, self.leave_t)
        self.parked = self.leave_t is not None

    def reset(self) -> None:
        """Back to the initial state, so that a second simulation pass starts from it."""
        self.s, self.v, self.hold_s, self.t_spawn, self.leave_t = self._initial
        self.lat = self.lat_base if self.lat0 is None else self.lat0
        self.ended, self.waited = False, 0.0
        self.parked = self.leave_t is not None
