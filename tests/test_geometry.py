import numpy as np
import pytest
import shapely
from nuscenes.eval.common.utils import quaternion_yaw
from pyquaternion import Quaternion

from bivo.data.geometry import (
    box_corners,
    poses_to_local,
    quaternion_from_yaw,
    rasterize_boxes,
    se2_matrix,
    to_local,
    transform_points,
    transform_states,
    wrap_angle,
    yaw_from_quaternion,
)
from bivo.data.grid import GridSpec, ego_grid

RNG = np.random.default_rng(7)


def test_wrap_angle():
    a = np.array([0.0, np.pi, -np.pi, 3 * np.pi / 2, -7.0, 20.0])
    w = wrap_angle(a)
    assert ((w >= -np.pi) & (w < np.pi)).all()
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert w[1] == -np.pi


def test_yaw_from_quaternion_matches_devkit():
    # Full 3D rotations (roll and pitch too); the devkit's yaw is the heading of the rotated +x.
    q = RNG.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    expected = [quaternion_yaw(Quaternion(qi)) for qi in q]
    np.testing.assert_allclose(yaw_from_quaternion(q), expected, atol=1e-9)
    np.testing.assert_allclose(yaw_from_quaternion(3.0 * q), expected, atol=1e-9)  # scale-free


def test_quaternion_yaw_round_trip():
    yaw = RNG.uniform(-np.pi, np.pi, size=(5, 7))
    q = quaternion_from_yaw(yaw)
    assert q.shape == (5, 7, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0)
    np.testing.assert_allclose(yaw_from_quaternion(q), yaw, atol=1e-12)
    np.testing.assert_allclose(
        Quaternion(*q[0, 0]).rotation_matrix[:2, :2], se2_matrix(0, 0, yaw[0, 0])[:2, :2]
    )


def test_se2_and_point_transforms():
    pose = np.array([10.0, -5.0, np.pi / 2])
    # Local +x of a frame facing +y (world) is world +y.
    np.testing.assert_allclose(transform_points([1.0, 0.0], pose), [10.0, -4.0], atol=1e-12)
    np.testing.assert_allclose(to_local([10.0, -4.0], pose), [1.0, 0.0], atol=1e-12)
    poses = RNG.normal(size=(6, 3)) * [20, 20, 3]
    pts = RNG.normal(size=(6, 9, 2)) * 30
    world = transform_points(pts, poses[:, None])
    hom = np.concatenate([pts, np.ones((6, 9, 1))], -1)
    via_matrix = np.einsum("nij,nkj->nki", se2_matrix(poses[:, 0], poses[:, 1], poses[:, 2]), hom)[..., :2]
    np.testing.assert_allclose(world, via_matrix, atol=1e-9)
    np.testing.assert_allclose(to_local(world, poses[:, None]), pts, atol=1e-9)
    assert se2_matrix(np.zeros(4), 0.0, 0.0).shape == (4, 3, 3)


def test_poses_to_local():
    ref = np.array([3.0, 4.0, 3.0])
    other = np.array([[3.0, 4.0, -3.0], [3.0 + np.cos(3.0), 4.0 + np.sin(3.0), 3.0]])
    np.testing.assert_allclose(poses_to_local(other, ref), [[0, 0, wrap_angle(-6.0)], [1, 0, 0]], atol=1e-12)


def test_transform_states_hand_case():
    pose = np.array([1.0, 2.0, np.pi / 2])
    # At (1, 3) moving along world +y at 5 m/s, braking at 1 m/s^2: straight ahead in the frame.
    s = np.array([1.0, 3.0, np.pi / 2, 0.0, 5.0, 0.0, -1.0])
    np.testing.assert_allclose(transform_states(s, pose), [1, 0, 0, 5, 0, -1, 0], atol=1e-12)


def test_transform_states_against_points():
    poses = RNG.normal(size=(4, 1, 3)) * [10, 10, 3]
    s = RNG.normal(size=(4, 5, 7)) * 10
    out = transform_states(s, poses)
    np.testing.assert_allclose(out[..., :2], to_local(s[..., :2], poses), atol=1e-9)
    # Vectors rotate only: the image of (p + v) minus the image of p.
    for k in (3, 5):
        tip = to_local(s[..., :2] + s[..., k : k + 2], poses)
        np.testing.assert_allclose(out[..., k : k + 2], tip - out[..., :2], atol=1e-9)
    np.testing.assert_allclose(np.cos(out[..., 2]), np.cos(s[..., 2] - poses[..., 2]), atol=1e-12)
    assert ((out[..., 2] >= -np.pi) & (out[..., 2] < np.pi)).all()
    s[0, 0, 3:5] = np.nan
    assert np.isnan(transform_states(s, poses)[0, 0, 3:5]).all()
    with pytest.raises(ValueError):
        transform_states(np.zeros((3, 5)), np.zeros(3))


