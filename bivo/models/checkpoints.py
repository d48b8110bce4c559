"""Reading Lightning checkpoints as data: tensors and plain types only, one-line errors.

Every checkpoint bivo reads goes through here: `read_checkpoint` (the raw dict) and
`load_module` (a LightningModule class's `load_from_checkpoint`), both with
`torch.load(weights_only=True)`, so a checkpoint cannot run code when it is read (a crafted
pickle is refused, not executed). `describe_load_error` names what is wrong with a file that
does not load (truncated, not a checkpoint, objects other than tensors), for these and for
the command line's top-level handler.
"""

from __future__ import annotations

import pickle
import re
from pathlib import Path
from typing import Any, TypeVar

import torch

from bivo.errors import BivoError

M = TypeVar("M")


def describe_load_error(err: BaseException) -> str | None:
    """Why `torch.load` could not read a file, in a few words; None when `err` is not such a failure."""
    text = str(err)
    if isinstance(err, pickle.UnpicklingError) and "Unsupported global" in text:
        found = re.search(r"Unsupported global: GLOBAL ([\w.]+)", text)
        what = f" ({found.group(1)})" if found else ""
        return (f"holds objects other than tensors and plain data{what}; refusing to unpickle them (a checkpoint must "
                "not run code when read)")
    if isinstance(err, EOFError) or (isinstance(err, RuntimeError) and "PytorchStreamReader" in text):
        detail = text.split(". ")[0].replace("PytorchStreamReader ", "")
        return "is truncated or damaged" + (f" ({detail})" if detail else " (it ends early)")
    if isinstance(err, pickle.UnpicklingError):
        return "is not a torch checkpoint (not a file torch.save writes)"
    return None


def read_checkpoint(path: str | Path, flag: str = "--checkpoint") -> dict[str, Any]:
    """The checkpoint dict at `path` (on the CPU), read with `weights_only=True`; BivoError when it is not one.

    `flag` names the option the path came from, for the message.
    """
    p = Path(path)
    if not p.is_file():
        raise BivoError(f"{flag} {p} does not exist" if not p.exists() else f"{flag} {p} is not a file")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch.load raises many kinds for a bad file; all mean "unreadable"
        why = describe_load_error(err) or f"is not a readable checkpoint ({type(err).__name__}: {err})"
        raise BivoError(f"{flag} {p} {why}") from None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise BivoError(f"{flag} {p} is not a Lightning checkpoint (no state_dict)")
    return ckpt


def load_module(cls: type[M], path: str | Path, flag: str = "--checkpoint", **kwargs: Any) -> M:
    """`cls.load_from_checkpoint(path)` on the CPU with `weights_only=True`, in eval mode; BivoError when it fails.

    A file that is no checkpoint, or the checkpoint of another model (missing or unexpected
    weights, other shapes), is one line naming `flag`, the file and the reason.
    """
    p = Path(path)
    if not p.is_file():
        raise BivoError(f"{flag} {p} does not exist" if not p.exists() else f"{flag} {p} is not a file")
    try:
        model = cls.load_from_checkpoint(str(p), map_location="cpu", weights_only=True, **kwargs)
    except Exception as err:
        why = describe_load_error(err)  # the file's own faults first, named as such
        if why is not None:
            raise BivoError(f"{flag} {p} {why}") from None
        if not isinstance(err, (AttributeError, KeyError, RuntimeError, TypeError, ValueError)):
            raise
        first = str(err).splitlines()[0] if str(err) else ""
        raise BivoError(f"{flag} {p} does not load as a {cls.__name__} ({type(err).__name__}: {first})") from None
    return model.eval()
