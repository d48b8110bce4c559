"""The model kinds `bivo export` can export, registered in `KINDS` (`register`).

A `ModelKind` names a LightningModule class (and the hyperparameters that tell kinds of one
class apart) and its `prepare`, which returns an `ExportSpec`: the module to trace and how to
describe it. Registered here: the DriverSensor and the generator's three (`GENERATOR`; a
checkpoint of one of its `FORMER_CLASSES` loads as it). Only classes in the registry are ever
imported (`ModelKind.load_class`): a class path from a checkpoint is looked up here, not imported.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import lightning as L
import torch
from torch import Tensor, nn

from bivo.errors import BivoError


@dataclass(frozen=True)
class ExportSpec:
    """What a kind's `prepare` returns: the module to trace and how to describe it."""

    module: nn.Module
    example_inputs: tuple[Tensor, ...]
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    batch_dims: tuple[int | None, ...]  # per input: the batch dimension, or None for a fixed-size input
    meta: dict[str, Any] = field(default_factory=dict)
    min_batch: int = 1  # lowest batch size the artifact accepts (0 where an empty batch is meaningful)
    # per input: a second dynamic dimension, "samples" (e.g. samples per frame), or None; None: no such dim
    sample_dims: tuple[int | None, ...] | None = None
    check: bool = True  # compare the artifact with the eager module after export


@dataclass(frozen=True)
class ModelKind:
    """A registry entry: short name (as in `bivo fit --model`), LightningModule class path, prepare,
    and the hyperparameter values that tell it from other kinds of the same class (none: the only one)."""

    name: str
    class_path: str
    prepare: Callable[[L.LightningModule, Mapping[str, Any] | None], ExportSpec]
    hparams: Mapping[str, Any] = field(default_factory=dict)

    def matches(self, model: L.LightningModule) -> bool:
        return all(model.hparams.get(k) == v for k, v in self.hparams.items())

    def load_class(self) -> type[L.LightningModule]:
        module, _, name = self.class_path.rpartition(".")
        return getattr(importlib.import_module(module), name)


class InferenceMethod(nn.Module):
    """A LightningModule's inference method as a module's forward, e.g. `InferenceMethod(model, "predict_ogm")`.

    Exporting the method the training code itself uses for inference keeps the artifact equal to
    it when the method picks among modes from the hyperparameters (Python branches are frozen at
    trace time, so the checkpoint's own choice is what gets exported).
    """

    def __init__(self, model: nn.Module, method: str) -> None:
        super().__init__()
        self.model = model
        self.method = method

    def forward(self, *inputs: Tensor) -> Any:
        return getattr(self.model, self.method)(*inputs)


KINDS: dict[str, ModelKind] = {}


def register(kind: ModelKind) -> None:
    """Adds a model kind to the registry (names, and class paths with their `hparams`, are unique).

    Adding a model kind (the pattern): write a `prepare` function and register it, in this
    module, next to `_prepare_driver_sensor`::

        def _prepare_generator(model: L.LightningModule, cache: Mapping[str, Any] | None) -> ExportSpec:
            # The module to trace: a network whose forward is inference, or a LightningModule's
            # inference method wrapped as InferenceMethod(model, "sample"); tensors in, tensors out.
            net = InferenceMethod(model, "sample")
            if cache is not None and cache["future_steps"] != model.hparams.future_steps:
                raise BivoError("...")  # check the model against the cache geometry it will be used with
            b = 3  # example batch: not 0 or 1, which torch.export would specialise
            return ExportSpec(
                module=net,
                example_inputs=(torch.zeros(b, ...), ...),
                input_names=("obs_ogm", ...), output_names=("trajectories", ...),
                batch_dims=(0, ...),  # per input: which dimension is the batch (None: fixed size)
                meta={"num_samples": ..., "class_limits": {...}},  # merged into model.json
            )

        register(ModelKind("generator", GENERATOR, _prepare_generator, {"conditioning": "fused"}))  # (as below)

    One entry per LightningModule class, or per value of the hyperparameters that tell kinds of one
    class apart (the name is the `bivo fit --model` short name); several kinds may share a
    `prepare`. `prepare` gets the LightningModule in eval mode on the CPU and the cache
    attributes (or None). The module's forward must take only tensors and return a
    tensor or a tuple of them. It is traced once: Python branches on hyperparameters are frozen
    (the checkpoint's choice is what is exported), branches on tensor values fail to export (use
    `torch.where`, argmax and indexing, which trace fine), and the module runs as in eval mode
    (an exported program cannot be switched to training). Export checks the artifact against the eager module
    on several batch sizes; set `check=False` for a module that samples internally (pass the
    noise as an input instead where possible, which keeps it checkable and reproducible).
    """
    if kind.name in KINDS or any(k.class_path == kind.class_path and (not k.hparams or not kind.hparams
                                                                      or k.hparams == kind.hparams)
                                 for k in KINDS.values()):
        raise ValueError(f"model kind {kind.name!r} ({kind.class_path}) is already registered")
    KINDS[kind.name] = kind


GENERATOR = "bivo.models.generator.TrajectoryGenerator"
#: The generator's classes before they became one (`TrajectoryGenerator`, configured by its
#: conditioning): a checkpoint or run config naming one loads as it, with that conditioning
#: (their `bivo fit` checkpoints do not record it).
FORMER_CLASSES: dict[str, tuple[str, dict[str, Any]]] = {
    "bivo.models.generator.BiVOGenerator": (GENERATOR, {"conditioning": "fused"}),
    "bivo.models.generator.TrajectoryCVAE": (GENERATOR, {"conditioning": "obs"}),
    "bivo.models.generator.SimpleCVAE": (GENERATOR, {"conditioning": "none"}),
}


