"""Real-scale synthetic maps (`bivo synth --map-scale real`): a street grid the size of a real map.

The small maps (:func:`.mapjson.build_map`) are one arterial with six sites. A real-scale map
covers the canvas of the real nuScenes map of the same name (boston-seaport 2979.5 x 2118.1 m,
singapore-queenstown 3228.6 x 3687.1 m, ...) with a street grid, turned by a small angle:

- Streets run along grid rows and columns, junction to junction about ``BLOCK_M`` apart
  (per map, jittered), with one or two lanes per direction, and dead-end arms (``STUB_M``) where they
  leave the grid. Some street pieces are left out at random, so the grid has four-way
  intersections, T-junctions and straight pieces: the site types of the small maps. Each
  junction is one :class:`~.layout.Site`, built by :func:`~.layout.build_site` with per-arm
  lengths (arms meet halfway between junctions), so every junction has its lane connectors
  (through, far-side and near-side turns) and the lanes of neighbouring junctions join.
- The six scene sites are the small maps' six (same parameters from the same seed: two of each
  kind, 150 m arms) on two rows and three columns of the grid, 300 m apart; scenes take place
  there exactly as on the small maps (the simulator works on the local site).
- Stop lines, marked crossings, traffic lights, centre-line road dividers and car parks along
  the blocks are drawn at rates tuned so that boston-seaport's layer counts come out near the
  real ones (the devkit's ``test_layer_stats``, :data:`REAL_LAYER_COUNTS`). The other three
  maps use the same rates with a street density chosen so that their lane counts come out near
  their real ones; their other layers follow boston's proportions, not their own (the real
  Singapore maps have e.g. hundreds of drivable-area records and almost no car parks).

This module holds the plan (:func:`grid_plan`: where the junctions are, how each is built and
which arms meet); :mod:`.real_map` builds the sites from it and merges their map-layer records.
Everything is deterministic for (map name, seed).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from .layout import ArmSpec, Site, SiteParams, build_site
from .tokens import make_token

#: The devkit's map sizes [width, height] (m), from the `NuScenesMap` docstring.
REAL_CANVAS = {"singapore-onenorth": (1585.6, 2025.0), "singapore-hollandvillage": (2808.3, 2922.9),
               "singapore-queenstown": (3228.6, 3687.1), "boston-seaport": (2979.5, 2118.1)}
#: Layer counts of the real maps (nuscenes-devkit map_expansion/tests/test_all_maps.py,
#: test_layer_stats), in the order of `NuScenesMap.non_geometric_layers`.
REAL_LAYER_COUNTS = {
    name: dict(zip(("drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway",
                    "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light"), counts))
    for name, counts in {
        "singapore-onenorth": (1, 783, 645, 936, 120, 838, 451, 39, 152, 357, 127),
        "singapore-hollandvillage": (426, 167, 387, 601, 28, 498, 300, 0, 107, 220, 119),
        "singapore-queenstown": (219, 260, 676, 910, 75, 457, 437, 40, 172, 257, 81),
        "boston-seaport": (2, 928, 969, 1215, 340, 301, 775, 275, 377, 671, 307),
    }.items()
}
#: Heading of the grid's rows on the canvas (rad).
GRID_YAW = {"singapore-onenorth": 0.12, "singapore-hollandvillage": -0.08, "singapore-queenstown": 0.1,
            "boston-seaport": 0.06}

#: Mean distance between neighbouring junctions (m), per map: boston-seaport's tuned to its real
#: layer counts, the others' so that their lane counts come out near their real ones.
BLOCK_M = {"singapore-onenorth": 58.0, "singapore-hollandvillage": 170.0, "singapore-queenstown": 166.0,
           "boston-seaport": 97.0}
SPACING_JITTER = (0.8, 1.25)  # each spacing is BLOCK_M times a uniform draw in this range
SCENE_ARM_M = 150.0  # arm length of the scene sites (SiteParams.half_length of the small maps)
MIN_ARM_M = 22.0  # room for a junction's crossing, stop line and the start of its dividers
STUB_M = 60.0  # dead-end arms where the streets leave the grid
OUTER_M = 20.0  # beyond a stub's end: its road half-width and walkway, with room to spare
CANVAS_MARGIN_M = 30.0  # between the geometry and the canvas edge
P_TWO_LANES = 0.08  # a street with two lanes per direction (else one)
P_MEDIAN = 0.6  # a one-lane street whose centre line is a road divider (else a lane divider)
P_CURB_LINES = 0.31  # a street with lane dividers along its parking strips
P_REMOVE = 0.1  # a street piece left out (where the junctions at its ends stay valid)
P_STOP = 0.78  # a junction arm with a stop line
P_CROSSING = 0.33  # a junction arm with a marked crossing (and its stop line)
P_SIGNALS = 0.5  # a four-way intersection with traffic lights (else all-way stop signs)
P_CARPARK = 0.34  # a block side with a car park behind its walkway

_DIRS = {"W": (-1, 0), "E": (1, 0), "N": (0, 1), "S": (0, -1)}
_OPPOSITE = {"W": "E", "E": "W", "N": "S", "S": "N"}
_STEM_ROTATION = {"S": 0, "E": 1, "N": 2, "W": 3}  # T-junction: missing world arm -> quarter turns


def _rotate_dir(d: str, k: int) -> str:
    """World direction of local arm `d` on a site turned by k quarter turns counter-clockwise."""
    x, y = _DIRS[d]
    for _ in range(k % 4):
        x, y = -y, x
    return next(n for n, v in _DIRS.items() if v == (x, y))


@dataclass
class GridNode:
    """One junction of the grid (a site): where it is and how it is built."""

    index: int
    col: int
    row: int
    xy: tuple[float, float]  # grid frame (m)
    params: SiteParams
    quarter_turns: int  # the site frame is the grid frame turned by this many quarter turns
    scene: bool


@dataclass
class GridPlan:
    """The street grid of one real-scale map, before any geometry is built."""

    map_name: str
    seed: int
    canvas: tuple[float, float]
    yaw: float
    origin: np.ndarray  # world xy of the grid frame's origin
    nodes: list[GridNode]  # scene sites first (in the order of the small map's sites)
    joins: list[tuple[int, str, int, str]]  # (node a, local arm of a, node b, local arm of b) per street piece
    cols: np.ndarray
    rows: np.ndarray
    edges: set  # street pieces ((col, row), (col, row)), grid-aligned neighbours

    def pose(self, node: GridNode) -> tuple[float, float, float]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        x, y = node.xy
        wx = self.origin[0] + c * x - s * y
        wy = self.origin[1] + s * x + c * y
        return float(wx), float(wy), float(self.yaw + node.quarter_turns * math.pi / 2)

    def token(self, *parts) -> str:
        return make_token(self.seed, "map", self.map_name, *parts)

    def build_site(self, node: GridNode) -> Site:
        return build_site(f"{self.map_name}/site{node.index}", node.params, self.pose(node), self.token,
                          for_scenes=node.scene)


def _lines(span: float, fixed: list[float], block: float, rng: np.random.Generator) -> tuple[np.ndarray, list[int]]:
    """Grid lines in [0, span], about `block` apart, around the scene lines `fixed` (offsets from the first).

    The regular lines next to the scene lines are a scene arm plus half a spacing away from it, so
    that the junctions there keep arms of regular length. Returns the sorted positions and the
    indices of the fixed lines among them.
    """
    lo_gap = SCENE_ARM_M + 0.5 * block * SPACING_JITTER[1]
    free = span - fixed[-1] - 2 * lo_gap
    if free < 0:
        raise ValueError(f"a grid of {span:.0f} m cannot hold the scene sites")
    start = lo_gap + float(rng.uniform(0.25, 0.75)) * free
    scene = [start + f for f in fixed]

    def gap() -> float:
        return SCENE_ARM_M + 0.5 * block * float(rng.uniform(*SPACING_JITTER))

    before, after = [scene[0] - gap()], [scene[-1] + gap()]
    while True:
        x = before[-1] - block * float(rng.uniform(*SPACING_JITTER))
        if x < 0:
            break
        before.append(x)
    while True:
        x = after[-1] + block * float(rng.uniform(*SPACING_JITTER))
        if x > span:
            break
        after.append(x)
    pos = np.array(sorted(before) + scene + after)
    return pos, [len(before) + i for i in range(len(scene))]


def _grid_span(canvas: tuple[float, float], yaw: float) -> tuple[float, float]:
    """Grid-frame width and height whose rectangle, turned by `yaw`, fills the canvas less its margins."""
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    W, H = canvas[0] - 2 * CANVAS_MARGIN_M, canvas[1] - 2 * CANVAS_MARGIN_M
    det = c * c - s * s
    gw, gh = (W * c - H * s) / det, (H * c - W * s) / det
    pad = 2 * (STUB_M + OUTER_M)
    return gw - pad, gh - pad


def _valid(arms: set[str]) -> bool:
    """Arm sets a site type has: three or four arms, or two opposite ones (a straight road)."""
    return len(arms) >= 3 or arms in ({"W", "E"}, {"N", "S"})


def _connected(edges: set, nodes: list) -> bool:
    adj: dict = {n: [] for n in nodes}
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen, todo = {nodes[0]}, deque([nodes[0]])
    while todo:
        for m in adj[todo.popleft()]:
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return len(seen) == len(nodes)


#: Grid junction (column, row): the index of each street-grid line crossing.
Node = tuple[int, int]
#: A street piece between grid neighbours (west or south node first), or a stub (node, world arm).
Piece = tuple


def _arms_of(n: Node, edges: set, stubs: set) -> set[str]:
    """World arms of junction `n`: its street pieces to neighbours and its stubs."""
    out = {d for (m, d) in stubs if m == n}
    for a, b in edges:
        if a == n:
            out.add("E" if b[0] > a[0] else "N")
        elif b == n:
            out.add("W" if b[0] > a[0] else "S")
    return out


@dataclass
class _StreetGrid:
    """The street grid while it is planned (grid frame, metres): lines, scene sites, pieces, draws.

    ``scene_at``: (col, row) -> (scene parameter index, world arms, quarter turns) of the scene
    sites; ``columns``: the scene parameter indices (top, bottom) of each scene column;
    ``arm_sets``: each junction's world arms; ``row_lanes`` / ``col_lanes``: lanes per
    direction along each row and column; ``median`` / ``curb``: per piece, a road divider for the
    centre line and lane dividers along the parking strips.
    """

    cols: np.ndarray  # x of the grid's columns (m)
    rows: np.ndarray  # y of the grid's rows (m)
    scene_cols: list[int]
    scene_rows: list[int]
    columns: list[list[int]]
    scene_at: dict[Node, tuple[int, set[str], int]]
    edges: set
    stubs: set
    arm_sets: dict[Node, set[str]] = field(default_factory=dict)
    row_lanes: list[int] = field(default_factory=list)
    col_lanes: list[int] = field(default_factory=list)
    median: dict[Piece, bool] = field(default_factory=dict)
    curb: dict[Piece, bool] = field(default_factory=dict)

    @property
    def nodes_ij(self) -> list[Node]:
        """Every junction, row by row."""
        return [(i, j) for j in range(len(self.rows)) for i in range(len(self.cols))]

    def arm_length(self, n: Node, d: str) -> float:
        """Length (m) of junction `n`'s world arm `d`: a stub, a scene site's arm, the rest of a
        piece beyond a scene site's arm, or half the piece."""
        if (n, d) in self.stubs:
            return STUB_M
        dx, dy = _DIRS[d]
        m = (n[0] + dx, n[1] + dy)
        span = abs(self.cols[m[0]] - self.cols[n[0]]) if dx else abs(self.rows[m[1]] - self.rows[n[1]])
        if n in self.scene_at:
            return SCENE_ARM_M
        if m in self.scene_at:
            return float(span - SCENE_ARM_M)
        return float(span / 2)

    def piece_of(self, n: Node, d: str) -> Piece:
        """The street piece (or stub) on junction `n`'s world arm `d`."""
        if (n, d) in self.stubs:
            return (n, d)
        dx, dy = _DIRS[d]
        m = (n[0] + dx, n[1] + dy)
        return (n, m) if d in "EN" else (m, n)


