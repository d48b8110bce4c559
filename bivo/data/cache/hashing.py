"""Canonical JSON and the hashes of a build: the config's (stored in the cache) and the staged scenes'."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any

import bivo
from bivo.data.jsonable import jsonable

from .schema import SCHEMA_VERSION


def canonical_json(obj: Any) -> str:
    """Canonical JSON: sorted keys, no spaces, ASCII, no NaN (the input of `config_hash`)."""
    return json.dumps(
        jsonable(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )


def config_hash(config: Mapping) -> str:
    """First 16 hex characters of the SHA-256 of the canonical JSON of `config`."""
    return hashlib.sha256(canonical_json(config).encode()).hexdigest()[:16]


def stage_hash(config: Mapping, attrs: Mapping) -> str:
    """Identity of staged scenes: anything that could change what `process_fn` returns."""
    ident = {
        "schema_version": SCHEMA_VERSION,
        "bivo_version": bivo.__version__,
        "config": config,
        "attrs": attrs,
    }
    return hashlib.sha256(canonical_json(ident).encode()).hexdigest()[:16]

