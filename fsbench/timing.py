"""Phase timings in the debug log (``fsbench -vv ...``), for finding where the time goes, and
progress bars over the phases of the long steps."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator
from typing import Self


@contextlib.contextmanager
def stopwatch(log: logging.Logger, what: str) -> Iterator[None]:
    """Log ``what``, its wall time and the process's CPU time meanwhile (all threads: above the
    wall time when threads overlap) at DEBUG level when the block ends."""
    start, cpu = time.perf_counter(), time.process_time()
    try:
        yield
    finally:
        log.debug("%s: %.2f s (cpu %.2f s)", what, time.perf_counter() - start, time.process_time() - cpu)


class Phases:
    """A progress bar over the named phases of a long step, each phase also timed in the debug
    log as :func:`stopwatch` does. The bar goes to stderr when it is a terminal (and not when
    ``enabled`` is false), and is erased when it closes, so error messages stay one line."""

    def __init__(self, log: logging.Logger, desc: str, total: int, *, enabled: bool = True) -> None:
        from tqdm import tqdm

        self._log = log
        self._bar = tqdm(total=total, desc=desc, unit="phase", disable=None if enabled else True, leave=False)

    @contextlib.contextmanager
    def phase(self, what: str) -> Iterator[None]:
        self._bar.set_postfix_str(what, refresh=True)
        with stopwatch(self._log, what):
            yield
        self._bar.update()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self._bar.close()
