"""Deterministic nuScenes-style tokens: 32 lowercase hex characters, no underscores."""

from __future__ import annotations

import hashlib


def make_token(seed: int, *parts: object) -> str:
    """Token for the thing named by `parts`, stable for a seed (blake2b, 16 bytes)."""
    key = f"{seed}|" + "|".join(str(p) for p in parts)
    return hashlib.blake2b(key.encode(), digest_size=16).hexdigest()
