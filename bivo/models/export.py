"""`bivo export`: a Lightning checkpoint as a self-contained `torch.export` artifact.

An artifact is a folder of two files, read by `bivo.plan.artifacts.load_artifact` with torch
alone (no Lightning, no `bivo.models`):

- `model.pt2`: `torch.export.save` of the inference network, traced on the CPU in eval mode,
  with a dynamic batch dimension;
- `model.json`: what a planner needs to use it (format `bivo-artifact`, `artifact_version`):
  the model `kind` and class, the bivo and torch versions, `inputs` and `outputs` (name,
  shape with the batch dimension written `"batch"`, dtype), `batch` (its lowest size), the
  cache geometry (`ego_grid`, `driver_grid`, `dt_s`, `past_steps`, `future_steps`, `driver_steps`,
  `state_fields`, `road_channels`, `category_names`; null when no cache was found), the
  `cache` it came from, the kind's own metadata (class limits and the like), the checkpoint
  (`name`, `sha256`: first 16 hex digits, `epoch`, `global_step`) and its `hyperparameters`.

The folder is written to a temporary sibling and renamed into place, so `out_dir` holds a
whole artifact or what was there before; an existing non-empty `out_dir` is replaced only
with `overwrite=True`, and only if it holds nothing but an artifact's files.

Which model a checkpoint holds is found, in this order, from:

1. `hyper_parameters["_class_path"]`, which LightningCLI (so `bivo fit`) writes;
2. the `config.yaml` LightningCLI saves in the run folder (`model.class_path`), next to
   `checkpoints/` (or next to the checkpoint file);
3. otherwise every registered class is tried with a strict state-dict load (a plain
   `Trainer.save_checkpoint` records no class); exactly one must fit.

Kinds that share a class (the generator's three, `TrajectoryGenerator`) are told apart by the
loaded model's hyperparameters (`ModelKind.hparams`: its conditioning). A checkpoint naming
one of the generator's former classes (`FORMER_CLASSES`: BiVOGenerator, TrajectoryCVAE,
SimpleCVAE, before they became one class) loads as `TrajectoryGenerator` with the
conditioning that class meant.

Only classes in the registry are ever imported: a class path from a checkpoint is looked up
there, not imported, so a checkpoint cannot make export run arbitrary code that way.

The cache geometry comes from `cache` when given, else from the cache path that the
checkpoint's DataModule hyperparameters recorded (`datamodule_hyper_parameters["cache"]`)
when it still opens, else it is left null (the JSON's `cache` says which).

Adding a model kind (the pattern)
---------------------------------
Write a `prepare` function and register it, here, next to `_prepare_driver_sensor`::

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

from __future__ import annotations

import importlib
import json
import math
import os
import shutil
import uuid
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import torch
import yaml
from torch import Tensor, nn

import bivo
from bivo.data.cache import open_cache
from bivo.data.jsonable import jsonable
from bivo.data.paths import publish_dir
from bivo.errors import BivoError
from bivo.models.checkpoints import read_checkpoint
from bivo.models.fused_cache import file_sha256

# Written into model.json; `bivo.plan.artifacts.SUPPORTED_VERSIONS` lists what the loader reads.
ARTIFACT_FORMAT = "bivo-artifact"
ARTIFACT_VERSION = 1
PROGRAM_FILE = "model.pt2"
META_FILE = "model.json"

# Cache root attributes copied into model.json (null without a cache).
GEOMETRY_KEYS = ("ego_grid", "driver_grid", "dt_s", "past_steps", "future_steps", "driver_steps", "state_fields",
                 "road_channels", "category_names")
# Keys export owns; a kind's metadata may not set them.
_RESERVED = frozenset({"format", "artifact_version", "kind", "class_path", "bivo_version", "torch_version", "inputs",
                       "outputs", "batch", "cache", "checkpoint", "hyperparameters", "datamodule_hyperparameters"})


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
    """Adds a model kind to the registry (names, and class paths with their `hparams`, are unique)."""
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


# -- reading the checkpoint -----------------------------------------------------------------
def _read_checkpoint(path: Path) -> dict[str, Any]:
    # Tensors and plain types only: a checkpoint is data, it must not run code when read.
    return read_checkpoint(path)


def _cli_config_class(path: Path) -> str | None:
    """`model.class_path` of the LightningCLI config.yaml of the checkpoint's run, if there is one."""
    run = path.parent.parent if path.parent.name == "checkpoints" else path.parent
    cfg_path = run / "config.yaml"
    if not cfg_path.is_file():
        return None
    try:
        cfg = yaml.safe_load(cfg_path.read_text())
    except yaml.YAMLError:
        return None
    model = cfg.get("model") if isinstance(cfg, dict) else None
    if isinstance(model, str):
        return model
    if isinstance(model, dict) and isinstance(model.get("class_path"), str):
        return model["class_path"]
    return None


