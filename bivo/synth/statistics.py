"""What the synthetic test bed contains, measured on its nuScenes tables as the cache sees them.

Read through the devkit (`bivo.data.nusc`, the reader `bivo preprocess` uses), with the line of
sight of `bivo.data.occlusion` from the ego centre on the ego grid and the DriverSensor's
20 x 30 m driver grid ahead of a driver's front bumper (REFERENCES.md §2). Definitions (also
in docs/synthetic-data.md, "Statistics"):

- *hidden*: an annotated agent whose centre is on the ego grid and that is not in line of sight;
- *driver sample*: a visible motor vehicle (`DRIVER_CATEGORIES`) annotated over its 2 s past,
  as `bivo preprocess` makes one DriverSensor sample of it; *braking*: its longitudinal
  acceleration falls below `brake_mps2` in that past (the keyframes its past covers);
  *cruising*: faster than `cruise_speed_mps` with |acceleration| below `cruise_mps2` throughout;
- *hazard*: a hidden road user that moves and, within the 5 s horizon, comes within
  `hazard_radius_m` of the ego's own path ahead (where it drives next, as far as it would get
  in the horizon at its present speed, so that a hazard it stops for still counts) at a point
  the ego has not yet reached (vehicles already in the ego's lane and heading its way are its
  queue, not hazards); it is
  *witnessed* when, at a keyframe where it is a hidden hazard, a braking driver sample holds
  it in its driver grid (`UNWITNESSED` names why the others are not);
- *moving*: not parked: faster than `moving_mps`, or at least 1 m away from where it is now at
  some keyframe of the 2 s before or the 5 s after (a car waiting in a queue moves);
- *lift*: P(moving hidden agent in the driver grid | braking) / P(... | cruising).

All lengths metres, speeds m/s, accelerations m/s^2, angles radians, times seconds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from bivo.data.config import AGENT_PREFIXES, DRIVER_CATEGORIES
from bivo.data.geometry import rasterize_boxes, to_local, wrap_angle
from bivo.data.grid import driver_grid, ego_grid
from bivo.data.nusc import load_nuscenes, scene_input
from bivo.data.occlusion import line_of_sight
from bivo.data.states import dense_tracks, world_states

#: Why a hazard has no witness, over the keyframes where it is a hidden hazard: no driver
#: sample holds it in its grid; only standing ones do (parked or queued: slower than
#: `moving_mps`); or moving ones do, but none of them brakes.
UNWITNESSED = ("no driver holds it", "held only by standing drivers", "held by moving drivers, none braking")


@dataclass(frozen=True)
class StatsConfig:
    """Thresholds of the statistics (module docstring)."""

    hazard_radius_m: float = 3.0
    horizon_steps: int = 10  # 5 s at 2 Hz
    past_steps: int = 4  # 2 s: the DriverSensor's input
    brake_mps2: float = -1.0
    cruise_mps2: float = 0.5
    cruise_speed_mps: float = 3.0
    moving_mps: float = 0.5
    path_substeps: int = 10  # ego path points per keyframe interval


@dataclass
class _Tracks:
    """One scene as dense arrays: I instances over K keyframes (world frame)."""

    t: np.ndarray  # [K]
    ego: np.ndarray  # [K, 3]
    pose: np.ndarray  # [I, K, 3]
    present: np.ndarray  # [I, K]
    size: np.ndarray  # [I, 2] width, length
    category: list[str]
    speed: np.ndarray  # [I, K]
    along: np.ndarray  # [I, K] longitudinal acceleration
    motion_ok: np.ndarray  # [I, K]


def _tracks(nusc, scene: dict) -> _Tracks:
    si = scene_input(nusc, scene, AGENT_PREFIXES)
    n = len(si.instance_tokens)
    pose, present = dense_tracks(n, si.n_frames, si.ann_frame, si.ann_instance, si.ann_pose)
    size = np.zeros((n, 2))
    size[si.ann_instance] = si.ann_size
    t = (si.timestamps_us - si.timestamps_us[0]) / 1e6
    st, ok = world_states(pose, present, t)
    c, s = np.cos(st[..., 2]), np.sin(st[..., 2])
    along = st[..., 5] * c + st[..., 6] * s
    # Acceleration needs two velocities: valid where the previous keyframe's velocity is.
    acc_ok = ok.copy()
    acc_ok[:, 1:] &= ok[:, :-1]
    acc_ok[:, 0] &= ok[:, 1] if si.n_frames > 1 else False
    return _Tracks(t, si.ego_pose, pose, present, size, list(si.instance_categories),
                   np.hypot(st[..., 3], st[..., 4]), along, acc_ok)


def tracks_from_scene(scene, keep: np.ndarray) -> _Tracks:
    """The same arrays from a simulated :class:`~bivo.synth.scenarios.Scene` and its annotated
    keyframes ``keep`` [A, K] (:func:`bivo.synth.annotate.annotated_keyframes`), agents only."""
    rows = [i for i, a in enumerate(scene.agents) if a.category.startswith(AGENT_PREFIXES) and keep[i].any()]
    K = len(scene.times)
    pose = np.zeros((len(rows), K, 3))
    for j, i in enumerate(rows):
        a = scene.agents[i]
        pose[j, :, :2], pose[j, :, 2] = a.xy, wrap_angle(a.yaw)
    present = keep[rows].reshape(len(rows), K)
    pose[~present] = 0.0
    size = np.array([scene.agents[i].size[:2] for i in rows]).reshape(-1, 2)
    t = np.asarray(scene.times, float)
    st, ok = world_states(pose, present, t)
    c, s = np.cos(st[..., 2]), np.sin(st[..., 2])
    acc_ok = ok.copy()
    acc_ok[:, 1:] &= ok[:, :-1]
    acc_ok[:, 0] &= ok[:, 1] if K > 1 else False
    return _Tracks(t, np.asarray(scene.ego, float), pose, present, size, [scene.agents[i].category for i in rows],
                   np.hypot(st[..., 3], st[..., 4]), st[..., 5] * c + st[..., 6] * s, acc_ok)


def _ego_path(tr: _Tracks, k: int, cfg: StatsConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ego's path ahead of keyframe k: points [P, 2] (its logged positions to the end of the
    scene, densified), their arc length from the ego at k [P] (m), and the ego's own arc length at
    keyframes k .. k + horizon [H+1] (where it actually is then)."""
    K = len(tr.t)
    xy = tr.ego[k:, :2]
    seg = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    sub = cfg.path_substeps
    fine = np.linspace(0.0, s[-1], max(len(s) - 1, 1) * sub + 1)
    pts = np.stack([np.interp(fine, s, xy[:, j]) for j in range(2)], 1)
    ego_s = s[: min(cfg.horizon_steps, K - 1 - k) + 1]
    return pts, fine, ego_s


