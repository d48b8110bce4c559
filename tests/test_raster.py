"""Road rasters against the devkit's own get_map_mask, on the synthetic nuScenes-format maps."""

from __future__ import annotations

import json
import math
import pickle
import shutil

import cv2
import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Polygon

from bivo.data.geometry import transform_points, yaw_from_quaternion
from bivo.data.grid import GridSpec, ego_grid, points_bounds, union_bounds
from bivo.data.raster import (
    LINE_LAYERS,
    ROAD_LAYERS,
    MapRaster,
    crop_bounds,
    devkit_mask_to_grid,
    devkit_patch,
    map_geometries,
)
from bivo.synth.mapjson import build_map

EDGE_M = 1.5  # polygon-layer cells this close to an edge are not compared
SEED = 0


@pytest.fixture(scope="session")
def rasters(nusc_maps):
    return {name: MapRaster.from_nusc_map(m) for name, m in nusc_maps.items()}


def ego_poses(root) -> np.ndarray:
    """World (x, y, yaw) of the LIDAR_TOP keyframes of the synthetic dataset (boston-seaport)."""
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes("v1.0-trainval", dataroot=str(root), verbose=False)
    out = []
    for sd in nusc.sample_data:
        if sd["is_key_frame"] and sd["channel"] == "LIDAR_TOP":
            ep = nusc.get("ego_pose", sd["ego_pose_token"])
            out.append((ep["translation"][0], ep["translation"][1], float(yaw_from_quaternion(ep["rotation"]))))
    return np.array(out)


def random_poses(nusc_map, n: int, rng: np.random.Generator) -> np.ndarray:
    """Poses near lane centrelines (within ~10 m) with uniform random headings."""
    pts = np.concatenate([np.asarray(p) for p in nusc_map.discretize_centerlines(2.0)])
    pick = pts[rng.integers(len(pts), size=n), :2] + rng.uniform(-10, 10, size=(n, 2))
    return np.column_stack([pick, rng.uniform(-math.pi, math.pi, n)])


def devkit_layer(nusc_map, pose, grid: GridSpec, layer: str) -> np.ndarray | None:
    """The devkit's mask of one layer, in our orientation, or None where the devkit itself fails."""
    box, angle, canvas = devkit_patch(pose, grid)
    try:
        mask = nusc_map.explorer.get_map_mask(box, angle, [layer], canvas)
    except (AttributeError, TypeError):  # the shapely-2 faults of REFERENCES.md section 4
        return None
    return devkit_mask_to_grid(mask)[0]


def edge_trees(nusc_map) -> dict[str, shapely.STRtree]:
    """Per polygon layer, an index of the boundaries of all its polygons."""
    out = {}
    for layer, geoms in map_geometries(nusc_map).items():
        if layer in LINE_LAYERS:
            continue
        rings = [r for g in geoms for r in (g.exterior, *g.interiors)]
        out[layer] = shapely.STRtree([LineString(r.coords) for r in rings])
    return out


def near_edge(tree: shapely.STRtree, pose, grid: GridSpec) -> np.ndarray:
    """bool [H, W]: cell centres within EDGE_M of a polygon edge of the layer."""
    centres = transform_points(grid.cell_centers().reshape(-1, 2), pose)
    pts = shapely.points(centres)
    hit = np.zeros(len(pts), bool)
    if len(tree.geometries):
        idx = tree.query(pts, predicate="dwithin", distance=EDGE_M)[0]
        hit[idx] = True
    return hit.reshape(grid.shape)


