"""The synthetic maps: sites placed on a canvas, written as nuScenes map expansion JSON.

Each of the four real map names gets its own set of sites (shapes drawn from the seed),
left-hand traffic in Singapore and right-hand traffic in Boston as in the real data. The
JSON holds every layer `NuScenesMap` reads (version 1.3): polygon, line, node,
drivable_area, road_segment, road_block, lane, ped_crossing, walkway, stop_line,
carpark_area, road_divider, lane_divider, traffic_light, lane_connector, arcline_path_3,
connectivity, canvas_edge.

Two scales (`MAP_SCALES`): "small" (the default), six sites along one arterial; "real", a
street grid of the real map's size and about its layer counts with the same six sites in it
(:mod:`.grid`).
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .layout import Site, SiteParams, build_site
from .scales import DEFAULT_MAP_SCALE, MAP_SCALES
from .tokens import make_token, token_hasher

MAP_NAMES = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")
SITE_MARGIN_M = 100.0
PRIOR_RESOLUTION_M = 0.1  # the devkit's MapMask convention for maps/<token>.png


@dataclass
class SynthMap:
    name: str
    token: str
    sites: list[Site]
    canvas: tuple[float, float]  # width (x), height (y) in metres
    scale: str = DEFAULT_MAP_SCALE
    extras: object = None  # real scale: the grid and its block car parks (real_map.RealMapExtras)

    @property
    def scene_sites(self) -> list[Site]:
        """The sites scenes take place at: every site of a small map, the six scene sites of a real one."""
        return self.sites if self.scale == "small" else self.sites[:6]


# Lanes per direction on each map's arterial, and its heading on the canvas (rad).
ARTERIAL = {"singapore-onenorth": (1, 0.35), "singapore-hollandvillage": (1, -0.6),
            "singapore-queenstown": (2, 1.1), "boston-seaport": (2, 0.25)}
# Probability that a curb allows parking, on the arterial and on side roads. Singapore's
# arterials mostly have none (parking is in car parks; Holland Village has some street
# parking), Boston Seaport's streets often have metered curb parking.
CURB_PARKING = {"singapore-onenorth": (0.15, 0.45), "singapore-hollandvillage": (0.3, 0.6),
                "singapore-queenstown": (0.1, 0.45), "boston-seaport": (0.55, 0.75)}


def site_params_for(map_name: str, rng: np.random.Generator,
                    park_rng: np.random.Generator | None = None) -> list[SiteParams]:
    """Six sites per map along one arterial: two of each kind, in a seeded order.

    Every site shares the arterial's lane count and widths, so that its lanes join the next
    site's into one connected lane network (the devkit's `get_disconnected_lanes` expects
    one network, and so do planners that follow lane successors).
    """
    ds = 1 if map_name.startswith("boston") else -1
    n_main = ARTERIAL[map_name][0]
    lane_w = float(rng.uniform(3.1, 3.7))
    park_w = float(rng.uniform(2.3, 2.8))
    walk_w = float(rng.uniform(2.5, 4.0))
    kinds = ["cross", "cross", "t_junction", "t_junction", "straight", "straight"]
    order = rng.permutation(len(kinds))
    out = []
    # Curb parking from its own stream, so that the road geometry does not depend on it.
    park_rng = park_rng or np.random.default_rng([MAP_NAMES.index(map_name), 17])
    p_main, p_side = CURB_PARKING[map_name]
    for i in order:
        kind = kinds[int(i)]
        curbs = tuple((a, side) for a in "WENS" for side in (-1, 1)
                      if park_rng.random() < (p_main if a in "WE" else p_side))
        out.append(SiteParams(kind=kind, lanes_main=n_main, lanes_side=int(rng.integers(1, 3)),
                              lane_width=lane_w, parking_width=park_w, walkway_width=walk_w,
                              drive_side=ds, carpark=bool(rng.random() < 0.6), parking_curbs=curbs))
    return out


def scene_site_params(map_name: str, seed: int) -> list[SiteParams]:
    """The six scene sites' parameters of `map_name` (the same at either map scale)."""
    rng = np.random.default_rng([seed, MAP_NAMES.index(map_name), 7919])
    return site_params_for(map_name, rng, np.random.default_rng([seed, MAP_NAMES.index(map_name), 7919, 17]))