def _is_hazard(tr: _Tracks, i: int, k: int, path: np.ndarray, path_s: np.ndarray, ego_s: np.ndarray,
               cfg: StatsConfig) -> bool:
    """Whether agent i, at keyframe k, is a hazard (module docstring).

    The ego's path is where it drives next, up to the distance it would cover in the horizon at its
    speed at k (so that a hazard it stops for still counts); a point counts while the ego has not
    reached it yet.
    """
    reach = max(tr_speed(tr, k) * cfg.horizon_steps * 0.5, 10.0)
    keep = path_s <= reach
    path, path_s = path[keep], path_s[keep]
    ks = np.arange(k, k + len(ego_s))
    ok = tr.present[i, ks]
    xy = tr.pose[i, ks[ok], :2]
    if len(xy) < 2 or (np.ptp(xy, axis=0).max() < 1.0 and tr.speed[i, ks[ok]].max() < cfg.moving_mps):
        return False
    d = np.hypot(xy[:, None, 0] - path[None, :, 0], xy[:, None, 1] - path[None, :, 1])  # [J, P]
    ahead = path_s[None, :] >= ego_s[ok][:, None] - 1e-6
    near = (d < cfg.hazard_radius_m) & ahead
    if not near.any():
        return False
    if ok[0] and near[0].any():
        # Already on the ego's path now: a vehicle of its own queue unless it crosses or faces it.
        j = int(np.argmin(np.where(near[0], d[0], np.inf)))
        p = path[min(j + 1, len(path) - 1)] - path[max(j - 1, 0)]
        if np.hypot(*p) > 1e-3 and abs(wrap_angle(tr.pose[i, k, 2] - np.arctan2(p[1], p[0]))) < np.pi / 6:
            return False
    return True


