"""What the synthetic test bed contains: issue 13's statistics and Table II's gap by agent class.

    .venv/bin/python benchmarks/synth_testbed.py --data /tmp/synth/s100 [--scenes 100 --seed 0]
        [--cache /tmp/synth/s100.zarr] [--out /tmp/synth/s100-testbed.json]

Writes the dataset (`bivo synth`) and its cache (`bivo preprocess`) where they do not exist yet,
then measures (1) `bivo.synth.statistics.dataset_statistics` on the tables and (2) on the
cache, the open-loop replay of Oracle and Occlusion agnostic over ALL scenes (the critical
share, overall and per split) and the Agnostic-to-Oracle gap in critical scenes by agent
class (`bivo.evaluation.gap_by_class`), over all critical scenes and over the test split's, and
(`critical_by_relation`) by the hidden mover's relation to the ego at t: in the ego's lane ahead
or behind, other lanes in the ego's direction, oncoming, crossing. No trained model is needed.
Prints one JSON object (also written to --out).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="synthetic dataset root (made if missing)")
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", default=None, help="its cache (default: DATA.zarr; made if missing)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scenario", action="append", default=[], metavar="NAME=VALUE",
                    help="ScenarioConfig override for the dataset written (as `bivo synth --scenario`)")
    ap.add_argument("--out", default=None, help="JSON file for the results (default: DATA-testbed.json)")
    ap.add_argument("--no-gap", action="store_true", help="only the critical share (no per-class replay)")
    args = ap.parse_args()
    data = Path(args.data)
    cache_path = Path(args.cache or f"{data}.zarr")
    res: dict = {"data": str(data), "cache": str(cache_path)}
    t0 = time.perf_counter()
    if not data.exists():
        from bivo.synth.dataset import SynthConfig, synthesize
        from bivo.synth.scenarios import scenario_config

        synthesize(data, SynthConfig(scenes=args.scenes, seed=args.seed, scenario=scenario_config(args.scenario)),
                   workers=args.workers, progress=False)
        res["synth_s"] = time.perf_counter() - t0
    from bivo.synth.statistics import dataset_statistics

    t0 = time.perf_counter()
    res["statistics"] = dataset_statistics(data)
    res["statistics_s"] = time.perf_counter() - t0
    if not cache_path.exists():
        from bivo.data.preprocess import preprocess

        t0 = time.perf_counter()
        preprocess(data, "v1.0-trainval", cache_path, workers=args.workers, progress=False)
        res["preprocess_s"] = time.perf_counter() - t0
    res.update(replay_statistics(cache_path, gap=not args.no_gap))
    text = json.dumps(res, indent=2)
    Path(args.out or f"{data}-testbed.json").write_text(text + "\n")
    print(text)


def replay_statistics(cache_path: Path, gap: bool = True) -> dict:
    """Critical share (all scenes, per split) and the gap by class in critical scenes."""
    import torch
    from scipy.stats import binomtest

    from bivo.data.cache import open_cache
    from bivo.data.splits import split_scene_rows
    from bivo.evaluation.config import ReplayConfig
    from bivo.evaluation.gap_by_class import class_methods, decompose
    from bivo.evaluation.logged import LoggedScenes
    from bivo.evaluation.open_loop import critical_scenes, ordered_methods, run_open_loop
    from bivo.plan.planner import Planner

    cache = open_cache(cache_path)
    cfg = ReplayConfig()
    planner = Planner()
    splits = split_scene_rows(cache.scene_splits)
    t0 = time.perf_counter()
    with torch.no_grad():
        base = run_open_loop(LoggedScenes(cache, splits["all"], read_fused=False), ordered_methods([]), planner, cfg)
    crit = critical_scenes(base, cfg.critical_tol)
    out: dict = {"critical": {}}
    for name, rows in splits.items():
        rows = np.asarray(rows)
        n_crit = int(np.isin(rows, crit).sum())
        out["critical"][name] = {"scenes": int(len(rows)), "critical_scenes": n_crit,
                                 "critical_share": n_crit / len(rows) if len(rows) else float("nan"),
                                 # scenes are independent draws: a binomial interval over them
                                 "interval_95": list(binomtest(n_crit, len(rows)).proportion_ci(method="wilson"))
                                 if len(rows) else [float("nan"), float("nan")]}
    out["replay_s"] = time.perf_counter() - t0
    if not gap:
        return out
    methods = ordered_methods(class_methods(list(cache.attrs["category_names"])))
    with torch.no_grad():
        ol = run_open_loop(LoggedScenes(cache, crit, read_fused=False), methods, planner, cfg)
    out["critical_breakdown"] = critical_breakdown(ol, methods[0].name, methods[1].name, cfg.critical_tol)
    rel_methods = ordered_methods(relation_methods(list(cache.attrs["category_names"])))
    with torch.no_grad():
        rel_ol = run_open_loop(LoggedScenes(cache, crit, read_fused=False), rel_methods, planner, cfg)
    out["critical_by_relation"] = by_relation(rel_ol, rel_methods[0].name, rel_methods[1].name, cfg.critical_tol)
    out["gap_by_class"] = {}
    for name in ("all", "test"):
        keep = np.isin(ol.scenes, splits[name])
        hs = {m: v[keep] for m, v in ol.hindsight.items()}
        out["gap_by_class"][name] = {"scenes": int(np.isin(crit, splits[name]).sum()),
                                     **decompose(hs, methods[0].name, methods[1].name)} if keep.any() else {}
    out["replay_s"] = time.perf_counter() - t0
    return out


def critical_breakdown(ol, oracle: str, agnostic: str, tol: float) -> dict:
    """Per critical scene: how large its Agnostic-to-Oracle gap is and which hidden agents make it.

    A scene's gap is the sum over its frames of (Agnostic - Oracle) hindsight cost, relative to the
    Oracle's sum. Its *cause* is the smallest set of perfect samples that removes every critical
    frame (each frame's plan then costs what the Oracle's does, within ``tol``): moving agents
    alone ("agents that move"), hidden stationary vehicles alone, or only both together.
    """
    from bivo.evaluation.gap_by_class import MOVING_UNION

    moving = ol.hindsight[f"perfect {MOVING_UNION}"]
    still = ol.hindsight["perfect stationary vehicles"]
    h_or, h_ag = ol.hindsight[oracle], ol.hindsight[agnostic]
    causes = {"agents that move": 0, "stationary vehicles": 0, "both": 0}
    rel = []
    for s in np.unique(ol.scenes):
        f = ol.scenes == s
        rel.append(float((h_ag[f] - h_or[f]).sum() / max(h_or[f].sum(), 1e-9)))
        crit = np.abs(h_ag[f] - h_or[f]) > tol
        if not (np.abs(moving[f] - h_or[f])[crit] > tol).any():
            causes["agents that move"] += 1
        elif not (np.abs(still[f] - h_or[f])[crit] > tol).any():
            causes["stationary vehicles"] += 1
        else:
            causes["both"] += 1
    rel_a = np.asarray(rel)
    return {
        "definition": "per critical scene: gap = sum over frames of (Agnostic - Oracle) hindsight over the Oracle's "
        "sum; cause = the perfect-sample set that alone removes every critical frame (benchmarks/synth_testbed.py)",
        "scenes": int(len(rel_a)),
        "cause": causes,
        "relative_gap_quantiles": {q: float(np.quantile(rel_a, q)) for q in (0.1, 0.25, 0.5, 0.75, 0.9)} if len(rel_a)
        else {},
        "scenes_with_gap_below_1pct": int((rel_a < 0.01).sum()),
        "scenes_with_gap_below_0.1pct": int((rel_a < 0.001).sum()),
    }


#: Lateral offset (m, ego frame at t) within which a hidden mover counts as in the ego's lane.
EGO_LANE_HALF_WIDTH_M = 1.75
RELATIONS = ("ego lane ahead", "ego lane behind", "other lanes, same direction", "oncoming", "crossing")


def relation_masks(state):
    """Relation of each agent to the ego from its state at t [..., 7] (ego frame: ego at the
    origin heading +x): same direction within pi/4 of the ego's heading, oncoming beyond 3 pi/4,
    crossing between; same-direction agents in the ego's lane (|y| < 1.75 m) ahead (x > 0) or behind."""
    import math

    import torch

    dyaw = torch.remainder(state[..., 2] + math.pi, 2 * math.pi) - math.pi
    same, oncoming = dyaw.abs() < math.pi / 4, dyaw.abs() > 3 * math.pi / 4
    in_lane = state[..., 1].abs() < EGO_LANE_HALF_WIDTH_M
    ahead = state[..., 0] > 0
    return dict(zip(RELATIONS, (same & in_lane & ahead, same & in_lane & ~ahead, same & ~in_lane, oncoming,
                                ~same & ~oncoming)))