def build_map(map_name: str, seed: int, scale: str = DEFAULT_MAP_SCALE) -> SynthMap:
    """Geometry of one synthetic map, deterministic for (map_name, seed, scale).

    Small: the sites sit end to end along one straight arterial (site half-length apart, so arm
    ends meet), rotated by the map's heading and shifted so that every coordinate is
    positive, as on the real nuScenes canvases. Real: :func:`.real_map.build_real_map`.
    """
    if scale not in MAP_SCALES:
        raise ValueError(f"unknown map scale {scale!r}; expected one of {', '.join(MAP_SCALES)}")
    if scale == "real":
        from .real_map import build_real_map

        plan, sites, extras = build_real_map(map_name, seed, scene_site_params(map_name, seed))
        return SynthMap(map_name, make_token(seed, "map-record", map_name), sites, plan.canvas, scale, extras)
    params = scene_site_params(map_name, seed)
    heading = ARTERIAL[map_name][1]
    u = np.array([math.cos(heading), math.sin(heading)])
    spacing = 2 * params[0].half_length
    centres = [i * spacing * u for i in range(len(params))]
    reach = params[0].half_length + 60.0  # side arms, walkways and car parks around a centre
    lo = np.min(centres, axis=0) - reach - SITE_MARGIN_M
    hi = np.max(centres, axis=0) + reach + SITE_MARGIN_M
    sites = []
    for i, p in enumerate(params):
        c = centres[i] - lo
        name = f"{map_name}/site{i}"

        def token(*parts):
            return make_token(seed, "map", map_name, *parts)

        sites.append(build_site(name, p, (float(c[0]), float(c[1]), heading), token))
    _join_arterial(sites)
    canvas = (float(round(hi[0] - lo[0])), float(round(hi[1] - lo[1])))
    return SynthMap(map_name, make_token(seed, "map-record", map_name), sites, canvas)


def _join_arterial(sites: list[Site]) -> None:
    """Links each site's E-arm lanes to the next site's W-arm lanes (both directions)."""
    def find(site, arm, inbound, k):
        for ln in site.lanes.values():
            if ln.layer == "lane" and ln.arm == arm and ln.inbound == inbound and ln.index == k:
                return ln
        raise KeyError((site.name, arm, inbound, k))

    for a, b in zip(sites[:-1], sites[1:]):
        for k in range(a.params.lanes_main):
            for src, dst in ((find(a, "E", False, k), find(b, "W", True, k)),
                             (find(b, "W", False, k), find(a, "E", True, k))):
                src.outgoing.append(dst.token)
                dst.incoming.append(src.token)


class _Writer:
    def __init__(self, seed: int, map_name: str):
        self.seed = seed
        self.map_name = map_name
        self.nodes: list[dict] = []
        self.polygons: list[dict] = []
        self.lines: list[dict] = []
        self.n = 0
        self._prefix: dict[str, object] = {}

    def _tok(self, kind: str) -> str:
        """`make_token(seed, "geom", map_name, kind, n)`, hashing the common prefix once per kind."""
        self.n += 1
        h = self._prefix.get(kind)
        if h is None:
            h = self._prefix[kind] = token_hasher(self.seed, "geom", self.map_name, kind)
        h = h.copy()
        h.update(str(self.n).encode())
        return h.hexdigest()

    def node(self, xy) -> str:
        t = self._tok("node")
        self.nodes.append({"token": t, "x": round(float(xy[0]), 4), "y": round(float(xy[1]), 4)})
        return t

    def ring(self, coords) -> list[str]:
        pts = np.asarray(coords)[:-1]  # shapely closes rings; nuScenes rings are open
        return [self.node(p) for p in pts]

    def polygon(self, geom) -> str:
        t = self._tok("polygon")
        self.polygons.append({"token": t, "exterior_node_tokens": self.ring(geom.exterior.coords),
                              "holes": [{"node_tokens": self.ring(h.coords)} for h in geom.interiors]})
        return t

    def line(self, coords) -> tuple[str, list[str]]:
        t = self._tok("line")
        nodes = [self.node(p) for p in np.asarray(coords)]
        self.lines.append({"token": t, "node_tokens": nodes})
        return t, nodes


