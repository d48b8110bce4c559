"""Evidential (Dempster-Shafer) fusion of DriverSensor predictions into the ego grid.

People as Sensors (Itkina et al., 2022), REFERENCES.md section 2. Per cell the frame of
discernment is Omega = {O, F} (occupied, free) and a body of evidence is (m(O), m(F), m(Omega)).

* Ego: occupied -> m(O) = 1, free -> m(F) = 1, occluded -> m(Omega) = 1 (vacuous).
* Driver with prediction p and evidence e: m(O) = e p, m(F) = e (1 - p), m(Omega) = 1 - e, in the
  cells its grid covers; vacuous elsewhere.
* Drivers of a frame are combined with Dempster's rule; the result fills only the cells the ego
  sees as occluded (ego-seen cells keep 0 or 1). Combining the ego's own vacuous mass there is the
  identity, so "fill occluded cells only" is the same as fusing the ego too.
* Output: the pignistic probability P(occ) = m(O) + m(Omega) / 2.

Relative evidence (``FusionConfig.mode = "relative"``, the default)
-----------------------------------------------------------------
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
  grids). Then Q_Omega = 0 and P(occ) = m(O), with odds  pi/(1 - pi) * prod_i q_i(O) / q_i(F);
  for e = 1 that is Bayes' rule with conditionally independent drivers, and a single driver gives
  back p when pi = r. Cells no driver covers stay vacuous (0.5, the raw observation), so the
  generator's conditioning keeps telling "unknown" from seen cells.

`bivo fuse` estimates ``driver_rate`` (mean prediction over the training split's drivers) and
``cell_rate`` (training frames) when they are left None (`bivo.models.fused_cache.estimate_rates`).

Closed form for n sources (why no loop over drivers is needed)
---------------------------------------------------------------
Write the commonalities of a source i as q_i(O) = m_i(O) + m_i(Omega), q_i(F) = m_i(F) + m_i(Omega),
q_i(Omega) = m_i(Omega). For two sources

    q_1(O) q_2(O) = m1O m2O + m1O m2Om + m1Om m2O + m1Om m2Om = num(mO) + num(mOm),
    q_1(Omega) q_2(Omega) = m1Om m2Om = num(mOm),

where num(.) are the numerators of Dempster's rule; likewise for F, and (masses summing to 1)
1 - K = num(mO) + num(mF) + num(mOm). So the unnormalised combination multiplies commonalities,
and Dempster's rule is that product followed by one positive per-cell rescaling. The product is
associative and commutative and a rescaling commutes with it, so normalising once at the end
equals normalising after every pairwise step. For all n sources of a cell:

    Q_O = prod_i q_i(O),   Q_F = prod_i q_i(F),   Q_Om = prod_i q_i(Omega),
    Z = Q_O + Q_F - Q_Om  (= 1 - K of the whole combination),
    m(O) = (Q_O - Q_Om) / Z,   m(F) = (Q_F - Q_Om) / Z,   m(Omega) = Q_Om / Z.

A vacuous source has q = 1 for all three, so cells outside a driver's grid drop out exactly.
The products are taken as sums of logs over the drivers of each frame (one ``index_add_`` over
the whole batch), shifted by L = max(log Q_O, log Q_F) before exponentiating: then Z >= 1 and
nothing underflows however many drivers overlap. Q_O - Q_Om is evaluated as
Q_O * (-expm1(log Q_Om - log Q_O)), which avoids cancellation when the drivers are nearly vacuous.

Total conflict (K = 1)
----------------------
Dempster's rule is undefined when Z = 0. Because Q_Om <= min(Q_O, Q_F), Z = 0 exactly when
Q_O = Q_F = 0: some source is certain of "free" (m(F) = 1) and some source is certain of
"occupied" (m(O) = 1), which needs evidence = 1. We then return the vacuous mass (m(Omega) = 1,
P = 0.5): fully contradictory certain sources leave the cell unknown, which is also what Yager's
rule gives there (the conflicting mass goes to Omega). `combine` applies the same rule to a pair.
`combine_all` applies it to the joint combination, which keeps the result independent of the
order of the drivers; a chain of pairwise `combine` calls that hits total conflict part-way would
instead let the sources after that step decide, and so depend on the order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from bivo.data.grid import GridSpec
from bivo.data.occlusion import OCCLUDED, OCCUPIED

Masses = tuple[torch.Tensor, torch.Tensor, torch.Tensor]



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
        cells get the prior ``cell_rate`` once (module docstring); "absolute": People as Sensors,
        p used as it is and no prior (the rates are then ignored).
    driver_rate: r in (0, 1), the DriverSensor's average P(occupied) (mean prediction over its
        training drivers' grid cells). None: to be estimated (`bivo fuse` does); `fuse` needs a
        number in "relative" mode.
    cell_rate: pi in (0, 1), the prior P(occupied) of an ego-occluded cell inside at least one
        driver grid (training frames' rate). None: to be estimated, as above.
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


def _as_float(x: torch.Tensor | np.ndarray) -> torch.Tensor:
    """float32 or float64 tensor (others, half precision included, become float32: too coarse)."""
    t = torch.as_tensor(x)
    return t if t.dtype in (torch.float32, torch.float64) else t.to(torch.float32)


def _sample_at(
    driver_probs: torch.Tensor,
    poses: torch.Tensor,
    xs: torch.Tensor,
    ys: torch.Tensor,
    driver_grid: GridSpec,
    sample: str,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Driver probabilities at ego points on a rows x columns lattice: (p, inside), each [D, R, C].

    ``poses`` [D, 3] = (x, y, yaw) of each driver-grid frame in the ego frame (metres, radians);
    ``xs`` [D or 1, 1, C] and ``ys`` [D or 1, R, 1] are ego-frame x of the columns and y of the
    rows (metres). ``inside`` follows the half-open convention of ``GridSpec.points_to_cells``:
    x in [x_min, x_max), y in (y_min, y_max] of the driver grid.
    """
    d = driver_probs.shape[0]
    h_d, w_d = driver_grid.shape
    # Ego point -> driver frame: p_d = R(yaw)^T (p_ego - t).
    dx = xs - poses[:, 0].view(d, 1, 1)
    dy = ys - poses[:, 1].view(d, 1, 1)
    c = torch.cos(poses[:, 2]).view(d, 1, 1)
    s = torch.sin(poses[:, 2]).view(d, 1, 1)
    # Continuous driver-grid coordinates with cell edges at integers (u along columns, v along rows).
    inv_res = 1.0 / driver_grid.resolution_m
    u = (c * dx + s * dy - driver_grid.x_min) * inv_res
    v = (driver_grid.y_max - (c * dy - s * dx)) * inv_res
    col = torch.floor(u)
    row = torch.floor(v)
    inside = (col >= 0) & (col < w_d) & (row >= 0) & (row < h_d)
    if sample == "nearest":
        flat = (row.clamp(0, h_d - 1) * w_d + col.clamp(0, w_d - 1)).long().view(d, -1)
        p = torch.gather(driver_probs.reshape(d, -1), 1, flat).view(u.shape)
    else:
        # align_corners=False maps [-1, 1] to the outer cell edges, i.e. u in [0, w_d];
        # "border" padding returns the edge cells in the outer half-cell band (inside points only
        # ever need that; outside points are discarded by ``inside``).
        grid = torch.stack((u * (2.0 / w_d) - 1.0, v * (2.0 / h_d) - 1.0), dim=-1)
        p = F.grid_sample(
            driver_probs.unsqueeze(1), grid, mode="bilinear", padding_mode="border", align_corners=False
        ).squeeze(1)
    return p, inside


