"""Paired differences over seeds and scenes (Tables I and II): their mean, standard error and 95 % interval,
seeds and scenes as crossed random factors (docs/models.md, "Intervals over seeds and scenes")."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy import stats


def paired_interval(d: np.ndarray, weights: np.ndarray | None = None, level: float = 0.95) -> dict[str, Any]:
    """The gap D, its standard error and `level` interval from per-seed, per-scene differences.

    d [S, J]: mean paired difference of scene j for seed s (NaN: the scene has no items);
    weights [J]: each scene's item count or share (default equal). Returns `mean`, `se`,
    `df`, `lo`, `hi`, the components `var_seed` and `var_scene`, `seeds` and `scenes`.

    D = mean_s D_s with D_s = sum_j w_j d[s, j]; variance V_seed + V_scene, V_seed = var_s(D_s) / S,
    V_scene = J / (J - 1) sum_j w_j^2 (e_j - D)^2 with e_j = mean_s d[s, j]; the interval is
    D +- t(level, df) sqrt(V), df by Satterthwaite (docs/models.md says why).
    """
    d = np.atleast_2d(np.asarray(d, np.float64))
    w = np.ones(d.shape[1]) if weights is None else np.asarray(weights, np.float64).copy()
    keep = np.isfinite(d).all(0) & (w > 0)
    d, w = d[:, keep], w[keep]
    s, j = d.shape
    if j == 0:
        nan = math.nan
        return {"mean": nan, "se": nan, "df": nan, "lo": nan, "hi": nan, "var_seed": nan, "var_scene": nan,
                "seeds": s, "scenes": 0, "level": level}
    w = w / w.sum()
    per_seed = d @ w  # D_s
    mean = float(per_seed.mean())
    v_seed = float(per_seed.var(ddof=1) / s) if s > 1 else 0.0
    e = d.mean(0)
    v_scene = float(j / (j - 1) * np.sum(w**2 * (e - mean) ** 2)) if j > 1 else 0.0
    v = v_seed + v_scene
    denom = (v_seed**2 / (s - 1) if s > 1 else 0.0) + (v_scene**2 / (j - 1) if j > 1 else 0.0)
    df = v**2 / denom if denom > 0 else math.inf
    se = math.sqrt(v)
    q = 0.5 + level / 2
    half = float(stats.t.ppf(q, df) if math.isfinite(df) else stats.norm.ppf(q)) * se
    return {"mean": mean, "se": se, "df": df, "lo": mean - half, "hi": mean + half, "var_seed": v_seed,
            "var_scene": v_scene, "seeds": s, "scenes": j, "level": level}


def scene_means(values: np.ndarray, scene: np.ndarray, scenes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-scene means [..., J] of per-item values [..., N] grouped by `scene` [N] (labels), for
    the scene labels `scenes` [J]; and the item counts [J]. A scene without items is NaN."""
    values = np.asarray(values, np.float64)
    idx = np.searchsorted(scenes, scene)
    counts = np.bincount(idx, minlength=len(scenes)).astype(np.float64)
    flat = values.reshape(-1, values.shape[-1])
    sums = np.stack([np.bincount(idx, weights=row, minlength=len(scenes)) for row in flat])
    with np.errstate(invalid="ignore", divide="ignore"):
        means = sums / counts
    return means.reshape(*values.shape[:-1], len(scenes)), counts


def format_interval(r: dict[str, Any], fmt: str = "{:+.3f}") -> str:
    """'+0.120 [+0.050, +0.190]' (the mean and its interval)."""
    if not math.isfinite(r.get("mean", math.nan)):
        return "-"
    return f"{fmt.format(r['mean'])} [{fmt.format(r['lo'])}, {fmt.format(r['hi'])}]"