def test_crop_agrees_with_devkit_get_map_mask(synth_root, nusc_maps, rasters):
    """Ours vs get_map_mask (reoriented) for ego poses and random poses on all four maps.

    Polygon layers: >= 98% agreement on cells at least EDGE_M from any edge of that layer
    (measured: >= 99.99%). Line layers (compared away from the 2 outermost cells, where the devkit
    clips lines at the patch and we do not): >= 98% of each one's line cells lie within one
    cell (3 x 3) of the other's, and the line areas agree within 10%.
    """
    grid = ego_grid()
    rng = np.random.default_rng(7)
    boston_ego = ego_poses(synth_root)
    k = np.ones((3, 3), np.uint8)
    poly_agree = {layer: [0, 0] for layer in ROAD_LAYERS if layer not in LINE_LAYERS}
    line_stats = {layer: np.zeros(5) for layer in LINE_LAYERS}  # dk, dk near ours, ours, ours near dk, both
    failures = calls = 0
    for name, nmap in nusc_maps.items():
        poses = random_poses(nmap, 12, rng)
        if name == "boston-seaport":
            poses = np.concatenate([poses, boston_ego[:: max(1, len(boston_ego) // 12)]])
        trees = edge_trees(nmap)
        for pose in poses:
            ours = rasters[name].crop(pose, grid)
            for c, layer in enumerate(ROAD_LAYERS):
                calls += 1
                dk = devkit_layer(nmap, pose, grid, layer)
                if dk is None:
                    failures += 1
                    continue
                assert dk.shape == ours[c].shape == grid.shape
                if layer in LINE_LAYERS:
                    o, d = ours[c].astype(bool), dk.astype(bool)
                    od, dd = cv2.dilate(ours[c], k).astype(bool), cv2.dilate(dk, k).astype(bool)
                    inner = (slice(2, -2), slice(2, -2))
                    o, d, od, dd = o[inner], d[inner], od[inner], dd[inner]
                    line_stats[layer] += [d.sum(), (d & od).sum(), o.sum(), (o & dd).sum(), (o & d).sum()]
                else:
                    away = ~near_edge(trees[layer], pose, grid)
                    poly_agree[layer][0] += int((ours[c] == dk)[away].sum())
                    poly_agree[layer][1] += int(away.sum())
    assert failures <= 0.05 * calls, f"the devkit failed on {failures} of {calls} layer masks"
    for layer, (same, total) in poly_agree.items():
        assert total > 0
        assert same / total >= 0.98, f"{layer}: {same / total:.4f} of {total} cells away from edges agree"
    for layer, (nd, nd_ok, no, no_ok, _) in line_stats.items():
        assert nd > 100 and no > 100, f"{layer}: too few line cells to compare ({nd}, {no})"
        assert nd_ok / nd >= 0.98 and no_ok / no >= 0.98, (layer, nd_ok / nd, no_ok / no)
        assert 0.9 <= no / nd <= 1.1, f"{layer}: our line area is {no / nd:.3f} of the devkit's"


def test_unflipped_devkit_mask_disagrees(nusc_maps, rasters):
    """The orientation matters: without the row flip, drivable area disagrees clearly."""
    grid = ego_grid()
    name = "boston-seaport"
    pose = random_poses(nusc_maps[name], 1, np.random.default_rng(3))[0]
    ours = rasters[name].crop(pose, grid)[0]
    box, angle, canvas = devkit_patch(pose, grid)
    raw = nusc_maps[name].explorer.get_map_mask(box, angle, ["drivable_area"], canvas)[0]
    assert (devkit_mask_to_grid(raw) == ours).mean() > (raw == ours).mean() + 0.05


def test_hand_checked_straight_road(nusc_maps, rasters):
    """A straight site of boston-seaport: its road runs along the site's x axis.

    On its W arm, 100 m from the site centre, heading along the road: the ego cell is drivable,
    on a lane and on the centre line (a road divider with 2+ lanes each way, else a lane
    divider); 30 m to either side nothing is mapped; the road is exactly as wide as built.
    """
    name = "boston-seaport"
    site = next(s for s in build_map(name, SEED).sites if s.params.kind == "straight")
    sx, sy, syaw = site.pose
    c, s = math.cos(syaw), math.sin(syaw)
    pose = np.array([sx - 100 * c, sy - 100 * s, syaw])
    grid = ego_grid()
    out = dict(zip(ROAD_LAYERS, rasters[name].crop(pose, grid)))
    rows, cols, _ = grid.points_to_cells(np.array([[0.5, 0.5], [0.5, -30.5], [0.5, 30.5], [30.5, 2.0],
                                                   [-15.5, 5.0]]))
    ego, right, left, ahead_lane, behind_lane = zip(rows, cols)
    da = out["drivable_area"]
    assert da[ego] == 1 and da[ahead_lane] == 1 and da[behind_lane] == 1
    assert da[right] == 0 and da[left] == 0
    centre_line = "road_divider" if site.params.lanes_main > 1 else "lane_divider"
    assert out["lane"][ahead_lane] == 1 and out[centre_line][ego] == 1
    assert all(out[layer][right] == 0 and out[layer][left] == 0 for layer in ROAD_LAYERS)
    half = site.params.lanes_main * site.params.lane_width + site.params.parking_width
    # The road is exactly 2 * half wide: count drivable cells across, at the ego's column.
    across = da[:, grid.points_to_cells(np.array([[0.5, 0.0]]))[1][0]]
    assert abs(int(across.sum()) - 2 * half) <= 1.0
    walk = out["walkway"][:, ego[1]]
    assert walk.sum() >= 2 * math.floor(site.params.walkway_width) and (walk & across).sum() == 0


def test_polygon_holes_are_empty(synth_root, tmp_path):
    """A hole cut into a drivable-area polygon of the map JSON: empty in ours, as in the devkit's."""
    from nuscenes.map_expansion.map_api import NuScenesMap

    name = "singapore-onenorth"
    root = tmp_path / "holes"
    (root / "maps" / "expansion").mkdir(parents=True)
    obj = json.loads((synth_root / "maps" / "expansion" / f"{name}.json").read_text())
    nodes = {n["token"]: (n["x"], n["y"]) for n in obj["node"]}
    poly_rec = next(p for p in obj["polygon"] if p["token"] == obj["drivable_area"][0]["polygon_tokens"][0])
    exterior = Polygon([nodes[t] for t in poly_rec["exterior_node_tokens"]])
    # A point at least `depth` metres inside the road, and a square hole of side 2 * half there.
    depth = next(d for d in (12.0, 10.0, 8.0, 6.0) if not exterior.buffer(-d).is_empty)
    centre = exterior.buffer(-depth).representative_point()
    hx, hy, half = centre.x, centre.y, depth / 3
    hole = []
    for i, (dx, dy) in enumerate(((-half, -half), (half, -half), (half, half), (-half, half))):
        tok = f"holenode{i}"
        obj["node"].append({"token": tok, "x": hx + dx, "y": hy + dy})
        hole.append(tok)
    poly_rec["holes"] = [{"node_tokens": hole}]
    (root / "maps" / "expansion" / f"{name}.json").write_text(json.dumps(obj))
    nmap = NuScenesMap(dataroot=str(root), map_name=name)
    raster = MapRaster.from_nusc_map(nmap)
    grid = GridSpec(1.0, -20.0, 20.0, -20.0, 20.0)
    pose = np.array([hx, hy, 0.3])
    ours = raster.crop(pose, grid)[0]
    dk = devkit_layer(nmap, pose, grid, "drivable_area")
    q = half - 1.0
    rows, cols, _ = grid.points_to_cells(np.array([[0.5, 0.5], [-q, q], [half + 1.5, 0.5]]))
    assert ours[rows[0], cols[0]] == 0 and ours[rows[1], cols[1]] == 0 and ours[rows[2], cols[2]] == 1
    assert dk is not None and dk[rows[0], cols[0]] == 0
    # Within depth - 1 m of the hole centre the road has no other edge: the hole's
    # (2 * half)^2 m^2 are as many empty cells, to within its perimeter's worth of cells. The
    # devkit clears holes with cv2.fillPoly, which also takes pixels an edge touches, so its
    # hole is about a cell larger across.
    disc = np.linalg.norm(grid.cell_centers(), axis=-1) <= depth - 1.0
    n_ours, n_dk = int((ours == 0)[disc].sum()), int((dk == 0)[disc].sum())
    assert abs(n_ours - (2 * half) ** 2) <= 4 * half, (n_ours, half)
    assert n_ours <= n_dk <= (2 * half + 1.5) ** 2, (n_ours, n_dk)
    shutil.rmtree(root)


def test_from_geometries_exact_cells():
    """A 10 m wide road with a 4 x 4 m hole and a divider, checked cell by cell at 1 m."""
    road = Polygon([(-100, -5), (100, -5), (100, 5), (-100, 5)], [[(10, -2), (14, -2), (14, 2), (10, 2)]])
    divider = LineString([(-100, 0.3), (100, 0.3)])
    raster = MapRaster.from_geometries({"drivable_area": [road], "lane_divider": [divider]},
                                       layers=("drivable_area", "lane_divider"), resolution_m=0.25,
                                       line_width_m=3.0)
    grid = GridSpec(1.0, -20.0, 60.0, -40.0, 40.0)
    crop = raster.crop((0.0, 0.0, 0.0), grid)
    xy = grid.cell_centers()
    inside = (np.abs(xy[..., 1]) < 5) & ~((xy[..., 0] > 10) & (xy[..., 0] < 14) & (np.abs(xy[..., 1]) < 2))
    np.testing.assert_array_equal(crop[0], inside)
    np.testing.assert_array_equal(crop[1], np.abs(xy[..., 1] - 0.3) <= 1.5)
    # World (x, y) = (-y_ego, x_ego): the road and its hole turn with it.
    turned = raster.crop((0.0, 0.0, math.pi / 2), grid)[0]
    hole = (np.abs(xy[..., 0]) < 2) & (xy[..., 1] > -14) & (xy[..., 1] < -10)
    np.testing.assert_array_equal(turned, (np.abs(xy[..., 0]) < 5) & ~hole)


def test_crop_many_pickle_and_outside(nusc_maps, rasters):
    name = "singapore-queenstown"
    raster = rasters[name]
    grid = ego_grid()
    poses = random_poses(nusc_maps[name], 5, np.random.default_rng(11))
    many = raster.crop_many(poses, grid)
    assert many.dtype == np.uint8 and many.shape == (5, len(ROAD_LAYERS), *grid.shape)
    assert set(np.unique(many)) <= {0, 1}
    for i, pose in enumerate(poses):
        np.testing.assert_array_equal(many[i], raster.crop(pose, grid))
    again = pickle.loads(pickle.dumps(raster))
    np.testing.assert_array_equal(again.crop_many(poses, grid), many)
    assert again.layers == raster.layers and again.canvas == raster.canvas
    far = raster.crop((-1e5, 3e4, 0.1), grid)
    assert far.shape == (len(ROAD_LAYERS), *grid.shape) and not far.any()
    with pytest.raises(ValueError):
        raster.crop((np.nan, 0.0, 0.0), grid)
    with pytest.raises(ValueError):
        MapRaster.from_nusc_map(nusc_maps[name], layers=("drivable_area", "no_such_layer"))


def _region_poses(region, grids: list[GridSpec], n: int, rng: np.random.Generator, raster: MapRaster) -> np.ndarray:
    """Random poses whose crops (of every grid) ``raster`` holds, most pushed against the region's edges."""
    out = []
    while sum(len(o) for o in out) < n:
        p = np.column_stack([rng.uniform(region[0], region[2], 4 * n), rng.uniform(region[1], region[3], 4 * n),
                             rng.uniform(-math.pi, math.pi, 4 * n)])
        p[: 2 * n, 0] = np.where(rng.random(2 * n) < 0.5, region[0] + 30.0, region[2] - 30.0)
        p[n : 3 * n, 1] = np.where(rng.random(2 * n) < 0.5, region[1] + 30.0, region[3] - 30.0)
        out.append(p[[all(raster.holds(crop_bounds(q, g)) for g in grids) for q in p]])
    return np.concatenate(out)[:n]


def test_region_raster_reads_as_the_whole_map(nusc_maps, rasters):
    """A raster of part of the map: the same pixels, crops and lane lookups as the whole map's there."""
    name = "boston-seaport"
    full, grid, rng = rasters[name], ego_grid(), np.random.default_rng(5)
    poses = random_poses(nusc_maps[name], 1, rng) + np.column_stack([rng.uniform(-50, 50, (6, 2)), np.zeros(6)])
    poses[:, 2] = rng.uniform(-math.pi, math.pi, 6)
    points = poses[:, :2] + rng.uniform(-80, 80, size=(6, 2))
    region = union_bounds(crop_bounds(poses, grid), points_bounds(points))
    sub = MapRaster.from_nusc_map(nusc_maps[name], region=region)
    assert sub.map_canvas == full.canvas and sub.nbytes < full.nbytes / 2
    (r0, c0), (h, w) = sub.offset, sub.canvas.shape
    np.testing.assert_array_equal(sub.packed, full.packed[r0 : r0 + h, c0 : c0 + w])
    assert sub.packed.any() and sub.holds(region) and not sub.holds((-1e4, -1e4, 1e4, 1e4))
    np.testing.assert_array_equal(sub.crop_packed_many(poses, grid), full.crop_packed_many(poses, grid))
    fine = GridSpec(0.25, -20.0, 60.0, -40.0, 40.0)  # the canvas's own cells: each reads the pixel at its centre
    near = _region_poses(region, [grid, fine], 400, rng, sub)
    np.testing.assert_array_equal(sub.crop_packed_many(near, grid), full.crop_packed_many(near, grid))
    np.testing.assert_array_equal(sub.crop_packed_many(near, fine), full.crop_packed_many(near, fine))
    xy = np.column_stack([rng.uniform(region[0], region[2], 20000), rng.uniform(region[1], region[3], 20000)])
    xy[:4] = [region[:2], region[2:], (region[0], region[3]), (region[2], region[1])]
    np.testing.assert_array_equal(sub.layer_at(xy, "lane"), full.layer_at(xy, "lane"))
    again = pickle.loads(pickle.dumps(sub))
    np.testing.assert_array_equal(again.crop_packed_many(near, grid), full.crop_packed_many(near, grid))
    assert again.offset == sub.offset and again.map_canvas == sub.map_canvas
    assert sub.crop((-1e5, 3e4, 0.1), grid).sum() == 0 and not sub.layer_at([(np.nan, 0.0)], "lane").any()


@pytest.mark.parametrize("off_m", [0.0, 1e-5, 1.2e-4])
def test_region_margin_covers_the_pixel_nearest_each_cell(off_m):
    """cv2 maps a cell centre to 1/1024 pixel: one a hair below a pixel border reads the pixel
    above it, outside the pixels the region touches. The one-pixel margin keeps it; one pixel
    less (the region shrunk by a pixel) loses some read."""
    road = Polygon([(-500, -500), (500, -500), (500, 500), (-500, 500)])  # every pixel read is set
    geoms = {"drivable_area": [road], "lane_divider": [LineString([(-400, 0.3), (400, 0.3)])]}
    layers = ("drivable_area", "lane_divider")
    full = MapRaster.from_geometries(geoms, layers=layers)
    grid, r = ego_grid(), full.canvas.resolution_m
    # The largest cell-centre x just below the border at x = 100 m, the smallest y just above
    # the one at y = -49 m (the map canvas's pixel borders are multiples of 0.25 m).
    poses = np.array([[100.0 - 59.5 - off_m, -49.0 + 39.5 + off_m, 0.0],
                      [-100.0 + 59.5 + off_m, 49.0 - 39.5 - off_m, math.pi]])
    for pose in poses:
        region = crop_bounds(pose, grid)
        sub = MapRaster.from_geometries(geoms, layers=layers, region=region)
        np.testing.assert_array_equal(sub.crop_packed_many(pose[None], grid), full.crop_packed_many(pose[None], grid))
        short = MapRaster.from_geometries(geoms, layers=layers,
                                          region=(region[0] + r, region[1] + r, region[2] - r, region[3] - r))
        lost = not np.array_equal(short.crop_packed_many(pose[None], grid), full.crop_packed_many(pose[None], grid))
        assert lost == (off_m > 0 and pose[2] == 0.0), (off_m, pose)
