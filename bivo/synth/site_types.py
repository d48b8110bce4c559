"""The types of a road site: its parameters and what :func:`.layout.build_site` returns.

:class:`SiteParams` (with :class:`ArmSpec` per arm on real-scale maps) says how a site is
shaped; :class:`Site` holds what is built from it: lanes and lane connectors (:class:`Lane`),
routes (:class:`Route`), map-layer records, curb parking (:class:`ParkingSlot`) and pedestrian
crossings (:class:`Crossing`). Lengths in metres, angles in radians, world frame unless noted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import Polygon


@dataclass(frozen=True)
class ArmSpec:
    """One arm of a site placed in a street grid (real-scale maps, :mod:`.grid`). Lengths in metres.

    ``crossing``: a marked pedestrian crossing where the arm meets the junction (with a stop line);
    ``stop_line``: a stop line there (a crossing implies one); ``road_divider``: the centre line
    is a road divider (None: when the arm has several lanes per direction, as on the small maps);
    ``curb_lines``: a lane divider between the outer lane and the parking strip on both sides.
    """

    length: float
    crossing: bool = True
    stop_line: bool = True
    road_divider: bool | None = None
    curb_lines: bool = False


@dataclass
class SiteParams:
    """Shape of one site. Lengths in metres."""

    kind: str  # "straight" | "t_junction" | "cross"
    lanes_main: int = 1  # lanes per direction on the main road
    lanes_side: int = 1  # lanes per direction on the side road
    lane_width: float = 3.5
    parking_width: float = 2.5  # curb-side parking strip, part of the drivable area
    walkway_width: float = 3.0
    half_length: float = 150.0  # arm length from the site centre
    drive_side: int = 1  # +1 right-hand traffic, -1 left-hand traffic
    carpark: bool = True
    # Curbs (arm, side of the arm's centre line: +1 left, -1 right) where parking is allowed;
    # None: every curb.
    parking_curbs: tuple[tuple[str, int], ...] | None = None
    # Per-arm shape in a street grid (real-scale maps): arm -> ArmSpec. None: every arm is
    # `half_length` long, with a crossing and stop line at each junction arm (the small maps).
    arm_specs: dict[str, ArmSpec] | None = None
    # Traffic lights at the stop lines of a four-way intersection. None: every "cross" site.
    signals: bool | None = None


@dataclass
class Lane:
    """A nuScenes lane or lane connector, in world coordinates."""

    token: str
    layer: str  # "lane" | "lane_connector"
    arcline: list[dict]
    polygon: Polygon
    left_edge: np.ndarray  # [2, 2] world xy of the left boundary (start, end)
    right_edge: np.ndarray
    incoming: list[str] = field(default_factory=list)
    outgoing: list[str] = field(default_factory=list)
    arm: str = ""
    inbound: bool = False
    index: int = 0  # 0 = innermost lane of its direction


@dataclass
class Route:
    """A drivable sequence of lanes through the site, with its centreline sampled densely."""

    lanes: list[str]
    poses: np.ndarray  # [P, 3] world x, y, yaw every `arclines.ROUTE_STEP_M`
    entry_arm: str
    exit_arm: str
    maneuver: str  # "through" | "left" | "right" | "straight"
    lane_index: int
    junction_s: tuple[float, float]  # arc-length interval inside the junction box (m)


@dataclass
class ParkingSlot:
    """A place along a curb where a vehicle can park (one every 0.5 m; runs are drawn later)."""

    pose: tuple[float, float, float]  # world x, y, yaw
    arm: str
    r: float  # distance from the site centre along the arm (m)
    q: float  # signed lateral offset in the arm frame (m)
    local_xy: tuple[float, float]  # site-local position (m)
    inward: tuple[float, float]  # world unit vector from the slot toward the road centre line
    r_min: float  # the arm's first slot distance (m): slots near it are at the junction corner


@dataclass
class Crossing:
    """A line pedestrians walk across the road on: from curb `a` to curb `b` (world xy)."""

    a: np.ndarray
    b: np.ndarray
    marked: bool  # a zebra crossing (True) or jaywalking line (False)
    arm: str
    r: float  # distance of the crossing from the site centre along the arm (m)


@dataclass
class Site:
    """One road site built on a map: its lanes, routes, map-layer records and curbside places."""

    name: str
    params: SiteParams
    pose: tuple[float, float, float]  # world x, y, yaw of the site frame
    arms: list[str]
    lanes: dict[str, Lane]
    routes: list[Route]
    polygons: dict[str, list[dict]]  # layer -> [{"geom": Polygon, ...record fields}]
    lines: dict[str, list[dict]]  # layer -> [{"geom": LineString, ...}]
    parking: list[ParkingSlot]
    crossings: list[Crossing]
    walk_lines: list[np.ndarray]  # [2, 2] world xy, walkway centrelines
    carpark_slots: list[tuple[float, float, float]]
    junction_xy: np.ndarray  # world xy of the site centre
    extent: float  # radius that bounds the site (m)

