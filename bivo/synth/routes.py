"""Lane routes as dense polylines for vectorised lookup, and timed pedestrian waypoints.

A route is a drivable sequence of lanes through a site (:class:`~.layout.Route`); here its
centreline is resampled every ``ROUTE_STEP_M`` with a curve speed limit. World metres, radians.
"""

from __future__ import annotations

import numpy as np

from .layout import ROUTE_STEP_M, Route

LAT_ACCEL = 2.0  # comfortable lateral acceleration on turns, m/s^2


class Routes:
    """Route centrelines resampled every ROUTE_STEP_M, concatenated for vectorised lookup."""

    def __init__(self, routes: list[Route]):
        xs, ys, yaws, vlim, self.offset, self.n = [], [], [], [], [], []
        off = 0
        for r in routes:
            p = r.poses
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))])
            grid = np.arange(0.0, s[-1], ROUTE_STEP_M)
            yaw = np.unwrap(p[:, 2])
            x, y, h = np.interp(grid, s, p[:, 0]), np.interp(grid, s, p[:, 1]), np.interp(grid, s, yaw)
            kappa = np.abs(np.gradient(h, ROUTE_STEP_M))
            lim = np.sqrt(LAT_ACCEL / np.maximum(kappa, 1e-4))
            # Slow down before curves: v(s)^2 <= min_{s' >= s} (vlim(s')^2 + 2 b (s' - s)), b = 1.5.
            q = lim**2 + 3.0 * grid
            ant = np.sqrt(np.maximum(np.minimum.accumulate(q[::-1])[::-1] - 3.0 * grid, 0.0))
            xs.append(x)
            ys.append(y)
            yaws.append(h)
            vlim.append(ant)
            self.offset.append(off)
            self.n.append(len(grid))
            off += len(grid)
        self.x, self.y, self.yaw, self.vlim = (np.concatenate(a) for a in (xs, ys, yaws, vlim))
        self.offset = np.array(self.offset)
        self.n = np.array(self.n)
        self.length = (self.n - 1) * ROUTE_STEP_M

    def lookup(self, route: np.ndarray, s: np.ndarray):
        """World x, y, yaw and curve speed limit at arc length s (m) on each route."""
        f = np.clip(s / ROUTE_STEP_M, 0.0, self.n[route] - 1.001)
        i = np.floor(f).astype(int)
        t = f - i
        j = self.offset[route] + i
        x = self.x[j] * (1 - t) + self.x[j + 1] * t
        y = self.y[j] * (1 - t) + self.y[j + 1] * t
        yaw = self.yaw[j] * (1 - t) + self.yaw[j + 1] * t
        return x, y, yaw, self.vlim[j]

    def point(self, route: int, s: float) -> tuple[float, float, float]:
        x, y, yaw, _ = self.lookup(np.array([route]), np.array([s]))
        return float(x[0]), float(y[0]), float(yaw[0])

    def s_of(self, route: int, xy) -> float:
        """Arc length (m) of the route point nearest to xy."""
        o, n = self.offset[route], self.n[route]
        d = np.hypot(self.x[o:o + n] - xy[0], self.y[o:o + n] - xy[1])
        return float(np.argmin(d) * ROUTE_STEP_M)


def ped_track(times: np.ndarray, way_t: list[float], way_xy: list[np.ndarray], yaw0: float):
    """Piecewise-linear pedestrian motion through timed waypoints; stands before/after."""
    wt = np.asarray(way_t, float)
    wxy = np.asarray(way_xy, float)
    x = np.interp(times, wt, wxy[:, 0])
    y = np.interp(times, wt, wxy[:, 1])
    vx = np.gradient(x, times)
    vy = np.gradient(y, times)
    speed = np.hypot(vx, vy)
    yaw = np.where(speed > 0.2, np.arctan2(vy, vx), np.nan)
    # Standing pedestrians keep the heading they last walked with (or face yaw0).
    if np.isnan(yaw[0]):
        yaw[0] = yaw0
    idx = np.where(~np.isnan(yaw), np.arange(len(yaw)), 0)
    np.maximum.accumulate(idx, out=idx)
    return np.stack([x, y], 1), yaw[idx], speed
