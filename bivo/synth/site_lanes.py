"""The drivable parts of a site: lanes along its arms, the movements through it, its lane
connectors and its routes (world frame, metres and radians; see :mod:`.site_geometry`)."""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry import LineString

from .arclines import densify, densify_many, straight_arc, turn_arc, wrap_angle
from .site_geometry import ARM_DIRS, SiteGeometry
from .site_types import Lane, Route

#: (from arm, to arm, maneuver "through" | "left" | "right", lane index on the from arm, on the to arm)
Movement = tuple[str, str, str, int, int]
#: (connector token, from lane token, to lane token, maneuver, arm pair such as "WN")
Connector = tuple[str, str, str, str, str]


def arm_lanes(g: SiteGeometry) -> dict[str, Lane]:
    """Every arm's lanes, outbound and inbound, from the junction's edge to the arm's end.

    Straight sites split each direction at the centre into two lanes, as nuScenes splits
    long roads into lane records joined by connectivity.
    """
    F, w = g.frame, g.lane_width
    lanes: dict[str, Lane] = {}
    for a in g.arms:
        u, _ = g.axes(a)
        h_out = math.atan2(u[1], u[0])
        h_in = wrap_angle(h_out + math.pi)
        for k in range(g.lanes_per_dir[a]):
            for inbound in (False, True):
                q = g.q_in(k) if inbound else g.q_out(k)
                r0, r1 = g.junction[a], g.length[a]
                if inbound:
                    start, heading = g.local(a, r1, q), h_in
                else:
                    start, heading = g.local(a, r0, q), h_out
                arc = straight_arc(F.pt(start), F.heading(heading), r1 - r0)
                poly = F.poly(g.arm_rect(a, r0, r1, q - w / 2, q + w / 2))
                # Left/right as seen driving along the lane.
                sgn = 1.0 if not inbound else -1.0
                lq, rq = q + sgn * w / 2, q - sgn * w / 2
                ends = (r0, r1) if not inbound else (r1, r0)
                left = g.world_segment(a, ends[0], ends[1], lq)
                right = g.world_segment(a, ends[0], ends[1], rq)
                tok = g.lane_token(a, inbound, k)
                lanes[tok] = Lane(tok, "lane", [arc], poly, left, right, arm=a, inbound=inbound, index=k)
    return lanes


def movements(g: SiteGeometry) -> list[Movement]:
    """The movements from every arm to every other: through (lane k to lane k) and turns.

    A turn toward the curb (near side) runs from the outer lane to the outer lane, one across
    the oncoming traffic (far side) from the inner lane to the inner lane.
    """
    n_of = g.lanes_per_dir
    out: list[Movement] = []
    for a in g.arms:
        u_in = -np.array(ARM_DIRS[a])  # heading of traffic arriving on arm a
        h_in = math.atan2(u_in[1], u_in[0])
        for b in g.arms:
            if b == a:
                continue
            ub = np.array(ARM_DIRS[b])
            turn = wrap_angle(math.atan2(ub[1], ub[0]) - h_in)
            if abs(turn) < 1e-6:
                kind = "through"
            elif abs(abs(turn) - math.pi / 2) < 1e-6:
                kind = "left" if turn > 0 else "right"
            else:
                continue
            if kind == "through":
                for k in range(min(n_of[a], n_of[b])):
                    out.append((a, b, kind, k, k))
            else:
                near = (kind == "right") == (g.drive_side > 0)  # the turn toward the curb
                ka = n_of[a] - 1 if near else 0
                kb = n_of[b] - 1 if near else 0
                out.append((a, b, kind, ka, kb))
    return out


def _movement_ends(g: SiteGeometry, lanes: dict[str, Lane], mv: Movement) -> tuple[Lane, Lane]:
    """The inbound lane a movement leaves and the outbound lane it enters."""
    a, b, _, ka, kb = mv
    return lanes[g.lane_token(a, True, ka)], lanes[g.lane_token(b, False, kb)]


