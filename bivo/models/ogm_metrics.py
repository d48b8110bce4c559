"""Occupancy-map metrics of People as Sensors, on a mask of cells (numpy).

A cell counts as occupied when P >= 0.6 and free when P <= 0.4 (undecided in between).

- accuracy: fraction of masked cells whose decision equals the truth (undecided = wrong);
- mse: mean squared error of P against the 0/1 truth;
- reliability: per bin of P, the cells, their mean P and the fraction truly occupied (a
  calibrated map has rate = mean P; the accuracy rule can gain over "all free" only in bins
  whose rate exceeds 0.5);
- image similarity (Birk and Carpin's psi, as used by People as Sensors): for the occupied
  cells of each map, the mean distance (metres) to the nearest occupied cell of the other
  map, summed both ways; lower is better. Distances are measured on the whole grid; a map
  with no occupied cell contributes the grid diagonal (the worst case).
"""

from __future__ import annotations

import cv2
import numpy as np

OCC_T, FREE_T = 0.6, 0.4

#: Bin edges of `reliability` (probabilities; the last bin includes 1).
RELIABILITY_EDGES = (0.0, 0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0)


def decide(p: np.ndarray) -> np.ndarray:
    """1 occupied, 0 free, -1 undecided."""
    return np.where(p >= OCC_T, 1, np.where(p <= FREE_T, 0, -1))


def accuracy(p: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    m = mask.astype(bool)
    return float((decide(p)[m] == truth[m]).mean()) if m.any() else float("nan")


def mse(p: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    m = mask.astype(bool)
    return float(((p[m] - truth[m]) ** 2).mean()) if m.any() else float("nan")


def _dist_to(occ: np.ndarray, res: float) -> np.ndarray:
    """Distance (m) of every cell to the nearest occupied cell of `occ`."""
    if not occ.any():
        return np.full(occ.shape, np.hypot(*occ.shape) * res)
    return cv2.distanceTransform((~occ).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * res


def image_similarity(p: np.ndarray, truth: np.ndarray, mask: np.ndarray, res: float = 1.0) -> float:
    """Birk and Carpin's psi restricted to the masked cells (metres, lower is better)."""
    m = mask.astype(bool)
    pred_occ = (p >= OCC_T) & m
    true_occ = (truth > 0.5) & m
    diag = np.hypot(*p.shape) * res
    a = _dist_to(pred_occ, res)[true_occ].mean() if true_occ.any() else 0.0
    b = _dist_to(true_occ, res)[pred_occ].mean() if pred_occ.any() else (diag if true_occ.any() else 0.0)
    return float(a + b)


def reliability(p: np.ndarray, truth: np.ndarray, mask: np.ndarray,
                edges: tuple[float, ...] = RELIABILITY_EDGES) -> list[dict[str, float]]:
    """Per bin `[lo, hi)` of P over the masked cells (the last bin closed): `cells`, `mean_p`
    and `rate` (fraction of them occupied in truth); empty bins have NaN mean_p and rate."""
    m = mask.astype(bool)
    pv, yv = p[m].astype(np.float64), (truth[m] > 0.5).astype(np.float64)
    k = np.clip(np.searchsorted(np.asarray(edges), pv, side="right") - 1, 0, len(edges) - 2)
    n = np.bincount(k, minlength=len(edges) - 1)
    sp = np.bincount(k, weights=pv, minlength=len(edges) - 1)
    sy = np.bincount(k, weights=yv, minlength=len(edges) - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return [{"lo": float(edges[i]), "hi": float(edges[i + 1]), "cells": int(n[i]),
                 "mean_p": float(sp[i] / n[i]) if n[i] else float("nan"),
                 "rate": float(sy[i] / n[i]) if n[i] else float("nan")} for i in range(len(edges) - 1)]