def test_box_corners():
    c = box_corners([1.0, 2.0], 0.0, 2.0, 4.0)
    np.testing.assert_allclose(c, [[3, 3], [-1, 3], [-1, 1], [3, 1]])
    c = box_corners(np.zeros((3, 2)), np.array([0.3, 1.0, -2.0]), 1.5, np.array([4.0, 2.0, 1.0]))
    assert c.shape == (3, 4, 2)
    areas = [shapely.Polygon(ci).area for ci in c]
    np.testing.assert_allclose(areas, [6.0, 3.0, 1.5])
    assert all(shapely.Polygon(ci).exterior.is_ccw for ci in c)


def test_rasterize_axis_aligned_2x4():
    g = ego_grid()
    # width 2 (y), length 4 (x) at (10, 0): centres x in {8.5..11.5}, y in {-0.5, 0.5}.
    lab = rasterize_boxes([[10.0, 0.0]], [0.0], [[2.0, 4.0]], g)
    expected = np.full(g.shape, -1)
    expected[39:41, 28:32] = 0
    np.testing.assert_array_equal(lab, expected)
    assert lab.dtype == np.int32
    # The closed box: centres on its edges belong to it (5 x 3 cells).
    lab = rasterize_boxes([[10.5, 0.5]], [0.0], [[2.0, 4.0]], g)
    assert (lab == 0).sum() == 15


def test_rasterize_rotated_against_shapely():
    g = GridSpec(0.5, -10.0, 10.0, -8.0, 8.0)
    centres = g.cell_centers().reshape(-1, 2)
    pts = shapely.points(centres)
    for _ in range(20):
        c = RNG.uniform(-9, 9, size=2)
        yaw = RNG.uniform(-np.pi, np.pi)
        size = RNG.uniform([0.8, 1.5], [3.0, 9.0])
        lab = rasterize_boxes([c], [yaw], [size], g)
        poly = shapely.Polygon(box_corners(c, yaw, size[0], size[1]))
        expected = shapely.covers(poly, pts).reshape(g.shape)
        np.testing.assert_array_equal(lab == 0, expected)


def test_rasterize_thin_overlap_min_size_outside():
    g = ego_grid()
    # Boxes 0 and 1 share 6 cells (x centres 4.5..6.5); 3 is off the grid.
    centres = np.array([[5.0, 5.0], [5.6, 5.0], [30.0, 0.0], [100.0, 0.0], [59.99, 0.0]])
    sizes = np.array([[2.0, 4.0], [2.0, 4.0], [0.3, 0.3], [2.0, 4.0], [0.2, 0.2]])
    lab = rasterize_boxes(centres, np.zeros(5), sizes, g)
    assert (lab == 0).sum() == 8 and (lab == 1).sum() == 2  # the lower index wins the overlap
    assert (lab[:, 23:27] == 1).sum() == 0 and (lab[:, 27] == 1).sum() == 2
    rows, cols, _ = g.points_to_cells(centres[[2, 4]])
    assert lab[rows[0], cols[0]] == 2 and (lab == 2).sum() == 1  # thin: the cell under its centre
    assert lab[rows[1], cols[1]] == 4
    assert (lab == 3).sum() == 0
    # Reversed order: the other box now wins the overlap.
    lab = rasterize_boxes(centres[[1, 0]], np.zeros(2), sizes[[1, 0]], g)
    assert (lab == 0).sum() == 8 and (lab == 1).sum() == 2 and (lab[:, 23] == 1).sum() == 2
    # min_size enlarges the thin box to 1.5 m: it now covers 1 or more centres of its own.
    lab = rasterize_boxes([[30.2, 0.2]], [0.4], [[0.3, 0.3]], g, min_size_m=1.5)
    poly = shapely.Polygon(box_corners([30.2, 0.2], 0.4, 1.5, 1.5))
    expected = shapely.covers(poly, shapely.points(g.cell_centers().reshape(-1, 2))).reshape(g.shape)
    np.testing.assert_array_equal(lab == 0, expected)
    assert expected.sum() >= 1
    assert (rasterize_boxes(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), g) == -1).all()
