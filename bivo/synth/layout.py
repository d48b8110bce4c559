"""Road sites of the synthetic maps: straight roads, T-junctions and four-way intersections.

A *site* is one road layout placed on a map canvas. Its geometry is built in a site-local
frame (metres; the main road runs along x, the side road along +y, the junction at the
origin) and then moved to world coordinates by the site pose. Everything the nuScenes map
expansion needs (polygons, lines, lanes with arcline paths and connectivity) and everything
the scenario simulator needs (routes as dense polylines, parking slots, crossings,
walkways) comes from here, so that agents drive exactly on the lanes the devkit returns.

Arms: ``W`` (x < 0) and ``E`` (x > 0) of the main road, ``N`` (y > 0) and ``S`` (y < 0) of
the side road. Along an arm, a point is ``r * u + q * n`` with ``u`` the outward unit vector
and ``n`` its left normal. ``drive_side`` is +1 for right-hand traffic (Boston) and -1 for
left-hand traffic (Singapore).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, box
from shapely.ops import unary_union

from bivo.data.lanes import discretize_lanes

ARM_DIRS = {"W": (-1.0, 0.0), "E": (1.0, 0.0), "N": (0.0, 1.0), "S": (0.0, -1.0)}
STRAIGHT_RADIUS = 999.999  # the devkit's convention for a straight arcline path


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
    poses: np.ndarray  # [P, 3] world x, y, yaw every `ROUTE_STEP_M`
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
    r: float


@dataclass
class Site:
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


ROUTE_STEP_M = 0.25


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


class _Frame:
    """Site-local -> world transform."""

    def __init__(self, pose: tuple[float, float, float]):
        self.o = np.array(pose[:2], dtype=float)
        self.yaw = float(pose[2])
        self.R = _rot(self.yaw)

    def pt(self, xy) -> np.ndarray:
        return np.asarray(xy, dtype=float) @ self.R.T + self.o

    def poly(self, p: Polygon) -> Polygon:
        ext = self.pt(np.asarray(p.exterior.coords))
        holes = [self.pt(np.asarray(h.coords)) for h in p.interiors]
        return Polygon(ext, holes)

    def line(self, xy) -> LineString:
        return LineString(self.pt(xy))

    def heading(self, h: float) -> float:
        return _wrap(h + self.yaw)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _straight_arc(start: np.ndarray, heading: float, length: float) -> dict:
    end = start + length * np.array([math.cos(heading), math.sin(heading)])
    return {
        "start_pose": [float(start[0]), float(start[1]), float(heading)],
        "end_pose": [float(end[0]), float(end[1]), float(heading)],
        "shape": "LSR",
        "radius": STRAIGHT_RADIUS,
        "segment_length": [0.0, float(length), 0.0],
    }


def _turn_arc(start: np.ndarray, h0: float, end: np.ndarray, h1: float) -> dict:
    """Arcline path for a 90-degree turn: an arc and a straight piece, in either order."""
    d = _rot(-h0) @ (end - start)
    dx, dy = float(d[0]), float(d[1])
    left = _wrap(h1 - h0) > 0
    ady = abs(dy)
    if ady >= dx:  # arc first, then straight
        radius, seg = dx, [dx * math.pi / 2, ady - dx, 0.0]
    else:  # straight first, then arc
        radius, seg = ady, [0.0, dx - ady, ady * math.pi / 2]
    return {
        "start_pose": [float(start[0]), float(start[1]), float(h0)],
        "end_pose": [float(end[0]), float(end[1]), float(h1)],
        "shape": "LSL" if left else "RSR",
        "radius": float(radius),
        "segment_length": [float(s) for s in seg],
    }


def _densify(arclines: list[dict]) -> np.ndarray:
    return _densify_many([arclines])[0]


def _densify_many(paths: list[list[dict]]) -> list[np.ndarray]:
    """Poses every `ROUTE_STEP_M` along each path (the devkit's discretize_lane, bit for bit)."""
    out = []
    for poses in discretize_lanes(paths, ROUTE_STEP_M):
        # Consecutive arcline pieces repeat their joint; drop zero-length steps.
        keep = np.ones(len(poses), bool)
        keep[1:] = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1) > 1e-6
        out.append(poses[keep])
    return out