def _scene_columns(scene_params: list[SiteParams], scene_cols: list[int], scene_rows: list[int],
                   rng: np.random.Generator) -> tuple[list[list[int]], dict[Node, tuple[int, set[str], int]]]:
    """Where the scene sites go: three columns of two (top, bottom), the two straight roads in
    one column at a random place, as a straight road has no side arm to meet the site above or
    below it. Returns the columns' parameter indices and (col, row) -> (parameter index, world
    arms, quarter turns)."""
    straight = [i for i, p in enumerate(scene_params) if p.kind == "straight"]
    other = [i for i, p in enumerate(scene_params) if p.kind != "straight"]
    columns = [other[0:2], other[2:4]]
    columns.insert(int(rng.integers(3)), straight)
    scene_at: dict[Node, tuple[int, set[str], int]] = {}
    for ci, pair in zip(scene_cols, columns):
        top, bottom = pair
        for pi, r, mate in ((top, scene_rows[1], bottom), (bottom, scene_rows[0], top)):
            kind = scene_params[pi].kind
            toward = "S" if r == scene_rows[1] else "N"  # the arm toward the other site of the column
            mate_meets = scene_params[mate].kind != "straight"
            if kind == "cross":
                arms, turns = {"W", "E", "N", "S"}, 0
            elif kind == "straight":
                arms, turns = {"W", "E"}, 0
            else:  # t_junction: its stem toward the site it shares the column with, if that one meets it
                stem = toward if mate_meets else _OPPOSITE[toward]
                arms, turns = {"W", "E", stem}, (0 if stem == "N" else 2)
            scene_at[(ci, r)] = (pi, arms, turns)
    return columns, scene_at


