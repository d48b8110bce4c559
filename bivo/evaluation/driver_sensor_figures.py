"""The PNG figures of `bivo evaluate driver-sensor` (matplotlib, Agg backend): example frames in `bivo.plot`'s
layers, the reliability of the fused map, and the metrics per driver state with their intervals."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bivo.data.occlusion import OCCLUDED

if TYPE_CHECKING:
    from bivo.data.cache import Cache

COLORS = {"fused": "tab:blue", "base rate": "tab:green", "raw observation": "0.55"}


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> None:
    from bivo.plot import save_figure

    save_figure(fig, path, dpi=110, close=False)


def reliability_figure(path: Path, reliability: dict[str, list[dict]], base_rates: dict[str, float]) -> None:
    """Reliability diagram per region (``reliability`` region -> bins of `ogm_metrics.reliability`)."""
    plt = _plt()
    fig, (ax, hx) = plt.subplots(1, 2, figsize=(10, 4))
    ax.plot([0, 1], [0, 1], color="0.6", ls="--", lw=1, label="calibrated")
    ax.axhline(0.5, color="tab:red", lw=0.8, ls=":", label="more often occupied than free")
    ax.axhline(base_rates["near drivers"], color="tab:green", lw=0.8,
               label=f"base rate near drivers {base_rates['near drivers']:.3f}")
    styles = {"near drivers": ("tab:blue", "o", 2.0)}
    others = ("tab:red", "tab:gray", "tab:orange")
    for i, region in enumerate(r for r in reliability if r != "near drivers"):
        styles[region] = (others[i % len(others)], ".", 1.0)
    n_bins = len(reliability["near drivers"])
    width = 0.8 / max(len(reliability), 1)
    for i, (region, bins) in enumerate(reliability.items()):
        color, marker, lw = styles[region]
        full = [b for b in bins if b["cells"]]
        ax.plot([b["mean_p"] for b in full], [b["rate"] for b in full], marker=marker, color=color, lw=lw,
                label=f"fused M_ego, {region}")
        hx.bar(np.arange(n_bins) + (i - (len(reliability) - 1) / 2) * width, [b["cells"] for b in bins],
               width=width, color=color)
    ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="mean fused P(occupied) in bin", ylabel="fraction truly occupied",
           title="reliability, ego-occluded cells near drivers")
    ax.legend(fontsize=6.5, loc="upper left")
    hx.set_xticks(range(n_bins), [f"{b['lo']:.2f}" for b in reliability["near drivers"]], rotation=60, fontsize=7)
    hx.set(yscale="log", xlabel="bin (lower edge of P)", ylabel="cells", title="cells per bin")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def states_figure(path: Path, results: dict) -> None:
    """Brier, log-loss, AUC and Brier skill over the base rate per near-driver region (near drivers, and by the
    covering driver's state), with the bootstrap intervals."""
    plt = _plt()
    regions = list(results["fused_vs_base_rate"])
    met = results["metrics"]
    boot = results["fused_vs_base_rate"]
    labels = [f"{r.replace('near ', '').replace(' drivers', '')}\n{met[f'{r}/fused']['cells']} cells"
              for r in regions]
    x = np.arange(len(regions))
    fig, axes = plt.subplots(1, 4, figsize=(15, 4))
    for ax, key, title, methods in ((axes[0], "mse", "Brier score (MSE)", ("fused", "base rate")),
                                    (axes[1], "log_loss", "log-loss (nats per cell)", ("fused", "base rate"))):
        for i, name in enumerate(methods):
            ax.bar(x + (i - 0.5) * 0.38, [met[f"{r}/{name}"][key] for r in regions], width=0.38,
                   color=COLORS[name], label=name)
        ax.set_title(title + "; raw 0.5: " + ("0.25" if key == "mse" else f"{math.log(2):.3f}"), fontsize=9)
        ax.set_xticks(x, labels, fontsize=7)
        ax.legend(fontsize=7)
    auc = [boot[r]["auc"] for r in regions]
    lo = [boot[r]["auc_ci95"][0] for r in regions]
    hi = [boot[r]["auc_ci95"][1] for r in regions]
    axes[2].bar(x, auc, color=COLORS["fused"], yerr=_err(auc, lo, hi), capsize=3, label="fused (95 % CI)")
    axes[2].axhline(0.5, color="0.4", lw=1, ls="--", label="constant maps (0.5)")
    axes[2].axhline(0.75, color="tab:red", lw=0.8, ls=":", label="target near braking (0.75)")
    axes[2].set(ylim=(0.4, 1.0), title="ROC-AUC of the fused map")
    skill = [100 * boot[r]["brier_skill"] for r in regions]
    slo = [100 * boot[r]["brier_skill_ci95"][0] for r in regions]
    shi = [100 * boot[r]["brier_skill_ci95"][1] for r in regions]
    axes[3].bar(x, skill, color=COLORS["fused"], yerr=_err(skill, slo, shi), capsize=3, label="fused (95 % CI)")
    axes[3].axhline(0, color="0.4", lw=1)
    axes[3].axhline(25, color="tab:red", lw=0.8, ls=":", label="target near braking (25 %)")
    axes[3].set(title="Brier skill over the base rate (%)")
    for ax in axes[2:]:
        ax.set_xticks(x, labels, fontsize=7)
        ax.legend(fontsize=7)
    fig.suptitle(f"DriverSensor, ego-occluded cells near drivers by the driver's state "
                 f"({results['frames']} {results['split']} frames)", fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def _err(v: list[float], lo: list[float], hi: list[float]) -> np.ndarray:
    """Asymmetric error bars [2, n] from intervals (NaN -> 0)."""
    e = np.array([np.subtract(v, lo), np.subtract(hi, v)], dtype=float)
    return np.nan_to_num(np.clip(e, 0, None))


def example_frames(fused: np.ndarray, near: np.ndarray, n: int) -> np.ndarray:
    """Indices of the ``n`` frames where the drivers add the most evidence (sum of |M_ego - 0.5| in
    frames with cells near drivers), best first."""
    score = np.abs(fused - 0.5).sum(axis=(1, 2)) * (near.sum(axis=(1, 2)) > 0)
    return np.argsort(-score, kind="stable")[:n]


def examples_figure(path: Path, cache: Cache, frames: np.ndarray, obs: np.ndarray, fused: np.ndarray,
                    gt: np.ndarray, near: np.ndarray, n: int) -> list[int]:
    """Observed OGM, fused M_ego and truth of the `example_frames` (rows: frames; returns their cache rows).

    ``frames`` are the cache frame rows of ``obs`` / ``fused`` / ``gt`` / ``near`` [F, H, W].
    Every panel has the road layers, the ego and the scale bar of `bivo.plot`, and a title with
    the frame's id; observed: occupied cells blue, hidden space shaded; M_ego: over the hidden
    cells; truth: occupied cells blue in line of sight, red where hidden (the hidden agents' colour).
    """
    from bivo import plot as P

    plt = P.plt()
    picks = example_frames(fused, near, n)
    grid = cache.ego_grid
    channels = list(cache.attrs.get("road_channels", []))
    rows = [int(frames[i]) for i in picks]
    fig, axes = plt.subplots(len(picks), 3, figsize=(14.5, 4.9 * len(picks) + 0.6), squeeze=False)
    fig.subplots_adjust(left=0.05, right=0.93, top=1 - 0.45 / fig.get_figheight(), bottom=0.75 / fig.get_figheight(),
                        wspace=0.32, hspace=0.3)
    handles: dict[str, object] = {}
    for row, i, f in zip(axes, picks, rows, strict=True):
        s = int(cache.frames["scene"][f])
        span = cache.scene_frames(s)
        ts = cache.frames["timestamp_us"]
        ident = P.frame_title(cache.scene_names[s], f - span.start, len(span), f,
                              (int(ts[f]) - int(ts[span.start])) / 1e6)
        road = cache.frames["road"][f]
        hidden = obs[i] == OCCLUDED
        for ax, what in zip(row, ("observed", "fused M_ego, P(occupied) on hidden cells", "truth"), strict=True):
            info = P.draw_frame(ax, grid, road=road, road_channels=channels, obs_ogm=obs[i],
                                fused=fused[i] if what.startswith("fused") else None,
                                title=f"{ident}\n{what}", labels=True)
            occ = obs[i] == 1 if what != "truth" else gt[i] > 0.5
            info["handles"] += P.draw_occupied(ax, grid, occ, hidden)
            for h in info["handles"]:
                handles.setdefault(h.get_label(), h)
            ax.title.set_fontsize(P.FONT_PT["label"])
            if ax is not row[0]:
                ax.set_ylabel("")
            if what.startswith("fused"):
                P.fused_colourbar(fig, ax.inset_axes((1.03, 0.0, 0.04, 1.0)), "P(occupied)")
    fig.legend(handles=list(handles.values()), loc="lower center", ncol=min(6, len(handles)),
               fontsize=P.FONT_PT["legend"], frameon=False)
    _save(fig, path)
    plt.close(fig)
    return rows
