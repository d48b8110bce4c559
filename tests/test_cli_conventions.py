"""`bivo fit`'s conventions: the shipped configs train, --print_config round-trips, the default
ModelCheckpoint keeps the best and the last checkpoint and says where, no warning bivo causes,
`bivo predict` refused in one line.

The fits run in this process for a couple of batches on the session's tiny cache (with the
stand-in M_ego of conftest.py, which the generator's config needs) and small networks.
"""

from __future__ import annotations

import csv
import re
import warnings
from pathlib import Path

import pytest
import torch
import yaml
from bivo.cli import demo as demo_cmd
from bivo.cli.main import main
from bivo.cli.train import MODELS

from bivo.evaluation.elbo import DEFAULT_LR

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
#: Small networks, few rows: the test is about the command, not the model.
SMALL = {"driver-sensor": ["--model.num_classes", "6", "--model.dec_hidden", "32", "--model.enc_channels", "8",
                           "--data.batch_size", "16"],
         "generator": ["--model.hidden", "16", "--model.feat", "16", "--data.batch_size", "16"]}
#: Two batches each way (not limit_val_batches 1: jsonargparse reads "1" as 1.0, all of them).
QUICK = ["--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "2",
         "--trainer.num_sanity_val_steps", "0",
         "--trainer.log_every_n_steps", "1", "--trainer.enable_progress_bar", "false",
         "--trainer.enable_model_summary", "false"]


def _small(name: str) -> list[str]:
    return SMALL["driver-sensor" if name == "driver-sensor" else "generator"]


def _as_a_user_sees_them() -> None:
    """Python's default warning filters (deprecations hidden outside __main__), every repeat shown."""
    warnings.simplefilter("always")
    for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
        warnings.filterwarnings("ignore", category=category)


def _printed(config: Path, capsys, *extra: str) -> dict:
    """The config `bivo fit --config FILE ... --print_config` prints, as a dict."""
    with pytest.raises(SystemExit) as exit_:
        main(["fit", "--config", str(config), *extra, "--print_config"])
    assert exit_.value.code in (0, None)
    return yaml.safe_load(capsys.readouterr().out)


def _written(out: str) -> dict[str, str]:
    """The lines `bivo fit` ends with: logs, best and last checkpoint."""
    got = {}
    for key, pat in (("logs", r"^logs: (.+)$"), ("best", r"^best checkpoint \((\S+) ([-\d.e]+)\): (.+)$"),
                     ("last", r"^last checkpoint: (.+)$")):
        m = re.search(pat, out, re.M)
        assert m, f"no '{key}' line in:\n{out[-2000:]}"
        got[key] = m.groups() if key == "best" else m.group(1)
    return got


@pytest.mark.parametrize("name", list(MODELS))
def test_shipped_configs_name_the_models_class_data_and_metric(name, capsys):
    for scale in ("demo", "trainval"):
        cfg = _printed(CONFIGS / f"{name}.{scale}.yaml", capsys)
        model_cls, data_cls, data_args, monitor = MODELS[name]
        assert cfg["model"]["class_path"] == model_cls and cfg["data"]["class_path"] == data_cls
        for k, v in data_args.items():
            assert cfg["data"]["init_args"][k] == v
        assert cfg["checkpoint"]["monitor"] == monitor and cfg["checkpoint"]["save_last"] is True
        assert cfg["trainer"]["default_root_dir"] == f"runs/{name}"
    # The demo configs train as `bivo demo` does (its epochs; the generators at the demo's rate).
    demo = _printed(CONFIGS / f"{name}.demo.yaml", capsys)
    defaults = {a.dest: a.default for a in _demo_parser()._actions}
    if name == "driver-sensor":
        assert demo["trainer"]["max_epochs"] == defaults["ds_epochs"]
    else:
        assert demo["trainer"]["max_epochs"] == defaults["gen_epochs"]
        assert demo["model"]["init_args"]["lr"] == DEFAULT_LR
    assert demo["data"]["init_args"]["cache"] == "runs/demo/cache/synth.zarr"  # where `make demo` puts it


def _demo_parser():
    import argparse

    sub = argparse.ArgumentParser().add_subparsers()
    demo_cmd.add_parser(sub)
    return sub.choices["demo"]