def tr_speed(tr: _Tracks, k: int) -> float:
    """The ego's speed at keyframe k (m/s), from its poses."""
    if len(tr.t) < 2:
        return 0.0
    j = max(k, 1)
    return float(np.hypot(*(tr.ego[j, :2] - tr.ego[j - 1, :2])) / max(tr.t[j] - tr.t[j - 1], 1e-6))


def _moving(tr: _Tracks, rows: np.ndarray, k: int, cfg: StatsConfig) -> np.ndarray:
    """bool [len(rows)]: agents that move about keyframe k (not parked): faster than `moving_mps`
    at k, or at least 1 m from their position at k at a keyframe of the 2 s before or the horizon after."""
    lo, hi = max(k - cfg.past_steps, 0), min(k + cfg.horizon_steps, len(tr.t) - 1)
    win = tr.pose[rows, lo:hi + 1, :2]
    ok = tr.present[rows, lo:hi + 1]
    far = np.hypot(*(win - tr.pose[rows, k, None, :2]).transpose(2, 0, 1)) >= 1.0
    return (tr.speed[rows, k] > cfg.moving_mps) | (far & ok).any(1)


def scene_statistics(tr: _Tracks, cfg: StatsConfig = StatsConfig()) -> dict[str, list]:
    """Per-keyframe and per-sample counts of one scene (summed by :func:`dataset_statistics`)."""
    eg, dg = ego_grid(), driver_grid()
    K = len(tr.t)
    is_drv_cat = np.array([c in DRIVER_CATEGORIES for c in tr.category], bool)
    out = {"hidden": [], "hidden_moving": [], "hazard_frames": 0, "hazard_frames_witnessed": 0,
           "hazards": set(), "witnessed": set(), "held": set(), "held_moving": set(), "hazard_category": {},
           "brake": [], "cruise": [], "standing": [], "drivers": 0}
    P = cfg.past_steps
    for k in range(K):
        rows = np.flatnonzero(tr.present[:, k])
        if not len(rows):
            out["hidden"].append(0)
            out["hidden_moving"].append(0)
            continue
        local = to_local(tr.pose[rows, k, :2], tr.ego[k])
        labels = rasterize_boxes(local, tr.pose[rows, k, 2] - tr.ego[k, 2], tr.size[rows], eg)
        _, visible = line_of_sight(labels, eg, len(rows))
        inside = eg.points_to_cells(local)[2]
        hidden = inside & ~visible
        moving = _moving(tr, rows, k, cfg)
        out["hidden"].append(int(hidden.sum()))
        out["hidden_moving"].append(int((hidden & moving).sum()))
        # Driver samples: visible motor vehicles annotated over the 2 s past.
        past_ok = np.ones(len(rows), bool) if k >= P else np.zeros(len(rows), bool)
        if k >= P:
            past_ok = tr.present[rows][:, k - P:k + 1].all(1)
        drv = np.flatnonzero(visible & is_drv_cat[rows] & past_ok)
        win = slice(max(k - P + 2, 0), k + 1)  # accelerations computed from the past window only
        acc = tr.along[rows][:, win]
        acc_ok = tr.motion_ok[rows][:, win]
        braking = np.where(acc_ok, acc, 0.0).min(1) < cfg.brake_mps2
        cruising = (tr.speed[rows, k] > cfg.cruise_speed_mps) & (np.abs(np.where(acc_ok, acc, 0.0)).max(1)
                                                                  < cfg.cruise_mps2) & acc_ok.all(1)
        holds = np.zeros((len(drv), len(rows)), bool)  # [driver, agent]: agent centre in the driver grid
        for j, d in enumerate(drv):
            gi = rows[d]
            p = tr.pose[gi, k]
            half = tr.size[gi, 1] / 2
            bumper = np.array([p[0] + half * np.cos(p[2]), p[1] + half * np.sin(p[2]), p[2]])
            loc = to_local(tr.pose[rows, k, :2], bumper)
            holds[j] = dg.points_to_cells(loc)[2]
            holds[j, d] = False
        out["drivers"] += len(drv)
        out["standing"].extend((tr.speed[rows[drv], k] < cfg.moving_mps).tolist())
        mh = holds[:, hidden & moving].any(1) if len(drv) else np.zeros(0, bool)
        out["brake"].extend(mh[braking[drv]].tolist())
        out["cruise"].extend(mh[cruising[drv]].tolist())
        if k + cfg.horizon_steps >= K:
            continue
        path, path_s, ego_s = _ego_path(tr, k, cfg)
        for a in np.flatnonzero(hidden):
            i = int(rows[a])
            if not _is_hazard(tr, i, k, path, path_s, ego_s, cfg):
                continue
            out["hazard_frames"] += 1
            out["hazards"].add(i)
            out["hazard_category"][i] = tr.category[i]
            if len(drv) and (holds[:, a] & braking[drv]).any():
                out["hazard_frames_witnessed"] += 1
                out["witnessed"].add(i)
            holders = drv[holds[:, a]] if len(drv) else drv
            if len(holders):
                out["held"].add(i)
                if (tr.speed[rows[holders], k] >= cfg.moving_mps).any():
                    out["held_moving"].add(i)
    return out


