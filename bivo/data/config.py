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
    past_steps: int = 4  # 2 s of past (not counting the current state)
    future_steps: int = 10  # 5 s of future, the paper's horizon T
    time_tolerance_s: float = 0.15  # a past/future keyframe further than this from t +- j*dt is masked
    ego_grid: GridSpec = field(default_factory=ego_grid)
    driver_grid: GridSpec = field(default_factory=driver_grid)
    ego_size_m: tuple[float, float] = (1.73, 4.084)  # width, length of the nuScenes ego (Renault Zoe)
    agent_prefixes: tuple[str, ...] = AGENT_PREFIXES
    driver_categories: tuple[str, ...] = DRIVER_CATEGORIES
    driver_ped_box_m: float = 1.5  # pedestrians as 1.5 m boxes in driver OGMs (People as Sensors)
    road_layers: tuple[str, ...] = ROAD_LAYERS
    map_resolution_m: float = 0.25  # the once-per-map raster that frames are cropped from
    lanes_radius_m: float = 30.0
    lanes_max: int = 16
    lane_points: int = 40
    lane_spacing_m: float = 2.0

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
