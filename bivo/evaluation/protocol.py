"""Table II over several trainings: per-scene cost sums of a replay, per-method means over seeds, and
paired differences with intervals over seeds and scenes (docs/planner.md, "Several trainings")."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Any

import numpy as np

from bivo.evaluation.intervals import format_interval, paired_interval

SEED_NAME = re.compile(r"^(?P<base>.*) \[seed (?P<seed>-?\d+)\]$")
#: Table II's columns with a per-scene decomposition: (column, per-scene key, scenes used).
COLUMNS = (("open_loop_all", "open_loop", "all"), ("open_loop_critical", "open_loop", "critical"),
           ("closed_loop_all", "closed_loop", "all"))
#: The paired differences reported, by method base name (those present).
PAIRS = (("BiVO", "Trajectory CVAE"), ("BiVO", "Occlusion agnostic"), ("Trajectory CVAE", "Occlusion agnostic"),
         ("BiVO (pi_e generator)", "BiVO"), ("BiVO (pi_e count)", "BiVO"))


def seed_name(name: str, seed: int | None) -> str:
    """The method name of one seed's training: ``"BiVO [seed 0]"`` (``name`` when seed is None)."""
    return name if seed is None else f"{name} [seed {seed}]"


def split_seed_name(name: str) -> tuple[str, int | None]:
    """(base name, seed) of a method name made by :func:`seed_name`."""
    m = SEED_NAME.match(name)
    return (m["base"], int(m["seed"])) if m else (name, None)


def per_scene_costs(open_loop: Any, closed: dict[str, Any] | None, critical: np.ndarray) -> dict[str, Any]:
    """Per scene (ascending scene rows) and method: sums and counts of the open-loop hindsight
    costs (``open_loop``) and of the closed-loop window costs (``closed_loop``), and which
    scenes are critical. ``open_loop`` is an ``OpenLoopResult``, ``closed`` maps method names
    to ``ClosedLoopResult``, ``critical`` the critical scene rows."""
    scenes = np.unique(open_loop.scenes)
    idx = np.searchsorted(scenes, open_loop.scenes)
    n = np.bincount(idx, minlength=len(scenes))
    out: dict[str, Any] = {"scenes": scenes.tolist(), "critical": np.isin(scenes, critical).tolist(),
                           "open_loop": {}, "closed_loop": {}}
    for m, hs in open_loop.hindsight.items():
        out["open_loop"][m] = {"sum": np.bincount(idx, weights=hs, minlength=len(scenes)).tolist(), "n": n.tolist()}
    for m, c in (closed or {}).items():
        pos = {int(s): i for i, s in enumerate(scenes)}
        sums, counts = np.zeros(len(scenes)), np.zeros(len(scenes), np.int64)
        for s, w in zip(c.scenes, c.window_cost):
            if int(s) in pos:
                sums[pos[int(s)]] += float(np.sum(w))
                counts[pos[int(s)]] += len(w)
        out["closed_loop"][m] = {"sum": sums.tolist(), "n": counts.tolist()}
    return out


