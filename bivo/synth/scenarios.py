"""Scenario simulation for the synthetic dataset: who is where, at every keyframe.

One scene = one site, an ego route through it and the agents around it, simulated at
`sim_dt_s` (10 Hz, :mod:`.world`) and sampled at jittered 2 Hz keyframes. The ordinary content
(parked vehicles, traffic, cyclists, pedestrians) comes from :mod:`.population`; planted
occlusion-critical events and cue crossings from :mod:`.hazards`, timed against a first
simulation pass (the second pass is the scene).

All positions are world metres, yaw radians (counter-clockwise from +x), time seconds
from the scene's first keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from bivo.errors import BivoError

from . import population as pop
from .cues import plant_cue
from .hazards import hazard_holds, plant_hazard
from .layout import Site
from .world import AgentTrack, Mover, World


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
    hazard_fraction: float = 0.3  # scenes with a planted hazard for the ego (hazards.py)
    witness_share: float = 0.75  # planted hazards with a planted witness; the rest have none
    hazard_tries: int = 10  # places tried for a planted hazard until one comes out as planned
    cue_events_mean: float = 3.0  # planted pedestrians crossing ahead of another driver (cues.py)
    traffic_density: tuple[float, float] = (0.5, 1.3)  # multiplies vehicle inflow, per scene
    parked_occupancy: tuple[float, float] = (0.25, 0.75)  # fraction of curb taken by parked vehicles
    pedestrians_mean: float = 13.0  # walkway pedestrians near the ego's path
    crossers_mean: float = 2.0  # pedestrians using marked crossings
    jaywalkers_mean: float = 0.8  # unplanned crossings away from crossings
    stopped_truck_prob: float = 0.3  # a delivery truck stopped in a lane
    cyclist_mean: float = 1.0
    leavers_mean: float = 0.8  # parked cars pulling out of their place near the ego's route
    courtesy_prob: float = 0.5  # drivers who stop to let a car out of its parking place
    bus_stop_prob: float = 0.3  # a bus stopping in the curb lane for 8-15 s
    roadworks_prob: float = 0.8  # a curb strip closed by barriers and cones (road works)
    roadworks_barriers: tuple[int, int] = (10, 36)  # barriers (2.6 m apart) in that strip: integers in [lo, hi)
    roadworks_cone_every: int = 2  # a cone beside every n-th barrier (and one at the start)
    carpark_occupancy: float = 0.9  # share of car-park places taken within 80 m of the ego's route
    street_objects_mean: float = 3.0  # bins and other pushable objects on the walkways
    ego_speed: tuple[float, float] = (8.0, 12.5)  # desired ego speed, m/s (29-45 km/h)

    @property
    def n_keyframes(self) -> int:
        return int(round(self.duration_s / self.keyframe_dt_s))


def scenario_config(pairs: list[str]) -> ScenarioConfig:
    """A :class:`ScenarioConfig` with ``NAME=VALUE`` overrides (tuples as ``LO,HI``); a
    :class:`~bivo.errors.BivoError` naming the bad pair."""
    defaults = ScenarioConfig()
    kinds = {f.name: type(getattr(defaults, f.name)) for f in fields(ScenarioConfig)}
    out = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or name not in kinds:
            raise BivoError(f"--scenario {pair!r}: expected NAME=VALUE with NAME one of {', '.join(sorted(kinds))}")
        kind = kinds[name]
        try:
            if kind is tuple:
                item = type(getattr(defaults, name)[0])
                value = tuple(item(v) for v in text.split(","))
                if len(value) != len(getattr(defaults, name)):
                    raise ValueError
            elif kind is bool:  # bool("false") is True: spell the two values out
                if text.lower() not in ("true", "false"):
                    raise ValueError
                value = text.lower() == "true"
            else:
                value = kind(text)
        except ValueError:
            raise BivoError(f"--scenario {pair!r}: {name} takes {kind.__name__} values like "
                             f"{getattr(defaults, name)!r}") from None
        out[name] = value
    return replace(defaults, **out)


@dataclass
class Scene:
    """A simulated scene: the ego and agents sampled at the keyframes."""

    site: Site
    times: np.ndarray  # [K] keyframe times (s), jittered
    ego: np.ndarray  # [K, 3] x, y, yaw
    ego_speed: np.ndarray  # [K]
    agents: list[AgentTrack]  # arrays sampled at keyframes
    hazard: str  # "" or the kind of planted hazard ("ped", "pullout", "+witness" when witnessed)
    cue_events: int
    hazard_info: dict = field(default_factory=dict)  # its times (s): enters the ego's lane, the witness reacts


def simulate_scene(site: Site, cfg: ScenarioConfig, rng: np.random.Generator) -> Scene:
    """Builds and simulates one scene at `site`, deterministic for the generator's state."""
    W = World(site, cfg, rng)
    R = W.R

    # The ego: a main-road route, reaching the junction (or the site centre) mid-scene.
    ego_route = pop.sample_route(site, rng, lambda r: r.entry_arm in "WE")
    r = site.routes[ego_route]
    v_des = float(rng.uniform(*cfg.ego_speed))
    t_mid = float(rng.uniform(6.0, 13.0))
    s0 = max(5.0, r.junction_s[0] - v_des * (t_mid + cfg.warmup_s) - 10.0)
    ego = Mover(ego_route, s0, v_des * float(rng.uniform(0.6, 1.0)), v_des, 1.5, 2.5)
    ego_path = R.lookup(np.full(400, ego_route), np.linspace(s0, min(s0 + v_des * 30, R.length[ego_route]), 400))
    ego_xy = np.stack(ego_path[:2], 1)

    def near_ego(xy, d=95.0) -> bool:
        return float(np.min(np.hypot(ego_xy[:, 0] - xy[0], ego_xy[:, 1] - xy[1]))) < d

    pop.add_roadworks(W, near_ego, rng)
    pop.add_parked(W, near_ego, rng)
    pop.add_leavers(W, near_ego, rng)
    pop.add_stopped_truck(W, ego_route, near_ego, rng)
    pop.add_bus_stop(W, ego_route, near_ego, rng)
    pop.add_traffic(W, rng)
    pop.add_cyclists(W, rng)
    pop.add_walkers(W, near_ego, rng)
    pop.add_crossers(W, near_ego, rng)

    # First pass: free motion, to time the planted events. A scene with a hazard gets no cue
    # crossings (the ego would react to them and miss the hazard's timing).
    hazard = ""
    cue_events = 0
    want_hazard = rng.random() < cfg.hazard_fraction
    n_cues = 0 if want_hazard else int(rng.poisson(cfg.cue_events_mean))
    ego_sim = W.simulate(ego)
    if want_hazard:
        hazard, ego_sim = _plant_checked(W, ego, ego_sim, rng)
    for _ in range(n_cues):
        cue_events += int(plant_cue(W, ego_sim, rng))
    if cue_events or (want_hazard and not hazard):
        ego_sim = W.simulate(ego)
    return _sample_keyframes(W, ego_sim, hazard, cue_events)