def summarize(per_scene: list[dict], annotations: int, keyframes: int, cfg: StatsConfig) -> dict:
    """The dataset-level statistics from :func:`scene_statistics` of every scene."""
    agg = {"hidden": [], "hidden_moving": [], "brake": [], "cruise": [], "standing": []}
    hz = wit = hzf = wf = drivers = 0
    by_kind: dict[str, list[int]] = {}
    why = dict.fromkeys(UNWITNESSED, 0)
    for s in per_scene:
        for i in s["hazards"] - s["witnessed"]:
            why[UNWITNESSED[0] if i not in s["held"] else UNWITNESSED[1] if i not in s["held_moving"]
                else UNWITNESSED[2]] += 1
        for key in agg:
            agg[key].extend(s[key])
        hz += len(s["hazards"])
        wit += len(s["witnessed"])
        hzf += s["hazard_frames"]
        wf += s["hazard_frames_witnessed"]
        drivers += s["drivers"]
        for i, cat in s["hazard_category"].items():
            kind = "pedestrian" if cat.startswith("human.") else "cyclist" if cat == "vehicle.bicycle" else "vehicle"
            c = by_kind.setdefault(kind, [0, 0])
            c[0] += 1
            c[1] += int(i in s["witnessed"])
    pb = float(np.mean(agg["brake"])) if agg["brake"] else float("nan")
    pc = float(np.mean(agg["cruise"])) if agg["cruise"] else float("nan")
    return {
        "scenes": len(per_scene),
        "keyframes": keyframes,
        "annotations_per_keyframe": annotations / max(keyframes, 1),
        "hidden_per_keyframe": float(np.mean(agg["hidden"])),
        "hidden_moving_per_keyframe": float(np.mean(agg["hidden_moving"])),
        "hazards": hz,
        "hazards_witnessed": wit,
        "hazard_witnessed_share": wit / hz if hz else float("nan"),
        "hazard_frames": hzf,
        "hazard_frame_witnessed_share": wf / hzf if hzf else float("nan"),
        "hazards_by_kind": {k: {"hazards": v[0], "witnessed": v[1]} for k, v in sorted(by_kind.items())},
        "unwitnessed_hazards": why,
        "driver_samples": drivers,
        "standing_driver_share": float(np.mean(agg["standing"])) if agg["standing"] else float("nan"),
        "braking_samples": len(agg["brake"]),
        "cruising_samples": len(agg["cruise"]),
        "p_moving_hidden_braking": pb,
        "p_moving_hidden_cruising": pc,
        "lift": pb / pc if pc > 0 else float("nan"),
        "config": asdict(cfg),
    }