def _load_model(path: Path, kind: ModelKind, overrides: Mapping[str, Any] | None = None) -> L.LightningModule:
    """`kind`'s class loaded from `path` (strictly, on the CPU, in eval mode); `overrides` replace
    hyperparameters of the checkpoint (a former class's conditioning and class path)."""
    cls = kind.load_class()
    model = cls.load_from_checkpoint(str(path), map_location="cpu", strict=True, weights_only=True,
                                     **(overrides or {}))
    return model.eval()


def _kind_of(model: L.LightningModule, class_path: str) -> ModelKind | None:
    """The registered kind of a loaded model of class `class_path` (by its hyperparameters)."""
    return next((k for k in KINDS.values() if k.class_path == class_path and k.matches(model)), None)


def _find_model(path: Path, ckpt: Mapping[str, Any]) -> tuple[ModelKind, L.LightningModule, str]:
    """(kind, model in eval mode on the CPU, how the class was found)."""
    hp = ckpt.get("hyper_parameters") or {}
    class_path, found = hp.get("_class_path"), "hyper_parameters._class_path"
    if not isinstance(class_path, str):
        class_path, found = _cli_config_class(path), "config.yaml"
    if class_path is not None:
        overrides: dict[str, Any] = {}
        if class_path in FORMER_CLASSES:
            current, overrides = FORMER_CLASSES[class_path]
            overrides = {"_class_path": current, **overrides}  # for Lightning's check of a recorded class
            class_path = current
        kind = next((k for k in KINDS.values() if k.class_path == class_path), None)
        if kind is None:
            raise BivoError(f"--checkpoint {path} holds a {class_path} ({found}), which bivo cannot export; "
                            f"exportable: {', '.join(dict.fromkeys(k.class_path for k in KINDS.values()))}")
        try:
            model = _load_model(path, kind, overrides)
        except (KeyError, RuntimeError, TypeError, ValueError) as err:
            raise BivoError(f"--checkpoint {path} does not load as a {class_path} ({type(err).__name__}: "
                            f"{str(err).splitlines()[0] if str(err) else ''})") from None
        return _known_kind(path, model, class_path), model, found
    # No class recorded: the class that loads the state dict strictly is the one.
    fits = []
    for class_path in dict.fromkeys(k.class_path for k in KINDS.values()):
        kind = next(k for k in KINDS.values() if k.class_path == class_path)
        try:
            fits.append((class_path, _load_model(path, kind)))
        except (KeyError, RuntimeError, TypeError, ValueError):
            continue
    if len(fits) != 1:
        what = "none" if not fits else "several (" + ", ".join(c for c, _ in fits) + ")"
        raise BivoError(f"--checkpoint {path} records no model class and {what} of the exportable kinds' "
                        f"classes ({', '.join(KINDS)}) fit its weights")
    class_path, model = fits[0]
    return _known_kind(path, model, class_path), model, "state_dict"


def _known_kind(path: Path, model: L.LightningModule, class_path: str) -> ModelKind:
    kind = _kind_of(model, class_path)
    if kind is None:
        told = {k for kd in KINDS.values() if kd.class_path == class_path for k in kd.hparams}
        raise BivoError(f"--checkpoint {path} holds a {class_path} with "
                        f"{', '.join(f'{k}={model.hparams.get(k)!r}' for k in sorted(told))}, which no exportable "
                        f"kind has")
    return kind


def _resolve_cache(cache: str | Path | None, ckpt: Mapping[str, Any]) -> tuple[dict[str, Any] | None, dict | None]:
    """(cache attrs or None, the JSON's `cache` entry)."""
    if cache is not None:
        c, source = open_cache(cache), "argument"  # an explicit cache that does not open is an error
    else:
        recorded = (ckpt.get("datamodule_hyper_parameters") or {}).get("cache")
        if not isinstance(recorded, str):
            return None, None
        try:
            c, source = open_cache(recorded), "checkpoint datamodule"
        except BivoError:
            return None, None  # moved or relative to another folder: export without geometry
    attrs = dict(c.attrs)
    missing = [k for k in GEOMETRY_KEYS if k not in attrs]
    if missing:
        raise BivoError(f"{c.location}: cache attributes lack {', '.join(missing)}")
    entry = {"location": c.location, "config_hash": attrs.get("config_hash"),
             "schema_version": attrs.get("schema_version"), "source": source}
    return attrs, entry