@pytest.mark.parametrize("name", list(MODELS))
def test_each_demo_config_fits_and_keeps_the_best_and_last_checkpoint(name, stand_in_fused_path, tmp_path, capsys):
    root = tmp_path / "runs"
    with warnings.catch_warnings(record=True) as caught:
        _as_a_user_sees_them()
        rc = main(["fit", "--config", str(CONFIGS / f"{name}.demo.yaml"), "--data.cache", str(stand_in_fused_path),
                   *_small(name), *QUICK, "--trainer.default_root_dir", str(root)])
    out, err = capsys.readouterr()
    assert rc == 0, err[-3000:]
    # No warning on a plain run: bivo causes none, and the third-party ones it cannot avoid are
    # filtered by name (cli/known_warnings.py).
    assert [str(w.message)[:200] for w in caught] == []
    assert "Tip:" not in out + err
    where = _written(out)
    assert Path(where["logs"]) == root / "version_0"
    metric, score, best = where["best"]
    assert metric == MODELS[name][3]
    best, last = Path(best), Path(where["last"])
    assert best.parent == last.parent == root / "version_0" / "checkpoints" and last.name == "last.ckpt"
    assert best.is_file() and last.is_file() and best.name.startswith("best-epoch=0-step=2")
    state = torch.load(best, map_location="cpu", weights_only=False)
    (cb,) = [v for k, v in state["callbacks"].items() if k.startswith("ModelCheckpoint")]
    assert cb["monitor"] == metric and float(cb["best_model_score"]) == pytest.approx(float(score), abs=1e-4)
    metrics = root / "version_0" / "metrics.csv"
    if metrics.is_file():  # CSV logger (TensorBoard when installed): the score is the logged validation value
        logged = [float(r[metric]) for r in csv.DictReader(metrics.open()) if r.get(metric)]
        assert logged and min(logged) == pytest.approx(float(score), abs=1e-4)


def test_print_config_then_config_reruns_the_same_options(cache_path, tmp_path, capsys):
    cfg = _printed(CONFIGS / "driver-sensor.demo.yaml", capsys, "--data.cache", str(cache_path),
                   *SMALL["driver-sensor"], "--model.num_classes", "7")
    saved = tmp_path / "printed.yaml"
    saved.write_text(yaml.safe_dump(cfg))
    root = tmp_path / "rerun"  # another root dir than the printed one: logs and checkpoints follow it
    rc = main(["fit", "--config", str(saved), *QUICK, "--trainer.default_root_dir", str(root)])
    out, err = capsys.readouterr()
    assert rc == 0, err[-3000:]
    last = Path(_written(out)["last"])
    assert last.parent == root / "version_0" / "checkpoints"
    hp = torch.load(last, map_location="cpu", weights_only=False)["hyper_parameters"]
    assert hp["num_classes"] == 7 and hp["dec_hidden"] == 32
    # The run's own config.yaml (Lightning's SaveConfigCallback) reruns as well.
    again = yaml.safe_load((root / "version_0" / "config.yaml").read_text())
    assert again["model"] == cfg["model"] and again["data"] == cfg["data"] and again["checkpoint"] == cfg["checkpoint"]


def test_a_short_model_name_is_taken_out_and_the_rest_kept_in_order():
    from bivo.cli.train import _defaults, _split_model

    from bivo.errors import BivoError

    args = ["--data.cache", "c.zarr", "--model", "traj-cvae", "--model.hidden", "16", "--model.lr=-1"]
    assert _split_model(args) == ("traj-cvae", ["--data.cache", "c.zarr", "--model.hidden", "16", "--model.lr=-1"])
    assert _split_model(["--model=generator"]) == ("generator", [])
    path = ["--model", "bivo.models.generator.TrajectoryGenerator", "--data.cache", "c.zarr"]
    assert _split_model(path) == (None, path)  # a class path is LightningCLI's
    assert _split_model(["--config", "x.yaml"]) == (None, ["--config", "x.yaml"])
    with pytest.raises(BivoError, match="unknown --model 'cvae'; available: driver-sensor, generator"):
        _split_model(["--model", "cvae"])
    assert _defaults("simple-cvae") == {
        "model": {"class_path": MODELS["simple-cvae"][0]},
        "data": {"class_path": "bivo.data.datamodules.GeneratorDataModule", "init_args": {"conditioning": "none"}}}


