"""`bivo evaluate elbo`: the paper's Table I — train and test -ELBO of the three generators.

For each model (BiVO `generator`, `traj-cvae`, `simple-cvae`) and each seed, the model is
trained with Lightning on the cache's train split (or loaded from
`OUT/checkpoints/<model>-seed<S>.ckpt` when that exists), then -ELBO (nats per trajectory,
`TrajectoryGenerator.neg_elbo`, the same bound for all three) is averaged over every
occluded trajectory of the train and test splits; the test bound's start term ("where":
-log p(start cell) + log cell area) is reported beside it, since that is where the
occupancy maps enter. The table reports mean and standard
error over seeds; `elbo.json`, `elbo.csv` and `elbo.png` (sampled trajectories on test
frames: occluded area shaded, visible agents, the hidden agents' true paths, each model's
samples) go to OUT.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import lightning as L
import numpy as np
import torch

from bivo.data.cache import open_cache
from bivo.data.datamodules import GeneratorDataModule
from bivo.errors import BivoError
from bivo.models.checkpoints import load_module, read_checkpoint
from bivo.models.generator import BiVOGenerator, SimpleCVAE, TrajectoryCVAE, TrajectoryGenerator

#: Adam learning rate of Table I's trainings. The paper's 3e-4 (the LightningModules' default)
#: needs about 3x the epochs to reach the same bound; on a CPU budget 1e-3 converges in a few.
DEFAULT_LR = 1e-3
#: Bumped when the generator's networks change, so that older saved checkpoints are retrained.
GENERATOR_FORMAT = 6

MODELS: dict[str, tuple[type[TrajectoryGenerator], str, str]] = {
    "generator": (BiVOGenerator, "fused", "BiVO"),
    "traj-cvae": (TrajectoryCVAE, "obs", "Trajectory CVAE"),
    "simple-cvae": (SimpleCVAE, "none", "Simple CVAE"),
}


def _mean_neg_elbo(model: TrajectoryGenerator, loader) -> tuple[float, float]:
    """Mean -ELBO and mean start term (-log p(start cell) + log cell area) over a loader, nats."""
    total = start = 0.0
    n = 0
    model.eval()
    with torch.no_grad():
        for batch in loader:
            out = model.losses(batch)
            total += float(out["per_sample"].sum())
            start += float(out["per_sample_start"].sum())
            n += len(out["per_sample"])
    return total / max(n, 1), start / max(n, 1)


def _training_record(cache: str, seed: int, max_epochs: int, batch_size: int, lr: float,
                     lr_schedule: str = "constant", motion_map: str = "observed") -> dict:
    """What a checkpoint of this table was trained with; a saved one is reused only if it matches."""
    c = open_cache(cache)
    return {"format": GENERATOR_FORMAT, "seed": seed, "max_epochs": max_epochs, "batch_size": batch_size, "lr": lr,
            "lr_schedule": lr_schedule, "motion_map": motion_map,
            "cache_config_hash": c.attrs.get("config_hash"),
            "fused_checkpoint": c.fused.attrs.get("checkpoint_sha256") if c.fused is not None else None,
            "fusion": c.fused.attrs.get("fusion") if c.fused is not None else None}


def train_or_load(name: str, cache: str, seed: int, out: Path, max_epochs: int, batch_size: int,
                  progress: bool, lr: float = DEFAULT_LR, lr_schedule: str = "constant",
                  motion_map: str = "observed") -> TrajectoryGenerator:
    """The model of `name` for `seed`: loaded from OUT/checkpoints when it was trained with the
    same settings on the same cache (and fused map), else trained and saved there."""
    cls, cond, _ = MODELS[name]
    ckpt = out / "checkpoints" / f"{name}-seed{seed}.ckpt"
    record = _training_record(cache, seed, max_epochs, batch_size, lr, lr_schedule, motion_map)
    if ckpt.is_file():
        try:
            saved = read_checkpoint(ckpt, "saved checkpoint").get("hyper_parameters", {})  # data only: no code runs
        except BivoError as err:  # e.g. truncated by a killed run: trained again, and replaced
            print(f"bivo evaluate elbo: note: {err}; training it again", file=sys.stderr)
            saved = {}
        if saved.get("_trained_with") == record:
            return load_module(cls, ckpt, "saved checkpoint")
    L.seed_everything(seed, workers=True, verbose=False)
    model = cls(lr=lr, lr_schedule=lr_schedule, motion_map=motion_map)
    dm = GeneratorDataModule(cache, batch_size=batch_size, conditioning=cond, seed=seed)
    trainer = L.Trainer(max_epochs=max_epochs, accelerator="cpu", devices=1, logger=L.pytorch.loggers.CSVLogger(
        str(out / "runs"), name=f"{name}-seed{seed}"), enable_checkpointing=False, enable_progress_bar=progress,
        enable_model_summary=False, deterministic=True, num_sanity_val_steps=0, limit_val_batches=0)
    trainer.fit(model, datamodule=dm)
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    # Record the class as LightningCLI does, so that `bivo export` knows which model it is.
    model.hparams["_class_path"] = f"{cls.__module__}.{cls.__qualname__}"
    model.hparams["_trained_with"] = record
    trainer.save_checkpoint(str(ckpt))
    return model


def evaluate_elbo(cache: str | Path, out_dir: str | Path, seeds: tuple[int, ...] = (0, 1, 2), max_epochs: int = 5,
                  batch_size: int = 128, models: tuple[str, ...] = tuple(MODELS), progress: bool = True,
                  eval_split: str = "test", lr: float = DEFAULT_LR, lr_schedule: str = "constant",
                  motion_map: str = "observed") -> dict:
    """Trains or loads each model per seed, computes Table I; returns the results dict.

    The "test" column is computed on `eval_split` (the DataModules' test split by default).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    c = open_cache(cache)
    if "generator" in models and c.fused is None:
        raise BivoError(f"{cache} has no fused/ego_ogm, which BiVO's generator needs: run bivo fuse first")
    probe = GeneratorDataModule(str(cache), conditioning="obs")
    probe.setup("fit")
    if not len(probe.split_rows[eval_split]):
        raise BivoError(f"{cache} has no occluded trajectories in its {eval_split} split (too few scenes?)")
    per: dict[str, dict[str, list[float]]] = {m: {"train": [], "test": [], "test_start": []} for m in models}
    trained: dict[str, TrajectoryGenerator] = {}
    for name in models:
        for seed in seeds:
            model = train_or_load(name, str(cache), seed, out, max_epochs, batch_size, progress, lr, lr_schedule,
                                  motion_map)
            dm = GeneratorDataModule(str(cache), batch_size=256, conditioning=MODELS[name][1], seed=seed)
            dm.setup("fit")
            per[name]["train"].append(_mean_neg_elbo(model, dm.loader("train"))[0])
            test, test_start = _mean_neg_elbo(model, dm.loader(eval_split))
            per[name]["test"].append(test)
            per[name]["test_start"].append(test_start)
            trained.setdefault(name, model)
    table = {}
    for name in models:
        row = {}
        for split in ("train", "test", "test_start"):
            v = np.array(per[name][split])
            row[split] = {"mean": float(v.mean()), "se": float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0,
                          "per_seed": v.tolist()}
        table[name] = row
    results = {"cache": str(cache), "seeds": list(seeds), "max_epochs": max_epochs, "lr": lr,
               "gaps": paired_gaps(table),
               "lr_schedule": lr_schedule, "motion_map": motion_map, "batch_size": batch_size,
               "unit": "nats per trajectory",
               "test_split": eval_split, "table": table}
    (out / "elbo.json").write_text(json.dumps(results, indent=2))
    with open(out / "elbo.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model", "train_mean", "train_se", "test_mean", "test_se", "test_start_mean", "test_start_se"])
        for name, row in table.items():
            w.writerow([MODELS[name][2], *(f"{row[k][m]:.3f}" for k in ("train", "test", "test_start")
                                           for m in ("mean", "se"))])
    _figure(out / "elbo.png", c, str(cache), trained, eval_split)
    results["files"] = [str(out / n) for n in ("elbo.json", "elbo.csv", "elbo.png")]
    return results


