"""How well a method's samples match the frame's true occluded road users (recorded per frame by the replay)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from bivo.data.grid import GridSpec
from bivo.evaluation.frames import FrameBatch
from bivo.evaluation.methods import start_in_occluded

#: Names of :func:`sample_quality`'s per-frame statistics.
SAMPLE_QUALITY = ("truth_agents", "start_precision", "start_recall", "min_ade_m")


def sample_quality(
    batch: FrameBatch,
    samples_xy: Tensor,
    samples_mask: Tensor,
    samples_weight: Tensor,
    grid: GridSpec,
    category_codes: Sequence[int],
    radius_m: float = 2.0,
) -> dict[str, Tensor]:
    """How well a method's samples match the frame's true occluded road users, per frame [B] (float64).

    Truth: the hidden agents a generator is trained on (``category_codes``, full 11-state
    future, start in an occluded cell of ``obs_ogm``). Samples: ``samples_xy`` [B, S, 11, 2]
    with ``samples_mask`` [B, S, 11] and ``samples_weight`` [B, S] (those of weight 0 or
    without a valid start are left out). Returns

    - ``truth_agents``: the number of truth agents;
    - ``start_precision``: the share of the sample weight whose start (t) lies within
      ``radius_m`` of a truth agent's start (nan: no samples);
    - ``start_recall``: the share of truth agents with a sample start within ``radius_m``
      (nan: no truth agent, or no samples);
    - ``min_ade_m``: the mean over truth agents of the smallest average displacement (m,
      over the 11 states, sample states unknown skipped) of any sample (nan as for recall).
    """
    dt = torch.float64
    xy = batch.agents_xy.to(dt)
    codes = torch.as_tensor(list(category_codes), dtype=batch.agents_category.dtype, device=xy.device)
    truth = batch.hidden & (batch.agents_category[..., None] == codes).any(-1) & batch.agents_mask.all(-1)
    truth = truth & start_in_occluded(xy[:, :, 0], batch.obs_ogm.to(xy.device), grid)
    sx = samples_xy.to(device=xy.device, dtype=dt)
    sm = samples_mask.to(xy.device).bool() & torch.isfinite(sx).all(-1)
    sw = samples_weight.to(device=xy.device, dtype=dt)
    alive = sm[:, :, 0] & (sw > 0)
    nan = torch.full((batch.size,), math.nan, dtype=dt, device=xy.device)
    n_truth = truth.sum(1).to(dt)
    if sx.shape[1] == 0:
        return {"truth_agents": n_truth, "start_precision": nan, "start_recall": nan.clone(),
                "min_ade_m": nan.clone()}
    s0 = torch.where(alive[..., None], sx[:, :, 0], torch.zeros((), dtype=dt, device=xy.device))
    close = (torch.cdist(s0, xy[:, :, 0]) <= radius_m) & alive[:, :, None] & truth[:, None, :]  # [B, S, N]
    w = torch.where(alive, sw, torch.zeros_like(sw))
    wsum = w.sum(1)
    prec = torch.where(wsum > 0, (w * close.any(2).to(dt)).sum(1) / wsum.clamp_min(1e-300), nan)
    has = (n_truth > 0) & alive.any(1)
    rec = torch.where(has, (close.any(1) & truth).sum(1).to(dt) / n_truth.clamp_min(1), nan)
    ade = nan.clone()
    for b in torch.nonzero(has).flatten().tolist():  # one frame at a time: [S, N_truth, 11] stays small
        a, t = sx[b, alive[b]], xy[b, truth[b]]
        am = sm[b, alive[b]]
        dist = (a[:, None] - t[None]).norm(dim=-1)  # [S, N, 11]; truth states are all known
        per = torch.where(am[:, None], dist, torch.zeros_like(dist)).sum(-1) / am.sum(-1, keepdim=True).clamp_min(1)
        ade[b] = per.min(0).values.mean()
    return {"truth_agents": n_truth, "start_precision": prec, "start_recall": rec, "min_ade_m": ade}
