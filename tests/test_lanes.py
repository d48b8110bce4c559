"""Nearby lane centrelines against the devkit's lanes, connectivity and discretization."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from bivo.data.geometry import to_local, transform_points, wrap_angle, yaw_from_quaternion
from bivo.data.lanes import LaneGraph
from bivo.synth.mapjson import MAP_NAMES

SPACING = 2.0
N_POINTS = 40


@pytest.fixture(scope="session")
def graphs(nusc_maps):
    return {name: LaneGraph.from_nusc_map(m) for name, m in nusc_maps.items()}


@pytest.fixture(scope="session")
def devkit_lanes(nusc_maps):
    """Per map: token -> the devkit's discretize_lanes points [K, 3] at 0.5 m."""
    out = {}
    for name, m in nusc_maps.items():
        tokens = [r["token"] for r in m.lane + m.lane_connector]
        out[name] = {t: np.asarray(p) for t, p in m.discretize_lanes(tokens, 0.5).items()}
    return out


def keyframe_poses(root) -> np.ndarray:
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes("v1.0-trainval", dataroot=str(root), verbose=False)
    out = []
    for sd in nusc.sample_data:
        if sd["is_key_frame"] and sd["channel"] == "LIDAR_TOP":
            ep = nusc.get("ego_pose", sd["ego_pose_token"])
            out.append((ep["translation"][0], ep["translation"][1], float(yaw_from_quaternion(ep["rotation"]))))
    return np.array(out)


def on_lane_poses(dk: dict[str, np.ndarray], n: int, rng: np.random.Generator) -> np.ndarray:
    """Poses near random lane points, heading roughly along the lane (as an ego drives)."""
    pts = np.concatenate(list(dk.values()))
    pick = pts[rng.integers(len(pts), size=n)]
    return np.column_stack([pick[:, :2] + rng.normal(0, 0.7, (n, 2)), pick[:, 2] + rng.normal(0, 0.15, n)])


def dist_to_polyline(p: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distances [n] of points p [n, 2] to the polyline line [K, 2]."""
    a, b = line[:-1], line[1:]
    v = b - a
    vv = np.maximum((v * v).sum(1), 1e-12)
    t = np.clip((((p[:, None] - a[None]) * v[None]).sum(-1)) / vv[None], 0, 1)
    return np.linalg.norm(a[None] + t[..., None] * v[None] - p[:, None], axis=-1).min(1)


def all_poses(name, synth_root, devkit_lanes, n=40, seed=0):
    poses = on_lane_poses(devkit_lanes[name], n, np.random.default_rng([seed, MAP_NAMES.index(name)]))
    if name == "boston-seaport":
        poses = np.concatenate([poses, keyframe_poses(synth_root)[::3]])
    return poses


def test_first_row_is_the_devkit_closest_lane(synth_root, nusc_maps, graphs, devkit_lanes):
    """Where get_closest_lane's lane is closest by a clear margin (0.3 m; its vertices are 0.5 m
    apart), row 0 passes through it at the ego, and row 0's points near the ego lie on it."""
    checked = 0
    for name, nmap in nusc_maps.items():
        dk = devkit_lanes[name]
        for pose in all_poses(name, synth_root, devkit_lanes):
            tok = nmap.get_closest_lane(pose[0], pose[1], radius=5)
            if not tok:
                continue
            d = sorted(np.linalg.norm(p[:, :2] - pose[:2], axis=1).min() for p in dk.values())
            if d[1] - d[0] < 0.3:
                continue
            segs = graphs[name].nearby_segments(pose, n_points=N_POINTS, spacing_m=SPACING)
            assert segs[0].pieces[segs[0].anchor][0] == tok, (name, pose)
            lanes, mask = graphs[name].nearby(pose, n_points=N_POINTS, spacing_m=SPACING)
            pts = lanes[0][mask[0], :2].astype(np.float64)
            line = to_local(dk[tok][:, :2], pose)
            # The points of row 0 on its anchor piece (the devkit's lane), near the ego.
            cum = np.concatenate([[0.0], np.cumsum([b - a for _, a, b in segs[0].pieces])])
            along = np.arange(len(pts)) * SPACING
            on_anchor = (along >= cum[segs[0].anchor] - 1e-9) & (along <= cum[segs[0].anchor + 1] + 1e-9)
            near = on_anchor & (np.linalg.norm(pts, axis=1) < 4.0)
            assert near.any()
            assert dist_to_polyline(pts[near], line).max() < 1e-3
            # Row 0 comes as close to the ego as the devkit's lane does (up to its vertex spacing).
            assert abs(dist_to_polyline(np.zeros((1, 2)), pts)[0] - d[0]) < 0.3
            checked += 1
    assert checked >= 100