def _street_pieces(C: int, R: int, scene_at: dict[Node, tuple[int, set[str], int]]) -> tuple[set, set]:
    """Every grid neighbour pair of a C x R grid, less the scene sites' missing arms, and a
    dead-end stub outward at the grid's edge. Returns the pieces and the stubs (node, world arm)."""
    edges: set = set()
    for i in range(C):
        for j in range(R):
            if i + 1 < C:
                edges.add(((i, j), (i + 1, j)))
            if j + 1 < R:
                edges.add(((i, j), (i, j + 1)))
    stubs = {((i, j), d) for i in range(C) for j in range(R)
             for d, edge in (("W", i == 0), ("E", i == C - 1), ("S", j == 0), ("N", j == R - 1)) if edge}
    for (ci, rj), (_, arms, _) in scene_at.items():
        for d in set(_DIRS) - arms:
            dx, dy = _DIRS[d]
            nb = (ci + dx, rj + dy)
            edges.discard(((ci, rj), nb) if (dx, dy) in ((1, 0), (0, 1)) else (nb, (ci, rj)))
    return edges, stubs


def _leave_out_pieces(g: _StreetGrid, rng: np.random.Generator) -> None:
    """Random street pieces and stubs left out (none at a scene site), where both ends keep a
    site type and the grid stays connected."""
    nodes_ij = g.nodes_ij
    fixed = set(g.scene_at)
    cand = sorted(e for e in g.edges if e[0] not in fixed and e[1] not in fixed)
    cand_stubs = sorted(s for s in g.stubs if s[0] not in fixed)
    pieces = [("edge", e) for e in cand] + [("stub", s) for s in cand_stubs]
    for k in rng.permutation(len(pieces)):
        if rng.random() >= P_REMOVE:
            continue
        what, piece = pieces[int(k)]
        if what == "edge":
            a, b = piece
            da = "E" if b[0] > a[0] else "N"
            if not (_valid(g.arm_sets[a] - {da}) and _valid(g.arm_sets[b] - {_OPPOSITE[da]})):
                continue
            if not _connected(g.edges - {piece}, nodes_ij):
                continue
            g.edges.discard(piece)
            g.arm_sets[a].discard(da)
            g.arm_sets[b].discard(_OPPOSITE[da])
        else:
            n, d = piece
            if not _valid(g.arm_sets[n] - {d}):
                continue
            g.stubs.discard(piece)
            g.arm_sets[n].discard(d)


