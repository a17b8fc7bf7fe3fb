"""Shared by the benchmark scripts: run a command and measure it as one process."""

from __future__ import annotations

import os
import subprocess
import tempfile
import time
from pathlib import Path


def timed(cmd: list[str], cwd: Path | None = None) -> tuple[float, float, str]:
    """Run ``cmd`` (in ``cwd``); its wall seconds, its own peak RSS in GiB (``wait4``, so neither this
    process nor earlier children count) and its stdout + stderr. SystemExit with the output
    when it fails."""
    wall, peak, _, text = timed_cpu(cmd, cwd)
    return wall, peak, text


def timed_cpu(cmd: list[str], cwd: Path | None = None) -> tuple[float, float, float, str]:
    """:func:`timed` with the process's CPU seconds (user + system, from the same ``wait4``) before
    the output: on a shared machine wall time swings with the load, CPU time much less."""
    start = time.perf_counter()
    with tempfile.TemporaryFile() as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=cwd)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
        out.seek(0)
        text = out.read().decode(errors="replace")
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{text}")
    return wall, usage.ru_maxrss / 2**20, usage.ru_utime + usage.ru_stime, text