def build_site(name: str, params: SiteParams, pose: tuple[float, float, float], token,
               for_scenes: bool = True) -> Site:
    """Builds the geometry of one site. `token(*parts)` makes deterministic record tokens.

    ``for_scenes=False`` leaves out what only the scenario simulator uses (routes, curb parking
    slots): the grid of a real-scale map builds its hundreds of filler sites that way.
    """
    P = params
    F = _Frame(pose)
    ds = P.drive_side
    w = P.lane_width
    arms = {"straight": ["W", "E"], "t_junction": ["W", "E", "N"], "cross": ["W", "E", "N", "S"]}[P.kind]
    n_of = {a: (P.lanes_main if a in "WE" else P.lanes_side) for a in arms}
    half = {a: n_of[a] * w + P.parking_width for a in arms}  # road half-width incl. parking
    has_side = P.kind != "straight"
    # Junction half-extent along each arm: the crossing road's half-width plus a margin.
    J = {}
    for a in arms:
        if not has_side:
            J[a] = 0.0
        else:
            cross_half = half["N"] if a in "WE" else half["W"]
            J[a] = cross_half + 3.0
    specs = P.arm_specs
    Ls = {a: (specs[a].length if specs else P.half_length) for a in arms}  # arm lengths

    def frame(a):
        u = np.array(ARM_DIRS[a])
        return u, np.array([-u[1], u[0]])

    def local(a, r, q):
        u, n = frame(a)
        return r * u + q * n

    def q_out(k):
        return -ds * (k + 0.5) * w

    def q_in(k):
        return ds * (k + 0.5) * w

    def arm_rect(a, r0, r1, q0, q1) -> Polygon:
        pts = [local(a, r0, q0), local(a, r1, q0), local(a, r1, q1), local(a, r0, q1)]
        return Polygon(pts)

    lanes: dict[str, Lane] = {}
    # Straight sites split each direction at the centre into two lanes, as nuScenes splits
    # long roads into lane records joined by connectivity.
    for a in arms:
        u, _ = frame(a)
        h_out = math.atan2(u[1], u[0])
        h_in = _wrap(h_out + math.pi)
        for k in range(n_of[a]):
            for inbound in (False, True):
                q = q_in(k) if inbound else q_out(k)
                r0, r1 = J[a], Ls[a]
                if inbound:
                    start, heading = local(a, r1, q), h_in
                else:
                    start, heading = local(a, r0, q), h_out
                arc = _straight_arc(F.pt(start), F.heading(heading), r1 - r0)
                poly = F.poly(arm_rect(a, r0, r1, q - w / 2, q + w / 2))
                # Left/right as seen driving along the lane.
                sgn = 1.0 if not inbound else -1.0
                lq, rq = q + sgn * w / 2, q - sgn * w / 2
                ends = (r0, r1) if not inbound else (r1, r0)
                left = F.pt(np.array([local(a, ends[0], lq), local(a, ends[1], lq)]))
                right = F.pt(np.array([local(a, ends[0], rq), local(a, ends[1], rq)]))
                tok = token(name, "lane", a, "in" if inbound else "out", k)
                lanes[tok] = Lane(tok, "lane", [arc], poly, left, right, arm=a, inbound=inbound, index=k)

    def lane_of(a, inbound, k) -> Lane:
        return lanes[token(name, "lane", a, "in" if inbound else "out", k)]

    # Connections. Straight site: inbound lane of one arm continues as the outbound lane of
    # the other. Junctions: lane connectors for through, far-side and near-side turns.
    movements = []  # (from_arm, to_arm, maneuver, k_from, k_to)
    for a in arms:
        u_in = -np.array(ARM_DIRS[a])  # heading of traffic arriving on arm a
        h_in = math.atan2(u_in[1], u_in[0])
        for b in arms:
            if b == a:
                continue
            ub = np.array(ARM_DIRS[b])
            turn = _wrap(math.atan2(ub[1], ub[0]) - h_in)
            if abs(turn) < 1e-6:
                kind = "through"
            elif abs(abs(turn) - math.pi / 2) < 1e-6:
                kind = "left" if turn > 0 else "right"
            else:
                continue
            if kind == "through":
                for k in range(min(n_of[a], n_of[b])):
                    movements.append((a, b, kind, k, k))
            else:
                near = (kind == "right") == (ds > 0)  # the turn toward the curb
                ka = n_of[a] - 1 if near else 0
                kb = n_of[b] - 1 if near else 0
                movements.append((a, b, kind, ka, kb))

    connectors: list[tuple[str, str, str, str, str]] = []  # (token, from, to, maneuver, arm pair)
    arcs = {}  # movement -> the connector's arcline path (junctions)
    for a, b, kind, ka, kb in movements:
        src, dst = lane_of(a, True, ka), lane_of(b, False, kb)
        if not has_side:
            src.outgoing.append(dst.token)
            dst.incoming.append(src.token)
            continue
        p0 = np.array(src.arcline[-1]["end_pose"][:2])
        h0 = src.arcline[-1]["end_pose"][2]
        p1 = np.array(dst.arcline[0]["start_pose"][:2])
        h1 = dst.arcline[0]["start_pose"][2]
        if kind == "through":
            arcs[(a, b, ka, kb)] = _straight_arc(p0, h0, float(np.linalg.norm(p1 - p0)))
        else:
            arcs[(a, b, ka, kb)] = _turn_arc(p0, h0, p1, h1)
    centres = dict(zip(arcs, _densify_many([[arc] for arc in arcs.values()])))
    for a, b, kind, ka, kb in (movements if has_side else ()):
        src, dst = lane_of(a, True, ka), lane_of(b, False, kb)
        p0 = np.array(src.arcline[-1]["end_pose"][:2])
        h0 = src.arcline[-1]["end_pose"][2]
        p1 = np.array(dst.arcline[0]["start_pose"][:2])
        h1 = dst.arcline[0]["start_pose"][2]
        arc = arcs[(a, b, ka, kb)]
        centre = centres[(a, b, ka, kb)][:, :2]
        line = LineString(centre)
        poly = line.buffer(w / 2, cap_style="flat", join_style="round")
        nrm = np.array([-math.sin(h0), math.cos(h0)]) * w / 2
        nrm1 = np.array([-math.sin(h1), math.cos(h1)]) * w / 2
        left = np.array([p0 + nrm, p1 + nrm1])
        right = np.array([p0 - nrm, p1 - nrm1])
        tok = token(name, "connector", a, b, ka, kb)
        lanes[tok] = Lane(tok, "lane_connector", [arc], poly, left, right, incoming=[src.token],
                          outgoing=[dst.token], arm=f"{a}{b}", index=ka)
        src.outgoing.append(tok)
        dst.incoming.append(tok)
        connectors.append((tok, src.token, dst.token, kind, a + b))

    # Routes: every inbound lane through every movement.
    routes: list[Route] = []
    junction_local = box(-J.get("W", 0), -J.get("S", J.get("N", 0)) if "S" in arms else -half["W"],
                         J.get("E", 0), J.get("N", 0) if has_side else half["W"])
    junction_world = F.poly(junction_local)
    for a, b, kind, ka, kb in (movements if for_scenes else ()):
        src, dst = lane_of(a, True, ka), lane_of(b, False, kb)
        seq = [src.token]
        if has_side:
            seq.append(next(c[0] for c in connectors if c[1] == src.token and c[2] == dst.token))
        seq.append(dst.token)
        arcs = [arc for t in seq for arc in lanes[t].arcline]
        poses = _densify(arcs)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1))])
        if has_side:
            inside = shapely.contains_xy(junction_world, poses[::8, 0], poses[::8, 1])
            idx = np.nonzero(inside)[0] * 8
            js = (float(s[idx[0]]), float(s[min(idx[-1], len(s) - 1)])) if len(idx) else (0.0, 0.0)
        else:
            mid = float(np.argmin(np.linalg.norm(poses[:, :2] - F.o, axis=1)))
            js = (float(s[int(mid)]), float(s[int(mid)]))
        routes.append(Route(seq, poses, a, b, "straight" if not has_side else kind, ka, js))

    # Area layers.
    road_parts = [arm_rect(a, 0.0, Ls[a], -half[a], half[a]) for a in arms]
    if has_side:
        road_parts.append(junction_local)
    road = unary_union(road_parts)
    polygons: dict[str, list[dict]] = {k: [] for k in
                                       ("drivable_area", "road_segment", "road_block", "lane",
                                        "ped_crossing", "walkway", "stop_line", "carpark_area",
                                        "lane_connector")}
    lines: dict[str, list[dict]] = {k: [] for k in ("road_divider", "lane_divider", "traffic_light")}

    carpark_local = None
    carpark_slots: list[tuple[float, float, float]] = []
    if P.carpark:
        # A car park beyond the walkway of the E arm, joined to the road by a driveway.
        qa = -ds * (half["E"] + P.walkway_width)
        q0, q1 = sorted([qa, qa - ds * 24.0])
        carpark_local = arm_rect("E", 60.0, 100.0, q0, q1)
        dq0, dq1 = sorted([-ds * half["E"], qa])
        driveway = arm_rect("E", 76.0, 82.0, dq0, dq1)
        road = unary_union([road, driveway])
        # Slots: two rows of 2.6 m bays, cars facing the aisle.
        for row_q, face in ((q0 + 2.8, math.pi / 2), (q1 - 2.8, -math.pi / 2)):
            for r in np.arange(62.0, 98.0, 2.7):
                if 75.0 < r < 83.0:
                    continue
                xy = F.pt(local("E", r, row_q))
                carpark_slots.append((float(xy[0]), float(xy[1]), F.heading(face)))

    da_token = token(name, "drivable_area")
    road_world = F.poly(road) if road.geom_type == "Polygon" else None
    assert road_world is not None, "site road must be one polygon"
    polygons["drivable_area"].append({"token": da_token, "geom": road_world})

    seg_tokens = {}
    for a in arms:
        seg = F.poly(arm_rect(a, J[a], Ls[a], -half[a], half[a]))
        st = token(name, "road_segment", a)
        seg_tokens[a] = st
        polygons["road_segment"].append({"token": st, "geom": seg, "is_intersection": False,
                                         "drivable_area_token": da_token})
        for inbound in (False, True):
            qs = sorted([0.0, (1 if inbound else -1) * ds * half[a]])
            blk = F.poly(arm_rect(a, J[a], Ls[a], qs[0], qs[1]))
            polygons["road_block"].append({"token": token(name, "road_block", a, inbound), "geom": blk,
                                           "road_segment_token": st})
    if has_side:
        jt = token(name, "road_segment", "junction")
        seg_tokens["junction"] = jt
        polygons["road_segment"].append({"token": jt, "geom": junction_world, "is_intersection": True,
                                         "drivable_area_token": da_token})

    for ln in lanes.values():
        polygons[ln.layer].append({"token": ln.token, "geom": ln.polygon, "lane": ln})

    crossings: list[Crossing] = []
    crossing_r = []  # (arm, r) of the crossings
    stop_r = []  # (arm, r, with a crossing) of the stop lines
    for a in arms:
        spec = specs[a] if specs else ArmSpec(Ls[a])
        if not (spec.crossing or spec.stop_line):
            continue
        if has_side:
            r0 = J[a] + 0.5
        elif a == "E" or specs:
            r0 = 55.0
            if r0 + 10.0 > Ls[a]:
                continue
        else:
            continue
        stop_r.append((a, r0, spec.crossing))
        if spec.crossing:
            crossing_r.append((a, r0))
    signals = P.kind == "cross" if P.signals is None else P.signals
    for a, r0, marked in stop_r:
        pct = token(name, "ped_crossing", a)
        if marked:
            pc = F.poly(arm_rect(a, r0, r0 + 4.0, -half[a], half[a]))
            polygons["ped_crossing"].append({"token": pct, "geom": pc, "road_segment_token": seg_tokens[a]})
            ca = F.pt(local(a, r0 + 2.0, -half[a] - 1.0))
            cb = F.pt(local(a, r0 + 2.0, half[a] + 1.0))
            crossings.append(Crossing(ca, cb, True, a, r0 + 2.0))
        # Stop line on the inbound lanes, just before the crossing.
        qs = sorted([0.0, ds * n_of[a] * w])
        sl = F.poly(arm_rect(a, r0 + 4.5, r0 + 5.5, qs[0], qs[1]))
        rec = {"token": token(name, "stop_line", a), "geom": sl, "road_block_token":
               token(name, "road_block", a, True), "ped_crossing_tokens": [pct] if marked else [],
               "traffic_light_tokens": [], "stop_line_type": "PED_CROSSING" if marked else "STOP_SIGN"}
        if signals and P.kind == "cross":
            tl = token(name, "traffic_light", a)
            rec["stop_line_type"] = "TRAFFIC_LIGHT"
            rec["ped_crossing_tokens"] = []
            rec["traffic_light_tokens"] = [tl]
            p0 = F.pt(local(a, r0 + 5.0, ds * (n_of[a] * w + 0.5)))
            p1 = F.pt(local(a, r0 + 5.0, ds * (n_of[a] * w + 1.0)))
            lines["traffic_light"].append({"token": tl, "geom": LineString([p0, p1]),
                                           "from_road_block_token": token(name, "road_block", a, True),
                                           "traffic_light_type": "VERTICAL"})
        elif (P.kind == "t_junction" and a == "N") or P.kind == "cross":
            rec["stop_line_type"] = "STOP_SIGN"
            rec["ped_crossing_tokens"] = []
        polygons["stop_line"].append(rec)

    # Walkways: curb-side strips along every arm, minus the road.
    strips = []
    for a in arms:
        for sgn in (-1, 1):
            q0, q1 = sorted([sgn * half[a], sgn * (half[a] + P.walkway_width)])
            strips.append(arm_rect(a, 0.0, Ls[a], q0, q1))
    walk = unary_union(strips).difference(road.buffer(0.01))
    walk_parts = [walk] if walk.geom_type == "Polygon" else list(walk.geoms)
    for i, wp in enumerate(sorted(walk_parts, key=lambda g: (round(g.centroid.x, 3), round(g.centroid.y, 3)))):
        if wp.area < 1.0:
            continue
        polygons["walkway"].append({"token": token(name, "walkway", i), "geom": F.poly(wp)})
    walk_lines = []
    for a in arms:
        for sgn in (-1, 1):
            q = sgn * (half[a] + P.walkway_width / 2)
            walk_lines.append(F.pt(np.array([local(a, J[a] + 1.0, q), local(a, Ls[a], q)])))

    if carpark_local is not None:
        polygons["carpark_area"].append({"token": token(name, "carpark"), "geom": F.poly(carpark_local),
                                         "orientation": F.heading(math.pi / 2),
                                         "road_block_token": token(name, "road_block", "E", False)})

    # Lines: the centre (a road divider on multi-lane roads, else a lane divider) and the
    # dividers between lanes of one direction.
    for a in arms:
        n = n_of[a]
        r0 = J[a] + (6.0 if has_side else 0.0)
        cl = F.pt(np.array([local(a, r0, 0.0), local(a, Ls[a], 0.0)]))
        median = specs[a].road_divider if specs else None
        if (n > 1) if median is None else median:
            lines["road_divider"].append({"token": token(name, "road_divider", a), "geom": LineString(cl),
                                          "road_segment_token": seg_tokens[a]})
        else:
            lines["lane_divider"].append({"token": token(name, "lane_divider", a, "centre"),
                                          "geom": LineString(cl), "segment_type": "DOUBLE_SOLID_YELLOW"})
        for k in range(1, n):
            for q in (k * w, -k * w):
                dl = F.pt(np.array([local(a, r0, q), local(a, Ls[a], q)]))
                lines["lane_divider"].append({"token": token(name, "lane_divider", a, q), "geom": LineString(dl),
                                              "segment_type": "DOUBLE_DASHED_WHITE"})
        if specs and specs[a].curb_lines:
            for sgn in (1, -1):
                dl = F.pt(np.array([local(a, r0, sgn * n * w), local(a, Ls[a], sgn * n * w)]))
                lines["lane_divider"].append({"token": token(name, "lane_divider", a, "curb", sgn),
                                              "geom": LineString(dl), "segment_type": "SINGLE_SOLID_WHITE"})

    parking: list[ParkingSlot] = []
    for a in (arms if for_scenes else ()):
        for side in (-1, 1):
            if P.parking_curbs is not None and (a, side) not in P.parking_curbs:
                continue
            q = side * (n_of[a] * w + P.parking_width / 2)
            # Vehicles park facing the traffic of the adjacent lanes.
            outbound_side = (side == -ds)
            u, _ = frame(a)
            h = math.atan2(u[1], u[0]) if outbound_side else _wrap(math.atan2(u[1], u[0]) + math.pi)
            for r in np.arange(J[a] + 9.0, Ls[a] - 4.0, 0.5):
                # Keep crossings and the car-park driveway clear.
                if any(ca == a and abs(r - cr) < 7.0 for ca, cr in crossing_r):
                    continue
                if P.carpark and a == "E" and outbound_side and 72.0 < r < 86.0:
                    continue
                lxy = local(a, float(r), q)
                xy = F.pt(lxy)
                inward = F.R @ (-np.sign(q) * frame(a)[1])
                parking.append(ParkingSlot((float(xy[0]), float(xy[1]), F.heading(h)), a, float(r), float(q),
                                           (float(lxy[0]), float(lxy[1])),
                                           (float(inward[0]), float(inward[1])), J[a] + 9.0))

    return Site(name=name, params=P, pose=pose, arms=arms, lanes=lanes, routes=routes,
                polygons=polygons, lines=lines, parking=parking, crossings=crossings,
                walk_lines=walk_lines, carpark_slots=carpark_slots, junction_xy=F.o.copy(),
                extent=max(Ls.values()) + 40.0)

