"""`bivo fit | validate | test`: Lightning's CLI over bivo's models and DataModules.

`bivo fit --model driver-sensor --data.cache cache/X.zarr` is LightningCLI with the short
model name (`MODELS`) standing for parser defaults: its LightningModule and, unless `--data`
names another, the DataModule that model trains on (the generators': `GeneratorDataModule`
with the model's conditioning). The generator's conditioning, ego grid and road channels
come from the instantiated DataModule, by LightningCLI's `link_arguments`
(`_BivoCLI.add_arguments_to_parser`), so model and data cannot disagree. Everything else
is LightningCLI's own: `--config cfg.yaml`
(configs/ has one per model and scale), `--print_config`, `--trainer.max_epochs 5`,
`--trainer.accelerator gpu --trainer.devices 4`, `--ckpt_path` for validate/test. Logs and
checkpoints go to `DIR/version_N/` (checkpoints in its `checkpoints/`), DIR being
`--trainer.default_root_dir` (default `runs/<model>`), with TensorBoard when installed, else
Lightning's CSV logger. A `ModelCheckpoint` (`--checkpoint.*`) keeps the best checkpoint by
the model's validation metric (`MODELS`) and `last.ckpt`; `bivo fit` ends by printing the log
folder and both checkpoints. `bivo predict` is not offered (`PREDICT_REFUSAL`).

Errors are one line and exit status 2 (`cli.main.report_error`): an option jsonargparse
rejects, an option value a constructor rejects or `_OPTION_RULES` catches (all before the
data are set up), a `--ckpt_path` that is no checkpoint.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import re
from typing import Any

from bivo.errors import BivoError

from .known_warnings import quiet_known_warnings

SUBCOMMANDS = ("fit", "validate", "test")
#: Lightning subcommands bivo refuses, with a line saying why (`PREDICT_REFUSAL`).
REFUSED = ("predict",)
#: Why `bivo predict` is not a subcommand (one line, exit status 2).
PREDICT_REFUSAL = ("bivo predict is not offered: the DriverSensor's predictions are used fused into M_ego, which "
                   "bivo fuse writes into the cache (fused/ego_ogm); the generators sample through an exported "
                   "artifact (bivo export, bivo.plan.artifacts)")

_GENERATOR = "bivo.models.generator.TrajectoryGenerator"
_GENERATOR_DATA = "bivo.data.datamodules.GeneratorDataModule"
# Short name -> (LightningModule, its DataModule, default DataModule arguments, the validation
# metric the default ModelCheckpoint keeps the lowest of). The DriverSensor's is the Brier
# score (MSE) of the occupancy it predicts, the probabilities `bivo fuse` fuses; the
# generators' the -ELBO per trajectory, Table I's quantity. The three generators are one
# class; the DataModule's conditioning (`bivo.models.generator.VARIANTS`) makes each.
MODELS: dict[str, tuple[str, str, dict, str]] = {
    "driver-sensor": ("bivo.models.driver_sensor.DriverSensor", "bivo.data.datamodules.DriverSensorDataModule", {},
                      "val/mse"),
    "generator": (_GENERATOR, _GENERATOR_DATA, {"conditioning": "fused"}, "val/neg_elbo"),
    "traj-cvae": (_GENERATOR, _GENERATOR_DATA, {"conditioning": "obs"}, "val/neg_elbo"),
    "simple-cvae": (_GENERATOR, _GENERATOR_DATA, {"conditioning": "none"}, "val/neg_elbo"),
}
#: The default ModelCheckpoint (`--checkpoint.*`): the best checkpoint is `best-epoch=E-step=S.ckpt`.
CHECKPOINT_DEFAULTS = {"save_last": True, "mode": "min", "save_top_k": 1, "filename": "best-{epoch}-{step}"}


def _split_model(args: list[str]) -> tuple[str | None, list[str]]:
    """(the short model name of `--model NAME`, or None, and the arguments LightningCLI parses).

    `--model` with a short name (`MODELS`) is bivo's option: argparse takes it out, and it
    becomes parser defaults (`_defaults`); the other arguments stay as given, in order. Any
    other `--model` value (a class path, a JSON object) is LightningCLI's, and `args` go to it
    whole.
    """
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False, exit_on_error=False)
    pre.add_argument("--model")
    known, rest = pre.parse_known_args(args)
    if known.model is None or known.model not in MODELS and "." in known.model:
        return None, args
    if known.model not in MODELS:
        raise BivoError(f"unknown --model {known.model!r}; available: {', '.join(MODELS)} (or a class path)")
    return known.model, rest


def _defaults(name: str) -> dict[str, Any]:
    """The parser defaults that `--model NAME` stands for: the model's class, its DataModule and arguments."""
    model, data, data_args, _ = MODELS[name]
    return {"model": {"class_path": model}, "data": {"class_path": data, "init_args": dict(data_args)}}


