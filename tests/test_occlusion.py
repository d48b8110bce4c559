"""Line of sight against brute-force references written here, independently of the traversal."""

import numpy as np
import pytest
import shapely

from bivo.data.geometry import rasterize_boxes
from bivo.data.grid import GridSpec, ego_grid
from bivo.data.occlusion import FREE, OCCLUDED, OCCUPIED, line_of_sight, visible_cells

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
    obs, vis = line_of_sight(np.where(lab == 1, -1, lab), g, 1)  # the first one alone
    assert vis.tolist() == [True] and obs[lab == 0].tolist() == [OCCUPIED]
    obs, vis = line_of_sight(lab, g, 2)
    assert vis.tolist() == [True, False]
    assert obs[lab == 0].tolist() == [OCCUPIED] and obs[lab == 1].tolist() == [OCCLUDED]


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


def test_line_of_sight_codes_match_definition():
    g = GridSpec(1.0, -6.0, 14.0, -8.0, 8.0)
    n = 12
    lab = rasterize_boxes(
        RNG.uniform([-6, -8], [16, 8], (n, 2)),
        RNG.uniform(-3, 3, n),
        RNG.uniform([0.5, 1], [2.5, 6], (n, 2)),
        g,
    )
    obs, vis = line_of_sight(lab, g, n)
    ref_vis = brute_shapely(lab >= 0, g)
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
