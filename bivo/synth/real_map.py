"""A real-scale map built from its street-grid plan (:mod:`.grid`), and its map-layer records.

:func:`build_real_map` builds every junction's site, joins the lanes that meet across each
street piece and draws the car parks behind the blocks' walkways (:class:`RealMapExtras`);
:func:`real_scene_sites` builds only the six scene sites. In the map expansion JSON
(:func:`real_map_records`) the two halves of a street between two junctions are one road
segment, two road blocks (one per direction) and one lane per lane and direction, as in
nuScenes; walkways are united around each block and the drivable area is one record.
World frame, metres and radians. Everything is deterministic for (map name, seed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from .arclines import straight_arc
from .grid import P_CARPARK, GridPlan, grid_plan
from .layout import Lane, Site, SiteParams


@dataclass
class RealMapExtras:
    """What a real-scale map holds beyond its sites: the grid and the block car parks."""

    plan: GridPlan
    carparks: list[dict]  # {"token", "geom", "orientation", "driveway"}
    records: tuple | None = None  # real_map_records(), once computed


def find_lane(site: Site, arm: str, inbound: bool, k: int) -> Lane:
    """The lane of `site` on local `arm`, direction and index `k` (0 = innermost)."""
    for ln in site.lanes.values():
        if ln.layer == "lane" and ln.arm == arm and ln.inbound == inbound and ln.index == k:
            return ln
    raise KeyError((site.name, arm, inbound, k))


def join_lanes(plan: GridPlan, sites: list[Site]) -> None:
    """Links the lanes of the two arms that meet across every street piece (both directions)."""
    for ia, aa, ib, ab in plan.joins:
        A, B = sites[ia], sites[ib]
        n = A.params.lanes_main if aa in "WE" else A.params.lanes_side
        for k in range(n):
            for src, dst in ((find_lane(A, aa, False, k), find_lane(B, ab, True, k)),
                             (find_lane(B, ab, False, k), find_lane(A, aa, True, k))):
                gap = np.hypot(*(np.array(src.arcline[-1]["end_pose"][:2]) - dst.arcline[0]["start_pose"][:2]))
                assert gap < 1e-6, (A.name, aa, B.name, ab, k, gap)
                src.outgoing.append(dst.token)
                dst.incoming.append(src.token)


def _block_carparks(plan: GridPlan, sites: list[Site]) -> list[dict]:
    """Car parks behind the walkways of the blocks, each with a driveway to its street."""
    from .mapjson import MAP_NAMES

    rng = np.random.default_rng([plan.seed, MAP_NAMES.index(plan.map_name), 7919, 2718, 5])
    base = plan.nodes[0].params
    c, s = math.cos(plan.yaw), math.sin(plan.yaw)
    rot = np.array([[c, -s], [s, c]])

    def world(poly_xy) -> Polygon:
        return Polygon(np.asarray(poly_xy) @ rot.T + plan.origin)

    taken = [rec["geom"].buffer(1.0) for st in sites for rec in st.polygons["carpark_area"]]
    row_lanes = {}
    col_lanes = {}
    for nd in plan.nodes:
        p = nd.params
        h, v = (p.lanes_main, p.lanes_side) if nd.quarter_turns % 2 == 0 else (p.lanes_side, p.lanes_main)
        row_lanes[nd.row] = h
        col_lanes[nd.col] = v
    out = []
    cols, rows = plan.cols, plan.rows
    for j in range(len(rows) - 1):
        for i in range(len(cols) - 1):
            x0, x1, y0, y1 = cols[i], cols[i + 1], rows[j], rows[j + 1]
            # Sides of the block: (street piece, along-axis range, the street's line, inward sign, axis).
            sides = [(((i, j), (i + 1, j)), (x0, x1), y0, +1, 0, row_lanes[j]),
                     (((i, j + 1), (i + 1, j + 1)), (x0, x1), y1, -1, 0, row_lanes[j + 1]),
                     (((i, j), (i, j + 1)), (y0, y1), x0, +1, 1, col_lanes[i]),
                     (((i + 1, j), (i + 1, j + 1)), (y0, y1), x1, -1, 1, col_lanes[i + 1])]
            for piece, (a0, a1), line, inward, axis, lanes in sides:
                draw = rng.random()
                depth = float(rng.uniform(16.0, 24.0))
                if piece not in plan.edges or draw >= P_CARPARK:
                    continue
                half = lanes * base.lane_width + base.parking_width
                near = half + base.walkway_width
                L = min(0.45 * (a1 - a0), 50.0)
                m = 0.5 * (a0 + a1)
                q0, q1 = sorted([line + inward * near, line + inward * (near + depth)])
                d0, d1 = sorted([line + inward * (half - 0.5), line + inward * near])  # into the road
                if axis == 0:
                    lot = [(m - L / 2, q0), (m + L / 2, q0), (m + L / 2, q1), (m - L / 2, q1)]
                    drive = [(m - 3.0, d0), (m + 3.0, d0), (m + 3.0, d1), (m - 3.0, d1)]
                    facing = plan.yaw + (math.pi / 2 if inward > 0 else -math.pi / 2)
                else:
                    lot = [(q0, m - L / 2), (q1, m - L / 2), (q1, m + L / 2), (q0, m + L / 2)]
                    drive = [(d0, m - 3.0), (d1, m - 3.0), (d1, m + 3.0), (d0, m + 3.0)]
                    facing = plan.yaw + (0.0 if inward > 0 else math.pi)
                geom = world(lot)
                if taken and shapely.intersects(geom, np.asarray(taken, dtype=object)).any():
                    continue
                taken.append(geom.buffer(1.0))
                tok = plan.token("block_carpark", i, j, piece, axis)
                out.append({"token": tok, "geom": geom, "driveway": world(drive),
                            "orientation": float((facing + math.pi) % (2 * math.pi) - math.pi)})
    return out


def build_real_map(map_name: str, seed: int, scene_params: list[SiteParams]):
    """Every site of the grid (scene sites first), their lanes joined, and the block car parks."""
    plan = grid_plan(map_name, seed, scene_params)
    sites = [plan.build_site(nd) for nd in plan.nodes]
    join_lanes(plan, sites)
    return plan, sites, RealMapExtras(plan, _block_carparks(plan, sites))


@lru_cache(maxsize=8)
def real_scene_sites(map_name: str, seed: int) -> tuple[Site, ...]:
    """Only the six scene sites of a real-scale map (cheap: the grid's plan, six sites built)."""
    from .mapjson import scene_site_params

    plan = grid_plan(map_name, seed, scene_site_params(map_name, seed))
    return tuple(plan.build_site(nd) for nd in plan.nodes if nd.scene)


def _union_parts(geoms, grid: float = 1e-3) -> list[Polygon]:
    """Polygons of the union of `geoms`, snapped to a `grid` (m) so that touching pieces merge,
    in a fixed order (by centroid)."""
    u = shapely.union_all(shapely.set_precision(np.asarray(geoms, dtype=object), grid))
    parts = [u] if u.geom_type == "Polygon" else [g for g in u.geoms if g.geom_type == "Polygon"]
    return sorted((p for p in parts if p.area >= 1.0),
                  key=lambda g: (round(g.centroid.x, 3), round(g.centroid.y, 3)))


def _rect_union(a: Polygon, b: Polygon) -> Polygon:
    """Two rectangles that share a side (the halves of a street piece) as one rectangle."""
    return shapely.oriented_envelope(shapely.union(a, b))


def real_map_records(m) -> tuple[dict[str, list[dict]], dict[str, list[dict]]]:
    """The map's layers as records (as `Site.polygons` / `Site.lines`), street halves merged.

    Computed once per map (kept in `m.extras`): the JSON and the prior PNG both use them.
    """
    if m.extras.records is None:
        m.extras.records = _merged_records(m)
    return m.extras.records


@dataclass
class _StreetMerge:
    """The two halves of every street piece (one per junction site) merged into one.

    ``by_token``: copies of every road_segment and road_block record, the kept half's geometry
    the whole piece's; ``merged_lanes``: the kept half's lanes, running the whole piece;
    ``remap``: the dropped half's token -> the kept half's; ``dropped``: the dropped halves.
    """

    by_token: dict[str, dict]
    lanes: dict[str, Lane]  # every site's lanes and lane connectors, by token
    merged_lanes: dict[str, Lane] = field(default_factory=dict)
    remap: dict[str, str] = field(default_factory=dict)
    dropped: set[str] = field(default_factory=set)

    def rm(self, t: str) -> str:
        """The token that stands for `t` in the merged records."""
        return self.remap.get(t, t)

    def drop(self, gone: str, kept: str) -> None:
        """Record `gone` as merged into `kept`."""
        self.remap[gone] = kept
        self.dropped.add(gone)


def _merged_lane(up: Lane, down: Lane) -> Lane:
    """One lane along a whole street piece: `up`, the half it starts on, then `down`."""
    u0 = up.arcline[0]
    length = up.arcline[0]["segment_length"][1] + down.arcline[0]["segment_length"][1]
    arc = straight_arc(np.array(u0["start_pose"][:2]), u0["start_pose"][2], length)
    left = np.array([up.left_edge[0], down.left_edge[1]])
    right = np.array([up.right_edge[0], down.right_edge[1]])
    poly = Polygon([left[0], left[1], right[1], right[0]])
    return Lane(up.token, "lane", [arc], poly, left, right, incoming=list(up.incoming),
                outgoing=[t for t in down.outgoing if t != up.token], arm=up.arm, inbound=up.inbound,
                index=up.index)


def _merge_street_halves(plan: GridPlan, sites: list[Site]) -> _StreetMerge:
    """Merges, across every street piece, site A's road segment, road blocks and lanes with
    site B's: A's segment and blocks are kept, and each lane is kept where it starts."""
    tok = plan.token
    by_token: dict[str, dict] = {}
    for st in sites:
        for layer in ("road_segment", "road_block"):
            for rec in st.polygons[layer]:
                by_token[rec["token"]] = dict(rec)
    merge = _StreetMerge(by_token, {t: ln for st in sites for t, ln in st.lanes.items()})
    for ia, aa, ib, ab in plan.joins:
        A, B = sites[ia], sites[ib]
        sa, sb = tok(A.name, "road_segment", aa), tok(B.name, "road_segment", ab)
        by_token[sa]["geom"] = _rect_union(by_token[sa]["geom"], by_token[sb]["geom"])
        merge.drop(sb, sa)
        for ina in (True, False):
            ba, bb = tok(A.name, "road_block", aa, ina), tok(B.name, "road_block", ab, not ina)
            by_token[ba]["geom"] = _rect_union(by_token[ba]["geom"], by_token[bb]["geom"])
            merge.drop(bb, ba)
        n = A.params.lanes_main if aa in "WE" else A.params.lanes_side
        for k in range(n):
            for up, down in ((find_lane(A, aa, False, k), find_lane(B, ab, True, k)),
                             (find_lane(B, ab, False, k), find_lane(A, aa, True, k))):
                merge.merged_lanes[up.token] = _merged_lane(up, down)
                merge.drop(down.token, up.token)
    return merge


def _road_records(m, merge: _StreetMerge, polygons: dict[str, list[dict]]) -> None:
    """The drivable area (one record: every site's road and the car parks' driveways, united),
    and the kept road segments and road blocks."""
    sites: list[Site] = m.sites
    da_token = m.extras.plan.token("drivable_area")
    roads = [rec["geom"] for st in sites for rec in st.polygons["drivable_area"]]
    roads += [cp["driveway"] for cp in m.extras.carparks]
    polygons["drivable_area"].append({"token": da_token, "geom": _union_parts(roads)})
    for st in sites:
        for rec in st.polygons["road_segment"]:
            if rec["token"] in merge.dropped:
                continue
            polygons["road_segment"].append({**merge.by_token[rec["token"]], "drivable_area_token": da_token})
    for st in sites:
        for rec in st.polygons["road_block"]:
            if rec["token"] in merge.dropped:
                continue
            r = merge.by_token[rec["token"]]
            polygons["road_block"].append({**r, "road_segment_token": merge.rm(r["road_segment_token"])})


def _lane_records(sites: list[Site], merge: _StreetMerge, polygons: dict[str, list[dict]]) -> None:
    """The kept lanes (merged along their street piece) and the lane connectors, their
    connectivity remapped to the kept tokens."""
    rm = merge.rm
    for st in sites:
        for layer in ("lane", "lane_connector"):
            for rec in st.polygons[layer]:
                t = rec["token"]
                if t in merge.dropped:
                    continue
                ln = merge.merged_lanes.get(t, merge.lanes[t])
                ln = replace(ln, incoming=[rm(x) for x in ln.incoming if rm(x) != t],
                             outgoing=[rm(x) for x in ln.outgoing if rm(x) != t])
                polygons[layer].append({"token": t, "geom": ln.polygon, "lane": ln})


def _crossing_walkway_carpark_records(m, merge: _StreetMerge, polygons: dict[str, list[dict]]) -> None:
    """Ped crossings, walkways (united around each block), stop lines, and car parks: the sites'
    and the blocks' (each on the road block nearest its driveway)."""
    sites: list[Site] = m.sites
    rm = merge.rm
    for st in sites:
        for rec in st.polygons["ped_crossing"]:
            polygons["ped_crossing"].append({**rec, "road_segment_token": rm(rec["road_segment_token"])})
    walks = [rec["geom"] for st in sites for rec in st.polygons["walkway"]]
    for i, g in enumerate(_union_parts(walks)):
        polygons["walkway"].append({"token": m.extras.plan.token("walkway", i), "geom": g})
    for st in sites:
        for rec in st.polygons["stop_line"]:
            polygons["stop_line"].append({**rec, "road_block_token": rm(rec["road_block_token"])})
    for st in sites:
        for rec in st.polygons["carpark_area"]:
            polygons["carpark_area"].append({**rec, "road_block_token": rm(rec["road_block_token"])})
    if m.extras.carparks:
        blocks = polygons["road_block"]
        tree = shapely.STRtree([b["geom"] for b in blocks])
        for cp in m.extras.carparks:
            near = int(tree.query_nearest(cp["driveway"])[0])
            polygons["carpark_area"].append({"token": cp["token"], "geom": cp["geom"],
                                             "orientation": cp["orientation"],
                                             "road_block_token": blocks[near]["token"]})


def _line_records(sites: list[Site], merge: _StreetMerge) -> dict[str, list[dict]]:
    """Road and lane dividers, the two halves of a street piece's divider (which end at the same
    point) joined into one line; and the traffic lights."""
    lines: dict[str, list[dict]] = {k: [] for k in ("road_divider", "lane_divider", "traffic_light")}
    ends: dict[tuple, list[tuple[int, str, dict]]] = {}
    for si, st in enumerate(sites):
        for layer in ("road_divider", "lane_divider"):
            for rec in st.lines[layer]:
                end = np.asarray(rec["geom"].coords)[-1]
                ends.setdefault((round(float(end[0]), 2), round(float(end[1]), 2)), []).append((si, layer, rec))
    partner: dict[str, dict] = {}
    skip: set[str] = set()
    for group in ends.values():
        if len(group) == 2 and group[0][0] != group[1][0]:
            (_, la, ra), (_, lb, rb) = group
            assert la == lb, (la, lb)
            first, second = (ra, rb) if ra["token"] < rb["token"] else (rb, ra)
            geom = LineString([np.asarray(first["geom"].coords)[0], np.asarray(second["geom"].coords)[0]])
            partner[first["token"]] = {**first, "geom": geom}
            skip.add(second["token"])
    for st in sites:
        for layer in ("road_divider", "lane_divider"):
            for rec in st.lines[layer]:
                if rec["token"] in skip:
                    continue
                r = partner.get(rec["token"], rec)
                if layer == "road_divider":
                    r = {**r, "road_segment_token": merge.rm(r["road_segment_token"])}
                lines[layer].append(r)
        for rec in st.lines["traffic_light"]:
            lines["traffic_light"].append({**rec, "from_road_block_token": merge.rm(rec["from_road_block_token"])})
    return lines


def _merged_records(m) -> tuple[dict[str, list[dict]], dict[str, list[dict]]]:
    """Every layer of the real-scale map `m` (a `mapjson.SynthMap`), street halves merged."""
    merge = _merge_street_halves(m.extras.plan, m.sites)
    polygons: dict[str, list[dict]] = {k: [] for k in ("drivable_area", "road_segment", "road_block", "lane",
                                                       "ped_crossing", "walkway", "stop_line", "carpark_area",
                                                       "lane_connector")}
    _road_records(m, merge, polygons)
    _lane_records(m.sites, merge, polygons)
    _crossing_walkway_carpark_records(m, merge, polygons)
    return polygons, _line_records(m.sites, merge)
