"""`bivo evaluate elbo`: the paper's Table I, the train and test -ELBO (nats per trajectory) of BiVO, the
Trajectory CVAE and the Simple CVAE over seeds, their gaps with paired intervals, and a figure of samples;
each (model, seed) is trained once and kept as `OUT/checkpoints/<model>-seed<S>.ckpt` (docs/models.md)."""

from __future__ import annotations

import csv
import json
import sys
from collections.abc import Collection, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bivo.data.cache import Cache, open_cache
from bivo.data.datamodules import GeneratorDataModule
from bivo.data.paths import atomic_file, write_text_atomic
from bivo.errors import BivoError
from bivo.evaluation.intervals import format_interval, paired_interval, scene_means
from bivo.models.checkpoints import load_module, read_checkpoint
from bivo.models.ensemble import save_checkpoint, train_ensemble
from bivo.models.generator import MOTION_MAPS, VARIANTS, TrajectoryGenerator

#: Adam learning rate of Table I's trainings. The paper's 3e-4 (the LightningModules' default)
#: needs about 3x the epochs to reach the same bound; on a CPU budget 1e-3 converges in a few.
DEFAULT_LR = 1e-3
#: The motion level's map by default (`TrajectoryGenerator.motion_map`; docs/models.md).
DEFAULT_MOTION_MAP = "full"  # the paper's decoder reads M_ego; chosen by Table I on 300 scenes (docs/models.md)
#: Bumped when the generator's networks change, so that older saved checkpoints are retrained.
GENERATOR_FORMAT = 7
#: Line style of a sample in the figure, by road-user class code (vehicle, cyclist, pedestrian).
CLASS_STYLE = ("-", "--", ":")

#: Table I's models, by `bivo fit --model` name: (the generator's conditioning, the printed name).
MODELS: dict[str, tuple[str, str]] = {
    name: (VARIANTS[name], label)
    for name, label in (("generator", "BiVO"), ("traj-cvae", "Trajectory CVAE"), ("simple-cvae", "Simple CVAE"))
}
#: The class path saved checkpoints record (as LightningCLI records it), so that `bivo export` knows the class.
CLASS_PATH = f"{TrajectoryGenerator.__module__}.{TrajectoryGenerator.__qualname__}"