def _draw_lane_counts(g: _StreetGrid, scene_params: list[SiteParams], rng: np.random.Generator) -> None:
    """Lanes per direction along each row and column: the scene rows carry the arterial's lanes,
    the scene columns their sites' side roads; the others one or two (`P_TWO_LANES`)."""
    g.row_lanes = [1 + int(rng.random() < P_TWO_LANES) for _ in range(len(g.rows))]
    g.col_lanes = [1 + int(rng.random() < P_TWO_LANES) for _ in range(len(g.cols))]
    for rj in g.scene_rows:
        g.row_lanes[rj] = scene_params[0].lanes_main
    for ci, pair in zip(g.scene_cols, g.columns):
        side = [scene_params[p].lanes_side for p in pair if scene_params[p].kind != "straight"]
        if side:
            g.col_lanes[ci] = side[0]


def _draw_dividers(g: _StreetGrid, rng: np.random.Generator) -> None:
    """Per street piece: a road divider for a centre line (one-lane streets; multi-lane ones
    always), and lines along the parking strips. Pieces that end at a scene site follow its rule
    (the small maps': a road divider on multi-lane roads only, no curb lines)."""
    for e in sorted(g.edges):
        lanes = g.row_lanes[e[0][1]] if e[0][1] == e[1][1] else g.col_lanes[e[0][0]]
        m_draw, c_draw = rng.random() < P_MEDIAN, rng.random() < P_CURB_LINES
        at_scene = e[0] in g.scene_at or e[1] in g.scene_at
        g.median[e] = lanes > 1 or (bool(m_draw) and not at_scene)
        g.curb[e] = bool(c_draw) and not at_scene
    for s in sorted(g.stubs):
        n, d = s
        lanes = g.row_lanes[n[1]] if d in "WE" else g.col_lanes[n[0]]
        g.median[s] = lanes > 1 or bool(rng.random() < P_MEDIAN)
        g.curb[s] = bool(rng.random() < P_CURB_LINES)


