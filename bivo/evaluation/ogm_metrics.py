"""Occupancy-map metrics on a mask of cells (numpy), for `bivo evaluate driver-sensor`: Brier, log-loss,
ROC-AUC, People as Sensors' accuracy, reliability bins and the image similarity psi (docs/models.md).

Probabilities ``p`` are P(occupied) per cell, ``truth`` 0/1, ``mask`` the cells evaluated."""

from __future__ import annotations

import cv2
import numpy as np

OCC_T, FREE_T = 0.6, 0.4

#: Probabilities are clipped to [LOG_EPS, 1 - LOG_EPS] in `log_loss` (= fusion.FUSED_MIN, the
#: bound fused maps keep anyway, so only maps with exact 0/1 values are affected).
LOG_EPS = 1e-6

#: Bin edges of `reliability` (probabilities; the last bin includes 1).
RELIABILITY_EDGES = (0.0, 0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0)


def decide(p: np.ndarray) -> np.ndarray:
    """1 occupied, 0 free, -1 undecided."""
    return np.where(p >= OCC_T, 1, np.where(p <= FREE_T, 0, -1))


def accuracy(p: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    m = mask.astype(bool)
    return float((decide(p)[m] == truth[m]).mean()) if m.any() else float("nan")


def mse(p: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """The Brier score of P on the masked cells (People as Sensors' MSE)."""
    m = mask.astype(bool)
    return float(((p[m].astype(np.float64) - truth[m]) ** 2).mean()) if m.any() else float("nan")


brier = mse


def log_loss(p: np.ndarray, truth: np.ndarray, mask: np.ndarray, eps: float = LOG_EPS) -> float:
    """Mean negative log-likelihood (nats per cell) of the 0/1 truth under P on the masked cells."""
    m = mask.astype(bool)
    if not m.any():
        return float("nan")
    q = np.clip(p[m].astype(np.float64), eps, 1.0 - eps)
    y = truth[m] > 0.5
    return float(-np.where(y, np.log(q), np.log1p(-q)).mean())


def auc_groups(scores: np.ndarray) -> tuple[np.ndarray, int]:
    """Per score, the index of its distinct value in ascending order, and the number of values.

    Prepared once, `roc_auc_grouped` then needs no sort (a bootstrap reuses it).
    """
    uniq, inverse = np.unique(scores, return_inverse=True)
    return inverse.reshape(-1), len(uniq)


def roc_auc_grouped(group: np.ndarray, n_groups: int, labels: np.ndarray,
                    weights: np.ndarray | None = None) -> float:
    """ROC-AUC from `auc_groups` output: sum over positives of the negatives below (ties one
    half), over (positives x negatives), each cell weighted by ``weights``; NaN if a class is empty."""
    y = labels.astype(bool)
    w = np.ones(len(group)) if weights is None else weights.astype(np.float64)
    wp = np.bincount(group, weights=w * y, minlength=n_groups)
    wn = np.bincount(group, weights=w * ~y, minlength=n_groups)
    total_p, total_n = wp.sum(), wn.sum()
    if total_p <= 0 or total_n <= 0:
        return float("nan")
    below = np.cumsum(wn) - wn
    return float((wp * (below + 0.5 * wn)).sum() / (total_p * total_n))


def roc_auc(p: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """ROC-AUC of P for the truth on the masked cells; NaN without both classes.

    The probability that a truly occupied cell gets a higher P than a truly free one, ties
    counted one half (the Mann-Whitney U statistic over all pairs): 0.5 for a constant map.
    """
    m = mask.astype(bool)
    group, n = auc_groups(p[m])
    return roc_auc_grouped(group, n, truth[m] > 0.5)


def _l1_distance_to(cells: np.ndarray) -> np.ndarray:
    """Manhattan distance (cells) of every cell of the grid to the nearest True cell of ``cells``."""
    return cv2.distanceTransform((~cells).astype(np.uint8), cv2.DIST_L1, 3)


def _two_way(a: np.ndarray, b: np.ndarray) -> float:
    """d(a, b) + d(b, a) in cells: each set's mean Manhattan distance to the nearest cell of the other."""
    return float(_l1_distance_to(b)[a].mean() + _l1_distance_to(a)[b].mean())


def image_similarity(p: np.ndarray, truth: np.ndarray, mask: np.ndarray, res: float = 1.0) -> float:
    """Birk and Carpin's psi (metres, lower is better) of one frame on the masked cells; NaN where undefined.

    P is thresholded as in `decide` (undecided cells belong to no class, as People as Sensors
    drop them); psi = sum over the classes occupied and free of d(pred, truth) + d(truth, pred),
    d(A, B) the mean Manhattan distance from A's cells of the class to the nearest cell of B of
    that class. Defined only where both maps have cells of both classes among the masked cells:
    People as Sensors add a worst-case constant (the grid's width + height) for each missing
    class, and at a 2-4 % occupancy rate, where no map calls a cell occupied, that constant was
    the whole score, the same for every method (226.27 m on the demo).
    """
    m = mask.astype(bool)
    d = decide(p)
    y = truth > 0.5
    pred_occ, pred_free = (d == 1) & m, (d == 0) & m
    true_occ, true_free = y & m, ~y & m
    if not (pred_occ.any() and pred_free.any() and true_occ.any() and true_free.any()):
        return float("nan")
    return res * (_two_way(pred_occ, true_occ) + _two_way(pred_free, true_free))


def top_cells(p: np.ndarray, mask: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """bool map of the ``n`` masked cells with the highest P; ties broken at random (``seed``)."""
    idx = np.flatnonzero(mask.reshape(-1))
    tiebreak = np.random.default_rng(seed).random(len(idx))
    order = np.lexsort((tiebreak, -p.reshape(-1)[idx].astype(np.float64)))
    out = np.zeros(p.size, bool)
    out[idx[order[:n]]] = True
    return out.reshape(p.shape)


def image_similarity_at_rate(p: np.ndarray, truth: np.ndarray, mask: np.ndarray, res: float = 1.0,
                             seed: int = 0) -> float:
    """psi of the occupied class (metres) with the map's n most probable masked cells called
    occupied, n the number truly occupied (`top_cells`); NaN without an occupied cell.

    A ranking version of `image_similarity` for rare occupancy: it asks whether the cells the map
    finds most likely are where the occupied ones are, at the truth's own count. Ties are broken
    at random, so a constant map scores as n cells drawn at random (as ROC-AUC counts a tie one
    half); a perfect ranking scores 0.
    """
    m = mask.astype(bool)
    true_occ = (truth > 0.5) & m
    n = int(true_occ.sum())
    if n == 0:
        return float("nan")
    return res * _two_way(top_cells(p, m, n, seed), true_occ)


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