def test_points_are_evenly_spaced_with_the_direction_of_travel(synth_root, graphs, devkit_lanes):
    gaps, dyaw = [], []
    for name, graph in graphs.items():
        for pose in all_poses(name, synth_root, devkit_lanes, n=30, seed=1):
            lanes, mask = graph.nearby(pose, n_points=N_POINTS, spacing_m=SPACING)
            assert lanes.dtype == np.float32 and lanes.shape == (16, N_POINTS, 3) and mask.shape == (16, N_POINTS)
            for row, m in zip(lanes.astype(np.float64), mask):
                p = row[m]
                if len(p) < 2:
                    continue
                step = np.diff(p[:, :2], axis=0)
                gaps.append(np.linalg.norm(step, axis=1))
                # A chord of a circular arc points along the tangent at its middle.
                travel = np.arctan2(step[:, 1], step[:, 0])
                mid = p[:-1, 2] + 0.5 * wrap_angle(p[1:, 2] - p[:-1, 2])
                dyaw.append(np.abs(wrap_angle(travel - mid)))
    gaps, dyaw = np.concatenate(gaps), np.concatenate(dyaw)
    assert np.abs(gaps - SPACING).max() < 0.05, np.abs(gaps - SPACING).max()
    assert dyaw.max() < 0.05, dyaw.max()


def test_extension_follows_devkit_outgoing_lanes(nusc_maps, graphs, devkit_lanes):
    """At 6 m before the end of a lane with several successors, the rows branch into exactly
    get_outgoing_lane_ids; every row's pieces follow the devkit's connectivity."""
    branched = 0
    for name, nmap in nusc_maps.items():
        graph, dk = graphs[name], devkit_lanes[name]
        for tok in sorted(dk):
            outgoing = nmap.get_outgoing_lane_ids(tok)
            if len(outgoing) < 2 or len(dk[tok]) < 30:
                continue
            end = dk[tok][-13]  # 6 m before the end, at 0.5 m spacing
            pose = np.array([end[0], end[1], end[2]])
            segs = graph.nearby_segments(pose, n_points=N_POINTS, spacing_m=SPACING)
            segs = [row.pieces for row in segs]
            for row in segs:
                for (a, _, a_to), (b, b_from, _) in zip(row[:-1], row[1:]):
                    assert b in nmap.get_outgoing_lane_ids(a)
                    assert b_from == 0.0 and abs(a_to - graph.lengths[graph.tokens.index(a)]) < 1e-9
            mine = [row for row in segs if tok in [t for t, _, _ in row]]
            nxt = {row[[t for t, _, _ in row].index(tok) + 1][0] for row in mine}
            assert nxt == set(outgoing), (tok, nxt, outgoing)
            # The branch rows, after the junction, lie on the devkit's successor polylines.
            lanes, mask = graph.nearby(pose, n_points=N_POINTS, spacing_m=SPACING)
            for r, row in enumerate(segs):
                if row not in mine:
                    continue
                world = transform_points(lanes[r][mask[r], :2].astype(np.float64), pose)
                union = np.min([dist_to_polyline(world, dk[t][:, :2]) for t, _, _ in row], axis=0)
                assert union.max() < 1e-3
            branched += 1
    assert branched >= 8


def test_rows_start_ten_metres_back_through_predecessors(nusc_maps, graphs, devkit_lanes):
    """3 m into a lane with a predecessor, row 0 starts ~7 m before the lane, on the predecessor."""
    nmap, graph, dk = nusc_maps["boston-seaport"], graphs["boston-seaport"], devkit_lanes["boston-seaport"]
    tok = next(t for t in sorted(dk) if nmap.get_incoming_lane_ids(t) and len(dk[t]) > 40
               and all(len(dk[p]) > 20 for p in nmap.get_incoming_lane_ids(t)))
    start = dk[tok][6]  # ~3 m in (the devkit's points are at most 0.5 m apart)
    into = np.linalg.norm(np.diff(dk[tok][:7, :2], axis=0), axis=1).sum()
    pose = np.array([start[0], start[1], start[2]])
    row = graph.nearby_segments(pose)[0].pieces
    assert row[0][0] in nmap.get_incoming_lane_ids(tok) and row[1][0] == tok
    pred_len = graph.lengths[graph.tokens.index(row[0][0])]
    assert abs((pred_len - row[0][1]) - (10.0 - into)) < 1e-6 and abs(row[0][2] - pred_len) < 1e-9
    lanes, mask = graph.nearby(pose)
    # Point 5 (10 m along the row) is the ego's own position.
    assert np.linalg.norm(lanes[0, 5, :2]) < 1e-3 and abs(lanes[0, 5, 2]) < 1e-3


