"""`bivo evaluate driver-sensor`: M_ego against the truth on ego-occluded cells, with baselines.

On the frames of the test split (the DataModules' split policy), only on cells the ego sees
as occluded, three maps are compared with `gt_ogm`:

- **fused**: `fused/ego_ogm` from `bivo fuse` (DriverSensor + Dempster-Shafer fusion);
- **base rate**: a constant map equal to the occupancy rate of the region's cells in the
  training frames (of all ego-occluded cells, `base_rate`; of those near drivers,
  `base_rates["near drivers"]`, which is higher: drivers are where traffic is);
- **raw observation**: 0.5 everywhere occluded (what the ego knows without drivers).

Two cell sets: all ego-occluded cells, and those "near visible drivers" (inside at least
one driver's 20 x 30 grid), where drivers can add evidence. Metrics (`bivo.models.ogm_metrics`):
accuracy (P >= 0.6 occupied, <= 0.4 free, undecided counts as wrong), MSE, and the image
similarity psi (metres, per frame then averaged). Results go to `driver_sensor.json`,
`driver_sensor.csv` and `driver_sensor.png` (example frames: observed OGM, fused OGM, truth).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import torch

from bivo.data.cache import open_cache
from bivo.data.splits import split_scenes
from bivo.errors import BivoError
from bivo.models import ogm_metrics as M
from bivo.models.fusion import driver_coverage

METHODS = ("fused", "base rate", "raw observation")


def _frames_of(cache, scenes: np.ndarray) -> np.ndarray:
    fs, fe = cache.scenes["frame_start"][:], cache.scenes["frame_stop"][:]
    return np.concatenate([np.arange(fs[s], fe[s]) for s in scenes]) if len(scenes) else np.zeros(0, int)


def _coverage(cache, frames: np.ndarray, block: int = 256) -> np.ndarray:
    """bool [F, H, W]: ego cells inside at least one driver grid of the frame (`driver_coverage`).

    `frames` ascending (frame rows); the drivers of each block of `block` frames are read at once.
    """
    out = np.zeros((len(frames), *cache.ego_grid.shape), bool)
    for s in range(0, len(frames), block):
        fr = frames[s:s + block]
        r0 = int(cache.frames["driver_start"][int(fr[0])])
        r1 = int(cache.frames["driver_stop"][int(fr[-1])])
        dframe = cache.drivers["frame"][r0:r1].astype(np.int64)
        pos = np.searchsorted(fr, dframe)
        keep = (pos < len(fr)) & (fr[np.minimum(pos, len(fr) - 1)] == dframe)
        poses = torch.from_numpy(cache.drivers["pose_in_ego"][r0:r1][keep].astype(np.float32))
        out[s:s + len(fr)] = driver_coverage(poses, torch.from_numpy(pos[keep]), len(fr), cache.ego_grid,
                                             cache.driver_grid).numpy()
    return out


def _region_rates(cache, frames: np.ndarray, block: int = 256) -> dict[str, float]:
    """Occupancy rates of ego-occluded cells, all and near drivers, over `frames` (in blocks)."""
    n = {"occluded": 0, "near drivers": 0}
    occ = dict(n)
    for s in range(0, len(frames), block):
        fr = frames[s:s + block]
        o = cache.frames["obs_ogm"].get_orthogonal_selection((fr,)) == 2
        g = cache.frames["gt_ogm"].get_orthogonal_selection((fr,)).astype(bool)
        for region, m in (("occluded", o), ("near drivers", o & _coverage(cache, fr))):
            n[region] += int(m.sum())
            occ[region] += int(g[m].sum())
    return {k: occ[k] / max(n[k], 1) for k in n}


def evaluate_driver_sensor(cache_path: str | Path, out_dir: str | Path, split: str = "test",
                           split_policy: str = "official", n_examples: int = 4) -> dict:
    """Computes the table, writes JSON, CSV and a PNG into `out_dir`; returns the results."""
    c = open_cache(cache_path)
    if c.fused is None:
        raise BivoError(f"{cache_path} has no fused/ego_ogm: run bivo fuse first")
    sets = split_scenes(c.scene_splits, split_policy)
    frames = _frames_of(c, sets[split])
    train_frames = _frames_of(c, sets["train"])
    if len(frames) == 0:
        raise BivoError(f"no {split} frames in {cache_path} under split policy {split_policy!r}")
    obs_all = c.frames["obs_ogm"]
    gt_all = c.frames["gt_ogm"]
    base_rates = _region_rates(c, train_frames)
    base = base_rates["occluded"]
    obs = obs_all.get_orthogonal_selection((frames,))
    gt = gt_all.get_orthogonal_selection((frames,)).astype(np.float32)
    fused = c.fused["ego_ogm"].get_orthogonal_selection((frames,))
    occluded = obs == 2
    near = occluded & _coverage(c, frames)
    res = c.ego_grid.resolution_m
    results: dict = {"split": split, "split_policy": split_policy, "frames": int(len(frames)), "base_rate": base,
                     "base_rates": base_rates,
                     "cells": {"occluded": int(occluded.sum()), "near drivers": int(near.sum())},
                     "occupancy_rate": {"occluded": float(gt[occluded].mean()) if occluded.any() else None,
                                        "near drivers": float(gt[near].mean()) if near.any() else None},
                     "checkpoint": c.fused.attrs.get("checkpoint_name"), "fusion": c.fused.attrs.get("fusion"),
                     "metrics": {}}
    for region, mask in (("occluded", occluded), ("near drivers", near)):
        maps = {"fused": fused, "base rate": np.full_like(fused, base_rates[region]),
                "raw observation": np.full_like(fused, 0.5)}
        for name, p in maps.items():
            psi = [M.image_similarity(p[i], gt[i], mask[i], res) for i in range(len(frames)) if mask[i].any()]
            results["metrics"][f"{region}/{name}"] = {
                "accuracy": M.accuracy(p, gt, mask), "mse": M.mse(p, gt, mask),
                "image_similarity_m": float(np.mean(psi)) if psi else float("nan")}
    results["reliability"] = {"near drivers": M.reliability(fused, gt, near)}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "driver_sensor.json").write_text(json.dumps(results, indent=2))
    with open(out / "driver_sensor.csv", "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["cells", "method", "accuracy", "mse", "image_similarity_m"])
        for key, m in results["metrics"].items():
            region, name = key.split("/")
            wr.writerow([region, name, f"{m['accuracy']:.4f}", f"{m['mse']:.4f}", f"{m['image_similarity_m']:.3f}"])
    _figure(out / "driver_sensor.png", obs, fused, gt, near, c.ego_grid, n_examples)
    _reliability_figure(out / "driver_sensor_reliability.png", results["reliability"]["near drivers"],
                        base_rates["near drivers"])
    results["files"] = [str(out / n) for n in ("driver_sensor.json", "driver_sensor.csv", "driver_sensor.png",
                                               "driver_sensor_reliability.png")]
    return results


def format_table(results: dict) -> str:
    rates = results.get("base_rates", {"occluded": results["base_rate"]})
    lines = [f"DriverSensor on {results['frames']} {results['split']} frames (base rates "
             + ", ".join(f"{k} {v:.3f}" for k, v in rates.items()) + f"; checkpoint {results['checkpoint']})",
             f"{'cells':<14}{'method':<18}{'accuracy':>10}{'MSE':>9}{'psi (m)':>10}"]
    for key, m in results["metrics"].items():
        region, name = key.split("/")
        lines.append(f"{region:<14}{name:<18}{m['accuracy']:>10.4f}{m['mse']:>9.4f}{m['image_similarity_m']:>10.2f}")
    bins = [b for b in results.get("reliability", {}).get("near drivers", []) if b["cells"]]
    if bins:
        lines.append("reliability of the fused map near drivers (P bin: cells, mean P, truly occupied):")
        lines += [f"  [{b['lo']:.2f}, {b['hi']:.2f}){b['cells']:>10}{b['mean_p']:>8.3f}{b['rate']:>8.3f}" for b in bins]
        best = max(bins, key=lambda b: b["rate"])
        if best["rate"] <= 0.5:
            lines.append(f"  no bin is more often occupied than free (highest {best['rate']:.3f}): in every bin, "
                         "calling the cells free is the most accurate decision, so on accuracy the base rate "
                         "(all free) is the best these probabilities allow")
    return "\n".join(lines)


def _reliability_figure(path: Path, bins: list[dict], base_rate: float) -> None:
    """Reliability diagram: fraction truly occupied against mean P per bin (near drivers)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    full = [b for b in bins if b["cells"]]
    fig, (ax, hx) = plt.subplots(1, 2, figsize=(9, 3.8))
    ax.plot([0, 1], [0, 1], color="0.6", ls="--", lw=1, label="calibrated")
    ax.axhline(0.5, color="tab:red", lw=0.8, ls=":", label="more often occupied than free")
    ax.axhline(base_rate, color="tab:green", lw=0.8, label=f"base rate {base_rate:.3f}")
    ax.plot([b["mean_p"] for b in full], [b["rate"] for b in full], marker="o", color="tab:blue", label="fused M_ego")
    ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="mean fused P(occupied) in bin", ylabel="fraction truly occupied",
           title="reliability, occluded cells near drivers")
    ax.legend(fontsize=7, loc="upper left")
    hx.bar(range(len(full)), [b["cells"] for b in full], color="tab:blue")
    hx.set_xticks(range(len(full)), [f"{b['lo']:.2f}" for b in full], rotation=60, fontsize=7)
    hx.set(yscale="log", xlabel="bin (lower edge of P)", ylabel="cells", title="cells per bin")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _figure(path: Path, obs, fused, gt, near, grid, n: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    # Frames where drivers add the most evidence make the best examples.
    score = np.abs(fused - 0.5).sum(axis=(1, 2)) * (near.sum(axis=(1, 2)) > 0)
    picks = np.argsort(-score)[:n]
    ext = [grid.x_min, grid.x_max, grid.y_min, grid.y_max]
    fig, axes = plt.subplots(len(picks), 3, figsize=(10.5, 3.5 * len(picks)), squeeze=False)
    obs_cmap = ListedColormap(["white", "black", "#9e9e9e"])
    for row, i in zip(axes, picks):
        row[0].imshow(obs[i], cmap=obs_cmap, vmin=0, vmax=2, extent=ext, interpolation="nearest")
        im = row[1].imshow(fused[i], cmap="magma_r", vmin=0, vmax=1, extent=ext, interpolation="nearest")
        row[2].imshow(gt[i], cmap="gray_r", vmin=0, vmax=1, extent=ext, interpolation="nearest")
        for ax, title in zip(row, ("observed (grey: occluded)", "fused M_ego, P(occupied)", "truth")):
            ax.set_title(title, fontsize=9)
            ax.plot(0, 0, marker=">", color="tab:green", ms=8)
            ax.set_xlabel("x (m, ego frame)")
            ax.set_ylabel("y (m)")
        fig.colorbar(im, ax=row[1], fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