# -- describing the program -----------------------------------------------------------------
def _dim(d: int | torch.SymInt, names: Mapping[Any, Any]) -> int | str:
    if isinstance(d, torch.SymInt):
        expr = d.node.expr
        return str(expr.subs(names)) if expr.free_symbols else int(expr)
    return int(d)


def _describe(ep: torch.export.ExportedProgram, spec: ExportSpec) -> tuple[list[dict], list[dict]]:
    """Inputs and outputs (name, shape with "batch", dtype) from the traced program's own metadata."""
    import sympy

    sig = ep.graph_signature
    nodes = {n.name: n for n in ep.graph.nodes}
    in_vals = [nodes[name].meta["val"] for name in sig.user_inputs]
    out_node = next(n for n in ep.graph.nodes if n.op == "output")
    out_vals = [a.meta["val"] for a in out_node.args[0]][-len(sig.user_outputs):]
    if len(out_vals) != len(spec.output_names):
        raise ValueError(f"the module returns {len(out_vals)} tensors but output_names has {len(spec.output_names)}")
    names: dict[Any, Any] = {}
    for dim_name, dims in (("batch", spec.batch_dims), ("samples", spec.sample_dims or ())):
        sym = sympy.Symbol(dim_name, integer=True)
        for v, d in zip(in_vals, dims):
            if d is not None and isinstance(v.shape[d], torch.SymInt):
                names[v.shape[d].node.expr] = sym

    def entry(name: str, v: Tensor) -> dict:
        return {"name": name, "shape": [_dim(s, names) for s in v.shape], "dtype": str(v.dtype).removeprefix("torch.")}

    return ([entry(n, v) for n, v in zip(spec.input_names, in_vals)],
            [entry(n, v) for n, v in zip(spec.output_names, out_vals)])


def _with_batch(x: Tensor, dim: int | None, n: int) -> Tensor:
    """The example input `x` resized to batch `n` along `dim` (repeating rows)."""
    if dim is None:
        return x
    reps = -(-n // x.shape[dim]) if n else 1
    return torch.cat([x] * reps, dim).narrow(dim, 0, n)


def _check(ep: torch.export.ExportedProgram, spec: ExportSpec) -> None:
    """The exported program must agree with the eager module on several batch sizes."""
    exported = ep.module()
    b = next(x.shape[d] for x, d in zip(spec.example_inputs, spec.batch_dims) if d is not None)
    for n in sorted({max(spec.min_batch, 1), spec.min_batch, b + 2}):
        args = tuple(_with_batch(x, d, n) for x, d in zip(spec.example_inputs, spec.batch_dims))
        with torch.no_grad():
            want, got = spec.module(*args), exported(*args)
        want = want if isinstance(want, tuple) else (want,)
        got = got if isinstance(got, tuple) else (got,)
        for w, g in zip(want, got):
            torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-6,
                                       msg=lambda m, n=n: f"exported != eager at batch {n}: {m}")


def _export(spec: ExportSpec) -> torch.export.ExportedProgram:
    if not (len(spec.example_inputs) == len(spec.input_names) == len(spec.batch_dims)):
        raise ValueError("example_inputs, input_names and batch_dims must have one entry per input")
    batched = [x.shape[d] for x, d in zip(spec.example_inputs, spec.batch_dims) if d is not None]
    if len({id(x) for x in spec.example_inputs}) != len(spec.example_inputs):
        raise ValueError("example inputs must be distinct tensors (their dynamic dims are keyed by tensor)")
    if not batched or len(set(batched)) != 1 or batched[0] < 2:
        # torch.export specialises sizes 0 and 1, so the example batch must be >= 2 to stay symbolic.
        raise ValueError(f"example inputs need one common batch size >= 2 on their batch dims, got {batched}")
    batch = torch.export.Dim("batch", min=spec.min_batch)
    # Keyed by tensor rather than by argument position: a forward(*inputs), like InferenceMethod's, is one
    # tuple argument to torch.export, and a plain tuple of per-input specs would not match its structure.
    samples = torch.export.Dim("samples", min=1)
    dynamic = torch.export.ShapesCollection()
    for i, (x, d) in enumerate(zip(spec.example_inputs, spec.batch_dims)):
        dims = {d: batch} if d is not None else {}
        if spec.sample_dims is not None and spec.sample_dims[i] is not None:
            dims[spec.sample_dims[i]] = samples
        if dims:
            dynamic[x] = dims
    with warnings.catch_warnings():
        # nn.LSTM reassigns its `_flat_weights` list in forward; export warns that these tensor attributes
        # were "assigned during export", but they are the module's registered parameters, traced as such
        # (the check below compares the result with the eager module).
        warnings.filterwarnings("ignore", message=r"The tensor attributes .*_flat_weights")
        return torch.export.export(spec.module, spec.example_inputs, strict=False,
                                   dynamic_shapes=dynamic.dynamic_shapes(spec.module, spec.example_inputs))