def relation_methods(category_names):
    """Perfect samples (weight 1) of the hidden road users that move, one relation to the ego at a time."""
    from bivo.evaluation.gap_by_class import ClassReplayModel, class_codes
    from bivo.evaluation.methods import SampledMethod

    codes = [c for kind in ("pedestrian", "cyclist", "vehicle") for c in class_codes(category_names, kind)]

    class RelationReplayModel(ClassReplayModel):
        def __init__(self, relation: str) -> None:
            super().__init__(codes, "moving")
            self.relation = relation

        def sample(self, frames_batch):
            xy, mask, mass = super().sample(frames_batch)
            keep = relation_masks(frames_batch["visible_state"])[self.relation]
            return xy, mask & keep[..., None], mass * keep.to(mass.dtype)

        def describe(self):
            return {**super().describe(), "relation": self.relation}

    return [SampledMethod(f"perfect {r}", RelationReplayModel(r), pi_e=1.0, start_filter=False) for r in RELATIONS]


def by_relation(ol, oracle: str, agnostic: str, tol: float) -> dict:
    """Per relation: its share of the critical scenes' gap (as `gap_by_class.decompose`), the
    critical frames its perfect samples alone fix, and the critical scenes whose every
    critical frame they alone fix."""
    h_or, h_ag = ol.hindsight[oracle], ol.hindsight[agnostic]
    gap = float(np.mean(h_ag) - np.mean(h_or))
    crit = np.abs(h_ag - h_or) > tol
    out: dict = {"definition": "perfect samples (weight 1) of the hidden moving road users of one relation to the "
                 "ego at t (benchmarks/synth_testbed.py relation_masks); share of the critical-scene gap, critical "
                 "frames fixed alone, critical scenes all of whose critical frames it fixes alone",
                 "critical_frames": int(crit.sum()), "relations": {}}
    scenes = np.unique(ol.scenes)
    for r in RELATIONS:
        h = ol.hindsight[f"perfect {r}"]
        fixed = crit & (np.abs(h - h_or) <= tol)
        scenes_fixed = sum(bool(fixed[ol.scenes == s].sum() == crit[ol.scenes == s].sum()) for s in scenes)
        out["relations"][r] = {"share": (float(np.mean(h_ag)) - float(np.mean(h))) / gap if gap > 0 else float("nan"),
                               "critical_frames_fixed": int(fixed.sum()), "critical_scenes_fixed": int(scenes_fixed)}
    return out


if __name__ == "__main__":
    main()