def _write_records(W: _Writer, layers: dict, arcline: dict, connectivity: dict, P: dict, Ls: dict) -> None:
    """Appends one set of layer records (a site's, or a whole real-scale map's) to the JSON layers."""
    for rec in P["drivable_area"]:
        geoms = rec["geom"] if isinstance(rec["geom"], list) else [rec["geom"]]
        layers["drivable_area"].append({"token": rec["token"], "polygon_tokens": [W.polygon(g) for g in geoms]})
    for rec in P["road_segment"]:
        layers["road_segment"].append({"token": rec["token"], "polygon_token": W.polygon(rec["geom"]),
                                       "is_intersection": rec["is_intersection"],
                                       "drivable_area_token": rec["drivable_area_token"]})
    for rec in P["road_block"]:
        e0, _ = W.line(np.asarray(rec["geom"].exterior.coords)[0:2])
        e1, _ = W.line(np.asarray(rec["geom"].exterior.coords)[2:4])
        layers["road_block"].append({"token": rec["token"], "polygon_token": W.polygon(rec["geom"]),
                                     "from_edge_line_token": e0, "to_edge_line_token": e1,
                                     "road_segment_token": rec["road_segment_token"]})
    for layer in ("lane", "lane_connector"):
        for rec in P[layer]:
            ln = rec["lane"]
            out = {"token": ln.token, "polygon_token": W.polygon(ln.polygon)}
            if layer == "lane":
                e0, _ = W.line(np.array([ln.left_edge[0], ln.right_edge[0]]))
                e1, _ = W.line(np.array([ln.left_edge[1], ln.right_edge[1]]))
                out.update({
                    "lane_type": "CAR", "from_edge_line_token": e0, "to_edge_line_token": e1,
                    "left_lane_divider_segments": [{"node_token": W.node(p), "segment_type": "DOUBLE_DASHED_WHITE"}
                                                   for p in ln.left_edge],
                    "right_lane_divider_segments": [{"node_token": W.node(p), "segment_type": "NIL"}
                                                    for p in ln.right_edge],
                })
            layers[layer].append(out)
            arcline[ln.token] = ln.arcline
            connectivity[ln.token] = {"incoming": list(ln.incoming), "outgoing": list(ln.outgoing)}
    for rec in P["ped_crossing"]:
        layers["ped_crossing"].append({"token": rec["token"], "polygon_token": W.polygon(rec["geom"]),
                                       "road_segment_token": rec["road_segment_token"]})
    for rec in P["walkway"]:
        layers["walkway"].append({"token": rec["token"], "polygon_token": W.polygon(rec["geom"])})
    for rec in P["stop_line"]:
        layers["stop_line"].append({"token": rec["token"], "polygon_token": W.polygon(rec["geom"]),
                                    "stop_line_type": rec["stop_line_type"],
                                    "ped_crossing_tokens": rec["ped_crossing_tokens"],
                                    "traffic_light_tokens": rec["traffic_light_tokens"],
                                    "road_block_token": rec["road_block_token"]})
    for rec in P["carpark_area"]:
        layers["carpark_area"].append({"token": rec["token"], "polygon_token": W.polygon(rec["geom"]),
                                       "orientation": rec["orientation"],
                                       "road_block_token": rec["road_block_token"]})
    for rec in Ls["road_divider"]:
        lt, _ = W.line(rec["geom"].coords)
        layers["road_divider"].append({"token": rec["token"], "line_token": lt,
                                       "road_segment_token": rec["road_segment_token"]})
    for rec in Ls["lane_divider"]:
        lt, nodes = W.line(rec["geom"].coords)
        layers["lane_divider"].append({"token": rec["token"], "line_token": lt,
                                       "lane_divider_segments": [{"node_token": n, "segment_type":
                                                                  rec["segment_type"]} for n in nodes]})
    for rec in Ls["traffic_light"]:
        lt, nodes = W.line(rec["geom"].coords)
        c = np.asarray(rec["geom"].coords)
        layers["traffic_light"].append({
            "token": rec["token"], "line_token": lt, "traffic_light_type": rec["traffic_light_type"],
            "from_road_block_token": rec["from_road_block_token"],
            "items": [{"color": "RED", "shape": "CIRCLE", "rel_pos": {"tx": 0.0, "ty": 0.0, "tz": 0.6,
                                                                      "rx": 0.0, "ry": 0.0, "rz": 0.0},
                       "to_road_block_tokens": []}],
            "pose": {"tx": float(c[0, 0]), "ty": float(c[0, 1]), "tz": 2.5, "rx": 0.0, "ry": 0.0, "rz": 0.0},
        })