# -- writing --------------------------------------------------------------------------------
def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _prepare_out(out: Path, overwrite: bool, shown: Path) -> None:
    """Refuses an out_dir that must not be replaced (`shown`: the path as the user wrote it)."""
    if out.exists() and not out.is_dir():
        raise BivoError(f"--out {shown} exists and is not a folder")
    if out.is_dir():
        present = sorted(p.name for p in out.iterdir())
        if present and not overwrite:
            raise BivoError(f"--out {shown} already exists and is not empty; pass --overwrite to replace it")
        foreign = [n for n in present if n not in (PROGRAM_FILE, META_FILE)]
        if foreign:  # --overwrite replaces an artifact, never an unrelated folder given by mistake
            raise BivoError(f"--out {shown} holds files that are not an artifact's ({', '.join(foreign[:5])}); "
                            f"refusing to replace it")


def export_checkpoint(checkpoint: str | Path, out_dir: str | Path, cache: str | Path | None = None,
                      overwrite: bool = False) -> Path:
    """Writes `out_dir/model.pt2` and `out_dir/model.json` from a Lightning checkpoint; returns `out_dir`."""
    path, out = Path(checkpoint), Path(out_dir)
    # Normalised for the sibling temp folder and the renames ("." or "x/.." have no usable name).
    where = Path(os.path.abspath(out))
    if where == where.parent:
        raise BivoError(f"--out {out} must name a folder to create, not the file system root")
    _prepare_out(where, overwrite, shown=out)  # refuse before loading and tracing anything
    ckpt = _read_checkpoint(path)
    kind, model, found = _find_model(path, ckpt)
    cache_attrs, cache_entry = _resolve_cache(cache, ckpt)
    spec = kind.prepare(model, cache_attrs)
    ep = _export(spec)
    if spec.check:
        _check(ep, spec)
    inputs, outputs = _describe(ep, spec)

    geometry = {k: (jsonable(cache_attrs[k], unknown_as_str=True) if cache_attrs is not None else None)
                for k in GEOMETRY_KEYS}
    extra = jsonable(spec.meta, unknown_as_str=True)
    for k, v in extra.items():
        if k in _RESERVED:
            raise ValueError(f"kind {kind.name!r} metadata must not set the reserved key {k!r}")
        if geometry.get(k) is not None and geometry[k] != v:
            raise BivoError(f"the model's {k} = {v!r} disagrees with the cache's {geometry[k]!r}")
    hp = {k: v for k, v in (ckpt.get("hyper_parameters") or {}).items() if k not in ("_class_path", "_instantiator")}
    meta = {
        "format": ARTIFACT_FORMAT,
        "artifact_version": ARTIFACT_VERSION,
        "kind": kind.name,
        "class_path": kind.class_path,
        "bivo_version": bivo.__version__,
        "torch_version": torch.__version__,
        "inputs": inputs,
        "outputs": outputs,
        "batch": {"dim_name": "batch", "min": spec.min_batch},
        **geometry,
        **{k: v for k, v in extra.items() if k not in geometry or geometry[k] is None},
        "cache": cache_entry,
        "checkpoint": {"name": path.name, "sha256": file_sha256(path), "epoch": ckpt.get("epoch"),
                       "global_step": ckpt.get("global_step"), "class_found_by": found},
        "hyperparameters": jsonable(hp, unknown_as_str=True),
        "datamodule_hyperparameters": jsonable(ckpt.get("datamodule_hyper_parameters"), unknown_as_str=True),
    }

    where.parent.mkdir(parents=True, exist_ok=True)
    tmp = where.with_name(f".{where.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    try:
        torch.export.save(ep, tmp / PROGRAM_FILE)
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
        for name in (PROGRAM_FILE, META_FILE):
            _fsync(tmp / name)
        publish_dir(tmp, where)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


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
