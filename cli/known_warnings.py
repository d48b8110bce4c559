"""Narrow filters for third-party messages that bivo cannot avoid, each with its reason.

`quiet_known_warnings()` is a context manager around a Lightning run (`bivo fit`): inside it,
exactly the warnings and log lines listed here are dropped; everything else is shown.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Iterator
from contextlib import contextmanager

#: (message regex, why it is filtered) of the warnings dropped.
WARNINGS: tuple[tuple[str, str], ...] = (
    ("LightningCLI's args parameter is intended",
     "bivo passes args= itself (its own --model NAME taken out by a pre-parser and given as parser "
     "defaults); sys.argv holds the same command"),
    (r"`isinstance\(treespec, LeafSpec\)` is deprecated",
     "Lightning's own pytree helper (lightning/pytorch/utilities/_pytree.py) uses a torch API that this torch "
     "deprecates; nothing bivo calls"),
)
#: Start of the Lightning log lines dropped: advertisements for Lightning's cloud services on every run.
LOG_PREFIXES = ("💡 Tip: For seamless cloud",)
#: The logger Lightning's rank-zero messages go through.
LIGHTNING_LOGGER = "lightning.pytorch.utilities.rank_zero"


class _DropPrefixes(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(LOG_PREFIXES)


@contextmanager
def quiet_known_warnings() -> Iterator[None]:
    """Drop the warnings of `WARNINGS` and the log lines of `LOG_PREFIXES` inside the block."""
    log = logging.getLogger(LIGHTNING_LOGGER)
    drop = _DropPrefixes()
    log.addFilter(drop)
    try:
        with warnings.catch_warnings():
            for pattern, _why in WARNINGS:
                warnings.filterwarnings("ignore", message=pattern)
            yield
    finally:
        log.removeFilter(drop)
