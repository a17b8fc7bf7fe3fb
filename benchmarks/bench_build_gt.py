"""Benchmark ``fsbench build-gt`` against the devkit doing the same work, in one run.

Usage::

    python benchmarks/bench_build_gt.py DATAROOT [--version v1.0-trainval] [--split all]
        [--no-devkit]

Runs ``fsbench build-gt`` in a subprocess (wall time and peak RSS from the OS), then, unless
--no-devkit, ``benchmarks/devkit_build_gt.py`` with the devkit oracle interpreter (built by
tests/helpers/devkit_oracle.py), and prints the ratio. Make a trainval-scale world first:
``fsbench synth --out W --scenes 850 --dense-sensors``.
"""

from __future__ import annotations

import argparse
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def timed(cmd: list[str]) -> tuple[float, float, str]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    start = time.perf_counter()
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    wall = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return wall, max(peak, before) / 2**20, out.stdout + out.stderr


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataroot", type=Path)
    parser.add_argument("--version", default="v1.0-trainval")
    parser.add_argument("--split", default="all")
    parser.add_argument("--no-devkit", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as work:
        wall, peak, out = timed([sys.executable, "-m", "cli.main", "build-gt", "--dataroot", str(args.dataroot),
                                 "--version", args.version, "--split", args.split, "--work", work])
    print(out.strip().splitlines()[-1])
    print(f"fsbench build-gt: {wall:.1f} s wall, {peak:.2f} GiB peak RSS")
    if args.no_devkit:
        return
    from tests.helpers.devkit_oracle import oracle_python

    dk_wall, dk_peak, dk_out = timed([str(oracle_python()), str(ROOT / "benchmarks" / "devkit_build_gt.py"),
                                      str(args.dataroot), args.version])
    print(dk_out.strip().splitlines()[-1])
    print(f"devkit: {dk_wall:.1f} s wall, {dk_peak:.2f} GiB peak RSS")
    print(f"ratio devkit / fsbench: {dk_wall / wall:.1f}x")
    if re.search("annotations", dk_out) is None:  # pragma: no cover - sanity
        raise SystemExit("devkit run printed nothing")


if __name__ == "__main__":
    main()