#: The gaps Table I is read for: each model against the next, in the paper's order.
GAPS = (("generator", "traj-cvae"), ("traj-cvae", "simple-cvae"))


def paired_gaps(table: dict) -> dict:
    """Per pair of `GAPS` present in `table`: mean and standard error of the per-seed difference
    of the test bound (and of its start term). Every model is trained with the same seeds (same
    initial weights where the shapes agree, same batches), so the difference is paired by seed."""
    out = {}
    for a, b in GAPS:
        if a not in table or b not in table:
            continue
        row = {}
        for split in ("test", "test_start"):
            d = np.subtract(table[a][split]["per_seed"], table[b][split]["per_seed"])
            row[split] = {"mean": float(d.mean()),
                          "se": float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0,
                          "per_seed": d.tolist()}
        out[f"{a} - {b}"] = row
    return out


def format_table(results: dict) -> str:
    """Table I as text; "of which where" is the test bound's start term (-log p(start cell))."""
    lines = [f"-ELBO ({results['unit']}; mean ± s.e. over seeds {results['seeds']}; lower is better)",
             f"{'model':<18}{'train':>18}{'test':>18}{'of which where':>18}"]
    for name, row in results["table"].items():
        cells = [f"{row[k]['mean']:>10.2f} ± {row[k]['se']:<5.2f}" for k in ("train", "test", "test_start") if k in row]
        lines.append(f"{MODELS[name][2]:<18}{''.join(cells)}")
    gaps = results.get("gaps") or {}
    if gaps:
        lines.append("gaps (test; mean ± s.e. of the per-seed differences: the seeds are shared)")
        for pair, row in gaps.items():
            a, b = (MODELS[m][2] for m in pair.split(" - "))
            cells = [f"{row[k]['mean']:>10.2f} ± {row[k]['se']:<5.2f}" for k in ("test", "test_start")]
            lines.append(f"{a + ' - ' + b:<36}{cells[0]}{cells[1]}")
    return "\n".join(lines)


def _figure(path: Path, c, cache: str, models: dict[str, TrajectoryGenerator], split: str, n_frames: int = 3,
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
            traj, ok, _, rate = model.sample(ctx, n_samples, cell_to_frame, generator=gen)
            for t in traj[0][ok[0]].numpy():
                ax.plot(t[:, 0], t[:, 1], "-", color=colors.get(name, "tab:red"), lw=0.7, alpha=0.5)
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
            ax.set_title(f"{MODELS[name][2]} — frame {int(f)} (accepted {rate:.0%})", fontsize=9)
            ax.plot([g.x_min + 5, g.x_min + 15], [g.y_min + 4] * 2, "k-", lw=3)
            ax.text(g.x_min + 10, g.y_min + 5.5, "10 m", ha="center", fontsize=8)
    axes[0][0].plot([], [], "k-", label="hidden agents (truth)")
    axes[0][0].plot([], [], "-", color="tab:red", label="samples")
    axes[0][0].legend(loc="upper right", fontsize=7)
    fig.suptitle("Occluded trajectories: grey = occluded from the ego (purple arrow)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
