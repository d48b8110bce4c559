"""Nearby lane centrelines for the planner: the cache arrays ``frames/lanes`` and ``lanes_mask``.

A :class:`LaneGraph` discretizes every lane and lane connector of a map (or only those that
the queries can touch from a region: ``bivo.data.lanereach``) ONCE from its arcline
path (the devkit's ``arcline_path_utils.discretize_lane``, computed bit for bit by
:func:`discretize_lane_array`), keeps the devkit's connectivity
(``get_outgoing_lane_ids`` / ``get_incoming_lane_ids``) and indexes all points with a
``scipy.spatial.cKDTree`` (scipy is a dependency of nuscenes-devkit).

:meth:`LaneGraph.nearby` returns, for an ego pose, ``lanes float32 [L, P, 3]`` = (x, y, yaw)
in the ego frame (metres, radians in [-pi, pi)) and ``mask bool [L, P]``. The rows are built
as follows (these rules define the public cache arrays):

1. Candidates: every lane and connector whose discretized centreline (a polyline through the
   devkit's points) passes within ``radius_m`` of the ego position. Its closest point is the
   exact projection of the ego onto that polyline.
2. Order: by the distance of that closest point to the ego (rounded to 1 cm, so lanes that
   share a point tie), then by heading agreement (cosine of the lane yaw at the closest point
   minus the ego yaw, larger first), then by lane token.
3. Rows: each candidate in turn starts rows ``back_m`` (10 m) behind its closest point, going
   back through predecessors if the lane is shorter than that behind it (the predecessor that
   turns least, then by token; no predecessor: the row starts at the lane's start). From there
   it runs forward through successors, depth-first, one row per branch, until the row is
   ``(n_points - 1) * spacing_m`` long (what P points span) or the graph ends. Successors are
   tried straightest first (smallest total turn of the successor lane), then by token; a lane
   is not entered twice in one row (loops). A candidate whose closest point already lies on an
   earlier row starts no rows of its own (they would repeat that row). Rows stop at L.
4. Points: each row is resampled every ``spacing_m`` from its start, by linear interpolation
   of the devkit's points (so every point lies on the devkit's polyline); yaw is the devkit's
   lane heading interpolated between its points. A row shorter than the full length has
   fewer points. Unused points and rows are masked out and zero.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from nuscenes.map_expansion.arcline_path_utils import compute_segment_sign, pose_at_length
from scipy.spatial import cKDTree

from bivo.data.geometry import to_local, wrap_angle
from bivo.data.grid import Bounds
from bivo.data.lanereach import LaneReach, reachable_polylines

#: One row's pieces: (lane index, from s, to s), arc lengths in metres along that lane.
Segment = tuple[int, float, float]

_EPS = 1e-6


def discretize_lanes(lanes: Sequence[Sequence[Mapping[str, Any]]], resolution_m: float) -> list[NDArray[np.float64]]:
    """The devkit's ``discretize_lane`` of each lane (a list of arcline paths), as arrays [K, 3], bit for bit.

    The same float operations in the same order as ``arcline_path_utils.discretize``, for all
    points of all lanes at once instead of one Python call chain per point (a real-scale map
    has hundreds of thousands): ``math.cos``/``math.sin`` as the devkit (numpy's may differ
    in the last bit), the devkit's own ``pose_at_length`` where a step enters the next piece
    of a path, and its step rule (at most one piece change per step). tests/test_lanes.py
    compares it with the devkit on every lane of the synthetic maps and on random paths.
    """
    # Runs of consecutive steps of one path that share a base pose and a curvature, in output
    # order: (base pose, g_s, kappa, step length, first step number in the path, steps).
    runs: list[tuple[Sequence[float], float, float, float, int, int]] = []
    sizes = []
    for lane in lanes:
        total = 0
        for path in lane:
            seg = path["segment_length"]
            path_length = sum(seg)
            n = int(max(math.ceil(path_length / resolution_m) + 1.5, 2))
            res = path_length / (n - 1)
            cumulative = (seg[0], seg[0] + seg[1], path_length + res)
            kappa = [sg / path["radius"] for sg in compute_segment_sign(path)]
            starts, g, k = [0], 0, 0
            while g < 2 and k < n:  # the first later step past the end of piece g
                st = max(k, min(n, int(cumulative[g] / res)))
                while st > k and (st - 1) * res > cumulative[g]:
                    st -= 1
                while st < n and not st * res > cumulative[g]:
                    st += 1
                if st >= n:
                    break
                starts.append(st)
                g += 1
                k = st + 1
            bounds = [*starts, n]
            for g, (k0, k1) in enumerate(zip(bounds[:-1], bounds[1:])):
                if k1 <= k0:
                    continue
                if g == 0:
                    base, g_s = path["start_pose"], 0.0
                else:
                    g_s = k0 * res
                    base = pose_at_length(path, g_s)
                runs.append((base, g_s, kappa[g], res, k0, k1 - k0))
            total += n
        sizes.append(total)
    if not runs:
        return [np.zeros((0, 3)) for _ in lanes]
    r_len = np.array([r[5] for r in runs], np.int64)

    def per_step(values: list[float]) -> NDArray[np.float64]:
        return np.repeat(np.array(values, np.float64), r_len)

    within = np.arange(int(r_len.sum())) - np.repeat(np.cumsum(r_len) - r_len, r_len)
    step_no = np.repeat(np.array([r[4] for r in runs], np.int64), r_len) + within
    kp = per_step([r[2] for r in runs])
    step = step_no * per_step([r[3] for r in runs]) - per_step([r[1] for r in runs])
    theta = kp * step
    tx, ty = 1.0 * step, 0.0 * step
    curved = np.abs(kp) >= 1e-6
    if curved.any():
        th = theta[curved].tolist()
        ct = np.fromiter(map(math.cos, th), np.float64, len(th))
        sn = np.fromiter(map(math.sin, th), np.float64, len(th))
        tx[curved] = (0.0 * (ct - 1.0) + 1.0 * sn) / kp[curved]
        ty[curved] = (1.0 * (1.0 - ct) + 0.0 * sn) / kp[curved]
    yaw0 = [float(r[0][2]) for r in runs]
    c0 = per_step(list(map(math.cos, yaw0)))
    s0 = per_step(list(map(math.sin, yaw0)))
    out = np.empty((len(step), 3), np.float64)
    out[:, 0] = c0 * tx - s0 * ty + per_step([float(r[0][0]) for r in runs])
    out[:, 1] = s0 * tx + c0 * ty + per_step([float(r[0][1]) for r in runs])
    out[:, 2] = (per_step(yaw0) + theta - -math.pi) % (2 * math.pi) + -math.pi
    return np.split(out, np.cumsum(sizes)[:-1])


def discretize_lane_array(lane: Sequence[Mapping[str, Any]], resolution_m: float) -> NDArray[np.float64]:
    """The devkit's ``discretize_lane`` of one lane as an array [K, 3], bit for bit (see :func:`discretize_lanes`)."""
    return discretize_lanes([lane], resolution_m)[0]


