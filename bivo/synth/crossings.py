"""Zebra crossings against lane routes: who must still wait for a pedestrian on a crossing.

Drivers stop before a marked crossing while a pedestrian on it has yet to pass their lane
(:meth:`CrossingTable.conflicts`). World metres, seconds.
"""

from __future__ import annotations

import numpy as np

from .layout import ROUTE_STEP_M, Site
from .routes import Routes

YIELD_LANE_M = 3.0  # a pedestrian within this of a lane's crossing point is still to pass it...
YIELD_AHEAD_S = 4.0  # ...or one walking toward it who gets there this soon


class CrossingTable:
    """The site's zebra crossings against its routes: where each route crosses each one.

    ``s`` [routes, C]: arc length (m) of the route at the crossing line (nan: it does not cross);
    ``q`` [routes, C]: where, along the crossing from curb ``a`` to curb ``b`` (m).
    """

    def __init__(self, site: Site, R: Routes):
        cr = [c for c in site.crossings if c.marked]
        self.n = len(cr)
        self.a = np.array([c.a for c in cr]).reshape(-1, 2)
        d = np.array([c.b - c.a for c in cr]).reshape(-1, 2)
        self.length = np.linalg.norm(d, axis=1)
        self.u = d / np.maximum(self.length[:, None], 1e-9)
        self.nrm = np.stack([-self.u[:, 1], self.u[:, 0]], 1) if self.n else np.zeros((0, 2))
        n_routes = len(R.n)
        self.s = np.full((n_routes, self.n), np.nan)
        self.q = np.full((n_routes, self.n), np.nan)
        for r in range(n_routes):
            o, n = R.offset[r], R.n[r]
            p = np.stack([R.x[o:o + n], R.y[o:o + n]], 1)
            for c in range(self.n):
                f = (p - self.a[c]) @ self.nrm[c]
                q = (p - self.a[c]) @ self.u[c]
                hit = np.flatnonzero((np.sign(f[1:]) != np.sign(f[:-1])) & (q[1:] > 0) & (q[1:] < self.length[c]))
                if len(hit):
                    self.s[r, c] = hit[0] * ROUTE_STEP_M
                    self.q[r, c] = q[hit[0]]

    def conflicts(self, xy: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """bool [routes, C]: a pedestrian (positions xy [P, 2], velocities [P, 2]) on the crossing
        has yet to pass the route's lane (within YIELD_LANE_M of it, or walking toward it and
        there within YIELD_AHEAD_S)."""
        if not len(xy) or not self.n:
            return np.zeros(self.s.shape, bool)
        rel = xy[None, :, :] - self.a[:, None, :]  # [C, P, 2]
        q = np.einsum("cpk,ck->cp", rel, self.u)
        f = np.einsum("cpk,ck->cp", rel, self.nrm)
        uq = np.einsum("pk,ck->cp", vel, self.u)
        on = (np.abs(f) < 2.5) & (q > -0.5) & (q < self.length[:, None] + 0.5)
        road = (q > 1.0) & (q < self.length[:, None] - 1.0)
        entering = ((q <= 1.0) & (uq > 0.3)) | ((q >= self.length[:, None] - 1.0) & (uq < -0.3))
        ped = on & (road | entering)  # [C, P]
        dq = self.q[:, :, None] - q[None]  # [routes, C, P]
        soon = (dq * uq[None] > 0) & (np.abs(dq) < np.abs(uq[None]) * YIELD_AHEAD_S)
        near = np.abs(dq) < YIELD_LANE_M
        return (ped[None] & (soon | near)).any(-1) & np.isfinite(self.q)
