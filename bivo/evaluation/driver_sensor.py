"""`bivo evaluate driver-sensor`: M_ego against the truth on ego-occluded cells, beside the base rate and
the raw observation, per region (all occluded cells, near drivers, by driver state), with intervals over
scenes and figures (docs/models.md, "Evaluating the DriverSensor")."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from bivo.data.cache import Cache, open_cache
from bivo.data.occlusion import OCCLUDED
from bivo.data.paths import write_text_atomic
from bivo.data.splits import split_scenes
from bivo.errors import BivoError
from bivo.evaluation import ogm_metrics as M
from bivo.evaluation.driver_sensor_figures import examples_figure, reliability_figure, states_figure
from bivo.evaluation.driver_state import DEFAULT_RULE, STATES, DriverStateRule, coverage_by_state

METHODS = ("fused", "base rate", "raw observation")
REGIONS = ("occluded", "near drivers", *(f"near {s} drivers" for s in STATES))
#: Scene-bootstrap resamples for the fused map's intervals, and their seed.
BOOTSTRAP, BOOTSTRAP_SEED = 500, 0


def _frames_of(cache: Cache, scenes: np.ndarray) -> np.ndarray:
    fs, fe = cache.scenes["frame_start"][:], cache.scenes["frame_stop"][:]
    return np.concatenate([np.arange(fs[s], fe[s]) for s in scenes]) if len(scenes) else np.zeros(0, int)


def _region_masks(obs: np.ndarray, covered: np.ndarray, state: np.ndarray) -> dict[str, np.ndarray]:
    """bool [F, H, W] per region name (`REGIONS`) from the observation, coverage and cell states."""
    occluded = obs == OCCLUDED
    out = {"occluded": occluded, "near drivers": occluded & covered}
    for code, name in enumerate(STATES):
        out[f"near {name} drivers"] = occluded & (state == code)
    return out


def _region_rates(cache: Cache, frames: np.ndarray, rule: DriverStateRule, block: int = 256) -> dict[str, float]:
    """Occupancy rate of each region's cells over `frames` (the training frames), in blocks."""
    n = dict.fromkeys(REGIONS, 0)
    occ = dict.fromkeys(REGIONS, 0)
    for s in range(0, len(frames), block):
        fr = frames[s:s + block]
        obs = cache.frames["obs_ogm"].get_orthogonal_selection((fr,))
        g = cache.frames["gt_ogm"].get_orthogonal_selection((fr,)).astype(bool)
        for region, m in _region_masks(obs, *coverage_by_state(cache, fr, rule)).items():
            n[region] += int(m.sum())
            occ[region] += int(g[m].sum())
    return {k: occ[k] / n[k] if n[k] else float("nan") for k in REGIONS}


def _psi(p: np.ndarray, gt: np.ndarray, mask: np.ndarray, res: float) -> dict:
    """Both psi versions per frame (frames with masked cells), averaged over the frames where defined."""
    frames = np.flatnonzero(mask.any(axis=(1, 2)))
    paper = np.array([M.image_similarity(p[i], gt[i], mask[i], res) for i in frames])
    at_rate = np.array([M.image_similarity_at_rate(p[i], gt[i], mask[i], res, seed=int(i)) for i in frames])

    def mean(v: np.ndarray) -> float:
        v = v[np.isfinite(v)]
        return float(v.mean()) if len(v) else float("nan")

    return {"image_similarity_m": mean(paper), "image_similarity_frames": int(np.isfinite(paper).sum()),
            "image_similarity_at_rate_m": mean(at_rate), "image_similarity_at_rate_frames":
            int(np.isfinite(at_rate).sum()), "frames_with_cells": int(len(frames))}


def _metrics(p: np.ndarray, gt: np.ndarray, mask: np.ndarray, res: float) -> dict:
    return {"cells": int(mask.sum()), "accuracy": M.accuracy(p, gt, mask), "mse": M.mse(p, gt, mask),
            "log_loss": M.log_loss(p, gt, mask), "auc": M.roc_auc(p, gt, mask), **_psi(p, gt, mask, res)}


def _interval(v: np.ndarray) -> list[float]:
    v = v[np.isfinite(v)]
    return [float(np.percentile(v, 2.5)), float(np.percentile(v, 97.5))] if len(v) else [float("nan")] * 2