def _filler_params(g: _StreetGrid, n: Node, base: SiteParams, rng: np.random.Generator) -> tuple[SiteParams, int]:
    """Parameters of the junction at `n` that is not a scene site, and its quarter turns.

    Its type follows its arms; each junction arm draws a stop line (`P_STOP`) and a marked
    crossing, a four-way intersection traffic lights (`P_SIGNALS`).
    """
    i, j = n
    arms = g.arm_sets[n]
    if len(arms) == 4:
        kind, turns = "cross", 0
    elif len(arms) == 3:
        kind, turns = "t_junction", _STEM_ROTATION[next(iter(set(_DIRS) - arms))]
    else:
        kind, turns = "straight", (0 if arms == {"W", "E"} else 1)
    local_arms = {"straight": "WE", "t_junction": "WEN", "cross": "WENS"}[kind]
    specs = {}
    for a in local_arms:
        d = _rotate_dir(a, turns)
        assert d in arms
        stop = kind != "straight" and bool(rng.random() < P_STOP)
        crossing = stop and bool(rng.random() < P_CROSSING / P_STOP)
        piece = g.piece_of(n, d)
        specs[a] = ArmSpec(g.arm_length(n, d), crossing=crossing, stop_line=stop, road_divider=g.median[piece],
                           curb_lines=g.curb[piece])
    main, side = (g.row_lanes[j], g.col_lanes[i]) if turns % 2 == 0 else (g.col_lanes[i], g.row_lanes[j])
    signals = kind == "cross" and bool(rng.random() < P_SIGNALS)
    p = SiteParams(kind=kind, lanes_main=main, lanes_side=side, lane_width=base.lane_width,
                   parking_width=base.parking_width, walkway_width=base.walkway_width,
                   half_length=max(s.length for s in specs.values()), drive_side=base.drive_side,
                   carpark=False, parking_curbs=(), arm_specs=specs, signals=signals)
    return p, turns