def connect_movements(g: SiteGeometry, lanes: dict[str, Lane], moves: list[Movement]) -> list[Connector]:
    """Links the lanes of every movement; adds the junction's lane connectors to `lanes`.

    Straight site: the inbound lane of one arm continues as the outbound lane of the other.
    Junctions: one lane connector per movement (a straight or turning arcline path).
    """
    if not g.has_side:
        for mv in moves:
            src, dst = _movement_ends(g, lanes, mv)
            src.outgoing.append(dst.token)
            dst.incoming.append(src.token)
        return []
    arcs = {}  # movement -> the connector's arcline path
    for mv in moves:
        a, b, kind, ka, kb = mv
        src, dst = _movement_ends(g, lanes, mv)
        p0 = np.array(src.arcline[-1]["end_pose"][:2])
        h0 = src.arcline[-1]["end_pose"][2]
        p1 = np.array(dst.arcline[0]["start_pose"][:2])
        h1 = dst.arcline[0]["start_pose"][2]
        if kind == "through":
            arcs[(a, b, ka, kb)] = straight_arc(p0, h0, float(np.linalg.norm(p1 - p0)))
        else:
            arcs[(a, b, ka, kb)] = turn_arc(p0, h0, p1, h1)
    centres = dict(zip(arcs, densify_many([[arc] for arc in arcs.values()])))
    connectors: list[Connector] = []
    for mv in moves:
        a, b, kind, ka, kb = mv
        src, dst = _movement_ends(g, lanes, mv)
        ln = _connector_lane(g, src, dst, arcs[(a, b, ka, kb)], centres[(a, b, ka, kb)], mv)
        lanes[ln.token] = ln
        src.outgoing.append(ln.token)
        dst.incoming.append(ln.token)
        connectors.append((ln.token, src.token, dst.token, kind, a + b))
    return connectors


def _connector_lane(g: SiteGeometry, src: Lane, dst: Lane, arc: dict, centre: np.ndarray, mv: Movement) -> Lane:
    """The lane connector of movement `mv` from `src` to `dst`: its arcline path `arc`, and
    its polygon, the densified `centre` ([P, 3] world poses) buffered by half a lane width."""
    a, b, _, ka, kb = mv
    w = g.lane_width
    p0 = np.array(src.arcline[-1]["end_pose"][:2])
    h0 = src.arcline[-1]["end_pose"][2]
    p1 = np.array(dst.arcline[0]["start_pose"][:2])
    h1 = dst.arcline[0]["start_pose"][2]
    line = LineString(centre[:, :2])
    poly = line.buffer(w / 2, cap_style="flat", join_style="round")
    nrm = np.array([-math.sin(h0), math.cos(h0)]) * w / 2
    nrm1 = np.array([-math.sin(h1), math.cos(h1)]) * w / 2
    left = np.array([p0 + nrm, p1 + nrm1])
    right = np.array([p0 - nrm, p1 - nrm1])
    tok = g.token(g.name, "connector", a, b, ka, kb)
    return Lane(tok, "lane_connector", [arc], poly, left, right, incoming=[src.token],
                outgoing=[dst.token], arm=f"{a}{b}", index=ka)


def site_routes(g: SiteGeometry, lanes: dict[str, Lane], moves: list[Movement],
                connectors: list[Connector]) -> list[Route]:
    """A route per movement: its lanes (inbound, connector, outbound) densified.

    Each route's ``junction_s`` is the arc-length interval (m) inside the junction box; on a
    straight site, the point nearest the site centre.
    """
    routes: list[Route] = []
    junction_world = g.frame.poly(g.junction_box)
    for mv in moves:
        a, b, kind, ka, kb = mv
        src, dst = _movement_ends(g, lanes, mv)
        seq = [src.token]
        if g.has_side:
            seq.append(next(c[0] for c in connectors if c[1] == src.token and c[2] == dst.token))
        seq.append(dst.token)
        poses = densify([arc for t in seq for arc in lanes[t].arcline])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1))])
        if g.has_side:
            inside = shapely.contains_xy(junction_world, poses[::8, 0], poses[::8, 1])
            idx = np.nonzero(inside)[0] * 8
            js = (float(s[idx[0]]), float(s[min(idx[-1], len(s) - 1)])) if len(idx) else (0.0, 0.0)
        else:
            mid = float(np.argmin(np.linalg.norm(poses[:, :2] - g.frame.o, axis=1)))
            js = (float(s[int(mid)]), float(s[int(mid)]))
        routes.append(Route(seq, poses, a, b, "straight" if not g.has_side else kind, ka, js))
    return routes
