"""The whole method on a synthetic nuScenes-format dataset, stage by stage (`bivo demo`).

synthesize -> preprocess -> fit the DriverSensor -> fuse -> fit the generator and its two
baselines over seeds (Table I) -> export -> evaluate the DriverSensor and the planners
(Table II) -> render one critical frame (a frame with hidden agents when no frame is
critical) to `figures/render_frame.png`. Every stage writes under `DemoConfig.out` and is
skipped on a re-run when its output exists (`fresh` redoes everything).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bivo.errors import BivoError

#: The nuScenes version the demo synthesizes and preprocesses.
VERSION = "v1.0-trainval"


@dataclass
class DemoConfig:
    """What `bivo demo` runs; the command line's defaults are these (cli/demo.py).

    Epochs chosen by measurement for the 10-minute budget (docs/demo.md: 5 generator epochs
    and 3 DriverSensor epochs took 13.3 min from a fresh clone at load ~3).
    """

    out: str = "runs/demo"
    scenes: int = 40
    seed: int = 0
    ds_epochs: int = 2
    gen_epochs: int = 3
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    motion_map: list[str] = field(default_factory=lambda: ["full", "observed"])
    samples: int = 200
    workers: int = 2
    fresh: bool = False


def cpu_s() -> float:
    """CPU seconds (user + system) of this process and its finished children so far."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


class Stages:
    """Numbered stage lines with wall and CPU seconds; `times` keeps them for demo.json."""

    def __init__(self, total: int):
        self.n, self.total, self.t0 = 0, total, time.perf_counter()
        self.times: list[dict] = []
        self._what, self._cpu = "", 0.0

    def start(self, what: str) -> float:
        self.n += 1
        self._what, self._cpu = what, cpu_s()
        print(f"\n[{self.n}/{self.total}] {what}", flush=True)
        return time.perf_counter()

    def done(self, t: float, note: str = "") -> None:
        wall, cpu = time.perf_counter() - t, cpu_s() - self._cpu
        self.times.append({"stage": self._what, "wall_s": round(wall, 1), "cpu_s": round(cpu, 1)})
        print(f"      done in {wall:.0f} s (CPU {cpu:.0f} s){'; ' + note if note else ''} "
              f"(total {time.perf_counter() - self.t0:.0f} s)", flush=True)


def fit_driver_sensor(cache: Path, out: Path, epochs: int, seed: int) -> Path:
    """Trains the DriverSensor on `cache` and saves OUT/checkpoints/driver-sensor.ckpt (returned)."""
    import lightning as L

    from bivo.data.datamodules import DriverSensorDataModule
    from bivo.models.driver_sensor import DriverSensor

    ckpt = out / "checkpoints" / "driver-sensor.ckpt"
    L.seed_everything(seed, verbose=False)
    model = DriverSensor()
    trainer = L.Trainer(max_epochs=epochs, accelerator="cpu", devices=1, default_root_dir=str(out / "runs"),
                        logger=L.pytorch.loggers.CSVLogger(str(out / "runs"), name="driver-sensor"),
                        enable_checkpointing=False, enable_model_summary=False, num_sanity_val_steps=0)
    trainer.fit(model, datamodule=DriverSensorDataModule(str(cache), batch_size=256, seed=seed))
    model.hparams["_class_path"] = "bivo.models.driver_sensor.DriverSensor"
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    trainer.save_checkpoint(str(ckpt))
    return ckpt


def test_scenes(scenes: int, version: str = VERSION) -> int:
    """Scenes of bivo's test split (`bivo.data.splits`) in a synthetic dataset of `scenes` scenes."""
    from bivo.data.splits import split_scenes
    from bivo.synth.dataset import scene_names

    return len(split_scenes([split for _, split in scene_names(version, scenes)])["test"])


test_scenes.__test__ = False  # a helper, not a test, for pytest's collection


def check_scenes(scenes: int, version: str = VERSION) -> None:
    """BivoError, before anything runs, when `scenes` synthetic scenes leave bivo's test split empty.

    Table II is computed on the test split: the odd positions of the nuScenes val scenes among
    the synthetic dataset's scenes (which interleave the official splits, `scene_names`).
    """
    if test_scenes(scenes, version):
        return
    from nuscenes.utils.splits import create_splits_scenes

    from bivo.data.splits import VAL_SPLITS
    from bivo.synth.dataset import VERSION_SPLITS, scene_names

    most = sum(len(create_splits_scenes()[s]) for s in VERSION_SPLITS[version])
    smallest = next((n for n in range(1, most + 1) if test_scenes(n, version)), None)
    val = sum(1 for _, split in scene_names(version, scenes) if split in VAL_SPLITS)
    why = (f"its {val} nuScenes val scene goes to val (test is every second val scene)" if val == 1 else
           f"it has {val} nuScenes val scenes and too few train scenes to hold test scenes out")
    fix = f"use --scenes {smallest} or more" if smallest else f"no number of {version} scenes has one"
    raise BivoError(f"--scenes {scenes} leaves bivo's test split, which Table II is computed on, empty: {why}; "
                    f"the synthetic scenes interleave {' and '.join(VERSION_SPLITS[version])} as nuScenes lists them; "
                    f"{fix}")


