"""The map-layer records of a site beyond its lanes, and its curbside places.

The road's outline (arms, junction box, car-park driveway), road segments and blocks, marked
crossings, stop lines and traffic lights, walkways, the car park, centre and lane dividers,
and the curb parking slots. Geometry is built site-local (:mod:`.site_geometry`, metres) and
written in world coordinates; headings in radians.
"""

from __future__ import annotations

import math

import numpy as np
from shapely.geometry import LineString, Polygon
from shapely.ops import unary_union

from .arclines import wrap_angle
from .site_geometry import SiteGeometry
from .site_types import Crossing, ParkingSlot

#: (arm, r (m) where its crossing starts, with a marked crossing): the stop places of a site.
StopPlace = tuple[str, float, bool]


def road_area(g: SiteGeometry) -> Polygon:
    """Site-local road surface: every arm's full width (parking included) and the junction box."""
    road_parts = [g.arm_rect(a, 0.0, g.length[a], -g.half_width[a], g.half_width[a]) for a in g.arms]
    if g.has_side:
        road_parts.append(g.junction_box)
    return unary_union(road_parts)


def car_park(g: SiteGeometry) -> tuple[Polygon, Polygon, list[tuple[float, float, float]]]:
    """A car park beyond the walkway of the E arm, joined to the road by a driveway.

    Returns the site-local lot and driveway polygons and the bays' world poses (x, y, yaw):
    two rows of 2.6 m bays, cars facing the aisle.
    """
    P, F, ds = g.params, g.frame, g.drive_side
    half = g.half_width["E"]
    qa = -ds * (half + P.walkway_width)
    q0, q1 = sorted([qa, qa - ds * 24.0])
    lot = g.arm_rect("E", 60.0, 100.0, q0, q1)
    dq0, dq1 = sorted([-ds * half, qa])
    driveway = g.arm_rect("E", 76.0, 82.0, dq0, dq1)
    slots: list[tuple[float, float, float]] = []
    for row_q, face in ((q0 + 2.8, math.pi / 2), (q1 - 2.8, -math.pi / 2)):
        for r in np.arange(62.0, 98.0, 2.7):
            if 75.0 < r < 83.0:
                continue
            xy = F.pt(g.local("E", r, row_q))
            slots.append((float(xy[0]), float(xy[1]), F.heading(face)))
    return lot, driveway, slots


def carpark_record(g: SiteGeometry, lot: Polygon) -> dict:
    """The carpark_area record of the site-local `lot`, on the E arm's outbound road block."""
    F = g.frame
    return {"token": g.token(g.name, "carpark"), "geom": F.poly(lot), "orientation": F.heading(math.pi / 2),
            "road_block_token": g.token(g.name, "road_block", "E", False)}


def drivable_area_record(g: SiteGeometry, road: Polygon) -> dict:
    """The site's one drivable_area record: the site-local `road` in world coordinates."""
    road_world = g.frame.poly(road) if road.geom_type == "Polygon" else None
    assert road_world is not None, "site road must be one polygon"
    return {"token": g.token(g.name, "drivable_area"), "geom": road_world}


def road_segment_records(g: SiteGeometry, da_token: str) -> tuple[list[dict], list[dict], dict[str, str]]:
    """Road segments (one per arm beyond the junction, and the junction) and road blocks (one
    per arm and direction). Returns the segment and block records and arm -> segment token
    (``"junction"`` for the junction's)."""
    F = g.frame
    segments, blocks, seg_tokens = [], [], {}
    for a in g.arms:
        J, L, half = g.junction[a], g.length[a], g.half_width[a]
        seg = F.poly(g.arm_rect(a, J, L, -half, half))
        st = g.token(g.name, "road_segment", a)
        seg_tokens[a] = st
        segments.append({"token": st, "geom": seg, "is_intersection": False, "drivable_area_token": da_token})
        for inbound in (False, True):
            qs = sorted([0.0, (1 if inbound else -1) * g.drive_side * half])
            blk = F.poly(g.arm_rect(a, J, L, qs[0], qs[1]))
            blocks.append({"token": g.token(g.name, "road_block", a, inbound), "geom": blk,
                           "road_segment_token": st})
    if g.has_side:
        jt = g.token(g.name, "road_segment", "junction")
        seg_tokens["junction"] = jt
        segments.append({"token": jt, "geom": F.poly(g.junction_box), "is_intersection": True,
                         "drivable_area_token": da_token})
    return segments, blocks, seg_tokens


