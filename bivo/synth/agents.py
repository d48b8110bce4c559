"""Agent categories of the synthetic data: real nuScenes names, sizes, speeds and limits."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bivo.data.categories import NUSCENES_CATEGORIES

CATEGORIES = NUSCENES_CATEGORIES

# The `index` of each category record in the official v1.0 tables: its class index in
# nuScenes-lidarseg (0 is "noise"; flat.*, static.* and vehicle.ego, 24-31, have no box category).
# Devkit code that colours or maps classes reads it (`NuScenes.lidarseg_name2idx_mapping`).
LIDARSEG_INDEX: dict[str, int] = {
    "animal": 1, "human.pedestrian.adult": 2, "human.pedestrian.child": 3,
    "human.pedestrian.construction_worker": 4, "human.pedestrian.personal_mobility": 5,
    "human.pedestrian.police_officer": 6, "human.pedestrian.stroller": 7, "human.pedestrian.wheelchair": 8,
    "movable_object.barrier": 9, "movable_object.debris": 10, "movable_object.pushable_pullable": 11,
    "movable_object.trafficcone": 12, "static_object.bicycle_rack": 13, "vehicle.bicycle": 14,
    "vehicle.bus.bendy": 15, "vehicle.bus.rigid": 16, "vehicle.car": 17, "vehicle.construction": 18,
    "vehicle.emergency.ambulance": 19, "vehicle.emergency.police": 20, "vehicle.motorcycle": 21,
    "vehicle.trailer": 22, "vehicle.truck": 23,
}

ATTRIBUTES: list[tuple[str, str]] = [
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move."),
    ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no immediate intent to move."),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
]

VISIBILITY: list[tuple[str, str, str]] = [
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
]


@dataclass(frozen=True)
class Kind:
    """Size distribution (metres: width, length, height; mean and std) and speeds of a kind."""

    category: str
    size_mean: tuple[float, float, float]
    size_std: tuple[float, float, float]
    speed: tuple[float, float] = (0.0, 0.0)  # desired speed range, m/s
    accel: float = 1.5  # comfortable acceleration, m/s^2
    decel: float = 2.5  # comfortable deceleration, m/s^2

    def sample_size(self, rng: np.random.Generator) -> tuple[float, float, float]:
        s = rng.normal(self.size_mean, self.size_std)
        s = np.maximum(s, np.asarray(self.size_mean) * 0.7)
        return float(s[0]), float(s[1]), float(s[2])


KINDS = {
    "car": Kind("vehicle.car", (1.95, 4.6, 1.7), (0.08, 0.3, 0.12), (8.0, 14.0), 1.6, 2.5),
    "van": Kind("vehicle.car", (2.05, 5.3, 2.2), (0.06, 0.3, 0.15), (7.5, 12.5), 1.4, 2.3),
    "truck": Kind("vehicle.truck", (2.5, 7.8, 3.1), (0.12, 1.3, 0.3), (6.5, 11.0), 1.0, 2.0),
    "bus": Kind("vehicle.bus.rigid", (2.9, 11.5, 3.4), (0.06, 0.6, 0.15), (6.0, 10.0), 0.9, 1.8),
    "pickup": Kind("vehicle.truck", (2.05, 5.5, 1.95), (0.08, 0.3, 0.12), (8.0, 13.5), 1.5, 2.5),
    "trailer": Kind("vehicle.trailer", (2.5, 9.5, 3.6), (0.1, 1.5, 0.3)),
    "construction": Kind("vehicle.construction", (2.8, 6.5, 3.0), (0.2, 0.8, 0.3)),
    "police": Kind("vehicle.emergency.police", (2.0, 4.9, 1.6), (0.05, 0.2, 0.1), (9.0, 14.0), 1.8, 2.5),
    "motorcycle": Kind("vehicle.motorcycle", (0.8, 2.1, 1.5), (0.08, 0.15, 0.1), (9.0, 15.0), 2.2, 3.0),
    "bicycle": Kind("vehicle.bicycle", (0.62, 1.75, 1.3), (0.05, 0.1, 0.08), (3.5, 6.0), 0.8, 1.5),
    "adult": Kind("human.pedestrian.adult", (0.68, 0.73, 1.75), (0.08, 0.1, 0.09), (1.0, 1.6)),
    "child": Kind("human.pedestrian.child", (0.5, 0.5, 1.25), (0.05, 0.05, 0.1), (0.9, 1.5)),
    "worker": Kind("human.pedestrian.construction_worker", (0.7, 0.75, 1.78), (0.06, 0.08, 0.08), (0.8, 1.3)),
    "stroller": Kind("human.pedestrian.stroller", (0.62, 0.95, 1.1), (0.05, 0.08, 0.08), (0.9, 1.3)),
    "wheelchair": Kind("human.pedestrian.wheelchair", (0.7, 1.1, 1.3), (0.05, 0.08, 0.08), (0.8, 1.2)),
    "barrier": Kind("movable_object.barrier", (2.4, 0.5, 1.0), (0.3, 0.06, 0.1)),
    "cone": Kind("movable_object.trafficcone", (0.42, 0.42, 0.95), (0.04, 0.04, 0.08)),
    "bin": Kind("movable_object.pushable_pullable", (0.6, 0.7, 1.1), (0.1, 0.1, 0.1)),
}

# Mixes by role: (kind, weight), near nuScenes trainval's category counts (trucks, pickups
# included, ~18% of cars, median length over 6 m as in nuScenes; adults 94% of pedestrians,
# construction workers 4%).
PARKED_MIX = [("car", 0.62), ("van", 0.12), ("pickup", 0.06), ("truck", 0.11), ("trailer", 0.05), ("bus", 0.01),
              ("construction", 0.03)]
MOVING_MIX = [("car", 0.72), ("van", 0.07), ("pickup", 0.07), ("truck", 0.07), ("bus", 0.035), ("motorcycle", 0.03),
              ("police", 0.005)]
PED_MIX = [("adult", 0.93), ("worker", 0.04), ("child", 0.015), ("stroller", 0.01), ("wheelchair", 0.005)]


def pick(mix: list[tuple[str, float]], rng: np.random.Generator) -> str:
    names = [m[0] for m in mix]
    w = np.array([m[1] for m in mix])
    return names[int(rng.choice(len(names), p=w / w.sum()))]