@dataclass
class _Paths:
    """Where the demo's stages write, under `DemoConfig.out`."""

    out: Path

    @property
    def dataroot(self) -> Path:
        return self.out / "nuscenes"

    @property
    def cache(self) -> Path:
        return self.out / "cache" / "synth.zarr"

    @property
    def evaluate(self) -> Path:
        return self.out / "evaluate"

    @property
    def artifacts(self) -> Path:
        return self.out / "artifacts"

    @property
    def driver_sensor(self) -> Path:
        return self.out / "checkpoints" / "driver-sensor.ckpt"


def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    """Runs (or resumes) every stage; prints the tables; writes OUT/demo.json and returns its content."""
    out = Path(cfg.out)
    if cfg.fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    p = _Paths(out)
    st = Stages(9)
    t0, cpu0 = time.perf_counter(), cpu_s()
    _data_stages(cfg, p, st)
    elbo = _table_i(cfg, p, st)
    _export(cfg, p, st)
    ds, plan, seeds_summary = _evaluations(cfg, p, st)
    render_info = _render(cfg, p, st)
    return _report(p, st, elbo, ds, plan, seeds_summary, render_info, t0, cpu0)


def _data_stages(cfg: DemoConfig, p: _Paths, st: Stages) -> None:
    """Synthesize, preprocess, fit the DriverSensor, fuse M_ego into the cache."""
    from bivo.data.cache import open_cache
    from bivo.data.preprocess import preprocess
    from bivo.synth.dataset import SynthConfig, synthesize

    t = st.start(f"synthesize {cfg.scenes} scenes in the nuScenes format -> {p.dataroot}")
    if not (p.dataroot / "bivo_synth.json").exists():
        s = synthesize(p.dataroot, SynthConfig(scenes=cfg.scenes, seed=cfg.seed), overwrite=True)
        st.done(t, f"{s['samples']} samples, {s['annotations']} annotations, "
                   f"{s['hazard_scenes']} scenes with a planted hazard")
    else:
        st.done(t, "reused")

    t = st.start(f"preprocess (bivo preprocess) -> {p.cache}")
    if not (p.cache / "zarr.json").exists():
        preprocess(p.dataroot, VERSION, p.cache, workers=cfg.workers, overwrite=True)
    c = open_cache(p.cache)
    st.done(t, f"{c.n_frames} frames, {c.n_occluded} occluded trajectories, {c.n_drivers} driver samples")

    t = st.start(f"fit the DriverSensor ({cfg.ds_epochs} epochs)")
    if not p.driver_sensor.exists():
        fit_driver_sensor(p.cache, p.out, cfg.ds_epochs, cfg.seed)
    st.done(t, str(p.driver_sensor))

    t = st.start("fuse the DriverSensor outputs into M_ego (bivo fuse)")
    from bivo.models.fused_cache import fuse_cache

    fuse_cache(p.cache, p.driver_sensor, overwrite=True)
    st.done(t)


def _table_i(cfg: DemoConfig, p: _Paths, st: Stages) -> dict:
    """Table I: BiVO's generator and its two baselines over the seeds (trained or reused)."""
    from bivo.evaluation.elbo import evaluate_elbo

    t = st.start(f"fit BiVO's generator, the Trajectory CVAE and the Simple CVAE over seeds {cfg.seeds} (Table I)")
    elbo = evaluate_elbo(p.cache, p.evaluate, seeds=tuple(cfg.seeds), max_epochs=cfg.gen_epochs, progress=True,
                         motion_maps=tuple(dict.fromkeys(cfg.motion_map)), workers=cfg.workers)
    st.done(t)
    return elbo


def _export(cfg: DemoConfig, p: _Paths, st: Stages) -> None:
    """The DriverSensor, and BiVO and the Trajectory CVAE of every seed, as planner artifacts."""
    from bivo.evaluation.elbo import checkpoint_path
    from bivo.models.export import export_checkpoint

    t = st.start(f"export the DriverSensor, and BiVO and the Trajectory CVAE of seeds {cfg.seeds} (bivo export)")
    export_checkpoint(p.driver_sensor, p.artifacts / "driver-sensor", cache=p.cache, overwrite=True)
    for seed in cfg.seeds:  # one artifact set per training: Table II over the seeds
        for name in ("generator", "traj-cvae"):
            export_checkpoint(checkpoint_path(p.evaluate, name, seed), p.artifacts / f"seed{seed}" / name,
                              cache=p.cache, overwrite=True)
    st.done(t, str(p.artifacts))


