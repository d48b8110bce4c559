"""`bivo evaluate driver-sensor`: M_ego against the truth on ego-occluded cells, with baselines.

On the frames of the test split (the DataModules' split policy), only on cells the ego sees
as occluded, three maps are compared with `gt_ogm`:

- **fused**: `fused/ego_ogm` from `bivo fuse` (DriverSensor + Dempster-Shafer fusion);
- **base rate**: a constant map equal to the occupancy rate of ego-occluded cells in the
  training frames;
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
from bivo.models.fusion import FusionConfig, driver_masses_in_ego

METHODS = ("fused", "base rate", "raw observation")


def _frames_of(cache, scenes: np.ndarray) -> np.ndarray:
    fs, fe = cache.scenes["frame_start"][:], cache.scenes["frame_stop"][:]
    return np.concatenate([np.arange(fs[s], fe[s]) for s in scenes]) if len(scenes) else np.zeros(0, int)


def _coverage(cache, frames: np.ndarray) -> np.ndarray:
    """bool [F, H, W]: ego cells inside at least one driver grid of the frame."""
    H, W = cache.ego_grid.shape
    h, w = cache.driver_grid.shape
    ds, de = cache.frames["driver_start"][:], cache.frames["driver_stop"][:]
    poses = cache.drivers["pose_in_ego"]
    out = np.zeros((len(frames), H, W), bool)
    for i, f in enumerate(frames):
        if de[f] > ds[f]:
            p = torch.from_numpy(poses[ds[f]:de[f]].astype(np.float32))
            _, _, m_om = driver_masses_in_ego(torch.full((len(p), h, w), 0.5), p, cache.ego_grid, cache.driver_grid,
                                              FusionConfig(sample="nearest"))
            out[i] = (m_om < 1.0).any(0).numpy()
    return out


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
    # Base rate from training frames (in blocks, to bound memory).
    occ_n = occ_sum = 0
    for s in range(0, len(train_frames), 512):
        fr = train_frames[s:s + 512]
        o, g = obs_all[fr[0]:fr[-1] + 1], gt_all[fr[0]:fr[-1] + 1]
        sel = np.isin(np.arange(fr[0], fr[-1] + 1), fr)
        m = o[sel] == 2
        occ_n += int(m.sum())
        occ_sum += int(g[sel][m].sum())
    base = occ_sum / max(occ_n, 1)
    obs = obs_all.get_orthogonal_selection((frames,))
    gt = gt_all.get_orthogonal_selection((frames,)).astype(np.float32)
    fused = c.fused["ego_ogm"].get_orthogonal_selection((frames,))
    occluded = obs == 2
    near = occluded & _coverage(c, frames)
    maps = {"fused": fused, "base rate": np.full_like(fused, base), "raw observation": np.full_like(fused, 0.5)}
    res = c.ego_grid.resolution_m
    results: dict = {"split": split, "split_policy": split_policy, "frames": int(len(frames)), "base_rate": base,
                     "cells": {"occluded": int(occluded.sum()), "near drivers": int(near.sum())},
                     "occupancy_rate": {"occluded": float(gt[occluded].mean()) if occluded.any() else None,
                                        "near drivers": float(gt[near].mean()) if near.any() else None},
                     "checkpoint": c.fused.attrs.get("checkpoint_name"), "metrics": {}}
    for region, mask in (("occluded", occluded), ("near drivers", near)):
        for name, p in maps.items():
            psi = [M.image_similarity(p[i], gt[i], mask[i], res) for i in range(len(frames)) if mask[i].any()]
            results["metrics"][f"{region}/{name}"] = {
                "accuracy": M.accuracy(p, gt, mask), "mse": M.mse(p, gt, mask),
                "image_similarity_m": float(np.mean(psi)) if psi else float("nan")}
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
    results["files"] = [str(out / n) for n in ("driver_sensor.json", "driver_sensor.csv", "driver_sensor.png")]
    return results


def format_table(results: dict) -> str:
    lines = [f"DriverSensor on {results['frames']} {results['split']} frames "
             f"(base rate {results['base_rate']:.3f}; checkpoint {results['checkpoint']})",
             f"{'cells':<14}{'method':<18}{'accuracy':>10}{'MSE':>9}{'psi (m)':>10}"]
    for key, m in results["metrics"].items():
        region, name = key.split("/")
        lines.append(f"{region:<14}{name:<18}{m['accuracy']:>10.4f}{m['mse']:>9.4f}{m['image_similarity_m']:>10.2f}")
    return "\n".join(lines)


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
