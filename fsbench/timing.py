"""Phase timings in the debug log (``fsbench -vv ...``), for finding where the time goes."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator


@contextlib.contextmanager
def stopwatch(log: logging.Logger, what: str) -> Iterator[None]:
    """Log ``what``, its wall time and the process's CPU time meanwhile (all threads: above the
    wall time when threads overlap) at DEBUG level when the block ends."""
    start, cpu = time.perf_counter(), time.process_time()
    try:
        yield
    finally:
        log.debug("%s: %.2f s (cpu %.2f s)", what, time.perf_counter() - start, time.process_time() - cpu)
