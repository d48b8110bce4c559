"""The derived geometry of one road site, which every part of :func:`.layout.build_site` reads.

A site's geometry lives in a site-local frame (metres; the main road along x, the side road
along +y, the junction at the origin), moved to the world by the site pose (:class:`.arclines.Frame`).
Arms: ``W`` (x < 0) and ``E`` (x > 0) of the main road, ``N`` (y > 0) and ``S`` (y < 0) of
the side road. Along an arm, a point is ``r * u + q * n`` with ``u`` the outward unit vector
and ``n`` its left normal. ``drive_side`` is +1 for right-hand traffic (Boston) and -1 for
left-hand traffic (Singapore).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from shapely.geometry import Polygon, box

from .arclines import Frame
from .site_types import ArmSpec, SiteParams

ARM_DIRS = {"W": (-1.0, 0.0), "E": (1.0, 0.0), "N": (0.0, 1.0), "S": (0.0, -1.0)}
SITE_ARMS = {"straight": ["W", "E"], "t_junction": ["W", "E", "N"], "cross": ["W", "E", "N", "S"]}


@dataclass(frozen=True)
class SiteGeometry:
    """What a site's parts are built from: its frame, arms, lane counts and extents (metres).

    ``lanes_per_dir``: lanes per direction on each arm; ``half_width``: road half-width of each
    arm, parking strip included; ``junction``: junction half-extent along each arm (0 on a
    straight site); ``length``: each arm's length from the site centre; ``junction_box``: the
    junction's site-local box (on a straight site, a zero-length box across the road).
    """

    name: str
    params: SiteParams
    frame: Frame
    token: Callable[..., str]  # token(*parts): a deterministic record token
    arms: list[str]
    lanes_per_dir: dict[str, int]
    half_width: dict[str, float]
    has_side: bool  # a junction (T or four-way), not a straight road
    junction: dict[str, float]
    length: dict[str, float]
    junction_box: Polygon

    @classmethod
    def of(cls, name: str, params: SiteParams, pose: tuple[float, float, float],
           token: Callable[..., str]) -> SiteGeometry:
        """The geometry of site `name` with `params` at world `pose` (x, y in m, yaw in rad)."""
        P = params
        w = P.lane_width
        arms = SITE_ARMS[P.kind]
        n_of = {a: (P.lanes_main if a in "WE" else P.lanes_side) for a in arms}
        half = {a: n_of[a] * w + P.parking_width for a in arms}
        has_side = P.kind != "straight"
        # Junction half-extent along each arm: the crossing road's half-width plus a margin.
        J = {}
        for a in arms:
            if not has_side:
                J[a] = 0.0
            else:
                cross_half = half["N"] if a in "WE" else half["W"]
                J[a] = cross_half + 3.0
        specs = P.arm_specs
        Ls = {a: (specs[a].length if specs else P.half_length) for a in arms}
        junction_box = box(-J.get("W", 0), -J.get("S", J.get("N", 0)) if "S" in arms else -half["W"],
                           J.get("E", 0), J.get("N", 0) if has_side else half["W"])
        return cls(name, P, Frame(pose), token, arms, n_of, half, has_side, J, Ls, junction_box)

    @property
    def drive_side(self) -> int:
        """+1 right-hand traffic, -1 left-hand traffic."""
        return self.params.drive_side

    @property
    def lane_width(self) -> float:
        return self.params.lane_width

    def arm_spec(self, a: str) -> ArmSpec:
        """Arm `a`'s shape: its grid spec, or the small maps' default (crossing and stop line)."""
        return self.params.arm_specs[a] if self.params.arm_specs else ArmSpec(self.length[a])

    def axes(self, a: str) -> tuple[np.ndarray, np.ndarray]:
        """Arm `a`'s site-local outward unit vector u and its left normal n."""
        u = np.array(ARM_DIRS[a])
        return u, np.array([-u[1], u[0]])

    def local(self, a: str, r: float, q: float) -> np.ndarray:
        """Site-local xy (m) of the point `r` out along arm `a` and `q` to its left."""
        u, n = self.axes(a)
        return r * u + q * n

    def q_out(self, k: int) -> float:
        """Lateral offset (m) of outbound lane `k`'s centre line (0 = innermost)."""
        return -self.drive_side * (k + 0.5) * self.lane_width

    def q_in(self, k: int) -> float:
        """Lateral offset (m) of inbound lane `k`'s centre line (0 = innermost)."""
        return self.drive_side * (k + 0.5) * self.lane_width

    def arm_rect(self, a: str, r0: float, r1: float, q0: float, q1: float) -> Polygon:
        """Site-local rectangle on arm `a` between distances r0, r1 and lateral offsets q0, q1 (m)."""
        pts = [self.local(a, r0, q0), self.local(a, r1, q0), self.local(a, r1, q1), self.local(a, r0, q1)]
        return Polygon(pts)

    def world_segment(self, a: str, r0: float, r1: float, q: float) -> np.ndarray:
        """[2, 2] world xy of the segment on arm `a` at lateral offset `q` from r0 to r1 (m)."""
        return self.frame.pt(np.array([self.local(a, r0, q), self.local(a, r1, q)]))

    def lane_token(self, a: str, inbound: bool, k: int) -> str:
        """Token of the lane on arm `a`, direction `inbound`, index `k`."""
        return self.token(self.name, "lane", a, "in" if inbound else "out", k)