def _grid_nodes(g: _StreetGrid, scene_params: list[SiteParams], rng: np.random.Generator) -> list[GridNode]:
    """Every junction as a node: the scene sites first (in their parameters' order, side-road
    lanes set to their column's), then the others row by row."""
    nodes: list[GridNode] = []
    scene_index = {n: v[0] for n, v in g.scene_at.items()}
    order = sorted(g.scene_at, key=lambda n: scene_index[n]) + [n for n in g.nodes_ij if n not in g.scene_at]
    for idx, n in enumerate(order):
        i, j = n
        xy = (float(g.cols[i]), float(g.rows[j]))
        if n in g.scene_at:
            pi, arms, turns = g.scene_at[n]
            p = scene_params[pi]
            if p.lanes_side != g.col_lanes[i]:
                p = replace(p, lanes_side=g.col_lanes[i])
            nodes.append(GridNode(idx, i, j, xy, p, turns, True))
            continue
        p, turns = _filler_params(g, n, scene_params[0], rng)
        nodes.append(GridNode(idx, i, j, xy, p, turns, False))
    return nodes


def _joins(nodes: list[GridNode], edges: set) -> list[tuple[int, str, int, str]]:
    """Which local arms meet across each street piece: (node a, arm of a, node b, arm of b)."""
    by_ij = {(nd.col, nd.row): nd for nd in nodes}

    def local_arm(nd: GridNode, d: str) -> str:
        return next(a for a in "WENS" if _rotate_dir(a, nd.quarter_turns) == d)

    joins = []
    for a, b in sorted(edges):
        d = "E" if b[0] > a[0] else "N"
        na, nb = by_ij[a], by_ij[b]
        joins.append((na.index, local_arm(na, d), nb.index, local_arm(nb, _OPPOSITE[d])))
    return joins


def _grid_origin(cols: np.ndarray, rows: np.ndarray, canvas: tuple[float, float], yaw: float) -> np.ndarray:
    """World xy (m) of the grid frame's origin: the grid's bounding box (stubs included), turned
    by `yaw` (rad), centred on the canvas."""
    reach = STUB_M + OUTER_M
    lo = np.array([cols[0] - reach, rows[0] - reach])
    hi = np.array([cols[-1] + reach, rows[-1] + reach])
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]) @ rot.T
    mid = 0.5 * (corners.min(axis=0) + corners.max(axis=0))
    return np.array(canvas) / 2 - mid


def grid_plan(map_name: str, seed: int, scene_params: list[SiteParams]) -> GridPlan:
    """Lays out the street grid of `map_name` around its six scene sites (`scene_params`)."""
    from .mapjson import MAP_NAMES

    rng = np.random.default_rng([seed, MAP_NAMES.index(map_name), 7919, 2718])
    canvas = REAL_CANVAS[map_name]
    yaw = GRID_YAW[map_name]
    span_x, span_y = _grid_span(canvas, yaw)
    scene_step = 2 * SCENE_ARM_M
    block = BLOCK_M[map_name]
    cols, scene_cols = _lines(span_x, [0.0, scene_step, 2 * scene_step], block, rng)
    rows, scene_rows = _lines(span_y, [0.0, scene_step], block, rng)
    columns, scene_at = _scene_columns(scene_params, scene_cols, scene_rows, rng)
    edges, stubs = _street_pieces(len(cols), len(rows), scene_at)
    g = _StreetGrid(cols, rows, scene_cols, scene_rows, columns, scene_at, edges, stubs)
    g.arm_sets = {n: _arms_of(n, edges, stubs) for n in g.nodes_ij}
    bad = [n for n in g.nodes_ij if not _valid(g.arm_sets[n])]
    assert not bad, f"grid junctions without a site type: {bad}"
    _leave_out_pieces(g, rng)
    _draw_lane_counts(g, scene_params, rng)
    _draw_dividers(g, rng)
    for n in g.nodes_ij:
        for d in g.arm_sets[n]:
            assert g.arm_length(n, d) >= MIN_ARM_M, (map_name, n, d, g.arm_length(n, d))
    nodes = _grid_nodes(g, scene_params, rng)
    joins = _joins(nodes, g.edges)
    origin = _grid_origin(cols, rows, canvas, yaw)
    return GridPlan(map_name, seed, canvas, yaw, origin, nodes, joins, cols, rows, g.edges)