def _scene_values(per_scene: dict[str, Any], key: str, which: str, method: str) -> tuple[np.ndarray, np.ndarray]:
    """(per-scene mean [J], weight [J]) of one method and column; NaN where a scene has none."""
    rec = per_scene[key].get(method)
    if rec is None:
        return np.zeros(0), np.zeros(0)
    s, n = np.asarray(rec["sum"], np.float64), np.asarray(rec["n"], np.float64)
    if which == "critical":
        keep = np.asarray(per_scene["critical"], bool)
        s, n = np.where(keep, s, 0.0), np.where(keep, n, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return s / n, n


def groups(names: Sequence[str]) -> dict[str, dict[int | None, str]]:
    """Method base name -> {seed (None: no seeds) -> method name}, in the order of ``names``."""
    out: dict[str, dict[int | None, str]] = {}
    for name in names:
        base, seed = split_seed_name(name)
        out.setdefault(base, {})[seed] = name
    return out


def seed_summary(results: dict[str, Any], pairs: Sequence[tuple[str, str]] = PAIRS) -> dict[str, Any]:
    """Table II over seeds from ``plan_results.json``'s ``table`` and ``per_scene``.

    Seeds are grouped by method name (``"<method> [seed S]"``, :func:`seed_name`): per column the
    mean over seeds (each seed's column is the frame- or window-weighted mean, as in Table II)
    with its standard error, and the paired differences of ``pairs`` (those present) with their
    intervals (:func:`bivo.evaluation.intervals.paired_interval`: paired by scene, scenes weighted
    by their frames or windows; a method without seeds counts as the same value for every seed).
    """
    table = {r["method"]: r for r in results["table"]}
    per_scene = results.get("per_scene") or {}
    g = groups([r["method"] for r in results["table"]])
    seeds = sorted({s for members in g.values() for s in members if s is not None})
    ref = results["table"][0]
    rows = []
    for base, members in g.items():
        row: dict[str, Any] = {"method": base, "seeds": [s for s in members if s is not None]}
        for col, _, _ in COLUMNS:
            v = np.array([table[m].get(col, math.nan) for m in members.values()], np.float64)
            v = v[np.isfinite(v)] if v.size else v
            row[col] = float(v.mean()) if len(v) else math.nan
            row[f"{col}_se"] = float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else 0.0
            r0 = ref.get(col)
            row[f"{col}_pct"] = 100.0 * (row[col] - r0) / r0 if r0 and math.isfinite(row[col]) else math.nan
            row[f"{col}_per_seed"] = v.tolist()
        rows.append(row)
    diffs = []
    for a, b in pairs:
        if a not in g or b not in g or not per_scene:
            continue
        entry: dict[str, Any] = {"pair": f"{a} - {b}"}
        for col, key, which in COLUMNS:
            if not per_scene.get(key):
                continue
            d, w = _paired(per_scene, key, which, g[a], g[b], seeds)
            if d.size:
                entry[col] = paired_interval(d, w)
        diffs.append(entry)
    return {"seeds": seeds, "table": rows, "differences": diffs,
            "interval": "95 % over seeds and scenes (bivo.evaluation.intervals.paired_interval), paired by scene"}


def _paired(per_scene: dict[str, Any], key: str, which: str, a: dict[int | None, str], b: dict[int | None, str],
            seeds: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """d [S, J] (A - B per seed and scene) and the scene weights, for two methods' seed groups."""
    rows, weight = [], None
    for s in seeds or [None]:
        ma, mb = a.get(s, a.get(None)), b.get(s, b.get(None))
        if ma is None or mb is None:
            continue
        va, w = _scene_values(per_scene, key, which, ma)
        vb, _ = _scene_values(per_scene, key, which, mb)
        if not len(va) or not len(vb):
            continue
        rows.append(va - vb)
        weight = w
    if not rows:
        return np.zeros((0, 0)), np.zeros(0)
    return np.stack(rows), weight


def format_seed_summary(summary: dict[str, Any]) -> str:
    """The seed summary as text: mean ± s.e. over seeds per column, then the paired intervals."""
    head = ("method", "open loop (all)", "open loop (critical)", "closed loop (all)")
    body = []
    for r in summary["table"]:
        cells = [r["method"] + (f" ({len(r['seeds'])} seeds)" if r["seeds"] else "")]
        for col, _, _ in COLUMNS:
            m, se, pct = r.get(col, math.nan), r.get(f"{col}_se", 0.0), r.get(f"{col}_pct", math.nan)
            if not math.isfinite(m):
                cells.append("-")
                continue
            cells.append(f"{m:.4f} ± {se:.4f}" + (f" ({pct:+.2f}%)" if math.isfinite(pct) and pct != 0 else ""))
        body.append(cells)
    widths = [max(len(x) for x in col) for col in zip(head, *body)]
    lines = [f"Table II over seeds {summary['seeds']} (mean ± s.e. over seeds; % over the Oracle)",
             "  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip()]
    lines += ["  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip() for cells in body]
    if summary["differences"]:
        lines.append("paired differences, 95 % interval over seeds and scenes (negative: the first is better):")
        for d in summary["differences"]:
            parts = [f"{label} {format_interval(d[col], '{:+.4f}')}" for col, label in
                     (("open_loop_all", "open loop all"), ("open_loop_critical", "critical"),
                      ("closed_loop_all", "closed loop")) if col in d]
            lines.append(f"  {d['pair']}: " + "; ".join(parts))
    return "\n".join(lines)
