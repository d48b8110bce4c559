import json

import numpy as np
import pytest

from bivo.data.grid import GridSpec, driver_grid, ego_grid
from bivo.errors import BivoError


def test_default_shapes():
    assert ego_grid().shape == (80, 80)
    assert driver_grid().shape == (20, 30)


def test_cell_to_frame_known_cells():
    g = ego_grid()
    m = g.cell_to_frame()
    for (row, col), xy in {
        (0, 0): (-19.5, 39.5),  # top-left: behind-left of the ego
        (79, 79): (59.5, -39.5),
        (40, 20): (0.5, -0.5),  # just ahead-right of the ego centre
        (39, 19): (-0.5, 0.5),
    }.items():
        np.testing.assert_allclose(m @ [row, col, 1], [*xy, 1])
    d = driver_grid().cell_to_frame()
    np.testing.assert_allclose(d @ [0, 0, 1], [0.5, 9.5, 1])
    np.testing.assert_allclose(d @ [19, 29, 1], [29.5, -9.5, 1])


def test_frame_to_cell_is_inverse():
    g = GridSpec(0.5, -3.0, 7.0, -2.0, 4.0)
    np.testing.assert_allclose(g.frame_to_cell() @ g.cell_to_frame(), np.eye(3), atol=1e-12)


def test_cell_centers_match_affine():
    g = GridSpec(0.25, -1.0, 2.0, -0.5, 1.5)
    h, w = g.shape
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    hom = np.stack([rows, cols, np.ones_like(rows)], -1) @ g.cell_to_frame().T
    np.testing.assert_allclose(g.cell_centers(), hom[..., :2])
    # imshow convention: x grows along columns, y shrinks along rows.
    c = g.cell_centers()
    assert (np.diff(c[..., 0], axis=1) > 0).all() and (np.diff(c[..., 1], axis=0) < 0).all()


def test_points_to_cells():
    g = ego_grid()
    rows, cols, inside = g.points_to_cells(g.cell_centers())
    h, w = g.shape
    assert inside.all()
    np.testing.assert_array_equal(rows, np.repeat(np.arange(h)[:, None], w, 1))
    np.testing.assert_array_equal(cols, np.repeat(np.arange(w)[None, :], h, 0))
    pts = np.array([[0.0, 0.0], [-20.0, 40.0], [60.0, 0.0], [0.0, -40.0], [-20.01, 0.0], [np.nan, 0.0]])
    rows, cols, inside = g.points_to_cells(pts)
    assert (rows[0], cols[0]) == (40, 20)  # a corner point goes to larger x, smaller y
    assert (rows[1], cols[1]) == (0, 0)
    np.testing.assert_array_equal(inside, [True, True, False, False, False, False])


def test_attrs_round_trip():
    g = driver_grid()
    attrs = json.loads(json.dumps(g.to_attrs()))
    assert attrs["shape"] == [20, 30]
    assert attrs["extent"] == {"x_min": 0.0, "x_max": 30.0, "y_min": -10.0, "y_max": 10.0}
    assert GridSpec.from_attrs(attrs) == g
    bad = dict(attrs, shape=[30, 20])
    with pytest.raises(BivoError, match="shape"):
        GridSpec.from_attrs(bad)
    with pytest.raises(BivoError, match="cell_to_frame"):
        GridSpec.from_attrs(dict(attrs, cell_to_frame=np.eye(3).tolist()))
    with pytest.raises(BivoError, match="malformed"):
        GridSpec.from_attrs({"resolution_m": 1.0})


def test_invalid_grids():
    with pytest.raises(ValueError):
        GridSpec(0.0, 0, 1, 0, 1)
    with pytest.raises(ValueError):
        GridSpec(1.0, 0, 2.5, 0, 1)
    with pytest.raises(ValueError):
        GridSpec(1.0, 0, 2, 1, 1)
