"""`bivo demo`: the whole method on a synthetic nuScenes-format dataset, stage by stage.

synthesize -> preprocess -> fit the DriverSensor -> fuse -> fit the generator and its two
baselines over seeds (Table I) -> export -> evaluate the DriverSensor and the planners
(Table II) -> render one critical frame (`bivo render`; a frame with hidden agents when no
frame is critical) to `figures/render_frame.png`. Every stage writes under `--out` and is
skipped on a re-run when its output exists (`--fresh` redoes everything). The defaults fit
in about ten minutes on two cores; `--scenes` and `--epochs` trade time for quality.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from bivo.errors import BivoError

from .known_warnings import quiet_known_warnings
from .synth import positive_int

#: The nuScenes version the demo synthesizes and preprocesses.
VERSION = "v1.0-trainval"


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="run the whole pipeline on a synthetic dataset",
                       description="Synthesize a nuScenes-format dataset and run every pipeline stage on it, "
                                   "printing the tables and the paths of the figures and artifacts.")
    p.add_argument("--out", default="runs/demo", help="folder for everything the demo makes (default runs/demo)")
    p.add_argument("--scenes", type=positive_int, default=40, help="synthetic scenes (default 40)")
    p.add_argument("--seed", type=int, default=0)
    # Epochs chosen by measurement for the 10-minute budget (docs/demo.md: 5 generator epochs
    # and 3 DriverSensor epochs took 13.3 min from a fresh clone at load ~3).
    p.add_argument("--ds-epochs", type=positive_int, default=2, help="DriverSensor epochs (default 2)")
    p.add_argument("--gen-epochs", type=positive_int, default=3, help="generator epochs per model and seed (3)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="generator seeds for Table I")
    p.add_argument("--motion-map", nargs="+", default=["full", "observed"], choices=["observed", "full"],
                   help="the motion level's map(s) in Table I (the first is every model's; BiVO gets a row per "
                   "further one; default: both, as issue 14 reports them)")
    p.add_argument("--samples", type=positive_int, default=200, help="generator samples per frame when planning")
    p.add_argument("--workers", type=positive_int, default=2,
                   help="processes for preprocessing and the Table I trainings (default 2: the two cores)")
    p.add_argument("--fresh", action="store_true", help="redo every stage instead of reusing finished ones")
    p.set_defaults(run=run)


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and its finished children so far."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


class _Stages:
    """Numbered stage lines with wall and CPU seconds; `times` keeps them for demo.json."""

    def __init__(self, total: int):
        self.n, self.total, self.t0 = 0, total, time.perf_counter()
        self.times: list[dict] = []
        self._what, self._cpu = "", 0.0

    def start(self, what: str) -> float:
        self.n += 1
        self._what, self._cpu = what, _cpu_s()
        print(f"\n[{self.n}/{self.total}] {what}", flush=True)
        return time.perf_counter()

    def done(self, t: float, note: str = "") -> None:
        wall, cpu = time.perf_counter() - t, _cpu_s() - self._cpu
        self.times.append({"stage": self._what, "wall_s": round(wall, 1), "cpu_s": round(cpu, 1)})
        print(f"      done in {wall:.0f} s (CPU {cpu:.0f} s){'; ' + note if note else ''} "
              f"(total {time.perf_counter() - self.t0:.0f} s)", flush=True)


def _fit_driver_sensor(cache: Path, out: Path, epochs: int, seed: int) -> Path:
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


def run(args) -> int:
    check_scenes(args.scenes)  # before anything is written
    with quiet_known_warnings():  # Lightning's, as in bivo fit (cli/known_warnings.py)
        return _run(args)


def _run(args) -> int:
    from bivo.data.cache import open_cache
    from bivo.data.paths import write_text_atomic
    from bivo.data.preprocess import preprocess
    from bivo.synth.dataset import SynthConfig, synthesize

    out = Path(args.out)
    if args.fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    dataroot, cache = out / "nuscenes", out / "cache" / "synth.zarr"
    ev = out / "evaluate"
    st = _Stages(9)
    t0, cpu0 = time.perf_counter(), _cpu_s()

    t = st.start(f"synthesize {args.scenes} scenes in the nuScenes format -> {dataroot}")
    if not (dataroot / "bivo_synth.json").exists():
        s = synthesize(dataroot, SynthConfig(scenes=args.scenes, seed=args.seed), overwrite=True)
        st.done(t, f"{s['samples']} samples, {s['annotations']} annotations, "
                   f"{s['hazard_scenes']} scenes with a planted hazard")
    else:
        st.done(t, "reused")

    t = st.start(f"preprocess (bivo preprocess) -> {cache}")
    if not (cache / "zarr.json").exists():
        preprocess(dataroot, VERSION, cache, workers=args.workers, overwrite=True)
    c = open_cache(cache)
    st.done(t, f"{c.n_frames} frames, {c.n_occluded} occluded trajectories, {c.n_drivers} driver samples")

    t = st.start(f"fit the DriverSensor ({args.ds_epochs} epochs)")
    ds_ckpt = out / "checkpoints" / "driver-sensor.ckpt"
    if not ds_ckpt.exists():
        _fit_driver_sensor(cache, out, args.ds_epochs, args.seed)
    st.done(t, str(ds_ckpt))

    t = st.start("fuse the DriverSensor outputs into M_ego (bivo fuse)")
    from bivo.models.fused_cache import fuse_cache

    fuse_cache(cache, ds_ckpt, overwrite=True)
    st.done(t)

    t = st.start(f"fit BiVO's generator, the Trajectory CVAE and the Simple CVAE over seeds {args.seeds} (Table I)")
    from bivo.evaluation.elbo import evaluate_elbo
    from bivo.evaluation.elbo import format_table as format_elbo

    elbo = evaluate_elbo(cache, ev, seeds=tuple(args.seeds), max_epochs=args.gen_epochs, progress=True,
                         motion_maps=tuple(dict.fromkeys(args.motion_map)), workers=args.workers)
    st.done(t)

    t = st.start(f"export the DriverSensor, and BiVO and the Trajectory CVAE of seeds {args.seeds} (bivo export)")
    from bivo.evaluation.elbo import checkpoint_path
    from bivo.models.export import export_checkpoint

    arts = out / "artifacts"
    s0 = args.seeds[0]
    export_checkpoint(ds_ckpt, arts / "driver-sensor", cache=cache, overwrite=True)
    for seed in args.seeds:  # one artifact set per training: Table II over the seeds
        for name in ("generator", "traj-cvae"):
            export_checkpoint(checkpoint_path(ev, name, seed), arts / f"seed{seed}" / name, cache=cache,
                              overwrite=True)
    st.done(t, str(arts))

    t = st.start("evaluate the DriverSensor on occluded cells (bivo evaluate driver-sensor)")
    from bivo.evaluation.driver_sensor import evaluate_driver_sensor
    from bivo.evaluation.driver_sensor import format_table as format_ds

    ds = evaluate_driver_sensor(cache, ev)
    st.done(t)

    t = st.start(f"plan with every method in open and closed loop, {args.samples} samples per frame (Table II)")
    from bivo.data.jsonable import jsonable
    from bivo.evaluation.method_set import plan_methods
    from bivo.evaluation.protocol import format_seed_summary, seed_summary
    from bivo.evaluation.report import format_table as format_plan
    from bivo.evaluation.table2 import evaluate as evaluate_plan

    methods = plan_methods(cache, arts, args.samples, pi_e_definitions=["generator", "count"])
    plan = evaluate_plan(cache, methods, ev / "plan", split="test")
    seeds_summary = seed_summary(plan)
    write_text_atomic(ev / "plan" / "plan_seeds.json", json.dumps(jsonable(seeds_summary), indent=2))
    st.done(t)

    t = st.start("render a critical frame with every method's plan (bivo render)")
    from bivo.evaluation.render import pick_frame

    from .render import render

    frame, why = pick_frame(ev / "plan" / "plan_frames.csv")
    # The README's figure: one frame, few layers (no lane centrelines), three plans (docs/rendering.md).
    layers = ("road", "hidden", "fused", "agents", "samples", "plans", "goal")
    plans = ("Oracle", "Occlusion agnostic", "BiVO")
    fig = render(cache, out / "figures" / "render_frame.png", frame=frame, artifacts=arts / f"seed{s0}",
                 samples=args.samples, seed=args.seed, layers=layers, plans=plans)
    quoted = " ".join(f'"{p}"' if " " in p else p for p in plans)
    render_info = {"path": fig["path"], "frame": frame, "why": why,
                   "command": f"bivo render --cache {cache} --frame {frame} --artifacts {arts / f'seed{s0}'} "
                              f"--samples {args.samples} --seed {args.seed} --layers {' '.join(layers)} "
                              f"--plans {quoted} --out {fig['path']}"}
    st.done(t, f"{fig['path']} (frame {frame}, {why})")

    print("\n" + "=" * 78)
    print(format_elbo(elbo))
    print()
    print(format_ds(ds))
    print()
    print(format_plan(plan))
    print()
    print(format_seed_summary(seeds_summary))
    files = elbo["files"] + ds["files"] + [str(p) for p in sorted((ev / "plan").rglob("*")) if p.is_file()]
    files.append(fig["path"])
    total = {"wall_s": round(time.perf_counter() - t0, 1), "cpu_s": round(_cpu_s() - cpu0, 1)}
    write_text_atomic(out / "demo.json", json.dumps(
        {"elbo": elbo, "driver_sensor": ds, "plan_results": str(ev / "plan"), "render": render_info,
         "timing": {"stages": st.times, "total": total}}, indent=2, default=str))
    print("\nfigures and tables:\n  " + "\n  ".join(files))
    print(f"artifacts: {arts}\ndemo finished in {total['wall_s']:.0f} s (CPU {total['cpu_s']:.0f} s); "
          f"everything is under {out}")
    return 0
