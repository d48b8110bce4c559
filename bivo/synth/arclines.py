"""Site-local frames and the devkit's arcline paths.

:class:`Frame` moves site-local geometry (metres, the site frame of :mod:`.layout`) to world
coordinates; :func:`straight_arc` and :func:`turn_arc` write lane centre lines as the map
expansion's arcline paths (world frame, headings in radians); :func:`densify` samples them
every :data:`ROUTE_STEP_M` metres exactly as the devkit does.
"""

from __future__ import annotations

import math

import numpy as np
from shapely.geometry import LineString, Polygon

from bivo.data.lanes import discretize_lanes

STRAIGHT_RADIUS = 999.999  # the devkit's convention for a straight arcline path
ROUTE_STEP_M = 0.25  # spacing of densified route poses (m)


def rotation(yaw: float) -> np.ndarray:
    """[2, 2] matrix turning vectors counter-clockwise by `yaw` (rad)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def wrap_angle(a: float) -> float:
    """Angle `a` (rad) wrapped into [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


class Frame:
    """Site-local -> world transform of a site pose (world x, y in metres, yaw in radians)."""

    def __init__(self, pose: tuple[float, float, float]):
        self.o = np.array(pose[:2], dtype=float)
        self.yaw = float(pose[2])
        self.R = rotation(self.yaw)

    def pt(self, xy) -> np.ndarray:
        """World xy of site-local points `xy` ([2] or [N, 2], m)."""
        return np.asarray(xy, dtype=float) @ self.R.T + self.o

    def poly(self, p: Polygon) -> Polygon:
        """A site-local polygon (holes included) in world coordinates."""
        ext = self.pt(np.asarray(p.exterior.coords))
        holes = [self.pt(np.asarray(h.coords)) for h in p.interiors]
        return Polygon(ext, holes)

    def line(self, xy) -> LineString:
        """A site-local polyline ([N, 2], m) as a world line."""
        return LineString(self.pt(xy))

    def heading(self, h: float) -> float:
        """World heading (rad) of the site-local heading `h` (rad)."""
        return wrap_angle(h + self.yaw)


def straight_arc(start: np.ndarray, heading: float, length: float) -> dict:
    """Arcline path of a straight piece: world start xy (m), heading (rad), length (m)."""
    end = start + length * np.array([math.cos(heading), math.sin(heading)])
    return {
        "start_pose": [float(start[0]), float(start[1]), float(heading)],
        "end_pose": [float(end[0]), float(end[1]), float(heading)],
        "shape": "LSR",
        "radius": STRAIGHT_RADIUS,
        "segment_length": [0.0, float(length), 0.0],
    }


def turn_arc(start: np.ndarray, h0: float, end: np.ndarray, h1: float) -> dict:
    """Arcline path for a 90-degree turn: an arc and a straight piece, in either order.

    World start and end xy (m) with their headings `h0`, `h1` (rad).
    """
    d = rotation(-h0) @ (end - start)
    dx, dy = float(d[0]), float(d[1])
    left = wrap_angle(h1 - h0) > 0
    ady = abs(dy)
    if ady >= dx:  # arc first, then straight
        radius, seg = dx, [dx * math.pi / 2, ady - dx, 0.0]
    else:  # straight first, then arc
        radius, seg = ady, [0.0, dx - ady, ady * math.pi / 2]
    return {
        "start_pose": [float(start[0]), float(start[1]), float(h0)],
        "end_pose": [float(end[0]), float(end[1]), float(h1)],
        "shape": "LSL" if left else "RSR",
        "radius": float(radius),
        "segment_length": [float(s) for s in seg],
    }


def densify(arclines: list[dict]) -> np.ndarray:
    """[P, 3] world x, y (m), yaw (rad) every `ROUTE_STEP_M` along one path of arcline pieces."""
    return densify_many([arclines])[0]


def densify_many(paths: list[list[dict]]) -> list[np.ndarray]:
    """Poses every `ROUTE_STEP_M` along each path (the devkit's discretize_lane, bit for bit)."""
    out = []
    for poses in discretize_lanes(paths, ROUTE_STEP_M):
        # Consecutive arcline pieces repeat their joint; drop zero-length steps.
        keep = np.ones(len(poses), bool)
        keep[1:] = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1) > 1e-6
        out.append(poses[keep])
    return out