def _ego_axes(
    ego_grid: GridSpec, rows: torch.Tensor, cols: torch.Tensor, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ego-frame y of ``rows`` and x of ``cols`` (integer cell indices), in metres."""
    res = ego_grid.resolution_m
    return ego_grid.y_max - (rows.to(dtype) + 0.5) * res, ego_grid.x_min + (cols.to(dtype) + 0.5) * res


def _sample_dense(
    driver_probs: torch.Tensor, poses: torch.Tensor, ego_grid: GridSpec, driver_grid: GridSpec, sample: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """(p, inside) [D, H, W] at every ego cell centre."""
    h_e, w_e = ego_grid.shape
    dev = driver_probs.device
    ys, xs = _ego_axes(ego_grid, torch.arange(h_e, device=dev), torch.arange(w_e, device=dev), driver_probs.dtype)
    return _sample_at(driver_probs, poses, xs.view(1, 1, w_e), ys.view(1, h_e, 1), driver_grid, sample)


def _sample_windows(
    driver_probs: torch.Tensor, poses: torch.Tensor, ego_grid: GridSpec, driver_grid: GridSpec, sample: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(p, inside, rows, cols) on an n x n window of ego cells around each driver's grid.

    A driver grid covers only its own footprint (600 of the 6400 default ego cells), so `fuse`
    samples a fixed-size window (the footprint's bounding box at any yaw, plus a margin of a cell
    for rounding) instead of the whole ego grid: about 4x less work with the default grids. Cells
    off the ego grid come back with ``inside`` False. ``rows`` [D, n], ``cols`` [D, n]: ego indices.
    """
    d = driver_probs.shape[0]
    dtype, dev = driver_probs.dtype, driver_probs.device
    res = ego_grid.resolution_m
    g = driver_grid
    diag = math.hypot(g.x_max - g.x_min, g.y_max - g.y_min)
    n = math.ceil(diag / res) + 3
    # Driver-grid corners in the ego frame -> the lowest ego column and row whose centre can be inside.
    cx = torch.tensor([g.x_min, g.x_min, g.x_max, g.x_max], dtype=dtype, device=dev)
    cy = torch.tensor([g.y_min, g.y_max, g.y_min, g.y_max], dtype=dtype, device=dev)
    c = torch.cos(poses[:, 2:3])
    s = torch.sin(poses[:, 2:3])
    x_lo = (poses[:, 0:1] + c * cx - s * cy).amin(1)
    y_hi = (poses[:, 1:2] + s * cx + c * cy).amax(1)
    col0 = torch.floor((x_lo - ego_grid.x_min) / res - 0.5).long() - 1
    row0 = torch.floor((ego_grid.y_max - y_hi) / res - 0.5).long() - 1
    steps = torch.arange(n, device=dev)
    rows = row0[:, None] + steps  # [D, n]
    cols = col0[:, None] + steps
    ys, xs = _ego_axes(ego_grid, rows, cols, dtype)
    p, inside = _sample_at(driver_probs, poses, xs.view(d, 1, n), ys.view(d, n, 1), driver_grid, sample)
    h_e, w_e = ego_grid.shape
    on_ego = ((rows >= 0) & (rows < h_e))[:, :, None] & ((cols >= 0) & (cols < w_e))[:, None, :]
    return p, inside & on_ego, rows, cols


def _check_drivers(
    driver_probs: torch.Tensor | np.ndarray, poses: torch.Tensor | np.ndarray, driver_grid: GridSpec
) -> tuple[torch.Tensor, torch.Tensor]:
    probs = _as_float(driver_probs)
    if probs.dim() != 3 or tuple(probs.shape[1:]) != driver_grid.shape:
        raise ValueError(
            f"driver_probs must be [D, {driver_grid.shape[0]}, {driver_grid.shape[1]}], got {tuple(probs.shape)}"
        )
    pose = torch.as_tensor(poses).to(device=probs.device, dtype=probs.dtype)
    if tuple(pose.shape) != (probs.shape[0], 3):
        raise ValueError(f"poses must be [D, 3] with D = {probs.shape[0]}, got {tuple(pose.shape)}")
    if probs.numel() and not bool(((probs >= 0) & (probs <= 1)).all()):
        raise ValueError("driver_probs must be probabilities in [0, 1] (no NaN)")
    if not bool(torch.isfinite(pose).all()):
        raise ValueError("poses must be finite")
    return probs, pose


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
    probs, pose = _check_drivers(driver_probs, poses, driver_grid)
    p, inside = _sample_dense(probs, pose, ego_grid, driver_grid, cfg.sample)
    if cfg.mode == "relative":
        p = relative_evidence(p, cfg._need("driver_rate"))
    e = cfg.evidence
    m_o = torch.where(inside, e * p, 0.0)
    m_f = torch.where(inside, e * (1.0 - p), 0.0)
    m_om = torch.where(inside, 1.0 - e, 1.0).to(p.dtype)
    return m_o, m_f, m_om


def combine(
    m_o1: torch.Tensor,
    m_f1: torch.Tensor,
    m_om1: torch.Tensor,
    m_o2: torch.Tensor,
    m_f2: torch.Tensor,
    m_om2: torch.Tensor,
) -> Masses:
    """Dempster's rule for two bodies of evidence on {O, F}, elementwise (broadcasting).

    K = m1F m2O + m1O m2F; m(O) = (m1O m2Om + m1Om m2O + m1O m2O) / (1 - K), m(F) likewise,
    m(Omega) = m1Om m2Om / (1 - K). Where K = 1 (total conflict) the result is vacuous (0, 0, 1).
    """
    k = m_f1 * m_o2 + m_o1 * m_f2
    norm = 1.0 - k
    conflict = norm <= 0
    norm = torch.where(conflict, torch.ones_like(norm), norm)
    m_o = (m_o1 * m_om2 + m_om1 * m_o2 + m_o1 * m_o2) / norm
    m_f = (m_f1 * m_om2 + m_om1 * m_f2 + m_f1 * m_f2) / norm
    m_om = m_om1 * m_om2 / norm
    zero = torch.zeros_like(m_o)
    return (
        torch.where(conflict, zero, m_o),
        torch.where(conflict, zero, m_f),
        torch.where(conflict, torch.ones_like(m_om), m_om),
    )


def _from_log_commonalities(l_o: torch.Tensor, l_f: torch.Tensor, l_om: torch.Tensor) -> Masses:
    """Normalised masses from log Q_O, log Q_F, log Q_Omega (-inf allowed); vacuous on total conflict."""
    top = torch.maximum(l_o, l_f)
    conflict = torch.isneginf(top)  # Q_O = Q_F = 0
    top = torch.where(conflict, torch.zeros_like(top), top)
    # After the shift max(q_o, q_f) = 1, so z >= 1 below: no underflow, no division by ~0.
    q_o, q_f, q_om = torch.exp(l_o - top), torch.exp(l_f - top), torch.exp(l_om - top)
    # Q_O - Q_Om without cancellation; 0 where Q_O = 0 (then Q_Om = 0 too, and the difference of
    # two -inf logs would be NaN). The clamp absorbs rounding where Q_O = Q_Om (all drivers p = 0).
    zero = torch.zeros_like(q_o)
    a_o = torch.where(torch.isneginf(l_o), zero, -q_o * torch.expm1(l_om - l_o)).clamp_min(0.0)
    a_f = torch.where(torch.isneginf(l_f), zero, -q_f * torch.expm1(l_om - l_f)).clamp_min(0.0)
    inv_z = torch.where(conflict, zero, 1.0 / (a_o + a_f + q_om))
    return a_o * inv_z, a_f * inv_z, torch.where(conflict, torch.ones_like(q_om), q_om * inv_z)


def combine_all(
    m_o: torch.Tensor,
    m_f: torch.Tensor,
    m_om: torch.Tensor,
    group: torch.Tensor | None = None,
    num_groups: int | None = None,
) -> Masses:
    """Dempster's rule over all sources of each group at once (closed form, module docstring).

    ``m_o, m_f, m_om`` [N, ...]: N sources; ``group`` [N] int: the group (frame) of each source,
    default all in group 0; returns masses [G, ...] with G = ``num_groups`` (default
    max(group) + 1). A group with no source gets the vacuous mass (0, 0, 1); a totally
    conflicting group too.
    """
    n = m_o.shape[0]
    if group is None:
        group = torch.zeros(n, dtype=torch.long, device=m_o.device)
    group = torch.as_tensor(group, device=m_o.device).long()
    if group.shape != (n,):
        raise ValueError(f"group must be [N] with N = {n}, got {tuple(group.shape)}")
    if num_groups is None:
        num_groups = int(group.max()) + 1 if n else 1
    if n and not (0 <= int(group.min()) and int(group.max()) < num_groups):
        raise ValueError(f"group indices must be in [0, {num_groups}), got [{int(group.min())}, {int(group.max())}]")
    cell_shape = tuple(m_o.shape[1:])
    # Log commonalities per source, summed per group: log Q = sum_i log q_i (-inf where q_i = 0).
    logs = torch.stack((torch.log(m_o + m_om), torch.log(m_f + m_om), torch.log(m_om)), dim=1)
    totals = torch.zeros((num_groups, 3, *cell_shape), dtype=logs.dtype, device=logs.device)
    totals.index_add_(0, group, logs)
    return _from_log_commonalities(*totals.unbind(1))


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
    probs, pose = _check_drivers(driver_probs, poses, driver_grid)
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
    p, inside, rows, cols = _sample_windows(probs, poses, ego_grid, driver_grid, cfg.sample)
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
    m_o, _, m_om = _from_log_commonalities(l_o, l_f, l_om)
    return m_o + 0.5 * m_om  # pignistic; exactly 0.5 where vacuous


def driver_coverage(
    poses: torch.Tensor | np.ndarray,
    frame_index: torch.Tensor | np.ndarray,
    num_frames: int,
    ego_grid: GridSpec,
    driver_grid: GridSpec,
) -> torch.Tensor:
    """bool [B, H, W]: ego cells whose centre is inside at least one driver grid of their frame.

    ``poses`` [D, 3] (metres, radians, ego frame) and ``frame_index`` [D] (0..B-1) as in `fuse`;
    the same cells that `fuse` lets drivers inform (and where "relative" mode adds the prior).
    """
    pose = _as_float(poses)
    h_e, w_e = ego_grid.shape
    out = torch.zeros(num_frames * h_e * w_e + 1, dtype=torch.bool, device=pose.device)
    d = pose.shape[0]
    if d:
        zeros = torch.zeros((d, *driver_grid.shape), dtype=pose.dtype, device=pose.device)
        _, inside, rows, cols = _sample_windows(zeros, pose, ego_grid, driver_grid, "nearest")
        index = torch.as_tensor(frame_index, device=pose.device).long()
        flat = index.view(-1, 1, 1) * (h_e * w_e) + rows[:, :, None] * w_e + cols[:, None, :]
        out[torch.where(inside, flat, num_frames * h_e * w_e).view(-1)] = True
    return out[:-1].view(num_frames, h_e, w_e)