def test_masks_when_few_lanes(nusc_maps, graphs, devkit_lanes):
    name = "singapore-onenorth"
    graph, dk, nmap = graphs[name], devkit_lanes[name], nusc_maps[name]
    # Far from every lane: nothing.
    lanes, mask = graph.nearby((-5000.0, -5000.0, 0.3))
    assert not mask.any() and not lanes.any()
    # A lane whose graph ends (no successors), ~20 m before its end: the row runs 10 m back
    # and then to the lane's end, so it is 30 m long and holds floor(30 / 2) + 1 points.
    tok = next(t for t in sorted(dk) if not nmap.get_outgoing_lane_ids(t) and len(dk[t]) > 80)
    line = dk[tok]
    p = line[-41]
    to_end = np.linalg.norm(np.diff(line[-41:, :2], axis=0), axis=1).sum()
    pose = (p[0], p[1], p[2])
    lanes, mask = graph.nearby(pose)
    segs = graph.nearby_segments(pose)
    length = graph.lengths[graph.tokens.index(tok)]
    assert segs[0].pieces == ((tok, pytest.approx(length - to_end - 10.0), length),)
    n_expected = math.floor((to_end + 10.0) / SPACING + 1e-6) + 1
    assert mask[0].sum() == n_expected and mask[0, :n_expected].all()
    for lanes_, mask_ in ((lanes, mask), graph.nearby(pose, n_lanes=3, n_points=10)):
        rows = mask_.any(1)
        assert rows.sum() <= len(mask_)
        assert not rows[np.argmin(rows):].any() or rows.all()  # used rows come first
        for m in mask_:
            assert not m[np.argmin(m):].any() or m.all()  # used points come first
        assert not lanes_[~mask_].any()
    assert mask.any(1).sum() == len(segs) < 16
    three, m3 = graph.nearby(pose, n_lanes=3, n_points=10)
    assert three.shape == (3, 10, 3) and m3.any(1).sum() == min(3, len(segs))
    np.testing.assert_array_equal(three[0][m3[0]], lanes[0, :10][m3[0]])


def test_points_reproduce_the_devkit_discretization(synth_root, graphs, devkit_lanes):
    """Back in the world, every point lies on the devkit's discretized polyline of a lane of its
    row, with the devkit's heading there."""
    for name, graph in graphs.items():
        dk = devkit_lanes[name]
        for pose in all_poses(name, synth_root, devkit_lanes, n=15, seed=2):
            lanes, mask = graph.nearby(pose)
            segs = graph.nearby_segments(pose)
            for r, (row, _, _) in enumerate(segs):
                pts = lanes[r][mask[r]].astype(np.float64)
                world = transform_points(pts[:, :2], pose)
                yaw = wrap_angle(pts[:, 2] + pose[2])
                best = np.full(len(world), np.inf)
                best_yaw_err = np.zeros(len(world))
                for t, _, _ in row:
                    line = dk[t]
                    d = dist_to_polyline(world, line[:, :2])
                    # The devkit's heading at its nearest vertex, vs ours (vertices 0.5 m apart).
                    j = np.linalg.norm(world[:, None] - line[None, :, :2], axis=-1).argmin(1)
                    err = np.abs(wrap_angle(yaw - line[j, 2]))
                    better = d < best
                    best, best_yaw_err = np.where(better, d, best), np.where(better, err, best_yaw_err)
                assert best.max() < 1e-3
                assert best_yaw_err.max() < 0.15  # 0.25 m of the tightest synthetic turn


