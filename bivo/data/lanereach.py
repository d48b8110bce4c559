"""The lanes of a map that :meth:`LaneGraph.nearby` can touch for ego positions in a region.

A real-scale map has thousands of lanes and connectors; the scenes of a build read a few
hundred of them. :func:`reachable_polylines` discretizes only those (world frame, metres):

1. Seeds: every lane that could be a candidate, i.e. pass within ``radius_m`` of a position
   in the region. First without discretizing: every point of an arcline path lies within the
   path's length of its start pose, so a lane lies in the box of those discs (:func:`lane_boxes`),
   and a lane whose box is more than ``radius_m + 1 m`` from the region's is no candidate. The
   others are discretized, and kept where a point lies within ``radius_m + 1 m`` plus half
   the lane's longest step of the region (:func:`seed_bounds`, which also bounds where on the
   lane the closest point can lie).
2. Ahead: a row enters a successor while it is shorter than ``length_m``; a seed's
   successors at no less than the seed's length past its latest closest point, theirs at no
   less than that plus the length of the lanes in between. Every outgoing lane of each lane that a row can leave
   below ``length_m`` is kept (so rows choose among the same successors).
3. Behind: a row starts ``back_m`` behind the seed's closest point (at its earliest), walking back
   through predecessors while metres are left to cover; every incoming lane of each lane
   walked is kept (so rows choose among the same predecessors).

The lengths in 2 and 3 are the discretized polylines' less 1 mm (a lower bound of what
:class:`LaneGraph` stores), so the kept set errs on the large side. Within the region,
``LaneGraph.nearby`` with at most the reach given answers as the whole map's graph does
(tests/test_lanes.py compares them).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from bivo.data.grid import Bounds

#: Slack (m) on the seed test and on each lane length of the closure.
_SEED_MARGIN_M = 1.0
_LENGTH_MARGIN_M = 1e-3


class LaneReach(NamedTuple):
    """How far ``LaneGraph.nearby`` reads from an ego position (m).

    ``radius_m``: candidate radius; ``length_m``: row length, ``(n_points - 1) * spacing_m``;
    ``back_m``: how far behind the closest point a row starts.
    """

    radius_m: float
    length_m: float
    back_m: float

    @classmethod
    def of_query(cls, radius_m: float, n_points: int, spacing_m: float, back_m: float = 10.0) -> LaneReach:
        """The reach of ``LaneGraph.nearby`` with these arguments."""
        return cls(float(radius_m), float((n_points - 1) * spacing_m), float(back_m))

    def covers(self, other: LaneReach) -> bool:
        """Whether every read of ``other`` lies within this reach."""
        return all(a >= b for a, b in zip(self, other))


def lane_boxes(paths: Sequence[Sequence[Mapping[str, Any]]]) -> NDArray[np.float64]:
    """World bounds (x0, y0, x1, y1) [N, 4] (m) holding every point of each lane's arcline paths."""
    out = np.full((len(paths), 4), np.nan)
    for i, lane in enumerate(paths):
        if not lane:
            continue
        pose = np.array([p["start_pose"][:2] for p in lane], np.float64)
        reach = np.array([sum(p["segment_length"]) for p in lane], np.float64)[:, None]
        out[i, :2] = (pose - reach).min(axis=0)
        out[i, 2:] = (pose + reach).max(axis=0)
    return out


def box_gap(boxes: NDArray[np.float64], region: Bounds) -> NDArray[np.float64]:
    """Euclidean distance (m) between each box [N, 4] and ``region`` (0 where they overlap)."""
    gx = np.maximum(0.0, np.maximum(boxes[:, 0] - region[2], region[0] - boxes[:, 2]))
    gy = np.maximum(0.0, np.maximum(boxes[:, 1] - region[3], region[1] - boxes[:, 3]))
    return np.hypot(gx, gy)