def _logger(name: str) -> dict:
    cls = ("lightning.pytorch.loggers.TensorBoardLogger"
           if importlib.util.find_spec("tensorboard") or importlib.util.find_spec("tensorboardX")
           else "lightning.pytorch.loggers.CSVLogger")
    # name "": logs in save_dir/version_N, save_dir following --trainer.default_root_dir (_BivoCLI).
    return {"class_path": cls, "init_args": {"save_dir": f"runs/{name}", "name": ""}}


def _positive(v: Any) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v) and v > 0


#: Option values checked before anything is built: (group, init_args key) -> (test, what it must be).
#: The DataModules and models check the rest of their arguments themselves, when they are made.
_OPTION_RULES = {
    ("model", "lr"): (_positive, "a positive number"),
    ("data", "batch_size"): (lambda v: isinstance(v, int) and v >= 1, "an integer >= 1"),
    ("data", "num_workers"): (lambda v: isinstance(v, int) and v >= 0, "an integer >= 0"),
}


def _check_options(cfg: Any) -> None:
    """BivoError naming the first option of `_OPTION_RULES` whose value is out of range."""
    for (group, key), (test, must) in _OPTION_RULES.items():
        node = cfg.get(group)
        init = node.get("init_args") if hasattr(node, "get") else None
        value = init.get(key) if hasattr(init, "get") else None
        if value is not None and not test(value):
            raise BivoError(f"--{group}.{key} must be {must}, got {value!r}")


def _chain(err: BaseException) -> list[BaseException]:
    out, seen = [err], {id(err)}
    while (nxt := out[-1].__cause__ or out[-1].__context__) is not None and id(nxt) not in seen:
        out.append(nxt)
        seen.add(id(nxt))
    return out


def _parse_error_line(err: BaseException) -> str:
    """One line for a jsonargparse error: the option ("Parser key" names, outermost first) and the innermost reason."""
    chain = _chain(err)
    keys: list[str] = []
    for e in chain:
        m = re.match(r'Parser key "([^"]+)"', str(e))
        if m and m.group(1) not in keys:
            keys.append(m.group(1))
    reason = next((ln.strip() for ln in str(chain[-1]).splitlines() if ln.strip()), type(chain[-1]).__name__)
    reason = re.sub(r"<class '([\w.]+)'>", r"\1", reason)
    return (f"--{'.'.join(keys)}: {reason}" if keys else reason) + " (--help lists the options)"


def _value_error_line(err: BaseException) -> str | None:
    """A constructor's refusal of an option value, from the chain jsonargparse wraps it in; None if not one."""
    from lightning.fabric.utilities.exceptions import MisconfigurationException

    chain = _chain(err)
    hit = next((e for e in chain if isinstance(e, BivoError)), None) or next(
        (e for e in reversed(chain) if isinstance(e, (ValueError, MisconfigurationException))), None)
    if hit is None:
        return None
    return next((ln.strip() for ln in str(hit).splitlines() if ln.strip()), type(hit).__name__)


def monitor_of(model_class_path: str | None) -> str | None:
    """The validation metric the default ModelCheckpoint keeps for a model class (None: not one of bivo's)."""
    return next((m[3] for m in MODELS.values() if m[0] == model_class_path), None)


def _follows_root(save_dir: Any, default: Any) -> bool:
    """Whether a logger's save_dir is one of bivo's defaults (`runs/<model>`), which follow --trainer.default_root_dir.

    A printed config (`--print_config`) holds the default save_dir of the model it was printed
    for, so a rerun with `--config` and another root dir must move it too; a save_dir the user
    chose stays.
    """
    names = {*MODELS, "model"}
    return save_dir == default or (isinstance(save_dir, str) and save_dir.startswith("runs/")
                                   and save_dir[len("runs/"):] in names)