def _evaluations(cfg: DemoConfig, p: _Paths, st: Stages) -> tuple[dict, dict, dict]:
    """The DriverSensor on occluded cells, then Table II in open and closed loop over the seeds."""
    from bivo.data.jsonable import jsonable
    from bivo.data.paths import write_text_atomic
    from bivo.evaluation.driver_sensor import evaluate_driver_sensor
    from bivo.evaluation.method_set import plan_methods
    from bivo.evaluation.protocol import seed_summary
    from bivo.evaluation.table2 import evaluate as evaluate_plan

    t = st.start("evaluate the DriverSensor on occluded cells (bivo evaluate driver-sensor)")
    ds = evaluate_driver_sensor(p.cache, p.evaluate)
    st.done(t)

    t = st.start(f"plan with every method in open and closed loop, {cfg.samples} samples per frame (Table II)")
    methods = plan_methods(p.cache, p.artifacts, cfg.samples, pi_e_definitions=["generator", "count"])
    plan = evaluate_plan(p.cache, methods, p.evaluate / "plan", split="test")
    seeds_summary = seed_summary(plan)
    write_text_atomic(p.evaluate / "plan" / "plan_seeds.json", json.dumps(jsonable(seeds_summary), indent=2))
    st.done(t)
    return ds, plan, seeds_summary


def _render(cfg: DemoConfig, p: _Paths, st: Stages) -> dict:
    """The README's figure: one critical frame, few layers (no lane centrelines), three plans
    (docs/rendering.md); returns its path, frame, why it was picked and the command that redraws it."""
    from bivo.evaluation.render import pick_frame
    from bivo.evaluation.render_file import render

    t = st.start("render a critical frame with every method's plan (bivo render)")
    frame, why = pick_frame(p.evaluate / "plan" / "plan_frames.csv")
    layers = ("road", "hidden", "fused", "agents", "samples", "plans", "goal")
    plans = ("Oracle", "Occlusion agnostic", "BiVO")
    arts = p.artifacts / f"seed{cfg.seeds[0]}"
    fig = render(p.cache, p.out / "figures" / "render_frame.png", frame=frame, artifacts=arts,
                 samples=cfg.samples, seed=cfg.seed, layers=layers, plans=plans)
    quoted = " ".join(f'"{x}"' if " " in x else x for x in plans)
    st.done(t, f"{fig['path']} (frame {frame}, {why})")
    return {"path": fig["path"], "frame": frame, "why": why,
            "command": f"bivo render --cache {p.cache} --frame {frame} --artifacts {arts} "
                       f"--samples {cfg.samples} --seed {cfg.seed} --layers {' '.join(layers)} "
                       f"--plans {quoted} --out {fig['path']}"}


def _report(p: _Paths, st: Stages, elbo: dict, ds: dict, plan: dict, seeds_summary: dict, render_info: dict,
            t0: float, cpu0: float) -> dict[str, Any]:
    """Prints the tables and the files made; writes OUT/demo.json (stage and total times)."""
    from bivo.data.paths import write_text_atomic
    from bivo.evaluation.driver_sensor import format_table as format_ds
    from bivo.evaluation.elbo import format_table as format_elbo
    from bivo.evaluation.protocol import format_seed_summary
    from bivo.evaluation.report import format_table as format_plan

    print("\n" + "=" * 78)
    print(format_elbo(elbo))
    print()
    print(format_ds(ds))
    print()
    print(format_plan(plan))
    print()
    print(format_seed_summary(seeds_summary))
    files = elbo["files"] + ds["files"] + [str(f) for f in sorted((p.evaluate / "plan").rglob("*")) if f.is_file()]
    files.append(render_info["path"])
    total = {"wall_s": round(time.perf_counter() - t0, 1), "cpu_s": round(cpu_s() - cpu0, 1)}
    summary = {"elbo": elbo, "driver_sensor": ds, "plan_results": str(p.evaluate / "plan"), "render": render_info,
               "timing": {"stages": st.times, "total": total}}
    write_text_atomic(p.out / "demo.json", json.dumps(summary, indent=2, default=str))
    print("\nfigures and tables:\n  " + "\n  ".join(files))
    print(f"artifacts: {p.artifacts}\ndemo finished in {total['wall_s']:.0f} s (CPU {total['cpu_s']:.0f} s); "
          f"everything is under {p.out}")
    return summary
