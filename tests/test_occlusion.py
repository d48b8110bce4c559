"""Line of sight (both rules) against brute-force references written here, independently of the traversals."""

import numpy as np
import pytest
import shapely

from bivo.data.geometry import rasterize_boxes
from bivo.data.grid import GridSpec, ego_grid
from bivo.data.occlusion import (
    FREE,
    OCCLUDED,
    OCCUPIED,
    line_of_sight,
    ray_angles,
    ray_visible_cells,
    visible_cells,
)

RNG = np.random.default_rng(1234)


def cell_squares(grid: GridSpec) -> np.ndarray:
    """[H*W, 4] = (x0, x1, y0, y1) of every cell square, metres."""
    h, w = grid.shape
    res = grid.resolution_m
    rows, cols = np.divmod(np.arange(h * w), w)
    x0 = grid.x_min + cols * res
    y1 = grid.y_max - rows * res
    return np.stack([x0, x0 + res, y1 - res, y1], axis=1)


def diagonal_pairs(occupied: np.ndarray, grid: GridSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Occupied diagonal neighbours (flat a, flat b) and their shared corner [n, 2] (metres)."""
    h, w = grid.shape
    res = grid.resolution_m
    a, b, k = [], [], []
    for dc in (1, -1):  # b is one row down and one column right / left of a
        r, c = np.nonzero(occupied[:-1, max(0, -dc) : w - max(0, dc)])
        c = c + max(0, -dc)
        both = occupied[r + 1, c + dc]
        r, c = r[both], c[both]
        a.append(r * w + c)
        b.append((r + 1) * w + c + dc)
        k.append(np.stack([grid.x_min + (c + max(dc, 0)) * res, grid.y_max - (r + 1) * res], axis=1))
    return np.concatenate(a), np.concatenate(b), np.concatenate(k).reshape(-1, 2)


def brute_shapely(occupied: np.ndarray, grid: GridSpec, origin=(0.0, 0.0)) -> np.ndarray:
    """The documented rule with shapely's exact predicates, every segment against every square."""
    h, w = grid.shape
    sq = cell_squares(grid)
    squares = shapely.box(sq[:, 0], sq[:, 2], sq[:, 1], sq[:, 3])
    o = shapely.Point(origin)
    centres = grid.cell_centers().reshape(-1, 2)
    segs = shapely.linestrings(np.stack([np.broadcast_to(origin, centres.shape), centres], axis=1))
    occ = occupied.reshape(-1)
    exempt = shapely.intersects(squares, o)  # cells whose closed square holds the observer
    blockers = np.flatnonzero(occ & ~exempt)
    t, b = np.meshgrid(np.arange(h * w), blockers, indexing="ij")
    t, b = t.ravel(), b.ravel()
    sel = t != b
    t, b = t[sel], b[sel]
    hit = shapely.relate_pattern(segs[t], squares[b], "T********")  # interiors meet
    blocked = np.zeros(h * w, bool)
    blocked[t[hit]] = True
    a, b2, k = diagonal_pairs(occupied, grid)
    if len(a):
        t, p = np.meshgrid(np.arange(h * w), np.arange(len(a)), indexing="ij")
        t, p = t.ravel(), p.ravel()
        through = shapely.contains(segs[t], shapely.points(k[p]))  # on the open segment
        meets_a = shapely.relate_pattern(segs[t], squares[a[p]], "T********")
        meets_b = shapely.relate_pattern(segs[t], squares[b2[p]], "T********")
        crack = through & ~meets_a & ~meets_b
        blocked[t[crack]] = True
    return ~blocked.reshape(h, w)


def brute_slab(occupied: np.ndarray, grid: GridSpec, origin=(0.0, 0.0)) -> np.ndarray:
    """The same rule by slab clipping in numpy (for full-size grids)."""
    h, w = grid.shape
    ox, oy = origin
    sq = cell_squares(grid)
    centres = grid.cell_centers().reshape(-1, 2)
    d = centres - [ox, oy]

    def meets(targets: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """Open segment O->centre(target) meets the open square of cell, pairwise [T, C]."""
        lo, hi = (
            np.full((2, len(targets), len(cells)), -np.inf),
            np.full((2, len(targets), len(cells)), np.inf),
        )
        for ax, (o_, (i0, i1)) in enumerate(((ox, (0, 1)), (oy, (2, 3)))):
            dd = d[targets, ax][:, None]
            a0, a1 = sq[cells, i0][None, :], sq[cells, i1][None, :]
            with np.errstate(divide="ignore", invalid="ignore"):
                t0, t1 = (a0 - o_) / dd, (a1 - o_) / dd
            moving = dd != 0
            inside = (a0 < o_) & (o_ < a1)
            lo[ax] = np.where(moving, np.minimum(t0, t1), np.where(inside, -np.inf, np.inf))
            hi[ax] = np.where(moving, np.maximum(t0, t1), np.where(inside, np.inf, -np.inf))
        t_in, t_out = lo.max(axis=0), hi.min(axis=0)
        return (t_in < t_out) & (t_in < 1) & (t_out > 0)

    occ = occupied.reshape(-1)
    exempt = (sq[:, 0] <= ox) & (ox <= sq[:, 1]) & (sq[:, 2] <= oy) & (oy <= sq[:, 3])
    blockers = np.flatnonzero(occ & ~exempt)
    targets = np.arange(h * w)
    hit = meets(targets, blockers) & (targets[:, None] != blockers[None, :])
    blocked = hit.any(axis=1)
    a, b, k = diagonal_pairs(occupied, grid)
    if len(a):
        rel = k[None, :, :] - [ox, oy]
        cross = d[:, None, 0] * rel[..., 1] - d[:, None, 1] * rel[..., 0]
        dot = (d[:, None, :] * rel).sum(-1)
        through = (cross == 0) & (dot > 0) & (dot < (d * d).sum(-1)[:, None])
        crack = through & ~meets(targets, a) & ~meets(targets, b)
        blocked |= crack.any(axis=1)
    return ~blocked.reshape(h, w)


def brute_rays(occupied: np.ndarray, grid: GridSpec, origin=(0.0, 0.0), step: float = 0.01) -> np.ndarray:
    """The "rays" rule by slab clipping: every ray against every cell, in numpy.

    Ray k meets cell c's open square on the parameter interval (t_in, t_out); it stops at the
    smallest t_in of an occupied cell that does not hold the observer, and reaches every cell
    it meets with t_in at or before that.
    """
    h, w = grid.shape
    ox, oy = origin
    sq = cell_squares(grid)
    th = ray_angles(step)
    d = np.stack([np.cos(th), np.sin(th)], 1)
    lo = np.full((2, len(th), h * w), -np.inf)
    hi = np.full((2, len(th), h * w), np.inf)
    for ax, (o_, (i0, i1)) in enumerate(((ox, (0, 1)), (oy, (2, 3)))):
        dd = d[:, ax][:, None]
        a0, a1 = sq[:, i0][None, :], sq[:, i1][None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (a0 - o_) / dd, (a1 - o_) / dd
        moving = dd != 0
        inside = (a0 < o_) & (o_ < a1)
        lo[ax] = np.where(moving, np.minimum(t0, t1), np.where(inside, -np.inf, np.inf))
        hi[ax] = np.where(moving, np.maximum(t0, t1), np.where(inside, np.inf, -np.inf))
    t_in, t_out = lo.max(axis=0), hi.min(axis=0)
    meets = (t_in < t_out) & (t_out > 0)
    exempt = (sq[:, 0] <= ox) & (ox <= sq[:, 1]) & (sq[:, 2] <= oy) & (oy <= sq[:, 3])
    stop = np.where(meets & (occupied.reshape(-1) & ~exempt)[None], t_in, np.inf).min(axis=1, keepdims=True)
    return (meets & (np.maximum(t_in, 0) <= stop)).any(axis=0).reshape(h, w)


def brute_rays_shapely(occupied: np.ndarray, grid: GridSpec, origin=(0.0, 0.0), step: float = 0.01) -> np.ndarray:
    """The "rays" rule with shapely's predicates: where each ray's line enters each square's interior."""
    h, w = grid.shape
    sq = cell_squares(grid)
    squares = shapely.box(sq[:, 0], sq[:, 2], sq[:, 1], sq[:, 3])
    far = 4 * (grid.x_max - grid.x_min + grid.y_max - grid.y_min)
    th = ray_angles(step)
    o = np.asarray(origin, float)
    rays = shapely.linestrings(np.stack([np.broadcast_to(o, (len(th), 2)),
                                         o + far * np.stack([np.cos(th), np.sin(th)], 1)], axis=1))
    r, c = np.meshgrid(np.arange(len(th)), np.arange(h * w), indexing="ij")
    r, c = r.ravel(), c.ravel()
    meets = shapely.relate_pattern(rays[r], squares[c], "T********")
    r, c = r[meets], c[meets]
    # Where the ray enters the square: the smallest distance from O over the intersection's points.
    inter = shapely.intersection(rays[r], squares[c])
    t_in = np.array([min(np.hypot(*(np.asarray(g.coords) - o).T)) for g in inter])
    exempt = shapely.intersects(squares, shapely.Point(o))
    blocks = occupied.reshape(-1)[c] & ~exempt[c]
    stop = np.full(len(th), np.inf)
    np.minimum.at(stop, r[blocks], t_in[blocks])
    reached = t_in <= stop[r] + 1e-9
    out = np.zeros(h * w, bool)
    out[c[reached]] = True
    return out.reshape(h, w)


def random_occupancy(grid: GridSpec, n_boxes: int, sprinkle: float) -> np.ndarray:
    """Rasterized random agents plus isolated cells (which make many diagonal cracks)."""
    lo = [grid.x_min, grid.y_min]
    hi = [grid.x_max, grid.y_max]
    c = RNG.uniform(lo, hi, size=(n_boxes, 2))
    sizes = RNG.uniform([0.3, 0.3], [3.0, 10.0], size=(n_boxes, 2))
    lab = rasterize_boxes(c, RNG.uniform(-np.pi, np.pi, n_boxes), sizes, grid)
    return (lab >= 0) | (RNG.random(grid.shape) < sprinkle)


@pytest.mark.parametrize(
    "grid, origin",
    [
        (GridSpec(1.0, -6.0, 14.0, -8.0, 8.0), (0.0, 0.0)),  # origin on a cell corner, as the ego's
        (GridSpec(0.5, -3.0, 7.0, -4.0, 4.0), (0.0, 0.0)),
        (GridSpec(1.0, -6.0, 14.0, -8.0, 8.0), (0.3671875, -0.2109375)),  # inside a cell (binary fractions)
        (GridSpec(1.0, -6.0, 14.0, -8.0, 8.0), (0.5, 2.0)),  # on a row line, a column's centre line
        (GridSpec(1.0, 2.0, 14.0, -3.0, 5.0), (0.0, 0.0)),  # observer outside the grid
    ],
)
def test_random_frames_equal_shapely_brute_force(grid, origin):
    n_ties = 0
    for i in range(8):
        occ = random_occupancy(grid, n_boxes=6, sprinkle=0.04 + 0.02 * i)
        got = visible_cells(occ, grid, origin)
        ref = brute_shapely(occ, grid, origin)
        np.testing.assert_array_equal(got, ref)
        n_ties += int((got != visible_cells(np.zeros_like(occ), grid, origin)).sum())
    assert n_ties > 0  # the frames do shadow something


def test_full_ego_frames_equal_slab_brute_force():
    g = ego_grid()
    for n in (10, 40):
        occ = random_occupancy(g, n_boxes=n, sprinkle=0.005)
        np.testing.assert_array_equal(visible_cells(occ, g), brute_slab(occ, g))


def test_slab_and_shapely_references_agree():
    g = GridSpec(1.0, -5.0, 9.0, -6.0, 6.0)
    occ = random_occupancy(g, n_boxes=4, sprinkle=0.1)
    np.testing.assert_array_equal(brute_slab(occ, g), brute_shapely(occ, g))


def _cell(grid: GridSpec, x: float, y: float) -> tuple[int, int]:
    r, c, inside = grid.points_to_cells([x, y])
    assert inside
    return int(r), int(c)


def test_truck_hides_car_behind_it():
    g = ego_grid()
    centres = np.array([[20.0, 0.0], [35.0, 0.0]])
    sizes = np.array([[2.5, 10.0], [1.8, 4.5]])  # (width, length)
    lab = rasterize_boxes(centres, np.zeros(2), sizes, g)
    obs, vis = line_of_sight(lab, g, 2)
    np.testing.assert_array_equal(vis, [True, False])
    assert (obs[lab == 0] == OCCUPIED).all() and (lab == 0).sum() == 20
    assert (obs[lab == 1] == OCCLUDED).all()
    for x, y in [(30.5, 0.5), (30.5, -0.5), (50.5, 2.5), (59.5, -0.5)]:  # in the truck's shadow
        assert obs[_cell(g, x, y)] == OCCLUDED
    for x, y in [(20.5, 5.5), (20.5, -5.5), (35.5, 4.5), (10.5, 0.5), (14.5, 0.5)]:  # beside, in front
        assert obs[_cell(g, x, y)] == FREE


def test_thin_pedestrian_at_range():
    g = ego_grid()
    bearing = 0.05
    ped = np.array([55.0, 58.0])[:, None] * [np.cos(bearing), np.sin(bearing)]
    lab = rasterize_boxes(ped, [0.3, 0.3], [[0.7, 0.7]] * 2, g)
    assert (lab == 0).sum() == 1 and (lab == 1).sum() == 1  # each keeps the cell under its centre
    assert lab[_cell(g, *ped[0])] == 0 and lab[_cell(g, *ped[1])] == 1
    obs, vis = line_of_sight(np.where(lab == 1, -1, lab), g, 1, rule="centres")  # the first one alone
    assert vis.tolist() == [True] and obs[lab == 0].tolist() == [OCCUPIED]
    obs, vis = line_of_sight(lab, g, 2, rule="centres")
    assert vis.tolist() == [True, False]
    assert obs[lab == 0].tolist() == [OCCUPIED] and obs[lab == 1].tolist() == [OCCLUDED]
    # The rays 0.01 rad apart: at bearing 0.05 the first one still hides the second, at bearing
    # 0.07 (cells [54, 55] x [3, 4] and [57, 58] x [4, 5]) a ray passes beside it and reaches it.
    for b, expect in ((bearing, [True, False]), (0.07, [True, True])):
        lab = rasterize_boxes(np.array([55.0, 58.0])[:, None] * [np.cos(b), np.sin(b)], [0.3, 0.3],
                              [[0.7, 0.7]] * 2, g)
        obs, vis = line_of_sight(lab, g, 2, rule="rays")
        assert vis.tolist() == expect == [bool(brute_rays(lab >= 0, g)[lab == i].any()) for i in range(2)]


def test_ego_cells_do_not_block():
    g = ego_grid()
    occ = np.zeros(g.shape, bool)
    occ[39:41, 19:21] = True  # the four cells that touch the ego centre (0, 0)
    assert visible_cells(occ, g).all()
    occ[40, 21] = True  # a cell just ahead-right of them does block
    assert not visible_cells(occ, g).all()
    # An observer inside a cell: that cell is exempt, its neighbours are not.
    occ = np.zeros(g.shape, bool)
    occ[39, 20] = True  # x in [0, 1], y in [0, 1]
    assert visible_cells(occ, g, origin_xy=(0.5, 0.5)).all()
    assert not visible_cells(occ, g, origin_xy=(1.5, 0.5)).all()


def test_boundary_rule_graze_and_crack():
    g = GridSpec(1.0, -5.0, 5.0, -5.0, 5.0)
    occ = np.zeros(g.shape, bool)
    occ[_cell(g, 1.5, 0.5)] = True  # square [1, 2] x [0, 1]
    vis = visible_cells(occ, g)
    # The ray to (1.5, 1.5) or (2.5, 2.5) only touches the corner (1, 1): not blocked.
    assert vis[_cell(g, 1.5, 1.5)] and vis[_cell(g, 2.5, 2.5)]
    assert not vis[_cell(g, 2.5, 0.5)] and not vis[_cell(g, 4.5, 1.5)]
    occ[_cell(g, 0.5, 1.5)] = True  # square [0, 1] x [1, 2]: a diagonal crack at (1, 1)
    vis = visible_cells(occ, g)
    assert not vis[_cell(g, 1.5, 1.5)] and not vis[_cell(g, 2.5, 2.5)] and not vis[_cell(g, 4.5, 4.5)]
    # The occupied cells themselves are the first hit on their rays.
    assert vis[_cell(g, 1.5, 0.5)] and vis[_cell(g, 0.5, 1.5)]


@pytest.mark.parametrize("rule", ["centres", "rays"])
def test_line_of_sight_codes_match_definition(rule):
    g = GridSpec(1.0, -6.0, 14.0, -8.0, 8.0)
    n = 12
    lab = rasterize_boxes(
        RNG.uniform([-6, -8], [16, 8], (n, 2)),
        RNG.uniform(-3, 3, n),
        RNG.uniform([0.5, 1], [2.5, 6], (n, 2)),
        g,
    )
    obs, vis = line_of_sight(lab, g, n, rule=rule)
    ref_vis = brute_shapely(lab >= 0, g) if rule == "centres" else brute_rays_shapely(lab >= 0, g)
    expected_agents = np.array([(ref_vis & (lab == i)).any() for i in range(n)])
    np.testing.assert_array_equal(vis, expected_agents)
    expected = np.where(ref_vis, FREE, OCCLUDED)
    for i in range(n):
        expected[lab == i] = OCCUPIED if expected_agents[i] else OCCLUDED
    np.testing.assert_array_equal(obs, expected)
    assert obs.dtype == np.uint8 and vis.dtype == bool


def test_agents_off_grid_and_bad_input():
    g = ego_grid()
    lab = rasterize_boxes([[100.0, 0.0], [10.0, 0.0]], [0.0, 0.0], [[2.0, 4.0]] * 2, g)
    obs, vis = line_of_sight(lab, g, 3)  # agent 2 has no box at all
    assert vis.tolist() == [False, True, False]
    assert (obs == OCCUPIED).sum() == 8
    with pytest.raises(ValueError, match="n_agents"):
        line_of_sight(lab, g, 1)
    with pytest.raises(ValueError, match="shape"):
        visible_cells(np.zeros((3, 3), bool), g)


# -- the "rays" rule ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "grid, origin",
    [
        (ego_grid(), (0.0, 0.0)),  # the ego on a cell corner: the ray at angle 0 runs on a grid line
        (GridSpec(0.5, -3.0, 7.0, -4.0, 4.0), (0.0, 0.0)),
        (GridSpec(1.0, -6.0, 14.0, -8.0, 8.0), (0.3671875, -0.2109375)),  # inside a cell
        (GridSpec(1.0, -6.0, 14.0, -8.0, 8.0), (0.5, 2.0)),  # on a row line, a column's centre line
    ],
)
def test_rays_equal_slab_brute_force(grid, origin):
    for i in range(4):
        occ = random_occupancy(grid, n_boxes=6 + 10 * (grid.shape[0] > 40), sprinkle=0.01 + 0.02 * i)
        np.testing.assert_array_equal(ray_visible_cells(occ, grid, origin), brute_rays(occ, grid, origin))


def test_ray_references_agree():
    g = GridSpec(1.0, -5.0, 9.0, -6.0, 6.0)
    occ = random_occupancy(g, n_boxes=4, sprinkle=0.1)
    for step in (0.01, 0.05):
        np.testing.assert_array_equal(brute_rays(occ, g, step=step), brute_rays_shapely(occ, g, step=step))


def test_rays_reach_every_cell_of_an_empty_grid_and_a_coarse_step_leaves_holes():
    g = ego_grid()
    assert ray_visible_cells(np.zeros(g.shape, bool), g).all()  # a cell 72 m away spans > 0.01 rad
    coarse = ray_visible_cells(np.zeros(g.shape, bool), g, step_rad=0.1)
    assert not coarse.all() and coarse[40, 21]  # far cells fall between rays 0.1 rad apart; near ones do not


def test_truck_behind_car_is_seen_by_rays_but_not_by_centre_lines():
    """The issue's case: a truck 9-19 m out behind a car's corner; lines at nearby angles reach it."""
    g = ego_grid()
    centres = np.array([[13.0, 2.0], [22.0, 4.0]])
    sizes = np.array([[1.9, 4.5], [2.5, 10.0]])
    lab = rasterize_boxes(centres, np.zeros(2), sizes, g)
    _, vis_c = line_of_sight(lab, g, 2, rule="centres")
    obs, vis_r = line_of_sight(lab, g, 2, rule="rays")
    assert vis_c.tolist() == [True, False] and vis_r.tolist() == [True, True]
    seen = brute_rays(lab >= 0, g) & (lab == 1)
    assert seen.any() and not (brute_slab(lab >= 0, g) & (lab == 1)).any()
    assert (obs[lab == 1] == OCCUPIED).all()  # a visible agent's whole footprint is occupied


def test_rays_ego_cells_do_not_block_and_stacks_equal_single_frames():
    g = ego_grid()
    occ = np.zeros(g.shape, bool)
    occ[39:41, 19:21] = True  # the four cells that touch the ego centre (0, 0)
    assert ray_visible_cells(occ, g).all()
    occ[40, 21] = True
    assert not ray_visible_cells(occ, g).all()
    frames = np.stack([random_occupancy(g, n_boxes=20, sprinkle=0.002) for _ in range(3)])
    stacked = ray_visible_cells(frames, g)
    for f in range(3):
        np.testing.assert_array_equal(stacked[f], ray_visible_cells(frames[f], g))


def test_rays_need_the_observer_in_the_grid():
    with pytest.raises(ValueError, match="inside the grid"):
        ray_visible_cells(np.zeros((8, 12), bool), GridSpec(1.0, 2.0, 14.0, -3.0, 5.0))


def test_no_agents_everything_free():
    g = ego_grid()
    for rule in ("rays", "centres"):
        obs, vis = line_of_sight(np.full(g.shape, -1), g, 0, rule=rule)
        assert (obs == FREE).all() and vis.shape == (0,)