def _cli_class():
    """bivo's LightningCLI subclass. Defined in a function so that Lightning is imported only
    when a training command runs (`bivo --help` and the other commands never load it); the
    function's length is the class body's, whose methods are short."""
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.cli import LightningCLI

    class _BivoCLI(LightningCLI):
        """LightningCLI with bivo's checks: options before anything is built, one-line errors, the root dir."""

        #: The short name `--model` gave (None: a class path or a config file names the model).
        model_name: str | None = None

        def add_arguments_to_parser(self, parser: Any) -> None:
            from bivo.models.generator import grid_dict

            parser.add_lightning_class_args(ModelCheckpoint, "checkpoint")
            parser.set_defaults({f"checkpoint.{k}": v for k, v in CHECKPOINT_DEFAULTS.items()})
            if self.model_name is not None:
                parser.set_defaults({**_defaults(self.model_name), "checkpoint.monitor": MODELS[self.model_name][3]})
            # The generator's arguments that its DataModule gives. A link whose source the DataModule
            # lacks, or whose target the model lacks (the DriverSensor's), is not applied.
            parser.link_arguments("data.conditioning", "model.init_args.conditioning", apply_on="instantiate")
            parser.link_arguments("data.ego_grid", "model.init_args.ego_grid", compute_fn=grid_dict,
                                  apply_on="instantiate")
            parser.link_arguments("data.road_channels", "model.init_args.road_channels", compute_fn=len,
                                  apply_on="instantiate")

        def parse_arguments(self, parser: Any, args: Any) -> None:
            super().parse_arguments(parser, args)
            sub = self.config.get("subcommand")
            _check_options(self.config[sub] if sub else self.config)  # before anything is built or set up

        def before_instantiate_classes(self) -> None:
            cfg = self.config[self.subcommand] if self.subcommand else self.config
            trainer = cfg.get("trainer")
            root = trainer.get("default_root_dir") if trainer is not None else None
            logger = trainer.get("logger") if trainer is not None else None
            init = logger.get("init_args") if hasattr(logger, "get") else None
            default = self.trainer_defaults.get("default_root_dir")
            # Lightning's convention: logs (and so checkpoints) under the root dir the user gives.
            if root and hasattr(init, "get") and _follows_root(init.get("save_dir"), default):
                init["save_dir"] = root
            ckpt = cfg.get("checkpoint")
            model = cfg.get("model")
            if ckpt is not None and ckpt.get("monitor") is None and hasattr(model, "get"):
                ckpt["monitor"] = monitor_of(model.get("class_path"))  # a config file naming bivo's class

        def instantiate_classes(self) -> None:
            try:
                super().instantiate_classes()
            except Exception as err:
                line = _value_error_line(err)
                if line is None:
                    raise
                raise BivoError(f"invalid option: {line}") from None

        def _parse_ckpt_path(self) -> None:  # LightningCLI reads --ckpt_path's hyperparameters here
            try:
                super()._parse_ckpt_path()
            except Exception as err:
                self._raise_checkpoint_error(err)
                raise

        def _run_subcommand(self, subcommand: str) -> None:
            try:
                super()._run_subcommand(subcommand)
            except Exception as err:
                self._raise_checkpoint_error(err)
                raise

        def after_fit(self) -> None:
            if self.trainer.is_global_zero:
                print(where_written(self.trainer), flush=True)

        def _raise_checkpoint_error(self, err: BaseException) -> None:
            from bivo.models.checkpoints import describe_load_error

            why = describe_load_error(err)
            if why is not None:
                ckpt = self.config[self.config.subcommand].get("ckpt_path") if self.config.get("subcommand") else None
                raise BivoError(f"--ckpt_path {ckpt} {why}" if ckpt else f"a checkpoint file {why}") from None

    return _BivoCLI


def where_written(trainer: Any) -> str:
    """What `bivo fit` wrote: the log folder, the best checkpoint (with its metric) and the last one."""
    if trainer.fast_dev_run:
        return "fast_dev_run: nothing written (Lightning runs it without loggers and checkpoints)"
    lines = [f"logs: {trainer.log_dir}" if trainer.loggers else "logs: none (--trainer.logger false)"]
    cb = trainer.checkpoint_callback
    if cb is None:
        lines.append("checkpoints: none (--trainer.enable_checkpointing false)")
        return "\n".join(lines)
    if cb.best_model_path:
        score = cb.best_model_score
        metric = f" ({cb.monitor} {float(score):.4f})" if cb.monitor and score is not None else ""
        lines.append(f"best checkpoint{metric}: {cb.best_model_path}")
    elif cb.monitor:
        lines.append(f"best checkpoint: none ({cb.monitor} was not logged: no validation ran)")
    if cb.last_model_path:
        lines.append(f"last checkpoint: {cb.last_model_path}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    """Runs LightningCLI; argv starts with the subcommand."""
    import lightning as L

    from .main import report_error

    sub, rest = argv[0], argv[1:]
    if sub in REFUSED:
        return report_error("bivo predict", BivoError(PREDICT_REFUSAL))
    strict = {"exit_on_error": False}  # parse errors are raised, and reported in one line below
    try:
        name, rest = _split_model(rest)
        cli = _cli_class()
        cli.model_name = name
        runs = name or "model"
        with quiet_known_warnings():
            cli(
                model_class=L.LightningModule, datamodule_class=L.LightningDataModule, subclass_mode_model=True,
                subclass_mode_data=True, args=[sub, *rest],
                trainer_defaults={"default_root_dir": f"runs/{runs}", "logger": _logger(runs)},
                save_config_kwargs={"overwrite": True}, parser_kwargs={**strict, sub: strict},
                seed_everything_default=0,  # Lightning's own default seed, without its warning on every run
            )
    except Exception as err:
        if isinstance(err, argparse.ArgumentError) or type(err).__name__ == "ArgumentError":
            err = BivoError(_parse_error_line(err))
        return report_error(f"bivo {sub}", err)
    except KeyboardInterrupt as err:
        return report_error(f"bivo {sub}", err)
    return 0