#: The statistics `scene_bootstrap` gives intervals for, each a ratio of two per-scene sums.
BOOTSTRAPPED = ("hazard_witnessed_share", "lift", "p_moving_hidden_braking", "p_moving_hidden_cruising",
                "standing_driver_share", "hidden_per_keyframe", "annotations_per_keyframe")


def _scene_sums(s: dict, annotations: int, keyframes: int) -> list[float]:
    """One scene's numerators and denominators of `BOOTSTRAPPED` (see `scene_bootstrap`)."""
    return [len(s["witnessed"]), len(s["hazards"]), sum(s["brake"]), len(s["brake"]), sum(s["cruise"]),
            len(s["cruise"]), sum(s["standing"]), len(s["standing"]), sum(s["hidden"]), len(s["hidden"]),
            annotations, keyframes]


def scene_bootstrap(per_scene: list[dict], annotations: list[int], keyframes: list[int], draws: int = 1000,
                    level: float = 0.95, seed: int = 0) -> dict[str, list[float]]:
    """Percentile intervals of `BOOTSTRAPPED` over `draws` samples of the scenes drawn with
    replacement (the scene is the unit: its hazards and driver samples are not independent).

    `annotations`, `keyframes`: per scene. Draws with no hazard (or no braking or cruising
    sample) have no value and are left out of that statistic's quantiles. Fixed `seed`: the
    same scenes give the same intervals.
    """
    sums = np.array([_scene_sums(s, a, k) for s, a, k in zip(per_scene, annotations, keyframes, strict=True)], float)
    idx = np.random.default_rng(seed).integers(0, len(per_scene), (draws, len(per_scene)))
    t = sums[idx].sum(1)  # [draws, 12]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = t[:, 0::2] / t[:, 1::2]  # witnessed, braking, cruising, standing, hidden, annotations
        values = {"hazard_witnessed_share": ratio[:, 0], "lift": ratio[:, 1] / ratio[:, 2],
                  "p_moving_hidden_braking": ratio[:, 1], "p_moving_hidden_cruising": ratio[:, 2],
                  "standing_driver_share": ratio[:, 3], "hidden_per_keyframe": ratio[:, 4],
                  "annotations_per_keyframe": ratio[:, 5]}
    q = [(1 - level) / 2, (1 + level) / 2]
    out = {}
    for key in BOOTSTRAPPED:
        v = values[key][np.isfinite(values[key])]
        out[key] = np.quantile(v, q).tolist() if len(v) else [float("nan"), float("nan")]
    return out


def scene_table(dataroot, version: str = "v1.0-trainval", cfg: StatsConfig = StatsConfig(),
                scenes: int | None = None) -> tuple[list[dict], list[int], list[int]]:
    """Per scene of the dataset (the first `scenes`): `scene_statistics`, annotations and keyframes."""
    nusc = load_nuscenes(dataroot, version)
    recs = list(nusc.scene)[:scenes]
    per_scene = [scene_statistics(_tracks(nusc, sc), cfg) for sc in recs]
    counts: dict[str, list[int]] = {r["token"]: [0, 0] for r in recs}
    for smp in nusc.sample:
        c = counts.get(smp["scene_token"])
        if c is not None:
            c[0] += len(smp["anns"])
            c[1] += 1
    annotations = [counts[r["token"]][0] for r in recs]
    keyframes = [counts[r["token"]][1] for r in recs]
    return per_scene, annotations, keyframes


def dataset_statistics(dataroot, version: str = "v1.0-trainval", cfg: StatsConfig = StatsConfig(),
                       scenes: int | None = None, draws: int = 1000) -> dict:
    """Item-5 statistics of a synthetic (or real) nuScenes dataset; see the module docstring.

    `intervals`: 95 % scene-bootstrap intervals of `BOOTSTRAPPED` (`draws` samples; 0: none).
    """
    per_scene, annotations, keyframes = scene_table(dataroot, version, cfg, scenes)
    out = summarize(per_scene, sum(annotations), sum(keyframes), cfg)
    if draws:
        out["intervals"] = scene_bootstrap(per_scene, annotations, keyframes, draws=draws)
    return out