class LaneRow(NamedTuple):
    """One row of :meth:`LaneGraph.nearby`, as lane pieces (for inspection and tests).

    ``pieces``: ``(token, from_s_m, to_s_m)`` in driving order, arc lengths along each lane;
    ``anchor``: index of the piece on the candidate lane that started the row;
    ``distance_m``: distance from the ego to that lane's closest point (the ordering key).
    """

    pieces: tuple[tuple[str, float, float], ...]
    anchor: int
    distance_m: float


class LaneGraph:
    """Discretized lanes and connectors of one map with their connectivity (world frame, metres).

    ``tokens`` are sorted, so lane indices order like tokens. Picklable.
    """

    def __init__(
        self,
        polylines: Mapping[str, ArrayLike],
        outgoing: Mapping[str, Sequence[str]],
        incoming: Mapping[str, Sequence[str]] | None = None,
        resolution_m: float = 0.5,
    ) -> None:
        """``polylines``: token -> [K, 3] world (x, y, yaw) along the lane, in driving order.

        ``outgoing`` / ``incoming``: token -> connected tokens (unknown tokens are ignored);
        ``incoming`` defaults to the reverse of ``outgoing``. Consecutive repeated points (the
        devkit repeats the joint of two arcline pieces) are dropped; a lane left with fewer
        than 2 distinct points is left out.
        """
        lanes: dict[str, NDArray[np.float64]] = {}
        for tok, pts in polylines.items():
            p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
            if len(p) == 0:
                continue
            keep = np.ones(len(p), bool)
            keep[1:] = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1) > _EPS
            p = p[keep]
            if len(p) >= 2:
                p[:, 2] = np.unwrap(p[:, 2])  # continuous yaw, so that interpolation is right
                lanes[tok] = p
        self.tokens: tuple[str, ...] = tuple(sorted(lanes))
        self.resolution_m = float(resolution_m)
        # Set by `from_nusc_map` for a graph of part of a map: where and how far it answers.
        self.region: Bounds | None = None
        self.reach: LaneReach | None = None
        index = {t: i for i, t in enumerate(self.tokens)}
        self._index = index
        pts = [lanes[t] for t in self.tokens]
        counts = np.array([len(p) for p in pts], dtype=np.int64)
        self._start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)  # CSR offsets
        self._points = np.concatenate(pts) if pts else np.zeros((0, 3))
        self._lane_of = np.repeat(np.arange(len(pts), dtype=np.int64), counts)
        s = [np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))]) for p in pts]
        self._s = np.concatenate(s) if s else np.zeros(0)
        self.lengths = np.array([x[-1] for x in s], dtype=np.float64)
        # A strictly increasing key over all points (lane base + s) for one global searchsorted.
        self._base = np.concatenate([[0.0], np.cumsum(self.lengths + 1.0)])[:-1]
        self._key = self._base[self._lane_of] + self._s
        seg = np.linalg.norm(np.diff(self._points[:, :2], axis=0), axis=1) if len(self._points) > 1 else [0.0]
        same = self._lane_of[1:] == self._lane_of[:-1] if len(self._points) > 1 else np.zeros(1, bool)
        # Any point within r of a polyline has a vertex within r + half the longest segment.
        self._pad = 0.5 * float(np.max(np.where(same, seg, 0.0), initial=0.0)) + _EPS
        self._tree = cKDTree(self._points[:, :2]) if len(self._points) else None

        turn = np.array([wrap_angle(p[-1, 2] - p[0, 2]) for p in pts]) if pts else np.zeros(0)
        self._turn = np.abs(turn)

        def ordered(links: Sequence[str]) -> tuple[int, ...]:
            ids = {index[t] for t in links if t in index}
            return tuple(sorted(ids, key=lambda i: (round(float(self._turn[i]), 6), i)))

        self._succ = tuple(ordered(outgoing.get(t, ())) for t in self.tokens)
        if incoming is None:
            rev: dict[str, list[str]] = {t: [] for t in self.tokens}
            for t in self.tokens:
                for o in outgoing.get(t, ()):
                    if o in rev:
                        rev[o].append(t)
            incoming = rev
        self._pred = tuple(ordered(incoming.get(t, ())) for t in self.tokens)

    @classmethod
    def from_nusc_map(
        cls, nusc_map: Any, resolution_m: float = 0.5, region: Bounds | None = None, reach: LaneReach | None = None
    ) -> LaneGraph:
        """Discretize the lanes and lane connectors of a devkit ``NuScenesMap`` (once per map).

        ``region`` (world bounds of the ego positions to be queried, m) with ``reach``: only the
        lanes that :meth:`nearby` can touch there (``bivo.data.lanereach``); its rows inside
        ``region`` are the whole map's (the points too, but for the key rounding noted in
        ``_interpolate``), and :meth:`nearby` refuses a pose outside it or a longer reach.
        Without ``region``: every lane.
        """
        paths = {}
        for rec in list(nusc_map.lane) + list(nusc_map.lane_connector):
            path = nusc_map.arcline_path_3.get(rec["token"], [])
            if path:
                paths[rec["token"]] = path
        conn = nusc_map.connectivity
        if region is None:
            polylines = dict(zip(paths, discretize_lanes(list(paths.values()), resolution_m)))
        else:
            if reach is None:
                raise ValueError("a region-limited LaneGraph needs the reach of its queries")
            polylines = reachable_polylines(paths, conn, region, reach,
                                            lambda p: discretize_lanes(p, resolution_m))
        outgoing = {t: conn[t]["outgoing"] for t in polylines if t in conn}
        incoming = {t: conn[t]["incoming"] for t in polylines if t in conn}
        graph = cls(polylines, outgoing, incoming, resolution_m)
        if region is not None:
            graph.region, graph.reach = tuple(float(v) for v in region), reach
        return graph

    def holds(self, region: Bounds | None, reach: LaneReach) -> bool:
        """Whether :meth:`nearby` with ``reach`` answers as the whole map's graph for positions in ``region`` (m)."""
        if self.region is None or self.reach is None:
            return True
        if region is None:
            return False
        (x0, y0, x1, y1), (a0, b0, a1, b1) = self.region, region
        return self.reach.covers(reach) and x0 <= a0 and y0 <= b0 and a1 <= x1 and b1 <= y1

    def __len__(self) -> int:
        return len(self.tokens)

    def __repr__(self) -> str:
        return f"LaneGraph({len(self.tokens)} lanes, {len(self._points)} points at {self.resolution_m} m)"

    def lane_points(self, token: str) -> NDArray[np.float64]:
        """World (x, y, yaw) [K, 3] of one lane, as stored (devkit points, repeats dropped)."""
        i = self._index[token]
        return self._points[self._start[i] : self._start[i + 1]].copy()

    def successors(self, token: str) -> tuple[str, ...]:
        """Outgoing lanes of ``token`` in the order rows try them (straightest first, then token)."""
        return tuple(self.tokens[j] for j in self._succ[self._index[token]])

    # -- queries -------------------------------------------------------------------------------

    def _candidates(
        self, x: float, y: float, yaw: float, radius_m: float
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
        """Lanes within ``radius_m`` of (x, y) in row order, the arc length of their closest
        point and its distance to (x, y)."""
        empty = (np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
        if self._tree is None:
            return empty
        # Sorted: ties in distance then go by point index, whatever points the tree holds.
        idx = np.sort(np.asarray(self._tree.query_ball_point((x, y), radius_m + self._pad), dtype=np.int64))
        if len(idx) == 0:
            return empty
        pts, s, lane_of = self._points, self._s, self._lane_of
        q = np.array([x, y])
        d2 = ((pts[idx, :2] - q) ** 2).sum(axis=1)
        order = np.lexsort((d2, lane_of[idx]))
        idx = idx[order]
        first = np.ones(len(idx), bool)
        first[1:] = lane_of[idx[1:]] != lane_of[idx[:-1]]
        j = idx[first]  # closest vertex of each lane
        lane = lane_of[j]
        lo, hi = self._start[lane], self._start[lane + 1] - 1
        best_d = np.full(len(j), np.inf)
        best_s = np.zeros(len(j))
        best_yaw = np.zeros(len(j))
        # The closest point of the polyline lies on a segment next to its closest vertex.
        for a, b in ((np.maximum(j - 1, lo), j), (j, np.minimum(j + 1, hi))):
            p0, p1 = pts[a, :2], pts[b, :2]
            v = p1 - p0
            vv = (v * v).sum(axis=1)
            t = np.clip(((q - p0) * v).sum(axis=1) / np.where(vv > 0, vv, 1.0), 0.0, 1.0)
            d = np.linalg.norm(p0 + t[:, None] * v - q, axis=1)
            better = d < best_d
            best_d = np.where(better, d, best_d)
            best_s = np.where(better, s[a] + t * (s[b] - s[a]), best_s)
            best_yaw = np.where(better, pts[a, 2] + t * (pts[b, 2] - pts[a, 2]), best_yaw)
        inside = best_d <= radius_m
        lane, best_d, best_s, best_yaw = lane[inside], best_d[inside], best_s[inside], best_yaw[inside]
        agree = np.cos(best_yaw - yaw)
        order = np.lexsort((lane, -agree, np.round(best_d, 2)))
        return lane[order], best_s[order], best_d[order]

    def _behind(self, lane: int, s0: float) -> tuple[list[Segment], float]:
        """Segments on predecessors covering ``-s0`` metres before ``lane``'s start, and the start s on ``lane``."""
        if s0 >= 0.0:
            return [], s0
        segs: list[Segment] = []
        need, cur, seen = -s0, lane, {lane}
        while need > _EPS:
            pred = next((p for p in self._pred[cur] if p not in seen), None)
            if pred is None:
                break
            length = float(self.lengths[pred])
            a = max(length - need, 0.0)
            segs.insert(0, (pred, a, length))
            need -= length - a
            seen.add(pred)
            cur = pred
        return segs, 0.0

    def _rows(
        self, pose: NDArray[np.float64], radius_m: float, n_lanes: int, length_m: float, back_m: float
    ) -> list[tuple[list[Segment], int, float]]:
        """Rows as (pieces, anchor piece index, anchor distance); see the module docstring."""
        lanes, s_closest, dist = self._candidates(pose[0], pose[1], pose[2], radius_m)
        rows: list[tuple[list[Segment], int, float]] = []
        covered: dict[int, list[tuple[float, float]]] = {}
        lengths = self.lengths

        def grow(path: list[Segment], acc: float, seen: frozenset[int], anchor: int, d: float) -> None:
            if len(rows) >= n_lanes:
                return
            last = path[-1][0]
            succ = [] if acc >= length_m - _EPS else [j for j in self._succ[last] if j not in seen]
            if not succ:
                rows.append((path, anchor, d))
                return
            for j in succ:
                take = min(float(lengths[j]), length_m - acc)
                grow([*path, (j, 0.0, take)], acc + take, seen | {j}, anchor, d)
                if len(rows) >= n_lanes:
                    return

        for lane, s_star, d in zip(lanes.tolist(), s_closest.tolist(), dist.tolist()):
            if len(rows) >= n_lanes:
                break
            if any(a - _EPS <= s_star <= b + _EPS for a, b in covered.get(lane, ())):
                continue
            prefix, a = self._behind(lane, s_star - back_m)
            acc = sum(sb - sa for _, sa, sb in prefix)
            b = min(float(lengths[lane]), a + length_m - acc)
            first = len(rows)
            seen = frozenset([lane, *(p for p, _, _ in prefix)])
            grow([*prefix, (lane, a, b)], acc + b - a, seen, len(prefix), d)
            for row, _, _ in rows[first:]:
                for ln, sa, sb in row:
                    covered.setdefault(ln, []).append((sa, sb))
        return rows

    def nearby_segments(
        self,
        pose_xyyaw_world: ArrayLike,
        radius_m: float = 30.0,
        n_lanes: int = 16,
        n_points: int = 40,
        spacing_m: float = 2.0,
        back_m: float = 10.0,
    ) -> list[LaneRow]:
        """The rows of :meth:`nearby` as lane pieces, in order (same arguments)."""
        pose = self._check(pose_xyyaw_world, radius_m, n_points, spacing_m, back_m)
        rows = self._rows(pose, radius_m, n_lanes, (n_points - 1) * spacing_m, back_m)
        return [LaneRow(tuple((self.tokens[ln], a, b) for ln, a, b in row), anchor, d)
                for row, anchor, d in rows]

    def nearby(
        self,
        pose_xyyaw_world: ArrayLike,
        radius_m: float = 30.0,
        n_lanes: int = 16,
        n_points: int = 40,
        spacing_m: float = 2.0,
        back_m: float = 10.0,
    ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        """Nearby centrelines (x, y, yaw) float32 [L, P, 3] in the ego frame of ``pose`` and mask [L, P].

        ``pose_xyyaw_world`` = world x, y (m), yaw (rad); see the module docstring for the rows.
        """
        pose = self._check(pose_xyyaw_world, radius_m, n_points, spacing_m, back_m)
        rows = self._rows(pose, radius_m, n_lanes, (n_points - 1) * spacing_m, back_m)
        out = np.zeros((n_lanes, n_points, 3), np.float32)
        mask = np.zeros((n_lanes, n_points), bool)
        if not rows:
            return out, mask
        lane_ids, qs, rr, pp = [], [], [], []
        for r, (row, _, _) in enumerate(rows):
            seg = np.array(row, dtype=np.float64)  # [k, 3]: lane, a, b
            cum = np.concatenate([[0.0], np.cumsum(seg[:, 2] - seg[:, 1])])
            n = min(n_points, int(math.floor(cum[-1] / spacing_m + 1e-6)) + 1)
            t = np.arange(n) * spacing_m
            k = np.clip(np.searchsorted(cum, t, side="right") - 1, 0, len(seg) - 1)
            lane_ids.append(seg[k, 0].astype(np.int64))
            qs.append(np.minimum(seg[k, 1] + t - cum[k], seg[k, 2]))
            rr.append(np.full(n, r))
            pp.append(np.arange(n))
        lane = np.concatenate(lane_ids)
        q = np.concatenate(qs)
        xyyaw = self._interpolate(lane, q)
        r_idx, p_idx = np.concatenate(rr), np.concatenate(pp)
        out[r_idx, p_idx, :2] = to_local(xyyaw[:, :2], pose)
        out[r_idx, p_idx, 2] = wrap_angle(xyyaw[:, 2] - pose[2])
        mask[r_idx, p_idx] = True
        return out, mask

    def nearby_many(
        self, poses: ArrayLike, **kwargs: Any
    ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        """:meth:`nearby` for each world pose of ``poses`` [N, 3]: ([N, L, P, 3], [N, L, P])."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        res = [self.nearby(p, **kwargs) for p in poses]
        if not res:
            n_l, n_p = kwargs.get("n_lanes", 16), kwargs.get("n_points", 40)
            return np.zeros((0, n_l, n_p, 3), np.float32), np.zeros((0, n_l, n_p), bool)
        return np.stack([a for a, _ in res]), np.stack([m for _, m in res])

    def _interpolate(self, lane: NDArray[np.int64], q: NDArray[np.float64]) -> NDArray[np.float64]:
        """World (x, y, yaw) [n, 3] at arc lengths ``q`` (m) along lanes ``lane``."""
        # The key rounds lane base + s, so where q lies within the key's last bit (~1e-11 m on a
        # real-scale map) below a point, that point is taken: the same rows in a graph of part of
        # the map (another base) may differ there in the last bits. Kept: it is what the caches hold.
        m = np.searchsorted(self._key, self._base[lane] + q, side="right")
        m = np.clip(m, self._start[lane] + 1, self._start[lane + 1] - 1)
        i0 = m - 1
        ds = self._s[m] - self._s[i0]
        t = np.clip((q - self._s[i0]) / ds, 0.0, 1.0)[:, None]
        return self._points[i0] + t * (self._points[m] - self._points[i0])

    def _check(self, pose: ArrayLike, radius_m: float, n_points: int, spacing_m: float,
               back_m: float) -> NDArray[np.float64]:
        """The pose as float64 (3,); raises on bad arguments or, for part of a map, a pose it does not hold."""
        p = np.asarray(pose, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise ValueError(f"pose must be a finite (x, y, yaw), got {pose!r}")
        if n_points < 1 or not spacing_m > 0:
            raise ValueError(f"need n_points >= 1 and spacing_m > 0, got {n_points}, {spacing_m}")
        if self.region is not None and not self.holds((p[0], p[1], p[0], p[1]),
                                                      LaneReach.of_query(radius_m, n_points, spacing_m, back_m)):
            raise ValueError(f"pose {p[:2].tolist()} or reach outside what this part of the map was built for "
                             f"(region {self.region}, {self.reach})")
        return p