def _plant_checked(W: World, ego: Mover, ego_first: np.ndarray, rng) -> tuple[str, np.ndarray]:
    """Plants a hazard and simulates the scene with it; one that does not come out as planned
    (:func:`~.hazards.hazard_holds`) is taken back and another place is tried, up to
    `ScenarioConfig.hazard_tries` times.

    Returns the hazard's kind ("" if none held) and the ego's track of the last pass.
    """
    ego_sim = ego_first
    witness = bool(rng.random() < W.cfg.witness_share)  # drawn once: the share holds among planted hazards
    for _ in range(W.cfg.hazard_tries):
        snap = W.checkpoint()
        kind = plant_hazard(W, ego, ego_first, rng, witness)
        if not kind:  # no place on this draw (the draws of the place and the hazard differ per try)
            W.rollback(snap)
            continue
        ego_sim = W.simulate(ego)
        if hazard_holds(W, ego_sim):
            return kind, ego_sim
        W.rollback(snap)
    return "", ego_sim


def _sample_keyframes(W: World, ego_sim: np.ndarray, hazard: str, cue_events: int) -> Scene:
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
        out.append(AgentTrack(a.kind, a.category, a.size, a.role, xy=xy, yaw=yaw, speed=speed, present=present,
                              tag=a.tag))
    return Scene(W.site, times, ego[:, :3], ego[:, 3], out, hazard, cue_events, dict(W.hazard_info))
