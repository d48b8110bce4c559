"""Real-scale synthetic maps (`bivo synth --map-scale real`) through the devkit's NuScenesMap.

Only boston-seaport's map is generated (no scenes), so the module stays quick.
"""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest
import shapely
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.map_expansion.utils import get_disconnected_lanes

from bivo.synth.dataset import SynthConfig
from bivo.synth.grid import REAL_CANVAS, REAL_LAYER_COUNTS
from bivo.synth.mapjson import DEFAULT_MAP_SCALE, MAP_SCALES, build_map, map_json

NAME = "boston-seaport"
# Relative tolerance on each layer count against the devkit's test_layer_stats figures
# (drivable_area: one record here, two there).
TOLERANCE = 0.25


@pytest.fixture(scope="module")
def real_map(tmp_path_factory):
    """The synthetic map, the devkit's NuScenesMap of its JSON, and its polygons per layer."""
    root = tmp_path_factory.mktemp("real-map")
    m = build_map(NAME, 0, "real")
    (root / "maps" / "expansion").mkdir(parents=True)
    with open(root / "maps" / "expansion" / f"{NAME}.json", "w") as f:
        json.dump(map_json(m, 0), f)
    nm = NuScenesMap(dataroot=str(root), map_name=NAME)
    polys = {layer: [nm.extract_polygon(t) for rec in getattr(nm, layer)
                     for t in (rec["polygon_tokens"] if layer == "drivable_area" else [rec["polygon_token"]])]
             for layer in nm.non_geometric_polygon_layers + ["lane_connector"]}
    return m, nm, polys


def test_layer_counts_near_the_real_map(real_map):
    """As the devkit's test_layer_stats counts them (json_obj, non_geometric_layers)."""
    _, nm, _ = real_map
    counts = {layer: len(nm.json_obj[layer]) for layer in nm.non_geometric_layers}
    ref = REAL_LAYER_COUNTS[NAME]
    assert set(counts) == set(ref)
    for layer, n in ref.items():
        if layer == "drivable_area":
            assert 1 <= counts[layer] <= 5
        else:
            assert abs(counts[layer] / n - 1) <= TOLERANCE, (layer, counts[layer], n)
    # Lane connectors through every junction: four-way intersections have 12 or more (through,
    # far and near turns from each arm), T-junctions 6 or more.
    assert len(nm.lane_connector) > 2 * len(nm.lane)


def test_canvas_and_geometry(real_map):
    m, nm, polys = real_map
    assert tuple(nm.canvas_edge) == REAL_CANVAS[NAME] == m.canvas
    xy = np.array([(n["x"], n["y"]) for n in nm.node])
    assert (xy > 0).all() and (xy < np.array(nm.canvas_edge)).all()
    assert np.ptp(xy[:, 0]) > 2500 and np.ptp(xy[:, 1]) > 1700  # a street grid over the whole canvas
    for layer, ps in polys.items():
        assert shapely.is_valid(np.asarray(ps, dtype=object)).all(), layer
    # One connected drivable area: the streets, with the blocks as its holes.
    assert len(nm.drivable_area) == 1 and len(polys["drivable_area"]) == 1
    assert len(polys["drivable_area"][0].interiors) > 100


def test_lane_network_is_connected_and_junctions_have_connectors(real_map):
    m, nm, polys = real_map
    assert get_disconnected_lanes(nm) == []
    junctions = [p for p, r in zip(polys["road_segment"], nm.road_segment) if r["is_intersection"]]
    assert len(junctions) == sum(s.params.kind != "straight" for s in m.sites)
    mids = shapely.points([nm.arcline_path_3[r["token"]][0]["start_pose"][:2] for r in nm.lane_connector])
    tree = shapely.STRtree(mids)
    per_junction = [len(tree.query(j.buffer(1.0), predicate="intersects")) for j in junctions]
    assert min(per_junction) >= 6
    # Every lane continues into a lane or connector unless it ends at the grid's edge.
    for rec in nm.lane:
        conn = nm.connectivity[rec["token"]]
        assert conn["incoming"] or conn["outgoing"]


def test_scene_sites_are_the_small_maps_sites(real_map):
    """The six sites scenes take place at: two of each kind, 150 m arms, routes for the simulator."""
    m, nm, polys = real_map
    small = build_map(NAME, 0)
    assert len(m.scene_sites) == 6 and m.scene_sites == m.sites[:6]
    assert sorted(s.params.kind for s in m.scene_sites) == sorted(s.params.kind for s in small.sites)
    assert all(s.routes and s.parking is not None and s.params.arm_specs is None for s in m.scene_sites)
    assert all(not s.routes for s in m.sites[6:])  # filler sites: geometry only
    lanes = shapely.STRtree(polys["lane"])
    driven = shapely.STRtree(polys["lane"] + polys["lane_connector"])
    for s in m.scene_sites:  # the scenes' routes run on the map's lanes and connectors
        pts = shapely.points(np.concatenate([r.poses[::20, :2] for r in s.routes]))
        hit, _ = driven.query(pts, predicate="intersects")
        assert set(hit.tolist()) == set(range(len(pts)))
        assert len(lanes.query(shapely.Point(*s.junction_xy).buffer(30.0))) >= 4


def test_the_option_and_its_default():
    assert MAP_SCALES == ("small", "real") and DEFAULT_MAP_SCALE == "small"
    assert SynthConfig().map_scale == SynthConfig.map_scale == DEFAULT_MAP_SCALE
    # The default is not recorded, so small-map datasets keep their bytes; "real" is.
    assert "map_scale" not in SynthConfig().summary_config()
    assert SynthConfig(map_scale="real").summary_config() == asdict(SynthConfig(map_scale="real"))
    with pytest.raises(ValueError, match="map scale"):
        build_map(NAME, 0, "huge")
