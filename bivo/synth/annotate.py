"""What the synthetic ego's sensors saw: a 2.5-D cast from LIDAR_TOP, and the annotation it allows.

nuScenes has boxes only for objects its sensors saw at some point of a scene; annotators follow
an object through short occlusions (so some boxes have no lidar points), and an object that no
sensor ever saw is not in the data. Here, at every keyframe, rays go from LIDAR_TOP (the
`calibrated_sensor` record: 0.94 m ahead of the ego pose, 1.84 m up) to sample points on each
box (five points of its footprint at three heights); a ray is blocked when it passes through
another box's footprint below that box's height (boxes are prisms from the ground). The
visible fraction of the points gives

- ``visibility``: the nuScenes visibility token (1: 0-40 %, 2: 40-60 %, 3: 60-80 %, 4: 80-100 %);
- ``num_lidar_pts``: the visible fraction times the points a 32-beam lidar (0.33 deg x 1.33 deg
  per point) puts on the box's silhouette at that range;
- ``sighted``: some sample point visible within the annotation range.

An instance is annotated at every keyframe from its first to its last sighting where it is
within range (minus the far-range drop-outs of :func:`annotated_keyframes`). This 2.5-D view
is the annotation's only; the cache's occlusion labels are bivo's own 2-D line of sight
(`bivo.data.occlusion`), which sees over nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bivo.synth.sight import clip_to_slab

LIDAR_OFFSET_M = (0.943713, 1.84023)  # forward offset from the ego pose, height (the calibrated_sensor record)
POINT_AREA_SR = np.deg2rad(0.33) * np.deg2rad(1.33)  # solid angle per lidar point (HDL-32E at 20 Hz)
_FOOT = np.array([[0.0, 0.0], [0.35, 0.35], [0.35, -0.35], [-0.35, 0.35], [-0.35, -0.35]])  # x/length, y/width
_HEIGHTS = np.array([0.3, 0.7, 0.95])  # fractions of the box height


@dataclass
class SensorView:
    """Per agent and keyframe [A, K]: visible fraction, lidar points, visibility token (1-4), sighted."""

    visible_fraction: np.ndarray
    num_lidar_pts: np.ndarray
    visibility: np.ndarray
    sighted: np.ndarray
    distance: np.ndarray  # ego pose to box centre (m)


def _blocked(sensor: np.ndarray, pts: np.ndarray, boxes: np.ndarray, owner: np.ndarray) -> np.ndarray:
    """bool [P]: whether the segment sensor (x, y, z) -> pts [P, 3] passes through a box below its top.

    ``boxes`` [B, 6]: x, y, yaw, width, length, height; ``owner`` [P]: the box each point lies
    on (never blocks its own points).
    """
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    # Segment ends in every box's frame: [P, B].
    def local(x, y):
        dx, dy = x[:, None] - boxes[None, :, 0], y[:, None] - boxes[None, :, 1]
        return c * dx + s * dy, -s * dx + c * dy

    ax, ay = local(np.full(len(pts), sensor[0]), np.full(len(pts), sensor[1]))
    bx, by = local(pts[:, 0], pts[:, 1])
    t0 = np.zeros(ax.shape)
    t1 = np.ones(ax.shape)
    for a, b, half in ((ax, bx, boxes[:, 4] / 2), (ay, by, boxes[:, 3] / 2)):
        t0, t1 = clip_to_slab(a, b, half, t0, t1)
    hit = t0 < t1
    z0 = sensor[2] + t0 * (pts[:, 2:3] - sensor[2])
    z1 = sensor[2] + t1 * (pts[:, 2:3] - sensor[2])
    hit &= np.minimum(z0, z1) < boxes[None, :, 5]
    hit[np.arange(len(pts)), owner] = False
    return hit.any(1)


def sensor_view(ego: np.ndarray, xy: np.ndarray, yaw: np.ndarray, size: np.ndarray, present: np.ndarray,
                range_m: float) -> SensorView:
    """The cast for A agents over K keyframes.

    ``ego`` [K, 3] world pose; ``xy`` [A, K, 2], ``yaw`` [A, K], ``present`` [A, K] bool;
    ``size`` [A, 3] width, length, height (m). Boxes beyond ``range_m`` + 10 m neither count
    nor block.
    """
    A, K = present.shape
    vis = np.zeros((A, K))
    dist = np.hypot(xy[..., 0] - ego[None, :, 0], xy[..., 1] - ego[None, :, 1])
    npts = len(_FOOT) * len(_HEIGHTS)
    for k in range(K):
        idx = np.flatnonzero(present[:, k] & (dist[:, k] < range_m + 10.0))
        if not len(idx):
            continue
        ex, ey, eyaw = ego[k]
        sensor = np.array([ex + LIDAR_OFFSET_M[0] * np.cos(eyaw), ey + LIDAR_OFFSET_M[0] * np.sin(eyaw),
                           LIDAR_OFFSET_M[1]])
        boxes = np.column_stack([xy[idx, k], yaw[idx, k], size[idx]])
        c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
        fx = _FOOT[None, :, 0] * boxes[:, 4:5]  # [B, 5]
        fy = _FOOT[None, :, 1] * boxes[:, 3:4]
        px = boxes[:, 0:1] + c[:, None] * fx - s[:, None] * fy
        py = boxes[:, 1:2] + s[:, None] * fx + c[:, None] * fy
        pz = _HEIGHTS[None, :] * boxes[:, 5:6]  # [B, 2]
        pts = np.stack([np.repeat(px, len(_HEIGHTS), 1), np.repeat(py, len(_HEIGHTS), 1),
                        np.tile(pz, (1, len(_FOOT)))], -1).reshape(-1, 3)
        owner = np.repeat(np.arange(len(idx)), npts)
        seen = ~_blocked(sensor, pts, boxes, owner)
        vis[idx, k] = seen.reshape(len(idx), npts).mean(1)
    # Lidar points: the visible fraction of the silhouette's solid angle.
    rel = np.arctan2(xy[..., 1] - ego[None, :, 1], xy[..., 0] - ego[None, :, 0]) - yaw
    width_seen = np.abs(size[:, None, 1] * np.sin(rel)) + np.abs(size[:, None, 0] * np.cos(rel))
    solid = width_seen * size[:, None, 2] / np.maximum(dist, 1.0) ** 2
    pts = np.where(present, np.round(vis * solid / POINT_AREA_SR), 0).astype(np.int64)
    inside = present & (dist < range_m)
    visibility = np.select([vis >= 0.8, vis >= 0.6, vis >= 0.4], [4, 3, 2], 1)
    return SensorView(vis, pts, visibility, inside & (vis > 0), dist)


def annotated_keyframes(view: SensorView, present: np.ndarray, range_m: float, dropout_range_m: float,
                        dropout_prob: float, rng: np.random.Generator) -> np.ndarray:
    """bool [A, K]: keyframes with a box, from each instance's first to its last sighting.

    Within that span an instance is annotated wherever it is present and within ``range_m``;
    beyond ``dropout_range_m`` a box drops out with ``dropout_prob`` (annotators miss some far
    objects, so tracks have gaps). One draw per agent and
    keyframe from ``rng``, in agent order.
    """
    A, K = present.shape
    keep = np.zeros((A, K), bool)
    ks = np.arange(K)
    for a in range(A):
        drop = rng.random(K) < dropout_prob
        seen = np.flatnonzero(view.sighted[a])
        if not len(seen):
            continue
        span = (ks >= seen[0]) & (ks <= seen[-1])
        keep[a] = span & present[a] & (view.distance[a] < range_m)
        keep[a] &= ~(drop & (view.distance[a] > dropout_range_m))
    return keep