def test_order_determinism_and_pickle(synth_root, nusc_maps, graphs, devkit_lanes):
    name = "singapore-queenstown"
    graph = graphs[name]
    poses = all_poses(name, synth_root, devkit_lanes, n=20, seed=3)
    again = pickle.loads(pickle.dumps(graph))
    fresh = LaneGraph.from_nusc_map(nusc_maps[name])
    many, many_mask = graph.nearby_many(poses)
    assert many.shape == (len(poses), 16, N_POINTS, 3)
    for i, pose in enumerate(poses):
        lanes, mask = graph.nearby(pose)
        for other in (again, fresh):
            l2, m2 = other.nearby(pose)
            np.testing.assert_array_equal(lanes, l2)
            np.testing.assert_array_equal(mask, m2)
        np.testing.assert_array_equal(many[i], lanes)
        # Rows are ordered by the distance of their anchor lane's closest point to the ego
        # (rounded to 1 cm), which is the devkit polyline's distance.
        segs = graph.nearby_segments(pose)
        dists = [row.distance_m for row in segs]
        assert all(round(a, 2) <= round(b, 2) for a, b in zip(dists[:-1], dists[1:]))
        for row in segs:
            tok = row.pieces[row.anchor][0]
            ref = dist_to_polyline(pose[None, :2], devkit_lanes[name][tok][:, :2])[0]
            assert abs(row.distance_m - ref) < 1e-6 and row.distance_m <= 30.0
    with pytest.raises(ValueError):
        graph.nearby((math.nan, 0.0, 0.0))


def test_discretize_lanes_is_the_devkit_discretization_bit_for_bit(nusc_maps):
    """`discretize_lanes` (all lanes at once) gives the bytes of the devkit's `discretize_lane`:
    on every lane and connector of the synthetic maps, and on random arcline paths of every
    shape, with zero-length, short and long pieces and several resolutions."""
    from nuscenes.map_expansion.arcline_path_utils import discretize_lane

    from bivo.data.lanes import discretize_lane_array, discretize_lanes

    for m in nusc_maps.values():
        paths = list(m.arcline_path_3.values())
        ours = discretize_lanes(paths, 0.5)
        for path, pts in zip(paths, ours):
            ref = np.asarray(discretize_lane(path, 0.5), dtype=np.float64)
            assert pts.shape == ref.shape and pts.tobytes() == ref.tobytes()
    rng = np.random.default_rng(0)
    lanes = []
    for _ in range(300):
        lane = []
        for _ in range(int(rng.integers(1, 4))):
            seg = [float(x) for x in rng.choice([0.0, 0.3, 1.0, 7.25, 40.0], 3) * rng.uniform(0.5, 1.5, 3)]
            if sum(seg) == 0.0:
                seg[1] = 2.0
            lane.append({"start_pose": [float(v) for v in rng.uniform([-500, -500, -4], [500, 500, 4])],
                         "end_pose": [0.0, 0.0, 0.0],  # not read by the discretization
                         "shape": str(rng.choice(["LSL", "RSR", "LSR", "RSL", "LRL", "RLR"])),
                         "radius": float(rng.choice([999.999, rng.uniform(2.0, 60.0)])),
                         "segment_length": seg})
        lanes.append(lane)
    for res in (0.5, 0.25, 1.3):
        for lane, pts in zip(lanes, discretize_lanes(lanes, res)):
            ref = np.asarray(discretize_lane(lane, res), dtype=np.float64)
            assert pts.shape == ref.shape and pts.tobytes() == ref.tobytes()
    assert discretize_lane_array(lanes[0], 0.5).tobytes() == discretize_lanes(lanes[:1], 0.5)[0].tobytes()
    assert discretize_lanes([], 0.5) == [] and discretize_lanes([[]], 0.5)[0].shape == (0, 3)


# -- a graph of the part of a map that queries from a region can reach -------------------------

REACH = dict(radius_m=30.0, n_points=N_POINTS, spacing_m=SPACING)
QUERY = dict(REACH, n_lanes=64)  # rows for every candidate, the far ones too