def _per_sample(model: TrajectoryGenerator, loader: Iterable[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Per trajectory of a loader: -ELBO, its start ("where") and class terms (nats), and the frame row."""
    parts: dict[str, list[np.ndarray]] = {"neg_elbo": [], "start": [], "class": [], "frame": []}
    model.eval()
    with torch.no_grad():
        for batch in loader:
            out = model.losses(batch)
            parts["neg_elbo"].append(out["per_sample"].double().numpy())
            parts["start"].append(out["per_sample_start"].double().numpy())
            parts["class"].append(out["per_sample_class"].double().numpy())
            parts["frame"].append(batch["frame"].numpy())
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()}


def _training_record(cache: str, seed: int, max_epochs: int, batch_size: int, lr: float,
                     lr_schedule: str = "constant", motion_map: str = DEFAULT_MOTION_MAP) -> dict:
    """What a checkpoint of this table was trained with; a saved one is reused only if it matches."""
    c = open_cache(cache)
    return {"format": GENERATOR_FORMAT, "seed": seed, "max_epochs": max_epochs, "batch_size": batch_size, "lr": lr,
            "lr_schedule": lr_schedule, "motion_map": motion_map,
            "cache_config_hash": c.attrs.get("config_hash"),
            "fused_checkpoint": c.fused.attrs.get("checkpoint_sha256") if c.fused is not None else None,
            "fusion": c.fused.attrs.get("fusion") if c.fused is not None else None}


def checkpoint_path(out: str | Path, name: str, seed: int, motion_map: str = DEFAULT_MOTION_MAP) -> Path:
    """OUT/checkpoints/<model>-seed<S>.ckpt, or generator-<motion map>-seed<S>.ckpt for BiVO's
    other motion map (the baselines read M_obs, the same under either map, or no map: untagged)."""
    tag = "" if motion_map == DEFAULT_MOTION_MAP or name != "generator" else f"-{motion_map}"
    return Path(out) / "checkpoints" / f"{name}{tag}-seed{seed}.ckpt"


def _load_saved(ckpt: Path, record: dict, conditioning: str) -> TrajectoryGenerator | None:
    if not ckpt.is_file():
        return None
    try:
        saved = read_checkpoint(ckpt, "saved checkpoint").get("hyper_parameters", {})  # data only: no code runs
    except BivoError as err:  # e.g. truncated by a killed run: trained again, and replaced
        print(f"bivo evaluate elbo: note: {err}; training it again", file=sys.stderr)
        return None
    if saved.get("_trained_with") != record or saved.get("conditioning") != conditioning:
        return None
    return load_module(TrajectoryGenerator, ckpt, "saved checkpoint")


def train_or_load(name: str, cache: str, seeds: tuple[int, ...], out: Path, max_epochs: int, batch_size: int,
                  progress: bool, lr: float = DEFAULT_LR, lr_schedule: str = "constant",
                  motion_map: str = DEFAULT_MOTION_MAP) -> tuple[list[TrajectoryGenerator], dict]:
    """The models of `name` for `seeds`: each loaded from OUT/checkpoints when it was trained with
    the same settings on the same cache (and fused map), the others trained together as one
    ensemble (`bivo.models.ensemble`) and saved there. Returns them in `seeds` order and a
    record of the training (seeds trained, wall time)."""
    cond = MODELS[name][0]
    models: dict[int, TrajectoryGenerator] = {}
    for seed in seeds:
        record = _training_record(cache, seed, max_epochs, batch_size, lr, lr_schedule, motion_map)
        if (m := _load_saved(checkpoint_path(out, name, seed, motion_map), record, cond)) is not None:
            models[seed] = m
    missing = [s for s in seeds if s not in models]
    info: dict = {"trained_seeds": missing, "loaded_seeds": [s for s in seeds if s in models], "wall_s": 0.0}
    if missing:
        trained, rec = train_ensemble(missing, cache, cond, max_epochs, batch_size, progress,
                                      log_dir=out / "runs" / checkpoint_path(out, name, 0, motion_map).stem[:-6],
                                      lr=lr, lr_schedule=lr_schedule, motion_map=motion_map)
        info.update(wall_s=rec["wall_s"], steps=rec["steps"], history=rec["history"])
        dm = GeneratorDataModule(cache, batch_size=batch_size, conditioning=cond)
        for seed, model in zip(missing, trained):
            # Record the class as LightningCLI does, so that `bivo export` knows which model it is.
            model.hparams["_class_path"] = CLASS_PATH
            model.hparams["_trained_with"] = _training_record(cache, seed, max_epochs, batch_size, lr, lr_schedule,
                                                              motion_map)
            save_checkpoint(model, checkpoint_path(out, name, seed, motion_map), max_epochs, rec["steps"],
                            dict(dm.hparams, seed=seed))
            models[seed] = model
    return [models[s] for s in seeds], info


def _train_one(name: str, cache: str, seed: int, out: Path, max_epochs: int, batch_size: int, lr: float,
               lr_schedule: str, motion_map: str, threads: int) -> dict:
    """Worker body of `pretrain`: trains (or finds) one (model, seed) with `threads` torch threads."""
    torch.set_num_threads(threads)
    _, info = train_or_load(name, cache, (seed,), out, max_epochs, batch_size, False, lr, lr_schedule, motion_map)
    return info


def pretrain(rows: list[tuple[str, str, str]], cache: str, seeds: tuple[int, ...], out: Path, max_epochs: int,
             batch_size: int, lr: float, lr_schedule: str, workers: int, progress: bool) -> dict[str, dict]:
    """Trains the missing (row, seed) checkpoints of Table I in `workers` processes, one torch
    thread each, so that `train_or_load` then loads them all. Returns per row key what was
    trained (seeds) and the summed training seconds.

    One thread per process: on two cores two single-thread trainings do more steps per second
    than one training with two threads (docs/models.md, "Training time"). A training's
    arithmetic then runs on one thread, so its numbers can differ from a `workers=1` run in
    the last digits (float reductions in another order); for a given `workers` they repeat.
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from tqdm.auto import tqdm

    jobs = []
    for key, name, mm in rows:
        for seed in seeds:
            record = _training_record(cache, seed, max_epochs, batch_size, lr, lr_schedule, mm)
            if _load_saved(checkpoint_path(out, name, seed, mm), record, MODELS[name][0]) is None:
                jobs.append((key, name, seed, mm))
    done: dict[str, dict] = {}
    if not jobs:
        return done
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(_train_one, name, cache, seed, out, max_epochs, batch_size, lr, lr_schedule, mm, 1):
                   (key, seed) for key, name, seed, mm in jobs}
        bar = tqdm(total=len(jobs), desc=f"Table I trainings ({workers} processes)", unit="model",
                   disable=not progress)
        from concurrent.futures import as_completed

        for fut in as_completed(futures):
            key, seed = futures[fut]
            info = fut.result()
            rec = done.setdefault(key, {"trained_seeds": [], "wall_s": 0.0})
            rec["trained_seeds"].append(seed)
            rec["wall_s"] += info["wall_s"]
            bar.update()
        bar.close()
    return done


def table_rows(models: tuple[str, ...], motion_maps: tuple[str, ...]) -> list[tuple[str, str, str]]:
    """(key, model, motion map) of Table I's rows: each model with the first motion map, then BiVO
    with each other one (key `generator@<map>`; the baselines' motion level reads the same input
    under either map: M_obs is all the ego sees)."""
    rows = [(m, m, motion_maps[0]) for m in models]
    if "generator" in models:
        rows += [(f"generator@{mm}", "generator", mm) for mm in motion_maps[1:]]
    return rows


def row_label(key: str, motion_maps: tuple[str, ...] = (DEFAULT_MOTION_MAP,)) -> str:
    """The printed name of a Table I row key: 'BiVO', 'BiVO (motion map full)', ..."""
    name, _, mm = key.partition("@")
    label = MODELS[name][1]
    if name == "generator" and len(motion_maps) > 1:
        label += f" (motion map {mm or motion_maps[0]})"
    return label


def _scenes_of(c: Cache, frames: np.ndarray) -> np.ndarray:
    return np.searchsorted(c.scenes["frame_start"][:], frames, side="right") - 1


def evaluate_elbo(cache: str | Path, out_dir: str | Path, seeds: tuple[int, ...] = (0, 1, 2), max_epochs: int = 5,
                  batch_size: int = 128, models: tuple[str, ...] = tuple(MODELS), progress: bool = True,
                  eval_split: str = "test", lr: float = DEFAULT_LR, lr_schedule: str = "constant",
                  motion_maps: tuple[str, ...] = (DEFAULT_MOTION_MAP,), workers: int = 1) -> dict:
    """Trains or loads each model per seed, computes Table I; returns the results dict.

    The "test" column is computed on `eval_split` (the DataModules' test split by default).
    `motion_maps`: the first is every model's; BiVO gets a row for each other one too.
    `workers` > 1 trains the missing (model, seed) pairs in that many processes (`pretrain`).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    c = open_cache(cache)
    if "generator" in models and c.fused is None:
        raise BivoError(f"{cache} has no fused/ego_ogm, which BiVO's generator needs: run bivo fuse first")
    if not motion_maps or any(mm not in MOTION_MAPS for mm in motion_maps) or len(set(motion_maps)) != len(motion_maps):
        raise BivoError(f"motion maps must be distinct, among {', '.join(MOTION_MAPS)}; got {list(motion_maps)}")
    probe = GeneratorDataModule(str(cache), conditioning="obs")
    probe.setup("fit")
    if not len(probe.split_rows[eval_split]):
        raise BivoError(f"{cache} has no occluded trajectories in its {eval_split} split (too few scenes?)")
    rows = table_rows(models, motion_maps)
    parallel = pretrain(rows, str(cache), tuple(seeds), out, max_epochs, batch_size, lr, lr_schedule, workers,
                        progress) if workers > 1 else {}
    per: dict[str, dict[str, list[float]]] = {}
    test_items: dict[str, list[np.ndarray]] = {}
    trained: dict[str, TrajectoryGenerator] = {}
    training: dict[str, dict] = {}
    test_frames = None
    for key, name, mm in rows:
        ms, training[key] = train_or_load(name, str(cache), tuple(seeds), out, max_epochs, batch_size, progress, lr,
                                          lr_schedule, mm)
        if key in parallel:  # trained by pretrain's processes just now, loaded here
            training[key]["trained_seeds"] = sorted(parallel[key]["trained_seeds"])
            training[key]["loaded_seeds"] = [sd for sd in seeds if sd not in parallel[key]["trained_seeds"]]
            training[key]["wall_s"] = parallel[key]["wall_s"]
        dm = GeneratorDataModule(str(cache), batch_size=256, conditioning=MODELS[name][0])
        dm.setup("fit")
        per[key] = {"train": [], "test": [], "test_start": [], "test_class": []}
        test_items[key] = []
        for model in ms:
            per[key]["train"].append(float(_per_sample(model, dm.loader("train"))["neg_elbo"].mean()))
            t = _per_sample(model, dm.loader(eval_split))
            per[key]["test"].append(float(t["neg_elbo"].mean()))
            per[key]["test_start"].append(float(t["start"].mean()))
            per[key]["test_class"].append(float(t["class"].mean()))
            test_items[key].append(t["neg_elbo"])
            test_frames = t["frame"]
        trained.setdefault(name, ms[0])
    table = {}
    for key, _, _ in rows:
        table[key] = {split: _mean_se(per[key][split]) for split in ("train", "test", "test_start", "test_class")}
    scene = _scenes_of(c, test_frames)
    results = {"cache": str(cache), "seeds": list(seeds), "max_epochs": max_epochs, "lr": lr,
               "gaps": paired_gaps(table, {k: np.stack(v) for k, v in test_items.items()}, scene),
               "lr_schedule": lr_schedule, "motion_maps": list(motion_maps), "batch_size": batch_size,
               "unit": "nats per trajectory", "workers": workers, "test_split": eval_split,
               "test_trajectories": int(len(scene)),
               "test_scenes": int(len(np.unique(scene))), "table": table,
               "rows": {key: {"model": name, "motion_map": mm, "label": row_label(key, motion_maps)}
                        for key, name, mm in rows},
               "training": {k: {"trained_seeds": v["trained_seeds"], "loaded_seeds": v["loaded_seeds"],
                                "wall_s": v["wall_s"]} for k, v in training.items()}}
    write_text_atomic(out / "elbo.json", json.dumps(results, indent=2))
    with atomic_file(out / "elbo.csv", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model", "train_mean", "train_se", "test_mean", "test_se", "test_start_mean", "test_start_se",
                    "test_class_mean", "test_class_se"])
        for key, row in table.items():
            w.writerow([row_label(key, motion_maps), *(f"{row[k][m]:.3f}" for k in ("train", "test", "test_start",
                                                                                     "test_class")
                                                       for m in ("mean", "se"))])
    _figure(out / "elbo.png", c, str(cache), trained, eval_split)
    results["files"] = [str(out / n) for n in ("elbo.json", "elbo.csv", "elbo.png")]
    return results


def _mean_se(v: list[float]) -> dict:
    a = np.array(v)
    return {"mean": float(a.mean()), "se": float(a.std(ddof=1) / np.sqrt(len(a))) if len(a) > 1 else 0.0,
            "per_seed": a.tolist()}


#: The gaps Table I is read for: each model against the next, in the paper's order (and BiVO
#: with another motion map against the Trajectory CVAE and against BiVO).
GAPS = (("generator", "traj-cvae"), ("traj-cvae", "simple-cvae"))


def gap_pairs(keys: Collection[str]) -> list[tuple[str, str]]:
    pairs = [(a, b) for a, b in GAPS if a in keys and b in keys]
    for k in keys:
        if k.startswith("generator@"):
            pairs += [(k, b) for b in ("traj-cvae", "generator") if b in keys]
    return pairs


def paired_gaps(table: dict, items: dict[str, np.ndarray] | None = None, scene: np.ndarray | None = None) -> dict:
    """Per pair of rows (`gap_pairs`): mean and standard error of the per-seed difference of the
    test bound (and of its start term), and, with the per-trajectory bounds `items` [S, N] and
    their scene labels `scene` [N], the 95 % interval over seeds and scenes
    (`bivo.evaluation.intervals.paired_interval`). Every model is trained with the same seeds (same
    initial weights where the shapes agree, same batches), so the difference is paired by seed,
    and by trajectory."""
    out = {}
    for a, b in gap_pairs(list(table)):
        row = {}
        for split in ("test", "test_start"):
            d = np.subtract(table[a][split]["per_seed"], table[b][split]["per_seed"])
            row[split] = {"mean": float(d.mean()),
                          "se": float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0,
                          "per_seed": d.tolist()}
        if items is not None and scene is not None:
            scenes = np.unique(scene)
            d, counts = scene_means(items[a] - items[b], scene, scenes)
            row["interval"] = paired_interval(d, counts)
        out[f"{a} - {b}"] = row
    return out


def format_table(results: dict) -> str:
    """Table I as text; "of which where" is the test bound's start term (-log p(start cell)) and
    "which" its class term (-log p(class | start cell))."""
    mms = tuple(results.get("motion_maps") or (DEFAULT_MOTION_MAP,))
    lines = [f"-ELBO ({results['unit']}; mean ± s.e. over seeds {results['seeds']}; lower is better)",
             f"{'model':<30}{'train':>16}{'test':>16}{'of which where':>16}{'which class':>16}"]
    for key, row in results["table"].items():
        cells = [f"{row[k]['mean']:>9.2f} ± {row[k]['se']:<4.2f}" for k in ("train", "test", "test_start",
                                                                            "test_class") if k in row]
        lines.append(f"{row_label(key, mms):<30}{''.join(cells)}")
    gaps = results.get("gaps") or {}
    if gaps:
        n = results.get("test_trajectories")
        lines.append(f"gaps (test; mean ± s.e. of the per-seed differences, and the 95 % interval over seeds and "
                     f"{results.get('test_scenes', '?')} scenes{f', {n} trajectories' if n else ''})")
        for pair, row in gaps.items():
            a, b = (row_label(m, mms) for m in pair.split(" - "))
            cells = [f"{row[k]['mean']:>9.2f} ± {row[k]['se']:<4.2f}" for k in ("test", "test_start")]
            ci = format_interval(row["interval"], "{:+.2f}") if "interval" in row else ""
            lines.append(f"{a + ' - ' + b:<46}{cells[0]}  {ci:<18}  where {cells[1].strip()}")
    return "\n".join(lines)


def _figure(path: Path, c: Cache, cache: str, models: dict[str, TrajectoryGenerator], split: str, n_frames: int = 3,
            n_samples: int = 60) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = c.ego_grid
    ext = [g.x_min, g.x_max, g.y_min, g.y_max]
    cell_to_frame = torch.tensor(g.cell_to_frame(), dtype=torch.float32)
    dm = GeneratorDataModule(cache, batch_size=512, conditioning="obs")
    dm.setup("fit")
    batch = next(iter(dm.loader(split)))
    # Frames with the most occluded trajectories make the clearest examples.
    frames, counts = np.unique(batch["frame"].numpy(), return_counts=True)
    picks = frames[np.argsort(-counts)[:n_frames]]
    fig, axes = plt.subplots(len(picks), len(models), figsize=(4.6 * len(models), 4.4 * len(picks)), squeeze=False)
    gen = torch.Generator().manual_seed(0)
    colors = {"generator": "tab:red", "traj-cvae": "tab:blue", "simple-cvae": "tab:olive"}
    for r, f in enumerate(picks):
        rows = np.flatnonzero(batch["frame"].numpy() == f)
        i0 = rows[0]
        obs = batch["obs"][i0].numpy()
        agents = c.frame_agents(int(f))
        for col, (name, model) in enumerate(models.items()):
            ax = axes[r][col]
            ax.imshow(batch["road"][i0, 0].numpy(), cmap="Greys", vmin=0, vmax=4, extent=ext, interpolation="nearest")
            shade = np.zeros((*obs.shape, 4))
            shade[obs == 0.5] = (0.3, 0.3, 0.4, 0.45)
            ax.imshow(shade, extent=ext, interpolation="nearest")
            cond = batch["cond"][i0:i0 + 1]
            if name == "generator":
                cond = torch.from_numpy(c.fused["ego_ogm"][int(f)][None, None].astype(np.float32))
            ctx = {"road": batch["road"][i0:i0 + 1], "cond": cond, "obs": batch["obs"][i0:i0 + 1]}
            s = model.sample(ctx, n_samples, cell_to_frame, generator=gen)
            rate = s.rate
            for t, k in zip(s.traj[0][s.accepted[0]].numpy(), s.cls[0][s.accepted[0]].tolist()):
                ax.plot(t[:, 0], t[:, 1], CLASS_STYLE[k], color=colors.get(name, "tab:red"), lw=0.7, alpha=0.5)
                ax.plot(t[0, 0], t[0, 1], ".", color=colors.get(name, "tab:red"), ms=2)
            vis = agents["visible"]
            st = agents["state"]
            ax.plot(st[vis, 0], st[vis, 1], "s", color="tab:green", ms=3, label="visible agents")
            for i in rows:
                tt = batch["traj"][i].numpy()
                ax.plot(tt[:, 0], tt[:, 1], "k-", lw=1.6)
                ax.plot(tt[0, 0], tt[0, 1], "ko", ms=3)
            ax.plot(0, 0, marker=">", color="tab:purple", ms=10)
            ax.set_xlim(g.x_min, g.x_max)
            ax.set_ylim(g.y_min, g.y_max)
            ax.set_title(f"{MODELS[name][1]} — frame {int(f)} (accepted {rate:.0%})", fontsize=9)
            ax.plot([g.x_min + 5, g.x_min + 15], [g.y_min + 4] * 2, "k-", lw=3)
            ax.text(g.x_min + 10, g.y_min + 5.5, "10 m", ha="center", fontsize=8)
    axes[0][0].plot([], [], "k-", label="hidden agents (truth)")
    axes[0][0].plot([], [], "-", color="tab:red", label="samples")
    axes[0][0].legend(loc="upper right", fontsize=7)
    fig.suptitle("Occluded trajectories: grey = occluded from the ego (purple arrow)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
