"""Deterministic nuScenes-style tokens: 32 lowercase hex characters, no underscores."""

from __future__ import annotations

import hashlib


def make_token(seed: int, *parts: object) -> str:
    """Token for the thing named by `parts`, stable for a seed (blake2b, 16 bytes)."""
    key = f"{seed}|" + "|".join(str(p) for p in parts)
    return hashlib.blake2b(key.encode(), digest_size=16).hexdigest()


def token_hasher(seed: int, *prefix: object):
    """A blake2b state that has hashed the key of `make_token(seed, *prefix, ...)` up to the last part:
    `h.copy()`, then `update(str(last).encode())` and `hexdigest()` give `make_token(seed, *prefix, last)`."""
    return hashlib.blake2b((f"{seed}|" + "|".join(str(p) for p in prefix) + "|").encode(), digest_size=16)