def _bootstrap(fused: np.ndarray, gt: np.ndarray, mask: np.ndarray, base: float, scene_of_frame: np.ndarray,
               resamples: int, seed: int) -> dict:
    """The fused map's Brier skill over the constant ``base`` and its AUC on ``mask``, with 95 %
    percentile intervals from resampling the scenes with replacement (``resamples`` times)."""
    f_idx = np.nonzero(mask)[0]
    p = fused[mask].astype(np.float64)
    y = gt[mask] > 0.5
    scenes, cell_scene = np.unique(scene_of_frame[f_idx], return_inverse=True)
    cell_scene = cell_scene.reshape(-1)
    s = len(scenes)
    se_f = np.bincount(cell_scene, weights=(p - y) ** 2, minlength=s)
    se_b = np.bincount(cell_scene, weights=(base - y) ** 2, minlength=s)
    group, n_groups = M.auc_groups(p)
    skill = 1.0 - se_f.sum() / se_b.sum() if se_b.sum() > 0 else float("nan")
    out = {"scenes": int(s), "resamples": int(resamples), "seed": int(seed), "brier_skill": float(skill),
           "auc": M.roc_auc_grouped(group, n_groups, y)}
    rng = np.random.default_rng(seed)
    sk, auc = np.full(resamples, np.nan), np.full(resamples, np.nan)
    for r in range(resamples if s > 1 else 0):
        w = np.bincount(rng.integers(0, s, s), minlength=s).astype(np.float64)
        den = (w * se_b).sum()
        sk[r] = 1.0 - (w * se_f).sum() / den if den > 0 else np.nan
        auc[r] = M.roc_auc_grouped(group, n_groups, y, w[cell_scene])
    out["brier_skill_ci95"], out["auc_ci95"] = _interval(sk), _interval(auc)
    return out


def evaluate_driver_sensor(cache_path: str | Path, out_dir: str | Path, split: str = "test",
                           split_policy: str = "official", n_examples: int = 4,
                           rule: DriverStateRule = DEFAULT_RULE, bootstrap: int = BOOTSTRAP,
                           seed: int = BOOTSTRAP_SEED, progress: bool = True) -> dict:
    """Computes the table, writes JSON, CSV and the PNGs into `out_dir`; returns the results."""
    c = open_cache(cache_path)
    if c.fused is None:
        raise BivoError(f"{cache_path} has no fused/ego_ogm: run bivo fuse first")
    sets = split_scenes(c.scene_splits, split_policy)
    frames = _frames_of(c, sets[split])
    if len(frames) == 0:
        raise BivoError(f"no {split} frames in {cache_path} under split policy {split_policy!r}")
    base_rates = _region_rates(c, _frames_of(c, sets["train"]), rule)
    obs = c.frames["obs_ogm"].get_orthogonal_selection((frames,))
    gt = c.frames["gt_ogm"].get_orthogonal_selection((frames,)).astype(np.float32)
    fused = c.fused["ego_ogm"].get_orthogonal_selection((frames,))
    covered, state = coverage_by_state(c, frames, rule)
    masks = _region_masks(obs, covered, state)
    scene_of_frame = c.frames["scene"].get_orthogonal_selection((frames,))
    res = c.ego_grid.resolution_m
    results: dict = {
        "split": split, "split_policy": split_policy, "frames": int(len(frames)),
        "scenes": int(len(sets[split])), "base_rate": base_rates["occluded"], "base_rates": base_rates,
        "driver_state_rule": rule.as_dict(), "state_priority": list(STATES),
        "cells": {k: int(m.sum()) for k, m in masks.items()},
        "occupancy_rate": {k: float(gt[m].mean()) if m.any() else None for k, m in masks.items()},
        "checkpoint": c.fused.attrs.get("checkpoint_name"), "fusion": c.fused.attrs.get("fusion"),
        "metrics": {}, "fused_vs_base_rate": {}, "reliability": {}}
    todo = [(r, n) for r in REGIONS for n in METHODS]
    for region, name in tqdm(todo, desc="driver-sensor metrics", disable=not progress):
        mask = masks[region]
        p = {"fused": fused, "base rate": np.full(fused.shape, base_rates[region], np.float32),
             "raw observation": np.full(fused.shape, 0.5, np.float32)}[name]
        results["metrics"][f"{region}/{name}"] = _metrics(p, gt, mask, res)
    for region in REGIONS[1:]:
        results["fused_vs_base_rate"][region] = _bootstrap(fused, gt, masks[region], base_rates[region],
                                                           scene_of_frame, bootstrap, seed)
        results["reliability"][region] = M.reliability(fused, gt, masks[region])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = ("driver_sensor.json", "driver_sensor.csv", "driver_sensor.png", "driver_sensor_reliability.png",
             "driver_sensor_states.png")
    results["files"] = [str(out / n) for n in names]
    examples_figure(out / names[2], c, frames, obs, fused, gt, masks["near drivers"], n_examples)
    reliability_figure(out / names[3], results["reliability"], base_rates)
    states_figure(out / names[4], results)
    write_text_atomic(out / names[1], _csv(results))
    write_text_atomic(out / names[0], json.dumps(results, indent=2))
    return results


