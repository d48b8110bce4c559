"""Loading the models that `bivo export` wrote: torch alone, no Lightning, no `bivo.models`.

An artifact folder holds `model.pt2` (a `torch.export` program) and `model.json` (its
description; see `bivo.models.export` for the fields). `load_artifact(dir, device)` returns
an :class:`Artifact`: call it with the input tensors, in the order of `meta["inputs"]`, all
on the artifact's device; it returns what the model's forward returns, without gradients::

    ds = load_artifact("artifacts/driver-sensor", device="cuda", kind="driver-sensor")
    ogm = ds(past, past_mask)  # [B, 20, 30]; geometry in ds.meta["driver_grid"]

The program was traced on the CPU; for another device every device constant in its graph is
rewritten (`torch.export.passes.move_to_device_pass`) before `.module()` is taken, so tensors
the graph creates itself land on that device too.

Loading is a data-only operation: `torch.export.load` would unpickle some archive entries and
evaluate strings of the program, so the archive is checked first and only what `bivo export`
writes is accepted (`bivo.plan.program_check`; docs/guarantees.md lists it).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from bivo.errors import BivoError
from bivo.plan.program_check import checked_program

ARTIFACT_FORMAT = "bivo-artifact"
SUPPORTED_VERSIONS = (1,)
#: The kinds that sample occluded trajectories (`bivo fit --model` names, as `bivo export` records them).
GENERATOR_KINDS = ("generator", "traj-cvae", "simple-cvae")
PROGRAM_FILE = "model.pt2"
META_FILE = "model.json"


@dataclass(frozen=True)
class Artifact:
    """An exported model, loaded: `meta` (model.json), `module` (the program's `.module()`), `device`."""

    path: Path
    meta: dict[str, Any] = field(repr=False)
    program: torch.export.ExportedProgram = field(repr=False)
    module: nn.Module = field(repr=False)
    device: torch.device

    @property
    def kind(self) -> str:
        return str(self.meta["kind"])

    @property
    def input_names(self) -> list[str]:
        return [i["name"] for i in self.meta["inputs"]]

    @property
    def output_names(self) -> list[str]:
        return [o["name"] for o in self.meta["outputs"]]

    def _check_inputs(self, tensors: tuple[Tensor, ...]) -> None:
        # The program checks shapes too, but with messages about `*args[0]`; these name the input.
        specs = self.meta["inputs"]
        if len(tensors) != len(specs):
            raise BivoError(f"{self.kind} artifact takes {len(specs)} inputs ({', '.join(self.input_names)}), "
                            f"got {len(tensors)}")
        lo = int(self.meta["batch"]["min"])
        batch = samples = None
        for t, s in zip(tensors, specs):
            name = s["name"]
            if not isinstance(t, Tensor):
                raise BivoError(f"{self.kind} input {name} must be a tensor, got {type(t).__name__}")
            if str(t.dtype).removeprefix("torch.") != s["dtype"]:
                raise BivoError(f"{self.kind} input {name} must be {s['dtype']}, got {t.dtype}")
            if t.device != self.device:
                raise BivoError(f"{self.kind} input {name} is on {t.device}, the artifact on {self.device}")
            want = s["shape"]
            ok = t.dim() == len(want)
            for got, w in zip(t.shape, want):
                if w == "batch":
                    batch = got if batch is None else batch
                    ok = ok and got == batch and got >= lo
                elif w == "samples":
                    samples = got if samples is None else samples
                    ok = ok and got == samples and got >= 1
                elif isinstance(w, int):
                    ok = ok and got == w
            if not ok:
                raise BivoError(f"{self.kind} input {name} must have shape {want} (batch >= {lo}, the same for all "
                                f"inputs; samples >= 1), got {list(t.shape)}")

    def __call__(self, *tensors: Tensor) -> Any:
        """Runs the model on a batch; the outputs are those of the exported forward."""
        self._check_inputs(tensors)
        with torch.no_grad():
            return self.module(*tensors)


def _read_meta(path: Path) -> dict[str, Any]:
    f = path / META_FILE
    if not f.is_file():
        raise BivoError(f"{path}: not a bivo artifact (no {META_FILE}; make one with bivo export)")
    try:
        meta = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise BivoError(f"{f}: not valid JSON ({err})") from None
    if not isinstance(meta, dict) or meta.get("format") != ARTIFACT_FORMAT:
        raise BivoError(f"{f}: not a bivo artifact description (format is not {ARTIFACT_FORMAT!r})")
    version = meta.get("artifact_version")
    if version not in SUPPORTED_VERSIONS:
        raise BivoError(f"{f}: artifact version {version!r} is not supported by this bivo (it reads "
                        f"{', '.join(map(str, SUPPORTED_VERSIONS))}); export it again with a matching bivo")
    for key in ("kind", "inputs", "outputs", "batch"):
        if key not in meta:
            raise BivoError(f"{f}: artifact description lacks {key!r}")
    return meta


def load_artifact(path: str | Path, device: str | torch.device = "cpu",
                  kind: str | tuple[str, ...] | None = None) -> Artifact:
    """Loads an artifact folder onto `device`; `kind` (e.g. "driver-sensor", or a tuple such as
    `GENERATOR_KINDS`) refuses any other model before its program is read."""
    p = Path(path)
    if not p.exists():
        raise BivoError(f"{p}: no such artifact (folder does not exist)")
    if not p.is_dir():
        raise BivoError(f"{p}: an artifact is a folder (with {PROGRAM_FILE} and {META_FILE}), this is a file")
    meta = _read_meta(p)
    kinds = (kind,) if isinstance(kind, str) else kind
    if kinds is not None and meta["kind"] not in kinds:
        want = repr(kinds[0]) if len(kinds) == 1 else "one of " + ", ".join(map(repr, kinds))
        raise BivoError(f"{p}: holds a {meta['kind']!r} model, expected {want}")
    prog = p / PROGRAM_FILE
    if not prog.is_file():
        raise BivoError(f"{p}: incomplete artifact (no {PROGRAM_FILE})")
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        # Tensors report "cuda:0", never "cuda": pin the index so the device check compares alike.
        dev = torch.device("cuda", torch.cuda.current_device())
    checked = checked_program(prog)  # before torch reads any of it: refuses what could run code
    try:
        ep = torch.export.load(checked)
    except Exception as err:  # noqa: BLE001 - a damaged or foreign .pt2 fails in many ways; all mean "unreadable"
        raise BivoError(f"{prog}: cannot load the exported program ({type(err).__name__}: "
                        f"{str(err).splitlines()[0] if str(err) else ''})") from None
    if dev.type != "cpu":
        from torch.export.passes import move_to_device_pass

        ep = move_to_device_pass(ep, dev)
    return Artifact(path=p, meta=meta, program=ep, module=ep.module(), device=dev)
