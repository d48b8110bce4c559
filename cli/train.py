"""`bivo fit | validate | test | predict`: Lightning's CLI over bivo's models and DataModules.

`bivo fit --model driver-sensor --data.cache cache/X.zarr` is LightningCLI with the short
model name resolved to its LightningModule and, unless `--data` names another, the
DataModule that model trains on. Everything else is LightningCLI's own: `--config cfg.yaml`,
`--print_config`, `--trainer.max_epochs 5`, `--trainer.accelerator gpu --trainer.devices 4`,
`--ckpt_path` for validate/test. Logs and checkpoints go to `runs/<model>/version_N/`
(TensorBoard when installed, else Lightning's CSV logger).
"""

from __future__ import annotations

import importlib.util
import sys

from bivo.errors import BivoError

SUBCOMMANDS = ("fit", "validate", "test", "predict")

# Short name -> (LightningModule, its DataModule, default DataModule arguments).
MODELS: dict[str, tuple[str, str, dict]] = {
    "driver-sensor": ("bivo.models.driver_sensor.DriverSensor", "bivo.data.datamodules.DriverSensorDataModule", {}),
    "generator": ("bivo.models.generator.BiVOGenerator", "bivo.data.datamodules.GeneratorDataModule",
                  {"conditioning": "fused"}),
    "traj-cvae": ("bivo.models.generator.TrajectoryCVAE", "bivo.data.datamodules.GeneratorDataModule",
                  {"conditioning": "obs"}),
    "simple-cvae": ("bivo.models.generator.SimpleCVAE", "bivo.data.datamodules.GeneratorDataModule",
                    {"conditioning": "none"}),
}


def _resolve(argv: list[str]) -> tuple[list[str], str]:
    """Rewrites `--model SHORT` to the class path and adds the model's DataModule."""
    out, name, has_data = [], None, False
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == "--model" and i + 1 < len(argv):
            key, value = a, argv[i + 1]
            i += 2
        elif a.startswith("--model="):
            key, value = "--model", a.split("=", 1)[1]
            i += 1
        else:
            if a == "--data" or a.startswith("--data="):
                has_data = True
            out.append(a)
            i += 1
            continue
        if value in MODELS:
            name = value
            value = MODELS[value][0]
        elif "." not in value:
            raise BivoError(f"unknown --model {value!r}; available: {', '.join(MODELS)} (or a class path)")
        out.append(f"{key}={value}")
    if name and not has_data:
        # Before any --data.X option: jsonargparse needs the class first; then the
        # DataModule arguments the model requires (the user's own, later, win).
        first = next((i for i, a in enumerate(out) if a.startswith("--data.")), len(out))
        defaults = [f"--data.{k}={v}" for k, v in MODELS[name][2].items()]
        out[first:first] = [f"--data={MODELS[name][1]}", *defaults]
    return out, name or "model"


def _logger(name: str) -> dict:
    cls = ("lightning.pytorch.loggers.TensorBoardLogger"
           if importlib.util.find_spec("tensorboard") or importlib.util.find_spec("tensorboardX")
           else "lightning.pytorch.loggers.CSVLogger")
    return {"class_path": cls, "init_args": {"save_dir": "runs", "name": name}}


def main(argv: list[str]) -> int:
    """Runs LightningCLI; argv starts with the subcommand."""
    import lightning as L
    from lightning.pytorch.cli import LightningCLI

    sub, rest = argv[0], argv[1:]
    try:
        rest, name = _resolve(rest)
        LightningCLI(
            model_class=L.LightningModule, datamodule_class=L.LightningDataModule, subclass_mode_model=True,
            subclass_mode_data=True, args=[sub, *rest],
            trainer_defaults={"default_root_dir": f"runs/{name}", "logger": _logger(name)},
            save_config_kwargs={"overwrite": True},
        )
    except BivoError as err:
        print(f"bivo {sub}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bivo {sub}: interrupted", file=sys.stderr)
        return 130
    return 0