def region_poses(dk: dict[str, np.ndarray], region: tuple, n: int, rng: np.random.Generator) -> np.ndarray:
    """Poses inside world ``region``: on lanes there, and on its edges and corners (lane headings)."""
    x0, y0, x1, y1 = region
    pts = np.concatenate(list(dk.values()))
    inside = pts[(pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)]
    lane = inside[rng.integers(len(inside), size=n)]
    u = rng.uniform(size=n)
    edge = np.column_stack([np.where(u < 0.5, x0 + (x1 - x0) * 2 * u, rng.choice([x0, x1], n)),
                            np.where(u < 0.5, rng.choice([y0, y1], n), y0 + (y1 - y0) * (2 * u - 1))])
    corners = np.array([[x0, y0], [x0, y1], [x1, y0], [x1, y1]])
    xy = np.concatenate([lane[:, :2], edge, corners])
    yaw = np.concatenate([lane[:, 2], rng.choice(pts[:, 2], n + 4) + rng.normal(0, 0.1, n + 4)])
    return np.column_stack([xy, yaw])


def same_answers(part: LaneGraph, whole: LaneGraph, poses: np.ndarray) -> bool:
    """Whether ``part`` gives ``whole``'s rows (exactly) and points (to 1e-6 m, rad) at every pose."""
    for p in poses:
        if part.nearby_segments(p, **QUERY) != whole.nearby_segments(p, **QUERY):
            return False
        (a, am), (b, bm) = part.nearby(p, **QUERY), whole.nearby(p, **QUERY)
        if not (np.array_equal(am, bm) and np.allclose(a, b, rtol=0.0, atol=1e-6)):
            return False
    return True


def small_regions(devkit_lanes: dict[str, np.ndarray], name: str, n: int = 12) -> list[tuple]:
    """World boxes (m) of 60 x 40 m around the map's middle and of 10 x 10 m around random lane points."""
    pts = np.concatenate(list(devkit_lanes[name].values()))
    c = pts[np.argmin(np.linalg.norm(pts[:, :2] - pts[:, :2].mean(0), axis=1)), :2]
    out = [(c[0] - 30.0, c[1] - 20.0, c[0] + 30.0, c[1] + 20.0)]
    for x, y in pts[np.random.default_rng(MAP_NAMES.index(name)).integers(len(pts), size=n), :2]:
        out.append((x - 5.0, y - 5.0, x + 5.0, y + 5.0))
    return out


def region_cases(nusc_maps, devkit_lanes):
    """(map name, region, poses inside it) for every map and its `small_regions`."""
    for name in nusc_maps:
        rng = np.random.default_rng(MAP_NAMES.index(name))
        for region in small_regions(devkit_lanes, name):
            yield name, region, region_poses(devkit_lanes[name], region, 8, rng)


def test_region_graph_answers_as_the_whole_map_inside_the_region(nusc_maps, graphs, devkit_lanes):
    """A graph of the lanes reachable from a region gives the whole map's rows there, edges
    and corners included, and refuses what it was not built for."""
    from bivo.data.lanereach import LaneReach

    reach = LaneReach.of_query(**REACH)
    for name, region, poses in region_cases(nusc_maps, devkit_lanes):
        part = LaneGraph.from_nusc_map(nusc_maps[name], region=region, reach=reach)
        assert 0 < len(part) < len(graphs[name]), name  # it does leave lanes out
        assert same_answers(part, graphs[name], poses), (name, region)
        assert part.holds(region, reach) and not part.holds(region, reach._replace(radius_m=31.0))
        with pytest.raises(ValueError, match="outside what this part"):
            part.nearby((region[2] + 1.0, region[3], 0.0), **REACH)
        with pytest.raises(ValueError, match="outside what this part"):
            part.nearby(poses[0], **{**REACH, "n_points": N_POINTS + 1})


@pytest.mark.parametrize("short", [{"radius_m": 25.0}, {"length_m": 20.0}])
def test_region_graph_comparison_catches_a_short_reach(nusc_maps, graphs, devkit_lanes, short):
    """Built for a shorter reach than it is asked, some answer differs: the comparison above
    fails where the kept lanes fall short. (The closure from the seeds' far edge keeps lanes
    well past the rows' ends, so a row length of 40 m for 78 m still passes; and on these maps
    a row's walk back from a candidate stays among the seeds, so `back_m` is not probed.)"""
    from bivo.data.lanereach import LaneReach

    full = LaneReach.of_query(**REACH)
    differs = []
    for name, region, poses in region_cases(nusc_maps, devkit_lanes):
        part = LaneGraph.from_nusc_map(nusc_maps[name], region=region, reach=full._replace(**short))
        part.reach = full  # as if it were built for the full reach
        differs.append(not same_answers(part, graphs[name], poses))
    assert any(differs), short