CSV_FIELDS = ("cells", "accuracy", "mse", "log_loss", "auc", "image_similarity_m", "image_similarity_frames",
              "image_similarity_at_rate_m")


def _csv(results: dict) -> str:
    import io

    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["cells_region", "method", *CSV_FIELDS, "base_rate", "brier_skill", "brier_skill_lo",
                 "brier_skill_hi", "auc_lo", "auc_hi"])
    for key, m in results["metrics"].items():
        region, name = key.split("/")
        row = [region, name, *(m[f] for f in CSV_FIELDS), results["base_rates"][region]]
        b = results["fused_vs_base_rate"].get(region)
        row += [b["brier_skill"], *b["brier_skill_ci95"], *b["auc_ci95"]] if b and name == "fused" else [""] * 5
        wr.writerow(row)
    return buf.getvalue()


def _fmt(v: float | None, spec: str) -> str:
    return "n/a" if v is None or not np.isfinite(v) else format(v, spec)


def format_table(results: dict) -> str:
    """The table `bivo evaluate driver-sensor` prints."""
    rates = results["base_rates"]
    rule = results.get("driver_state_rule", {})
    lines = [f"DriverSensor on {results['frames']} {results['split']} frames ({results.get('scenes', '?')} scenes; "
             f"checkpoint {results['checkpoint']}); base rate = the region's training occupancy rate",
             f"driver states at t: standing v < {rule.get('standing_speed_mps')} m/s, braking a <= "
             f"{rule.get('braking_accel_mps2')} m/s^2, else cruising; a cell near several drivers takes the first "
             f"of {', '.join(results.get('state_priority', STATES))}",
             f"{'cells':<22}{'method':<17}{'n':>8}{'rate':>7}{'Brier':>8}{'logloss':>9}{'AUC':>7}{'acc':>8}"
             f"{'psi (m) [frames]':>19}{'psi@rate':>10}"]
    for key, m in results["metrics"].items():
        region, name = key.split("/")
        rate = results["occupancy_rate"].get(region)
        psi = f"{_fmt(m['image_similarity_m'], '.2f')} [{m['image_similarity_frames']}]"
        lines.append(f"{region:<22}{name:<17}{m['cells']:>8}{_fmt(rate, '.3f'):>7}{_fmt(m['mse'], '.4f'):>8}"
                     f"{_fmt(m['log_loss'], '.4f'):>9}{_fmt(m['auc'], '.3f'):>7}{_fmt(m['accuracy'], '.4f'):>8}"
                     f"{psi:>19}{_fmt(m['image_similarity_at_rate_m'], '.2f'):>10}")
    lines.append("base rates (training): " + ", ".join(f"{k} {_fmt(v, '.3f')}" for k, v in rates.items()))
    lines.append("fused vs base rate, 95 % intervals over scenes (Brier skill = 1 - Brier / Brier of the base rate):")
    for region, b in results.get("fused_vs_base_rate", {}).items():
        lo, hi = b["brier_skill_ci95"]
        alo, ahi = b["auc_ci95"]
        lines.append(f"  {region:<22} Brier skill {_fmt(100 * b['brier_skill'], '+.1f')} % "
                     f"[{_fmt(100 * lo, '+.1f')}, {_fmt(100 * hi, '+.1f')}]   AUC {_fmt(b['auc'], '.3f')} "
                     f"[{_fmt(alo, '.3f')}, {_fmt(ahi, '.3f')}]")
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