def test_the_generator_takes_conditioning_grid_and_road_channels_from_its_data(stand_in_fused_path, tmp_path,
                                                                               monkeypatch, capsys):
    from bivo.data.datamodules import GeneratorDataModule
    from bivo.data.grid import GridSpec

    shifted = GridSpec(1.0, -30.0, 50.0, -40.0, 40.0)  # another extent of the same 80 x 80 cells
    monkeypatch.setattr(GeneratorDataModule, "ego_grid", property(lambda self: shifted))
    root = tmp_path / "runs"
    rc = main(["fit", "--model", "traj-cvae", "--data.cache", str(stand_in_fused_path), "--data.conditioning", "none",
               *SMALL["generator"], *QUICK, "--trainer.default_root_dir", str(root)])
    out, err = capsys.readouterr()
    assert rc == 0, err[-3000:]
    hp = torch.load(_written(out)["last"], map_location="cpu", weights_only=True)["hyper_parameters"]
    assert hp["conditioning"] == "none" and hp["road_channels"] == 8
    assert hp["ego_grid"] == {"resolution_m": 1.0, "x_min": -30.0, "x_max": 50.0, "y_min": -40.0, "y_max": 40.0}


def test_predict_is_refused_in_one_line(cache_path, capsys):
    rc = main(["predict", "--model", "driver-sensor", "--data.cache", str(cache_path)])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "bivo predict is not offered" in err and "bivo fuse" in err
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "predict" not in capsys.readouterr().out


# --------------------------------------------------------------------------------------------
# Feedback on long work


def test_synth_bar_reaches_100_percent_after_the_tables(tmp_path, capsys):
    from bivo.synth.dataset import SynthConfig, synthesize

    synthesize(tmp_path / "s", SynthConfig(scenes=2, seed=3), workers=2, progress=True)
    states = [s for s in capsys.readouterr().err.replace("\r", "\n").splitlines() if s.startswith("bivo synth")]
    assert states and "2/2" in states[-1] and "100%" in states[-1] and "closing the tables" in states[-1]
    assert (tmp_path / "s" / "v1.0-trainval" / "sample_annotation.json").is_file()


def test_preprocess_announces_the_devkit_load_before_it(synth_root, monkeypatch, capsys):
    from importlib.metadata import version

    from bivo.data import preprocess as P
    from bivo.data.config import PreprocessConfig

    def slow_load(*_args):
        raise KeyboardInterrupt  # as if the user gave up waiting: the line must be out already

    monkeypatch.setattr(P, "load_nuscenes", slow_load)
    with pytest.raises(KeyboardInterrupt):
        P.prepare(synth_root, "v1.0-trainval", PreprocessConfig(), announce=True)
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"loading nuScenes v1.0-trainval from {synth_root} with nuscenes-devkit "
                           f"{version('nuscenes-devkit')}")


def test_demo_refuses_a_scene_count_without_test_scenes(cache_path, tmp_path, capsys):
    from bivo.data.cache import open_cache
    from bivo.data.splits import split_scenes

    # The session's 6-scene cache really has no test scene, and the demo says so for 6 up front.
    assert len(split_scenes(open_cache(cache_path).scene_splits)["test"]) == 0
    assert demo_cmd.test_scenes(6) == 0
    rc = main(["demo", "--scenes", "6", "--out", str(tmp_path / "demo")])
    err = capsys.readouterr().err
    smallest = next(n for n in range(1, 50) if demo_cmd.test_scenes(n))
    assert rc == 2 and f"use --scenes {smallest} or more" in err and not (tmp_path / "demo").exists()
    assert demo_cmd.test_scenes(smallest - 1) == 0 and demo_cmd.test_scenes(40) > 0  # the demo's default works
    demo_cmd.check_scenes(smallest)


def test_cache_verify_shows_progress_unless_quiet(cache_path, capsys):
    assert main(["cache", "verify", str(cache_path)]) == 0
    out, err = capsys.readouterr()
    last = err.replace("\r", "\n").strip().splitlines()[-1]
    assert last.startswith("verify: 100%") and "OK: no faults" in out
    assert main(["cache", "verify", str(cache_path), "--quiet"]) == 0
    assert "verify" not in capsys.readouterr().err
