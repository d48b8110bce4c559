"""Road sites of the synthetic maps: straight roads, T-junctions and four-way intersections.

A *site* is one road layout placed on a map canvas. Its geometry is built in a site-local
frame (metres; the main road runs along x, the side road along +y, the junction at the
origin; :mod:`.site_geometry`) and then moved to world coordinates by the site pose. Everything
the nuScenes map expansion needs (polygons, lines, lanes with arcline paths and connectivity)
and everything the scenario simulator needs (routes as dense polylines, parking slots,
crossings, walkways) comes from :func:`build_site`, so that agents drive exactly on the lanes
the devkit returns.

This module holds :func:`build_site`, which puts a site together from its parts: lanes,
connectors and routes (:mod:`.site_lanes`), the other map layers and curbside places
(:mod:`.site_areas`). The types it returns (:mod:`.site_types`) and the route sampling
step are importable from here too.
"""

from __future__ import annotations

from collections.abc import Callable

from shapely.ops import unary_union

from .arclines import ROUTE_STEP_M
from .site_areas import (
    car_park,
    carpark_record,
    crossing_records,
    curb_parking,
    divider_records,
    drivable_area_record,
    road_area,
    road_segment_records,
    stop_places,
    walkway_records,
)
from .site_geometry import SiteGeometry
from .site_lanes import arm_lanes, connect_movements, movements, site_routes
from .site_types import ArmSpec, Crossing, Lane, ParkingSlot, Route, Site, SiteParams

__all__ = ["ROUTE_STEP_M", "ArmSpec", "Crossing", "Lane", "ParkingSlot", "Route", "Site", "SiteParams",
           "build_site"]

POLYGON_LAYERS = ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway", "stop_line",
                  "carpark_area", "lane_connector")
LINE_LAYERS = ("road_divider", "lane_divider", "traffic_light")


def build_site(name: str, params: SiteParams, pose: tuple[float, float, float], token: Callable[..., str],
               for_scenes: bool = True) -> Site:
    """Builds the geometry of one site at world `pose` (x, y in m, yaw in rad).

    `token(*parts)` makes deterministic record tokens. ``for_scenes=False`` leaves out what
    only the scenario simulator uses (routes, curb parking slots): the grid of a real-scale
    map builds its hundreds of filler sites that way.
    """
    g = SiteGeometry.of(name, params, pose, token)
    lanes = arm_lanes(g)
    moves = movements(g)
    connectors = connect_movements(g, lanes, moves)
    routes = site_routes(g, lanes, moves, connectors) if for_scenes else []

    road = road_area(g)
    lot = None
    carpark_slots: list[tuple[float, float, float]] = []
    if params.carpark:
        lot, driveway, carpark_slots = car_park(g)
        road = unary_union([road, driveway])

    polygons: dict[str, list[dict]] = {k: [] for k in POLYGON_LAYERS}
    lines: dict[str, list[dict]] = {k: [] for k in LINE_LAYERS}
    drivable = drivable_area_record(g, road)
    polygons["drivable_area"].append(drivable)
    segments, blocks, seg_tokens = road_segment_records(g, drivable["token"])
    polygons["road_segment"] += segments
    polygons["road_block"] += blocks
    for ln in lanes.values():
        polygons[ln.layer].append({"token": ln.token, "geom": ln.polygon, "lane": ln})
    stops = stop_places(g)
    peds, stop_lines, lights, crossings = crossing_records(g, stops, seg_tokens)
    polygons["ped_crossing"] += peds
    polygons["stop_line"] += stop_lines
    lines["traffic_light"] += lights
    walkways, walk_lines = walkway_records(g, road)
    polygons["walkway"] += walkways
    if lot is not None:
        polygons["carpark_area"].append(carpark_record(g, lot))
    lines["road_divider"], lines["lane_divider"] = divider_records(g, seg_tokens)
    parking = curb_parking(g, stops) if for_scenes else []

    return Site(name=name, params=params, pose=pose, arms=g.arms, lanes=lanes, routes=routes,
                polygons=polygons, lines=lines, parking=parking, crossings=crossings,
                walk_lines=walk_lines, carpark_slots=carpark_slots, junction_xy=g.frame.o.copy(),
                extent=max(g.length.values()) + 40.0)
