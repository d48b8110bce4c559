"""Occupancy-map metrics of People as Sensors, on a mask of cells (numpy).

A cell counts as occupied when P >= 0.6 and free when P <= 0.4 (undecided in between).

- accuracy: fraction of masked cells whose decision equals the truth (undecided = wrong);
- mse: mean squared error of P against the 0/1 truth;
- image similarity (Birk and Carpin's psi, as used by People as Sensors): for the occupied
  cells of each map, the mean distance (metres) to the nearest occupied cell of the other
  map, summed both ways; lower is better. Distances are measured on the whole grid; a map
  with no occupied cell contributes the grid diagonal (the worst case).
"""

from __future__ import annotations

import cv2
import numpy as np

OCC_T, FREE_T = 0.6, 0.4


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