def seed_bounds(polyline: NDArray[np.float64], region: Bounds, reach: LaneReach) -> tuple[float, float] | None:
    """For a lane that may be a candidate from ``region``: (least row length (m) when a row leaves
    it, most metres a row covers before its start); None if it is no candidate.

    ``polyline``: [K, 3] world points. The closest point of a candidate lies within a step of a
    vertex within ``radius_m`` plus a step of the region, which bounds its arc length s*; a row
    leaves the lane at least ``length - s*`` on and starts at most ``back_m - s*`` before it.
    """
    if len(polyline) == 0:
        return None
    seg = np.linalg.norm(np.diff(polyline[:, :2], axis=0), axis=1)
    step = float(seg.max(initial=0.0))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    gap = box_gap(np.tile(polyline[:, :2], 2), region)
    if float(gap.min()) - 0.5 * step > reach.radius_m + _SEED_MARGIN_M:
        return None
    near = s[gap <= reach.radius_m + _SEED_MARGIN_M + step]
    s_lo, s_hi = float(near.min()) - step, float(near.max()) + step
    return max(float(s[-1]) - s_hi - _LENGTH_MARGIN_M, 0.0), reach.back_m - max(s_lo, 0.0) + _LENGTH_MARGIN_M


def reachable_polylines(
    paths: Mapping[str, Sequence[Mapping[str, Any]]],
    connectivity: Mapping[str, Mapping[str, Sequence[str]]],
    region: Bounds,
    reach: LaneReach,
    discretize: Callable[[list[Sequence[Mapping[str, Any]]]], list[NDArray[np.float64]]],
) -> dict[str, NDArray[np.float64]]:
    """Discretized polylines (token -> [K, 3] world x, y, yaw) of the lanes ``nearby`` can touch.

    ``paths``: token -> arcline paths; ``connectivity``: the devkit's token -> {"outgoing",
    "incoming"}; ``region``: world bounds (m) of the ego positions queried; ``discretize``:
    arcline paths -> polylines (``lanes.discretize_lanes`` at the graph's resolution).
    """
    tokens = list(paths)
    gap = box_gap(lane_boxes([paths[t] for t in tokens]), region)
    polylines: dict[str, NDArray[np.float64]] = {}
    lengths: dict[str, float] = {}

    def add(new: Iterable[str]) -> None:
        todo = sorted({t for t in new if t not in polylines})
        for t, p in zip(todo, discretize([paths[t] for t in todo])):
            polylines[t] = p
            length = float(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1).sum()) if len(p) > 1 else 0.0
            lengths[t] = max(length - _LENGTH_MARGIN_M, 0.0)

    def links(t: str, key: str) -> list[str]:
        return [j for j in connectivity.get(t, {}).get(key, ()) if j in paths]

    add(t for t, g in zip(tokens, gap.tolist()) if g <= reach.radius_m + _SEED_MARGIN_M)
    seeds = {t: b for t in list(polylines) if (b := seed_bounds(polylines[t], region, reach)) is not None}
    ahead = {t: a for t, (a, _) in seeds.items()}  # least row length (m) when a row leaves the lane
    behind = {t: b for t, (_, b) in seeds.items()}  # most metres a row still covers before the lane
    front_a, front_b = set(seeds), set(seeds)
    while front_a or front_b:
        out = {t: links(t, "outgoing") for t in front_a if ahead[t] < reach.length_m}
        inc = {t: links(t, "incoming") for t in front_b if behind[t] > 0.0}
        add(j for js in (*out.values(), *inc.values()) for j in js)
        front_a, front_b = set(), set()
        for t, js in out.items():
            for j in js:
                e = ahead[t] + lengths[j]
                if e < ahead.get(j, np.inf):
                    ahead[j] = e
                    front_a.add(j)
        for t, js in inc.items():
            for j in js:
                n = behind[t] - lengths[j]
                if n > behind.get(j, -np.inf):
                    behind[j] = n
                    front_b.add(j)
    return {t: polylines[t] for t in sorted(ahead.keys() | behind.keys())}