def map_json(m: SynthMap, seed: int) -> dict:
    """The map expansion JSON object of a synthetic map."""
    W = _Writer(seed, m.name)
    layers = {k: [] for k in ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway",
                              "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
                              "lane_connector")}
    arcline: dict[str, list[dict]] = {}
    connectivity: dict[str, dict] = {}
    if m.scale == "small":
        for site in m.sites:
            _write_records(W, layers, arcline, connectivity, site.polygons, site.lines)
    else:
        from .real_map import real_map_records

        _write_records(W, layers, arcline, connectivity, *real_map_records(m))
    obj = {"version": "1.3", "canvas_edge": [float(m.canvas[0]), float(m.canvas[1])],
           "polygon": W.polygons, "line": W.lines, "node": W.nodes}
    obj.update(layers)
    obj["arcline_path_3"] = arcline
    obj["connectivity"] = connectivity
    return obj


def write_prior(m: SynthMap, path: str | Path) -> None:
    """Writes the map's semantic prior PNG (see :func:`render_prior`).

    A real-scale canvas at 0.1 m is up to ~1.2 gigapixels, so it is drawn and compressed in
    strips of rows (holes of the drivable area cleared) instead of as one image in memory.
    """
    if m.scale == "small":
        cv2.imwrite(str(path), render_prior(m), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        return
    from .real_map import real_map_records

    res = PRIOR_RESOLUTION_M
    H, W = int(round(m.canvas[1] / res)), int(round(m.canvas[0] / res))
    rings = []
    for rec in real_map_records(m)[0]["drivable_area"]:
        for poly in rec["geom"]:
            for ring in (poly.exterior, *poly.interiors):
                xy = np.asarray(ring.coords)
                rings.append(np.stack([xy[:, 0] / res, H - xy[:, 1] / res], axis=1))
    comp = zlib.compressobj(1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    strip = 1024
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", W, H, 8, 0, 0, 0, 0)))
        for r0 in range(0, H, strip):
            h = min(strip, H - r0)
            img = np.zeros((h, W), np.uint8)
            # One call with every ring: cv2 fills them even-odd, so the holes stay empty.
            cv2.fillPoly(img, [np.round(p - [0, r0]).astype(np.int32) for p in rings], 255)
            rows = np.concatenate([np.zeros((h, 1), np.uint8), img], axis=1)  # filter byte 0 per row
            f.write(chunk(b"IDAT", comp.compress(rows.tobytes())))
        f.write(chunk(b"IDAT", comp.flush()) + chunk(b"IEND", b""))


def render_prior(m: SynthMap) -> np.ndarray:
    """The map's semantic prior PNG content (255 = drivable) at 0.1 m, row 0 at the top (max y)."""
    res = PRIOR_RESOLUTION_M
    H, W = int(round(m.canvas[1] / res)), int(round(m.canvas[0] / res))
    img = np.zeros((H, W), np.uint8)
    for site in m.sites:
        for rec in site.polygons["drivable_area"]:
            ext = np.asarray(rec["geom"].exterior.coords)
            px = np.stack([ext[:, 0] / res, H - ext[:, 1] / res], axis=1)
            cv2.fillPoly(img, [np.round(px).astype(np.int32)], 255)
    return img
