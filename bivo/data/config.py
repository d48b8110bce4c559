"""Preprocessing configuration: every default in one place, recorded into every cache."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from bivo.data.grid import GridSpec, driver_grid, ego_grid
from bivo.errors import BivoError

ROAD_LAYERS = ("drivable_area", "lane", "ped_crossing", "walkway", "carpark_area", "road_divider", "lane_divider",
               "stop_line")

# nuScenes categories that are traffic agents (moving or parked road users).
AGENT_PREFIXES = ("vehicle.", "human.pedestrian.")
# Agents whose motion carries the people-as-sensors cue: drivers of motor vehicles.
DRIVER_CATEGORIES = ("vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "vehicle.bus.bendy", "vehicle.construction",
                     "vehicle.emergency.ambulance", "vehicle.emergency.police")


@dataclass
class PreprocessConfig:
    """What `bivo preprocess` computes, and how. Lengths in metres, times in seconds."""

    dt_s: float = 0.5  # keyframe period of nuScenes
    past_steps: int = 4  # agents/ and ego past: 2 s before t (the state at t is agents/state)
    future_steps: int = 10  # 5 s of future, the paper's horizon T
    time_tolerance_s: float = 0.15  # a past/future keyframe further than this from t +- j*dt is masked
    ego_grid: GridSpec = field(default_factory=ego_grid)
    driver_grid: GridSpec = field(default_factory=driver_grid)
    ego_size_m: tuple[float, float] = (1.73, 4.084)  # width, length of the nuScenes ego (Renault Zoe)
    agent_prefixes: tuple[str, ...] = AGENT_PREFIXES
    driver_categories: tuple[str, ...] = DRIVER_CATEGORIES
    # DriverSensor input x_{t-T:t}: this many steps before t plus the state at t (2 s + now).
    driver_past_steps: int = 4
    # Parked vehicles are no driver samples: a track that never leaves a disc of this radius
    # around its first position, with no annotated centre on the map's `lane` layer. None: keep all.
    parked_max_motion_m: float | None = 1.0
    # One pedestrian footprint rule for every grid (ego truth, line of sight, driver targets):
    # boxes at least this wide and long. 0: the annotated box (People as Sensors drew 1.5 m).
    pedestrian_min_size_m: float = 0.0
    # Line of sight: "rays" (the paper's: rays from the ego centre every los_ray_step_rad that
    # stop at the first agent cell) or "centres" (one exact sight line to each cell centre).
    los_rule: str = "rays"
    los_ray_step_rad: float = 0.01
    road_layers: tuple[str, ...] = ROAD_LAYERS
    map_resolution_m: float = 0.25  # the once-per-map raster that frames are cropped from
    lanes_radius_m: float = 30.0
    lanes_max: int = 16
    lane_points: int = 40
    lane_spacing_m: float = 2.0

    def __post_init__(self) -> None:
        if self.los_rule not in ("rays", "centres"):
            raise BivoError(f"los_rule must be rays or centres, got {self.los_rule!r}")
        if not 0 < self.los_ray_step_rad <= 0.1:
            raise BivoError(f"los_ray_step_rad must be in (0, 0.1], got {self.los_ray_step_rad}")
        for name in ("past_steps", "future_steps", "driver_past_steps"):
            if int(getattr(self, name)) < 1:
                raise BivoError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.parked_max_motion_m is not None and not self.parked_max_motion_m >= 0:
            raise BivoError(f"parked_max_motion_m must be >= 0 or null, got {self.parked_max_motion_m}")
        if not self.pedestrian_min_size_m >= 0:
            raise BivoError(f"pedestrian_min_size_m must be >= 0, got {self.pedestrian_min_size_m}")

    @property
    def driver_steps(self) -> int:
        """Rows of `drivers/past`: `driver_past_steps` before t, then the state at t."""
        return self.driver_past_steps + 1

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["ego_grid"] = self.ego_grid.to_attrs()
        d["driver_grid"] = self.driver_grid.to_attrs()
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "config") -> PreprocessConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise BivoError(f"{where}: unknown preprocessing option(s) {', '.join(unknown)}")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            if k in ("ego_grid", "driver_grid"):
                if "extent" in v:
                    v = GridSpec.from_attrs(v)
                else:
                    v = GridSpec(**v)
            elif isinstance(getattr(cls(), k), tuple):
                v = tuple(v)
            kw[k] = v
        return cls(**kw)

    @classmethod
    def from_yaml(cls, path: str | Path) -> PreprocessConfig:
        p = Path(path)
        if not p.is_file():
            raise BivoError(f"--config {p} does not exist")
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as err:
            raise BivoError(f"--config {p} is not valid YAML ({str(err).splitlines()[0]})") from None
        if not isinstance(data, dict):
            raise BivoError(f"--config {p} must be a mapping of option: value")
        try:
            return cls.from_dict(data, where=str(p))
        except TypeError as err:
            raise BivoError(f"--config {p}: {err}") from None