def stop_places(g: SiteGeometry) -> list[StopPlace]:
    """Where the site's stop lines (and marked crossings) go: at each junction arm's entry; on
    a straight site 55 m out along the E arm (small maps) or along every long enough arm (grid)."""
    specs = g.params.arm_specs
    out: list[StopPlace] = []
    for a in g.arms:
        spec = g.arm_spec(a)
        if not (spec.crossing or spec.stop_line):
            continue
        if g.has_side:
            r0 = g.junction[a] + 0.5
        elif a == "E" or specs:
            r0 = 55.0
            if r0 + 10.0 > g.length[a]:
                continue
        else:
            continue
        out.append((a, r0, spec.crossing))
    return out


def crossing_records(g: SiteGeometry, stops: list[StopPlace], seg_tokens: dict[str, str]
                     ) -> tuple[list[dict], list[dict], list[dict], list[Crossing]]:
    """Marked crossings, stop lines and traffic lights at the stop places.

    Returns the ped_crossing, stop_line and traffic_light records and the marked crossings'
    walking lines (curb to curb, 1 m beyond each side of the road).
    """
    F = g.frame
    P = g.params
    signals = P.kind == "cross" if P.signals is None else P.signals
    peds, stop_lines, lights, crossings = [], [], [], []
    for a, r0, marked in stops:
        half = g.half_width[a]
        pct = g.token(g.name, "ped_crossing", a)
        if marked:
            pc = F.poly(g.arm_rect(a, r0, r0 + 4.0, -half, half))
            peds.append({"token": pct, "geom": pc, "road_segment_token": seg_tokens[a]})
            ca = F.pt(g.local(a, r0 + 2.0, -half - 1.0))
            cb = F.pt(g.local(a, r0 + 2.0, half + 1.0))
            crossings.append(Crossing(ca, cb, True, a, r0 + 2.0))
        rec, light = _stop_line(g, a, r0, marked, pct, signals)
        if light is not None:
            lights.append(light)
        stop_lines.append(rec)
    return peds, stop_lines, lights, crossings


def _stop_line(g: SiteGeometry, a: str, r0: float, marked: bool, pct: str, signals: bool
               ) -> tuple[dict, dict | None]:
    """The stop line on arm `a`'s inbound lanes, just before the crossing at `r0` (m), and its
    traffic light where the four-way intersection is signalled. Its type: traffic light,
    stop sign (a T-junction's stem, every arm of an unsignalled intersection, or no marked
    crossing) or pedestrian crossing."""
    F, P, ds, w = g.frame, g.params, g.drive_side, g.lane_width
    n = g.lanes_per_dir[a]
    qs = sorted([0.0, ds * n * w])
    sl = F.poly(g.arm_rect(a, r0 + 4.5, r0 + 5.5, qs[0], qs[1]))
    rec = {"token": g.token(g.name, "stop_line", a), "geom": sl, "road_block_token":
           g.token(g.name, "road_block", a, True), "ped_crossing_tokens": [pct] if marked else [],
           "traffic_light_tokens": [], "stop_line_type": "PED_CROSSING" if marked else "STOP_SIGN"}
    light = None
    if signals and P.kind == "cross":
        tl = g.token(g.name, "traffic_light", a)
        rec["stop_line_type"] = "TRAFFIC_LIGHT"
        rec["ped_crossing_tokens"] = []
        rec["traffic_light_tokens"] = [tl]
        p0 = F.pt(g.local(a, r0 + 5.0, ds * (n * w + 0.5)))
        p1 = F.pt(g.local(a, r0 + 5.0, ds * (n * w + 1.0)))
        light = {"token": tl, "geom": LineString([p0, p1]),
                 "from_road_block_token": g.token(g.name, "road_block", a, True), "traffic_light_type": "VERTICAL"}
    elif (P.kind == "t_junction" and a == "N") or P.kind == "cross":
        rec["stop_line_type"] = "STOP_SIGN"
        rec["ped_crossing_tokens"] = []
    return rec, light


