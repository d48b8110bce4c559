"""Checks on output paths, made before any slow work starts."""

from __future__ import annotations

import os
from pathlib import Path

from bivo.errors import BivoError


def check_parent_writable(out: Path) -> None:
    """BivoError unless `out` could be created: its nearest existing ancestor is a writable folder."""
    probe = out.absolute().parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise BivoError(f"cannot create --out {out}: {probe} is not a folder")
    if not os.access(probe, os.W_OK):
        raise BivoError(f"cannot write to {probe} (permission denied)")
