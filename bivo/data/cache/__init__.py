"""The bivo cache: a Zarr v3 store of scenes, frames, agents and DriverSensor samples.

`build_cache` writes one (parallel, resumable, atomic), `open_cache` reads one, and
`verify_cache` reads every chunk back and checks it. The schema (schema version
`SCHEMA_VERSION`) is declared once in `bivo.data.cache.schema`; docs/cache-format.md is
the public description.
"""

from .build import build_cache, config_hash
from .reader import Cache, open_cache
from .schema import SCHEMA_VERSION
from .verify import VerifyReport, verify_cache

__all__ = [
    "SCHEMA_VERSION",
    "Cache",
    "VerifyReport",
    "build_cache",
    "config_hash",
    "open_cache",
    "verify_cache",
]
