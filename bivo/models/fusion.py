"""Evidential (Dempster-Shafer) fusion of DriverSensor predictions into the ego grid (People as Sensors).

`fuse` makes M_ego from the ego's line of sight and the drivers' grids; `FusionConfig` says how
a prediction becomes evidence; `driver_masses_in_ego`, `relative_evidence` and
`cell_prior_masses` give the sources' masses. Dempster's rule is in `bivo.models.dempster_shafer`,
the driver grids are sampled at ego cells in `bivo.models.driver_grid_sampling` (`driver_coverage`
too); their public names are importable from here too. docs/models.md has the measurements.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from bivo.data.grid import GridSpec
from bivo.data.occlusion import OCCLUDED, OCCUPIED
from bivo.models.dempster_shafer import Masses, masses_from_log_commonalities

# Dempster's rule and the sampling of driver grids, importable from here as before they had their own modules.
from bivo.models.dempster_shafer import combine as combine
from bivo.models.dempster_shafer import combine_all as combine_all
from bivo.models.driver_grid_sampling import check_drivers, sample_dense, sample_windows
from bivo.models.driver_grid_sampling import driver_coverage as driver_coverage

#: Fused probabilities of occluded cells lie in [FUSED_MIN, 1 - FUSED_MIN]: never exactly 0 or 1,
#: which only the ego's own seen cells are.
FUSED_MIN = 1e-6


@dataclass(frozen=True)
class FusionConfig:
    """How driver predictions become evidence in the ego grid.

    evidence: e in [0, 1]; a driver's value x (p in "absolute" mode, its likelihood l in
        "relative" mode) gives m(O) = e x, m(F) = e (1 - x), m(Omega) = 1 - e (0.95 in People as
        Sensors).
    sample: how an ego cell takes a driver's value at the cell centre mapped into the driver's
        grid: "bilinear" between driver cell centres (clamped to the edge cells within half a cell
        of the border) or "nearest" (the driver cell containing the point).
    mode: "relative" (default): drivers give likelihoods relative to ``driver_rate`` and covered
        cells get the prior ``cell_rate`` once (below); "absolute": People as Sensors, p used as it
        is and no prior (the rates are then ignored).
    driver_rate: r in (0, 1), the DriverSensor's average P(occupied) (mean prediction over its
        training drivers' grid cells). None: to be estimated (`bivo fuse` does); `fuse` needs a
        number in "relative" mode.
    cell_rate: pi in (0, 1), the prior P(occupied) of an ego-occluded cell inside at least one
        driver grid (training frames' rate). None: to be estimated, as above.

    Relative evidence (``mode = "relative"``, the default):

    People as Sensors feed each driver's P(occupied) p in as evidence as it is ("absolute" mode). A
    DriverSensor's p is a posterior that already holds the base rate of its training grids; used as
    a body of evidence, every driver then re-asserts that prior, so n drivers that have nothing to say
    (p = the average prediction r) push a cell to near-certain "free" (4 drivers at p = 0.06 give
    P = 0.0002), while a single one leaves P = e p + (1 - e) / 2 (0.08 for p = 0.06). On the
    synthetic data this miscalibration cancelled what the drivers know (docs/models.md). "relative"
    mode keeps Dempster's rule and changes only what goes in:

    * each driver contributes its *likelihood* of the cell's state: the probability
      l = sigmoid(logit p - logit r) whose odds are p's odds over the DriverSensor's average
      prediction r (``driver_rate``), with the same evidence e: m(O) = e l, m(F) = e (1 - l),
      m(Omega) = 1 - e. A driver that predicts the average (p = r) gives l = 1/2, which changes no
      combination with a Bayesian mass;
    * every ego cell that at least one driver covers also gets, once, the Bayesian prior
      m(O) = pi, m(F) = 1 - pi (``cell_rate``: the occupancy rate of ego-occluded cells inside driver
      grids). Then Q_Omega = 0 and P(occ) = m(O), with odds  pi/(1 - pi) * prod_i q_i(O) / q_i(F)
      (commonalities q, `bivo.models.dempster_shafer.combine_all`);
      for e = 1 that is Bayes' rule with conditionally independent drivers, and a single driver gives
      back p when pi = r. Cells no driver covers stay vacuous (0.5, the raw observation), so the
      generator's conditioning keeps telling "unknown" from seen cells.

    `bivo fuse` estimates ``driver_rate`` (mean prediction over the training split's drivers) and
    ``cell_rate`` (training frames) when they are left None (`bivo.models.fused_cache.estimate_rates`).
    """

    evidence: float = 0.95
    sample: Literal["bilinear", "nearest"] = "bilinear"
    mode: Literal["relative", "absolute"] = "relative"
    driver_rate: float | None = None
    cell_rate: float | None = None

    def __post_init__(self) -> None:
        if not (0.0 <= self.evidence <= 1.0):
            raise ValueError(f"fusion evidence must be in [0, 1], got {self.evidence}")
        if self.sample not in ("bilinear", "nearest"):
            raise ValueError(f"fusion sample must be 'bilinear' or 'nearest', got {self.sample!r}")
        if self.mode not in ("relative", "absolute"):
            raise ValueError(f"fusion mode must be 'relative' or 'absolute', got {self.mode!r}")
        for name in ("driver_rate", "cell_rate"):
            v = getattr(self, name)
            if v is not None and not (0.0 < v < 1.0):
                raise ValueError(f"fusion {name} must be in (0, 1) or None, got {v}")

    @property
    def resolved(self) -> bool:
        """True when `fuse` can run with this config (rates set, or not needed)."""
        return self.mode == "absolute" or (self.driver_rate is not None and self.cell_rate is not None)

    def _need(self, name: str) -> float:
        v = getattr(self, name)
        if v is None:
            raise ValueError(f"FusionConfig.{name} must be set for mode='relative' "
                             "(bivo fuse estimates it: bivo.models.fused_cache.estimate_rates)")
        return float(v)


def relative_evidence(p: torch.Tensor, driver_rate: float) -> torch.Tensor:
    """The likelihood l = sigmoid(logit p - logit r) of a driver's P(occupied) p given its average r.

    odds(l) = odds(p) / odds(r); p = 0 or 1 give exactly 0 or 1, p = r gives 1/2.
    """
    return torch.sigmoid(torch.logit(p) - math.log(driver_rate / (1.0 - driver_rate)))


def cell_prior_masses(covered: torch.Tensor, cell_rate: float, dtype: torch.dtype = torch.float64) -> Masses:
    """The prior source of "relative" mode: (pi, 1 - pi, 0) where ``covered``, vacuous (0, 0, 1) elsewhere."""
    one, zero = torch.ones((), dtype=dtype), torch.zeros((), dtype=dtype)
    return (torch.where(covered, cell_rate * one, zero), torch.where(covered, (1.0 - cell_rate) * one, zero),
            torch.where(covered, zero, one))


def driver_masses_in_ego(
    driver_probs: torch.Tensor | np.ndarray,
    poses: torch.Tensor | np.ndarray,
    ego_grid: GridSpec,
    driver_grid: GridSpec,
    cfg: FusionConfig | None = None,
) -> Masses:
    """Each driver's masses at the ego cell centres: (m(O), m(F), m(Omega)), each [D, H, W].

    ``driver_probs`` [D, h, w]: P(occupied) in each driver's grid (its own frame).
    ``poses`` [D, 3]: (x, y, yaw) of each driver-grid frame in the ego frame (metres, radians).
    Ego cells whose centre falls outside a driver's grid get the vacuous mass (0, 0, 1). In
    "relative" mode the masses are those of the likelihood l (`relative_evidence`); the prior
    source is not included (`cell_prior_masses`).
    """
    cfg = cfg or FusionConfig()
    probs, pose = check_drivers(driver_probs, poses, driver_grid)
    p, inside = sample_dense(probs, pose, ego_grid, driver_grid, cfg.sample)
    if cfg.mode == "relative":
        p = relative_evidence(p, cfg._need("driver_rate"))
    e = cfg.evidence
    m_o = torch.where(inside, e * p, 0.0)
    m_f = torch.where(inside, e * (1.0 - p), 0.0)
    m_om = torch.where(inside, 1.0 - e, 1.0).to(p.dtype)
    return m_o, m_f, m_om


def fuse(
    obs_ogm: torch.Tensor | np.ndarray,
    driver_probs: torch.Tensor | np.ndarray,
    poses: torch.Tensor | np.ndarray,
    frame_index: torch.Tensor | np.ndarray | None,
    ego_grid: GridSpec,
    driver_grid: GridSpec,
    cfg: FusionConfig | None = None,
) -> torch.Tensor:
    """Fused occupancy probability M_ego: float32 with the shape of ``obs_ogm`` ([B, H, W] or [H, W]).

    People as Sensors (Itkina et al., 2022), REFERENCES.md section 2. Per cell the frame of
    discernment is Omega = {O, F} (occupied, free) and a body of evidence is (m(O), m(F), m(Omega)).

    * Ego: occupied -> m(O) = 1, free -> m(F) = 1, occluded -> m(Omega) = 1 (vacuous).
    * Driver with prediction p and evidence e: m(O) = e p, m(F) = e (1 - p), m(Omega) = 1 - e, in the
      cells its grid covers; vacuous elsewhere.
    * Drivers of a frame are combined with Dempster's rule; the result fills only the cells the ego
      sees as occluded (ego-seen cells keep 0 or 1). Combining the ego's own vacuous mass there is the
      identity, so "fill occluded cells only" is the same as fusing the ego too.
    * Output: the pignistic probability P(occ) = m(O) + m(Omega) / 2.

    ``obs_ogm``: ego line-of-sight codes (0 free, 1 occupied, 2 occluded) in the ego grid.
    ``driver_probs`` [D, h, w]: DriverSensor P(occupied) in each driver's grid.
    ``poses`` [D, 3]: (x, y, yaw) of each driver-grid frame in the ego frame of its frame.
    ``frame_index`` [D]: the frame (0..B-1) of each driver; None means all in frame 0 (B must be 1).
    Ego-seen cells keep 0 (free) or 1 (occupied); occluded cells get the pignistic probability of
    all the drivers of their frame combined (with the cell prior in "relative" mode; 0.5 where no
    driver covers them). The result does not depend on the order of the drivers (up to float
    rounding in the per-frame sums). Computed on the device of ``driver_probs``.
    """
    cfg = cfg or FusionConfig()
    if not cfg.resolved:
        cfg._need("driver_rate")
        cfg._need("cell_rate")
    probs, pose = check_drivers(driver_probs, poses, driver_grid)
    obs = torch.as_tensor(obs_ogm).to(probs.device)
    unbatched = obs.dim() == 2
    if unbatched:
        obs = obs.unsqueeze(0)
    if obs.dim() != 3 or tuple(obs.shape[1:]) != ego_grid.shape:
        raise ValueError(
            f"obs_ogm must be [B, {ego_grid.shape[0]}, {ego_grid.shape[1]}] or [H, W], got {tuple(obs.shape)}"
        )
    if obs.is_floating_point() or obs.is_complex():
        raise ValueError(f"obs_ogm must hold integer codes 0/1/2, got dtype {obs.dtype}")
    if obs.numel() and not bool(((obs >= 0) & (obs <= 2)).all()):
        raise ValueError("obs_ogm codes must be 0 (free), 1 (occupied) or 2 (occluded)")
    b = obs.shape[0]
    d = probs.shape[0]
    if frame_index is None:
        if b != 1 and d:
            raise ValueError(f"frame_index is required for a batch of {b} frames")
        index = torch.zeros(d, dtype=torch.long, device=probs.device)
    else:
        index = torch.as_tensor(frame_index).to(probs.device)
        if index.shape != (d,) or index.is_floating_point():
            raise ValueError(f"frame_index must be [D] integers with D = {d}, got {tuple(index.shape)} {index.dtype}")
        index = index.long()
        if d and not (0 <= int(index.min()) and int(index.max()) < b):
            raise ValueError(f"frame_index must be in [0, {b}), got [{int(index.min())}, {int(index.max())}]")

    seen = torch.where(obs == OCCUPIED, 1.0, 0.0).to(torch.float32)
    if d == 0:
        # Pure ignorance in occluded cells, exactly 0.5.
        out = torch.where(obs == OCCLUDED, torch.full_like(seen, 0.5), seen)
    else:
        out = _fuse_drivers(probs, pose, index, b, ego_grid, driver_grid, cfg)
        # Kept inside (0, 1): float32 rounds P within 6e-8 of 1 to exactly 1, and an occluded cell
        # must never read as a seen one (the generators tell them apart by 0 < M < 1).
        out = torch.where(obs == OCCLUDED, out.to(torch.float32).clamp(FUSED_MIN, 1.0 - FUSED_MIN), seen)
    return out[0] if unbatched else out


def _fuse_drivers(
    probs: torch.Tensor,
    poses: torch.Tensor,
    index: torch.Tensor,
    b: int,
    ego_grid: GridSpec,
    driver_grid: GridSpec,
    cfg: FusionConfig,
) -> torch.Tensor:
    """P(occ) [B, H, W] of the combined evidence of the drivers of each frame (closed form).

    Same closed form as `combine_all`, but the log commonalities come straight from p with log1p
    (q(O) = 1 - e (1 - p), q(F) = 1 - e p, q(Omega) = 1 - e), which stays exact for p near 0 or 1,
    and they are scattered from each driver's window into the frame's cells in one ``index_add_``
    (with a fourth channel counting the drivers that cover each cell). In "relative" mode p is
    first replaced by the likelihood l, and covered cells add the prior's log commonalities
    (log pi, log(1 - pi), -inf).
    """
    e = cfg.evidence
    p, inside, rows, cols = sample_windows(probs, poses, ego_grid, driver_grid, cfg.sample)
    relative = cfg.mode == "relative"
    if relative:
        p = relative_evidence(p, cfg._need("driver_rate"))
    h_e, w_e = ego_grid.shape
    zero = torch.zeros((), dtype=p.dtype, device=p.device)
    # Uncovered cells contribute log 1 = 0; selecting (not multiplying by the coverage) means
    # 0 * log(0) = NaN never arises when e = 1.
    l_om_one = torch.full((), math.log1p(-e) if e < 1 else -math.inf, dtype=p.dtype, device=p.device)
    logs = torch.stack(
        (
            torch.where(inside, torch.log1p(-e * (1.0 - p)), zero),
            torch.where(inside, torch.log1p(-e * p), zero),
            torch.where(inside, l_om_one, zero),
            inside.to(p.dtype),
        ),
        dim=-1,
    )
    # Flat target cell of every window cell; cells off the ego grid go to one spare slot.
    flat = index.view(-1, 1, 1) * (h_e * w_e) + rows[:, :, None] * w_e + cols[:, None, :]
    flat = torch.where(inside, flat, b * h_e * w_e)
    totals = torch.zeros((b * h_e * w_e + 1, 4), dtype=p.dtype, device=p.device)
    totals.index_add_(0, flat.view(-1), logs.view(-1, 4))
    l_o, l_f, l_om, n_cover = totals[:-1].view(b, h_e, w_e, 4).unbind(-1)
    if relative:
        pi = cfg._need("cell_rate")
        covered = n_cover > 0
        l_o = torch.where(covered, l_o + math.log(pi), l_o)
        l_f = torch.where(covered, l_f + math.log1p(-pi), l_f)
        l_om = torch.where(covered, torch.full_like(l_om, -math.inf), l_om)
    m_o, _, m_om = masses_from_log_commonalities(l_o, l_f, l_om)
    return m_o + 0.5 * m_om  # pignistic; exactly 0.5 where vacuous