def walkway_records(g: SiteGeometry, road: Polygon) -> tuple[list[dict], list[np.ndarray]]:
    """Walkways: curb-side strips along every arm, minus the site-local `road`.

    Returns the walkway records (ordered by centroid) and the walkways' centre lines
    ([2, 2] world xy each, from 1 m beyond the junction to the arm's end).
    """
    F, ww = g.frame, g.params.walkway_width
    strips = []
    for a in g.arms:
        for sgn in (-1, 1):
            q0, q1 = sorted([sgn * g.half_width[a], sgn * (g.half_width[a] + ww)])
            strips.append(g.arm_rect(a, 0.0, g.length[a], q0, q1))
    walk = unary_union(strips).difference(road.buffer(0.01))
    walk_parts = [walk] if walk.geom_type == "Polygon" else list(walk.geoms)
    records = []
    for i, wp in enumerate(sorted(walk_parts, key=lambda p: (round(p.centroid.x, 3), round(p.centroid.y, 3)))):
        if wp.area < 1.0:
            continue
        records.append({"token": g.token(g.name, "walkway", i), "geom": F.poly(wp)})
    walk_lines = []
    for a in g.arms:
        for sgn in (-1, 1):
            q = sgn * (g.half_width[a] + ww / 2)
            walk_lines.append(g.world_segment(a, g.junction[a] + 1.0, g.length[a], q))
    return records, walk_lines


def divider_records(g: SiteGeometry, seg_tokens: dict[str, str]) -> tuple[list[dict], list[dict]]:
    """Road dividers and lane dividers along every arm (from 6 m beyond a junction's edge).

    The centre line is a road divider on multi-lane roads (or where the arm's spec says so),
    else a lane divider; lane dividers also run between the lanes of one direction and, where
    the spec asks, along the parking strips. Returns the road_divider and lane_divider records.
    """
    specs = g.params.arm_specs
    w = g.lane_width
    road_dividers, lane_dividers = [], []
    for a in g.arms:
        n = g.lanes_per_dir[a]
        r0, L = g.junction[a] + (6.0 if g.has_side else 0.0), g.length[a]
        cl = g.world_segment(a, r0, L, 0.0)
        median = specs[a].road_divider if specs else None
        if (n > 1) if median is None else median:
            road_dividers.append({"token": g.token(g.name, "road_divider", a), "geom": LineString(cl),
                                  "road_segment_token": seg_tokens[a]})
        else:
            lane_dividers.append({"token": g.token(g.name, "lane_divider", a, "centre"),
                                  "geom": LineString(cl), "segment_type": "DOUBLE_SOLID_YELLOW"})
        for k in range(1, n):
            for q in (k * w, -k * w):
                dl = g.world_segment(a, r0, L, q)
                lane_dividers.append({"token": g.token(g.name, "lane_divider", a, q), "geom": LineString(dl),
                                      "segment_type": "DOUBLE_DASHED_WHITE"})
        if specs and specs[a].curb_lines:
            for sgn in (1, -1):
                dl = g.world_segment(a, r0, L, sgn * n * w)
                lane_dividers.append({"token": g.token(g.name, "lane_divider", a, "curb", sgn),
                                      "geom": LineString(dl), "segment_type": "SINGLE_SOLID_WHITE"})
    return road_dividers, lane_dividers


def curb_parking(g: SiteGeometry, stops: list[StopPlace]) -> list[ParkingSlot]:
    """Curb parking slots every 0.5 m along the allowed curbs, clear of the marked crossings
    and of the car park's driveway; vehicles park facing the traffic of the adjacent lanes."""
    P, F, ds = g.params, g.frame, g.drive_side
    crossing_r = [(a, r0) for a, r0, marked in stops if marked]
    parking: list[ParkingSlot] = []
    for a in g.arms:
        for side in (-1, 1):
            if P.parking_curbs is not None and (a, side) not in P.parking_curbs:
                continue
            q = side * (g.lanes_per_dir[a] * g.lane_width + P.parking_width / 2)
            outbound_side = (side == -ds)
            u, n = g.axes(a)
            h = math.atan2(u[1], u[0]) if outbound_side else wrap_angle(math.atan2(u[1], u[0]) + math.pi)
            r_min = g.junction[a] + 9.0
            for r in np.arange(r_min, g.length[a] - 4.0, 0.5):
                # Keep crossings and the car-park driveway clear.
                if any(ca == a and abs(r - cr) < 7.0 for ca, cr in crossing_r):
                    continue
                if P.carpark and a == "E" and outbound_side and 72.0 < r < 86.0:
                    continue
                lxy = g.local(a, float(r), q)
                xy = F.pt(lxy)
                inward = F.R @ (-np.sign(q) * n)
                parking.append(ParkingSlot((float(xy[0]), float(xy[1]), F.heading(h)), a, float(r), float(q),
                                           (float(lxy[0]), float(lxy[1])),
                                           (float(inward[0]), float(inward[1])), r_min))
    return parking
