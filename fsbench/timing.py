"""Phase timings in the debug log (``fsbench -vv ...``), for finding where the time goes."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator


@contextlib.contextmanager
def stopwatch(log: logging.Logger, what: str) -> Iterator[None]:
    """Log ``what`` and its wall time at DEBUG level when the block ends."""
    start = time.perf_counter()
    try:
        yield
    finally:
        log.debug("%s: %.2f s", what, time.perf_counter() - start)
