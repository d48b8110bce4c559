"""The paper's DriverSensor baseline: vehicles placed at the most likely occupied occluded cells of M_ego."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from bivo.data.grid import GridSpec
from bivo.data.occlusion import OCCLUDED
from bivo.evaluation.estimators import estimate_heuristic_threshold, estimate_typical_speed
from bivo.evaluation.methods import OcclusionModel
from bivo.plan.lanes import LaneRows, interpolate_rows, project_onto_rows


@dataclass(frozen=True)
class HeuristicConfig:
    """Settings of :class:`DriverSensorHeuristic` (metres, seconds, m/s, probabilities).

    ``threshold``: the M_ego value a cell needs to get a vehicle. :meth:`DriverSensorHeuristic.from_cache`
    (what ``bivo evaluate plan`` uses) estimates it on the training split
    (:func:`estimate_heuristic_threshold`) unless one is given; the default here, 0.6, is
    People as Sensors' "occupied" level, used only by heuristics built directly. It never
    fires on the synthetic caches: their fused M_ego stays below 0.5 in every occluded cell
    (the DriverSensor predicts p < 0.5 everywhere, and one driver's p gives 0.95 p + 0.025).
    ``lift``: the estimated threshold is the lowest M_ego whose cells (and all higher ones)
    are occupied at least ``lift`` times as often as an average occluded cell of the split.
    ``evidence_tol``: cells with ``|M_ego - 0.5| <= evidence_tol`` carry no DriverSensor
    evidence (no driver sees them: the fusion's ignorance value) and never get a vehicle.
    """

    speed_mps: float = 5.0
    max_agents: int = 5  # top-n local maxima (greedy non-maximum suppression)
    threshold: float = 0.6
    lift: float = 5.0
    evidence_tol: float = 1e-3
    car_size_m: tuple[float, float] = (1.95, 4.6)  # width, length of the placed vehicle (a car)
    lane_snap_m: float = 5.0  # farther than this from every lane: the vehicle stands still
    dt_s: float = 0.5
    steps: int = 11  # states t .. t+T

    def __post_init__(self) -> None:
        if self.max_agents < 1 or self.lift <= 0 or self.evidence_tol < 0:
            raise ValueError("max_agents must be >= 1, lift > 0 and evidence_tol >= 0")


class DriverSensorHeuristic(OcclusionModel):
    """The paper's DriverSensor baseline: vehicles at the most likely occupied occluded cells of M_ego.

    Per frame, the candidate cells are those the ego sees as occluded (``obs_ogm == 2``) that
    carry DriverSensor evidence (``|M_ego - 0.5| > evidence_tol``) with ``M_ego >= threshold``.
    The highest is taken, a car footprint (``car_size_m``, along the nearest lane's heading
    there) around it is suppressed, and so on, ``max_agents`` times (greedy non-maximum
    suppression: the top-n local maxima). Each placed vehicle drives along its nearest lane
    row (the cache's ``lanes``, nearest by distance to the polyline) at ``speed_mps`` for the
    horizon, keeping its offset from the lane's centre line: ``p(t) = c + lane(s0 + v t) -
    lane(s0)`` with ``s0`` the cell's foot point (past the row's end the last segment is
    extended). A cell farther than ``lane_snap_m`` from every lane (car parks, kerbs) gets a
    vehicle standing still. The planner weights the placed vehicles ``pi_e / K``.
    :meth:`from_cache` sets ``speed_mps`` (:func:`estimate_typical_speed`) and ``threshold``
    (:func:`estimate_heuristic_threshold`) from the training split and keeps their statistics
    in :attr:`statistics` (recorded by :meth:`describe`).
    """

    name = "driver-sensor heuristic"
    needs_fused = True

    def __init__(self, grid: GridSpec, config: HeuristicConfig | None = None, **kw: Any) -> None:
        if config is not None and kw:
            raise ValueError("pass either config or keyword settings, not both")
        self.grid = grid
        self.config = config or HeuristicConfig(**kw)
        centres = grid.cell_centers().reshape(-1, 2)
        self._centres = torch.as_tensor(centres)
        self.statistics: dict[str, Any] = {}

    @classmethod
    def from_cache(cls, cache: Any, split: str = "train", policy: str = "official", **kw: Any) -> DriverSensorHeuristic:
        """With ``speed_mps`` and ``threshold`` estimated on ``split`` of ``cache`` (unless given; HeuristicConfig)."""
        stats: dict[str, Any] = {}
        if "config" not in kw:
            if "speed_mps" not in kw:
                stats["typical_speed"] = estimate_typical_speed(cache, split, policy=policy)
                kw["speed_mps"] = stats["typical_speed"]["speed_mps"]
            if "threshold" not in kw:
                lift = kw.get("lift", HeuristicConfig.lift)
                tol = kw.get("evidence_tol", HeuristicConfig.evidence_tol)
                stats["threshold"] = estimate_heuristic_threshold(cache, split, lift, tol, policy=policy)
                kw["threshold"] = stats["threshold"]["threshold"]
        model = cls(cache.ego_grid, **kw)
        model.statistics = stats
        return model

    def describe(self) -> dict[str, Any]:
        c = self.config
        return {
            "model": type(self).__name__,
            "speed_mps": c.speed_mps,
            "max_agents": c.max_agents,
            "threshold": c.threshold,
            "lift": c.lift,
            "evidence_tol": c.evidence_tol,
            "car_size_m": list(c.car_size_m),
            "lane_snap_m": c.lane_snap_m,
            "statistics": self.statistics,
        }

    def _nearest_row(self, rows: LaneRows, xy: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Nearest row to points ``xy`` [B, M, 2]: (row [B, M] long, s0, dist, yaw [B, M])."""
        proj = project_onto_rows(rows, xy)  # [B, L, M]
        dist, row = proj.dist.min(1)
        s0 = proj.s.gather(1, row[:, None]).squeeze(1)
        yaw = proj.yaw.gather(1, row[:, None]).squeeze(1)
        return row, s0, dist, yaw

    def sample(self, frames_batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        if "fused" not in frames_batch:
            raise ValueError("the DriverSensor heuristic needs fused/ego_ogm (run bivo fuse on the cache)")
        cfg = self.config
        fused = frames_batch["fused"]
        obs = frames_batch["obs_ogm"]
        lanes = frames_batch["lanes"]
        dtype, dev = lanes.dtype, lanes.device
        b, h, w = fused.shape
        centres = self._centres.to(device=dev, dtype=dtype)  # [HW, 2]
        p = fused.to(device=dev, dtype=dtype).reshape(b, h * w)
        evidence = (p - 0.5).abs() > cfg.evidence_tol
        cand = (obs.to(dev).reshape(b, h * w) == OCCLUDED) & evidence & (p >= cfg.threshold)
        score = torch.where(cand, p, -1.0)
        rows = LaneRows.build(lanes.to(dtype), frames_batch["lanes_mask"].to(dev).bool())
        has_lane = rows.row_valid.any(1)  # [B]
        hw_, hl_ = 0.5 * cfg.car_size_m[0], 0.5 * cfg.car_size_m[1]
        picks, oks, rows_i, s0s, movings = [], [], [], [], []
        for _ in range(cfg.max_agents):
            best, idx = score.max(1)
            ok = best >= 0  # a candidate cell is left (suppressed and other cells score -1)
            xy = centres[idx]  # [B, 2]
            if rows.shape[1]:
                row, s0, dist, yaw = self._nearest_row(rows, xy[:, None])
                row, s0, dist, yaw = row[:, 0], s0[:, 0], dist[:, 0], yaw[:, 0]
            else:
                row = torch.zeros(b, dtype=torch.long, device=dev)
                s0 = dist = torch.full((b,), math.inf, dtype=dtype, device=dev)
                yaw = torch.zeros(b, dtype=dtype, device=dev)
            moving = ok & has_lane & (dist <= cfg.lane_snap_m)
            yaw = torch.where(moving, yaw, torch.zeros_like(yaw))
            # Suppress the car footprint around the pick (and the pick itself).
            d = centres[None] - xy[:, None]  # [B, HW, 2]
            c, s = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
            along = d[..., 0] * c + d[..., 1] * s
            across = d[..., 1] * c - d[..., 0] * s
            inside = (along.abs() <= hl_) & (across.abs() <= hw_)
            inside[torch.arange(b, device=dev), idx] = True
            score = torch.where(inside & ok[:, None], torch.full_like(score, -1.0), score)
            picks.append(xy)
            oks.append(ok)
            rows_i.append(row)
            s0s.append(torch.where(moving, s0, torch.zeros_like(s0)))
            movings.append(moving)
        xy0 = torch.stack(picks, 1)  # [B, n, 2]
        ok = torch.stack(oks, 1)
        moving = torch.stack(movings, 1)
        t = torch.arange(cfg.steps, dtype=dtype, device=dev) * cfg.dt_s
        traj = xy0[:, :, None].expand(-1, -1, cfg.steps, -1).clone()
        if rows.shape[1] and bool(moving.any()):
            row = torch.stack(rows_i, 1)  # [B, n]
            s0 = torch.stack(s0s, 1)
            s = s0[..., None] + cfg.speed_mps * t  # [B, n, T]
            n = s.shape[1]
            # interpolate_rows wants [B, L, M]: put every (agent, time) on every row, pick its row.
            s_all = s.reshape(b, 1, n * cfg.steps).expand(-1, rows.shape[1], -1)
            pts, _, _ = interpolate_rows(rows, s_all, extrapolate=True)  # [B, L, n*T, 2]
            sel = row[:, None, :, None].expand(-1, 1, -1, cfg.steps).reshape(b, 1, n * cfg.steps)
            pts = pts.gather(1, sel[..., None].expand(-1, -1, -1, 2)).reshape(b, n, cfg.steps, 2)
            shift = pts - pts[:, :, :1]
            shift = torch.nan_to_num(shift, nan=0.0)
            traj = torch.where(moving[..., None, None], xy0[:, :, None] + shift, traj)
        mask = ok[..., None].expand(-1, -1, cfg.steps)
        return traj, mask