# -- the kinds ------------------------------------------------------------------------------
def _prepare_driver_sensor(model: L.LightningModule, cache: Mapping[str, Any] | None) -> ExportSpec:
    """DriverSensor.predict_ogm: past [B, Tp, 7] float32, past_mask [B, Tp] bool -> ogm [B, 20, 30]."""
    net = model.net
    tp, f = int(model.hparams.past_steps), int(net.state_scale.numel())
    if cache is not None:
        steps = int(cache["driver_steps"])  # rows of drivers/past
        if steps != tp:
            raise BivoError(f"the checkpoint's DriverSensor reads {tp} input steps, the cache's drivers/past "
                            f"has {steps}")
        if list(cache["driver_grid"]["shape"]) != list(net.grid_shape):
            raise BivoError(f"the checkpoint's DriverSensor predicts a {list(net.grid_shape)} grid, the cache's "
                            f"driver_grid is {cache['driver_grid']['shape']}")
        if len(cache["state_fields"]) != f:
            raise BivoError(f"the checkpoint's DriverSensor reads {f} state fields, the cache has "
                            f"{len(cache['state_fields'])}")
    g = torch.Generator().manual_seed(0)
    b = 3
    past = torch.randn(b, tp, f, generator=g)
    mask = torch.rand(b, tp, generator=g) < 0.8
    inference = str(model.hparams.get("inference", "mixture"))
    meaning = {"mixture": "the prior's expected grid, sum_k p(k | past) P(occupied | k)",
               "argmax": "P(occupied) decoded from the prior's most likely latent class"}.get(inference, inference)
    return ExportSpec(
        # predict_ogm, not net.forward: it is what `bivo fuse` calls, with the checkpoint's inference mode.
        module=InferenceMethod(model, "predict_ogm"), example_inputs=(past, mask),
        input_names=("past", "past_mask"), output_names=("ogm",),
        batch_dims=(0, 0), min_batch=0,  # a frame may have no visible drivers
        meta={"driver_steps": tp, "num_classes": int(net.num_classes), "inference": inference,
              "output_grid": "driver_grid", "output_meaning": f"per driver-grid cell: {meaning}"},
    )


register(ModelKind("driver-sensor", "bivo.models.driver_sensor.DriverSensor", _prepare_driver_sensor))


def _prepare_generator(model: L.LightningModule, cache: Mapping[str, Any] | None) -> ExportSpec:
    """GeneratorSampler: road [B, C, H, W], cond [B, 1, H, W], u [B, N, 4] -> traj [B, N, 11, 2],
    log_prob [B, N], cls [B, N] (road-user class codes, `classes` in model.json)."""
    from bivo.data.trajectories import CLASS_LIMITS, ROAD_USER_CLASSES
    from bivo.models.generator import TRAJ_STEPS, UNIFORMS, grid_dict

    c = int(model.hparams.road_channels)
    grid = model.net.grid
    h, w = grid.shape
    if cache is not None:
        if len(cache["road_channels"]) != c:
            raise BivoError(f"the checkpoint's generator reads {c} road channels, the cache has "
                            f"{len(cache['road_channels'])}")
        if int(cache["future_steps"]) + 1 != TRAJ_STEPS:
            raise BivoError(f"the checkpoint's generator makes {TRAJ_STEPS} states, the cache has "
                            f"{cache['future_steps']} future steps + 1")
        cg = cache["ego_grid"]
        mine = grid_dict(grid)
        if any(k in cg and not math.isclose(float(cg[k]), v) for k, v in mine.items()):
            raise BivoError(f"the checkpoint's generator uses the ego grid {mine}, the cache another one")
    g = torch.Generator().manual_seed(0)
    b = 3
    road = (torch.rand(b, c, h, w, generator=g) < 0.3).float()
    cond = torch.rand(b, 1, h, w, generator=g)
    u = torch.rand(b, 5, UNIFORMS, generator=g)
    cond_name = {"fused": "fused/ego_ogm (M_ego)", "obs": "obs_ogm as {0, 1, 0.5} (M_obs)",
                 "none": "unused (zeros)"}[model.hparams.conditioning]
    return ExportSpec(
        module=model.sampler(), example_inputs=(road, cond, u), input_names=("road", "cond", "u"),
        output_names=("traj", "log_prob", "cls"), batch_dims=(0, 0, 0), sample_dims=(None, None, 1),
        meta={"conditioning": model.hparams.conditioning, "cond_input": cond_name, "traj_steps": TRAJ_STEPS,
              "codes": int(model.hparams.codes),
              "units": "metres, ego frame at t; log_prob natural log of p(class, start cell) p(code | start, "
                       "class); cls the road-user class, an index into classes",
              "u": "uniforms in [0, 1): (class, start cell) (inverse CDF), x and y offset in the cell, code",
              "classes": list(ROAD_USER_CLASSES),
              "class_limits": {c: CLASS_LIMITS[c].to_dict() for c in ROAD_USER_CLASSES},
              "sampling": "bivo.data.trajectories.sample: u ~ U[0, 1), keep samples that start in an occluded "
                          "cell and stay within their class's class_limits"},
    )


# The names and conditionings of `bivo.models.generator.VARIANTS` (not imported here: export
# imports a model's module only when a checkpoint needs it).
register(ModelKind("generator", GENERATOR, _prepare_generator, {"conditioning": "fused"}))
register(ModelKind("traj-cvae", GENERATOR, _prepare_generator, {"conditioning": "obs"}))
register(ModelKind("simple-cvae", GENERATOR, _prepare_generator, {"conditioning": "none"}))
