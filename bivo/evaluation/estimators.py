"""Statistics of a cache's training split that set the methods: ``pi_e`` (the weight the K samples share), and
the DriverSensor heuristic's speed and M_ego threshold."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from bivo.data.occlusion import OCCLUDED
from bivo.data.splits import split_frame_rows
from bivo.data.trajectories import ROAD_USER_CLASSES, class_codes, road_user_categories
from bivo.evaluation.methods import generator_categories

if TYPE_CHECKING:
    from bivo.data.cache import Cache


def _cache(cache_or_path: Any) -> Cache:
    if isinstance(cache_or_path, (str, bytes)) or hasattr(cache_or_path, "__fspath__"):
        from bivo.data.cache import open_cache

        return open_cache(cache_or_path)
    return cache_or_path


PI_E_DEFINITIONS = ("count", "generator", "any")
#: The definition :func:`estimate_pi_e` uses unless told (and ``bivo evaluate plan``).
DEFAULT_PI_E_DEFINITION = "generator"  # the paper's existence prior; chosen by Table II on 300 scenes (docs/planner.md)


def pi_e_statistics(cache_or_path: Any, split: str = "train", policy: str = "official") -> dict[str, Any]:
    """The counts behind :func:`estimate_pi_e`, for every definition (recorded in the results).

    ``count_given_any`` is the mean number of generator subjects in the frames that have one;
    ``count_by_class`` the mean number per frame of each road-user class (they sum to ``count``).
    """
    cache = _cache(cache_or_path)
    frames = split_frame_rows(cache, split, policy)
    full_ego = cache.frames["ego_future_mask"][:][frames].all(1)
    frames = frames[full_ego]
    names = list(cache.attrs["category_names"])
    codes = np.array([names.index(n) for n in generator_categories(names)], np.int64)
    occ_agent = cache.occluded["agent"][:]
    start, stop = cache.frames["occluded_start"][:], cache.frames["occluded_stop"][:]
    occ_frame = np.repeat(np.arange(len(start), dtype=np.int64), stop - start)
    cat = cache.agents["category"][:][occ_agent]
    full = cache.agents["future_mask"][:][occ_agent].all(1)
    subject = full & np.isin(cat, codes)
    cls = class_codes(names)[cat]
    n = max(len(frames), 1)
    has_gen = np.isin(frames, occ_frame[subject])
    has_any = np.isin(frames, occ_frame)
    per_frame = np.bincount(occ_frame[subject], minlength=len(start))[frames]
    by_class = {c: float(np.bincount(occ_frame[subject & (cls == i)], minlength=len(start))[frames].sum() / n)
                for i, c in enumerate(ROAD_USER_CLASSES)}
    return {
        "split": split,
        "frames": int(len(frames)),
        "frames_with_generator_subject": int(has_gen.sum()),
        "frames_with_any_occluded": int(has_any.sum()),
        "generator_subjects": int(per_frame.sum()),
        "generator": float(has_gen.sum() / n),
        "any": float(has_any.sum() / n),
        "count": float(per_frame.sum() / n),
        "count_given_any": float(per_frame.sum() / max(int(has_gen.sum()), 1)),
        "count_by_class": by_class,
        "generator_categories": generator_categories(names),
    }


def estimate_pi_e(
    cache_or_path: Any,
    split: str = "train",
    definition: str | None = None,
    policy: str = "official",
) -> float:
    """The weight ``pi_e`` that K samples of an occlusion model share (``pi_k = pi_e / K``), from a cache's split.

    Counted on the ``split`` scenes' frames with a full ego future (the frames a planner is
    evaluated on), over *generator subjects*: occluded-start agents (rows of the cache's
    ``occluded`` group: centre in an occluded cell, not in line of sight) of the generator's
    categories (every road user: vehicles, cyclists, pedestrians; one ``pi_e`` over all
    classes, as one generator's K samples are draws over all of them) with a full 5 s future.
    Definitions:

    - ``"count"`` (default, :data:`DEFAULT_PI_E_DEFINITION`): the mean number of generator
      subjects per frame. Why: the generator is trained on one subject per example, so its K
      samples are draws of "an occluded agent's trajectory", and the expected collision cost
      of the frame's hidden agents is ``E[N] * E[phi(one agent)]``; ``sum_k (pi_e / K) phi_k``
      estimates exactly that when ``pi_e = E[N]``. With the true hidden vehicles as samples
      (:class:`ReplayOcclusionModel`, uniform mass) this weighting closes 2.0 of the 7.6
      points between Occlusion agnostic and the Oracle in critical scenes on a 100-scene
      synthetic cache, the existence probability only 0.8 (``docs/planner.md``).
    - ``"generator"``: the fraction of those frames that hold at least one generator subject:
      the paper's wording, "the prior for the existence of any occluded agent", read as a
      probability. It under-weights the samples by ``E[N | N >= 1]`` (about 4.5 on the
      synthetic data, where 93% of frames hide a vehicle).
    - ``"any"``: the fraction of frames with at least one occluded-start agent of any
      category, any future.
    """
    definition = DEFAULT_PI_E_DEFINITION if definition is None else definition
    if definition not in PI_E_DEFINITIONS:
        raise ValueError(f"unknown pi_e definition {definition!r} (choose {', '.join(PI_E_DEFINITIONS)})")
    return float(pi_e_statistics(cache_or_path, split, policy)[definition])


def estimate_typical_speed(
    cache_or_path: Any, split: str = "train", min_speed_mps: float = 1.0, policy: str = "official"
) -> dict[str, Any]:
    """The DriverSensor heuristic's speed: median speed (m/s) at t of the split's moving occluded vehicles.

    Occluded vehicles are rows of the ``occluded`` group of the road-user class "vehicle"
    (``vehicle.*`` but bicycles and motorcycles: the heuristic places cars); "moving" is speed
    >= ``min_speed_mps``. Most
    occluded vehicles are parked (the median of all is 0 m/s on nuScenes-like data), and a
    heuristic of parked vehicles would never model one that emerges, so the moving ones set
    the speed. Returns ``speed_mps`` and the statistics behind it (recorded in the results).
    """
    cache = _cache(cache_or_path)
    frames = split_frame_rows(cache, split, policy)
    names = list(cache.attrs["category_names"])
    codes = np.array([names.index(n) for n in road_user_categories(names, ("vehicle",))], np.int64)
    occ_agent = cache.occluded["agent"][:]
    start, stop = cache.frames["occluded_start"][:], cache.frames["occluded_stop"][:]
    occ_frame = np.repeat(np.arange(len(start), dtype=np.int64), stop - start)
    keep = np.isin(occ_frame, frames) & np.isin(cache.agents["category"][:][occ_agent], codes)
    rows = occ_agent[keep]
    st = cache.agents["state"].oindex[(rows, slice(None))] if len(rows) else np.zeros((0, 7), np.float32)
    speed = np.hypot(st[:, 3], st[:, 4]).astype(np.float64)
    moving = speed >= min_speed_mps
    med_moving = float(np.median(speed[moving])) if moving.any() else 0.0
    return {
        "speed_mps": med_moving,
        "split": split,
        "occluded_vehicles": int(len(speed)),
        "moving": int(moving.sum()),
        "min_speed_mps": float(min_speed_mps),
        "median_all_mps": float(np.median(speed)) if len(speed) else 0.0,
        "median_moving_mps": med_moving,
    }


def lift_threshold(values: np.ndarray, occupied: np.ndarray, target: float) -> tuple[float, float, int]:
    """The lowest value ``t`` such that the cells with ``values >= t`` are occupied at rate >= ``target``.

    ``values`` [M] scores, ``occupied`` [M] bool truth. Cells are ranked by value (ties kept
    together); the cumulative occupancy rate of the top ranks is computed and the largest top
    set whose rate is still >= ``target`` gives ``t`` (its lowest value). Returns (``t``, the
    rate of that set, its size); (inf, nan, 0) when no top set reaches ``target``.
    """
    v = np.asarray(values, np.float64).ravel()
    g = np.asarray(occupied, bool).ravel()
    if len(v) == 0:
        return math.inf, math.nan, 0
    order = np.argsort(-v, kind="stable")
    v, g = v[order], g[order]
    # Only positions where the value changes (or the end) are admissible cut points: ties stay together.
    last = np.r_[v[1:] != v[:-1], True]
    n = np.arange(1, len(v) + 1)
    rate = np.cumsum(g) / n
    ok = last & (rate >= target)
    if not ok.any():
        return math.inf, math.nan, 0
    i = int(np.flatnonzero(ok)[-1])
    return float(v[i]), float(rate[i]), int(i + 1)


def estimate_heuristic_threshold(
    cache_or_path: Any,
    split: str = "train",
    lift: float = 5.0,
    evidence_tol: float = 1e-3,
    max_frames: int = 2000,
    policy: str = "official",
) -> dict[str, Any]:
    """The DriverSensor heuristic's M_ego threshold from the ``split`` scenes of a fused cache.

    On up to ``max_frames`` frames of the split (every n-th frame, in order): ``base_rate`` is
    the fraction of occluded cells (``obs_ogm == 2``) that are occupied in ``gt_ogm``; among
    occluded cells with DriverSensor evidence (``|M_ego - 0.5| > evidence_tol``) the threshold
    is the lowest M_ego whose cells at or above it are occupied at rate ``>= lift * base_rate``
    (:func:`lift_threshold`). Returns ``threshold`` and the statistics behind it (recorded in
    the results). A ``threshold`` of inf means no M_ego value reaches the lift (the heuristic
    then places nothing, like the Occlusion agnostic planner).
    """
    cache = _cache(cache_or_path)
    if cache.fused is None or "ego_ogm" not in cache.fused:
        raise ValueError(f"{getattr(cache, 'location', cache)}: the heuristic's threshold needs fused/ego_ogm")
    frames = split_frame_rows(cache, split, policy)
    stride = max(1, math.ceil(len(frames) / max(1, max_frames)))
    frames = frames[::stride]
    occupied, values, n_occ, n_occ_hit = [], [], 0, 0
    obs_a, gt_a, m_a = cache.frames["obs_ogm"], cache.frames["gt_ogm"], cache.fused["ego_ogm"]
    # Read contiguous runs of frame rows (one per scene) and keep every stride-th row.
    for run in np.split(frames, np.flatnonzero(np.diff(frames) != stride) + 1) if len(frames) else []:
        a, b = int(run[0]), int(run[-1]) + 1
        obs, gt, m = obs_a[a:b:stride], gt_a[a:b:stride], m_a[a:b:stride]
        occ = obs == OCCLUDED
        n_occ += int(occ.sum())
        n_occ_hit += int((occ & (gt > 0)).sum())
        ev = occ & (np.abs(m - 0.5) > evidence_tol)
        values.append(m[ev].astype(np.float64))
        occupied.append(gt[ev] > 0)
    v = np.concatenate(values) if values else np.zeros(0)
    g = np.concatenate(occupied) if occupied else np.zeros(0, bool)
    base = n_occ_hit / n_occ if n_occ else math.nan
    thr, rate, count = lift_threshold(v, g, lift * base) if n_occ else (math.inf, math.nan, 0)
    return {
        "threshold": thr,
        "split": split,
        "frames": int(len(frames)),
        "frame_stride": int(stride),
        "lift": float(lift),
        "evidence_tol": float(evidence_tol),
        "base_rate": float(base),
        "occluded_cells": int(n_occ),
        "evidence_cells": int(len(v)),
        "evidence_rate": float(g.mean()) if len(g) else math.nan,
        "cells_at_threshold": int(count),
        "precision_at_threshold": rate,
        "max_evidence_value": float(v.max()) if len(v) else math.nan,
    }
