"""`bivo export`: a Lightning checkpoint as a self-contained `torch.export` artifact (`export_checkpoint`).

Here: finding the model kind a checkpoint holds and the cache geometry it goes with, and
writing the artifact folder (`model.pt2`, `model.json`). The exportable kinds are registered in
`bivo.models.export_kinds`, the program is traced and checked in `bivo.models.export_program`;
their public names are importable from here too. docs/models.md ("Export") describes the artifact.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import lightning as L
import torch
import yaml

import bivo
from bivo.data.cache import open_cache
from bivo.data.jsonable import jsonable
from bivo.data.paths import publish_dir
from bivo.errors import BivoError
from bivo.models.checkpoints import read_checkpoint
from bivo.models.export_kinds import FORMER_CLASSES, KINDS, ModelKind

# The registry's names, importable from here as before they had their own module.
from bivo.models.export_kinds import GENERATOR as GENERATOR
from bivo.models.export_kinds import ExportSpec as ExportSpec
from bivo.models.export_kinds import InferenceMethod as InferenceMethod
from bivo.models.export_kinds import _prepare_driver_sensor as _prepare_driver_sensor  # tests/test_export.py
from bivo.models.export_kinds import register as register
from bivo.models.export_program import check_program, describe_program, trace_program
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
    """(kind, model in eval mode on the CPU, how the class was found).

    The class is found, in this order, from:

    1. `hyper_parameters["_class_path"]`, which LightningCLI (so `bivo fit`) writes;
    2. the `config.yaml` LightningCLI saves in the run folder (`model.class_path`), next to
       `checkpoints/` (or next to the checkpoint file);
    3. otherwise every registered class is tried with a strict state-dict load (a plain
       `Trainer.save_checkpoint` records no class); exactly one must fit.

    Kinds that share a class (the generator's three, `TrajectoryGenerator`) are told apart by the
    loaded model's hyperparameters (`ModelKind.hparams`: its conditioning). A checkpoint naming
    one of the generator's former classes (`FORMER_CLASSES`: BiVOGenerator, TrajectoryCVAE,
    SimpleCVAE, before they became one class) loads as `TrajectoryGenerator` with the
    conditioning that class meant. A class path is looked up in the registry, never imported
    as such, so a checkpoint cannot make export run arbitrary code that way.
    """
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
    """(cache attrs or None, the JSON's `cache` entry): from `cache` when given, else from the
    cache path that the checkpoint's DataModule hyperparameters recorded
    (`datamodule_hyper_parameters["cache"]`) when it still opens, else none (the JSON's `cache`
    says which)."""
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
    """Writes `out_dir/model.pt2` and `out_dir/model.json` from a Lightning checkpoint; returns `out_dir`.

    The artifact is read by `bivo.plan.artifacts.load_artifact` with torch alone (no Lightning,
    no `bivo.models`):

    - `model.pt2`: `torch.export.save` of the inference network, traced on the CPU in eval mode,
      with a dynamic batch dimension;
    - `model.json`: what a planner needs to use it (format `bivo-artifact`, `artifact_version`):
      the model `kind` and class, the bivo and torch versions, `inputs` and `outputs` (name,
      shape with the batch dimension written `"batch"`, dtype), `batch` (its lowest size), the
      cache geometry (`GEOMETRY_KEYS`; null when no cache was found), the `cache` it came from,
      the kind's own metadata (class limits and the like), the checkpoint (`name`, `sha256`:
      first 16 hex digits, `epoch`, `global_step`) and its `hyperparameters`.

    The folder is written to a temporary sibling and renamed into place, so `out_dir` holds a
    whole artifact or what was there before; an existing non-empty `out_dir` is replaced only
    with `overwrite=True`, and only if it holds nothing but an artifact's files.
    """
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
    ep = trace_program(spec)
    if spec.check:
        check_program(ep, spec)
    meta = _artifact_meta(path, ckpt, kind, spec, ep, found, cache_attrs, cache_entry)
    _write_artifact(where, ep, meta)
    return out


def _artifact_meta(path: Path, ckpt: Mapping[str, Any], kind: ModelKind, spec: ExportSpec,
                   ep: torch.export.ExportedProgram, found: str, cache_attrs: Mapping[str, Any] | None,
                   cache_entry: dict | None) -> dict[str, Any]:
    """model.json's content (`export_checkpoint`); refuses a kind's metadata that sets a reserved key
    or disagrees with the cache's geometry."""
    inputs, outputs = describe_program(ep, spec)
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
    return meta


def _write_artifact(where: Path, ep: torch.export.ExportedProgram, meta: Mapping[str, Any]) -> None:
    """Writes the program and meta into a temporary sibling of `where` and renames it into place."""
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
