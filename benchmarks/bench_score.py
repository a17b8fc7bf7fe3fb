"""Benchmark ``fsbench score`` (detection) against the devkit's DetectionEval, in one run.

Usage::

    python benchmarks/bench_score.py DATAROOT [--preset weak] [--no-devkit]

DATAROOT is a synth world (``fsbench synth --out W --scenes 150``: 6000 val samples, about 1.2M
predicted boxes per preset). Builds the val ground truth in a temporary WORK, then times in
subprocesses (wall time and peak RSS from the OS): ``fsbench score --pred`` (JSON import and
scoring), ``fsbench score --runs`` (scoring the imported run), and, unless --no-devkit, the
devkit's DetectionEval with the oracle interpreter (tests/helpers/devkit_oracle.py). Prints the
ratio and checks that mAP and NDS agree.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def timed(cmd: list[str]) -> tuple[float, float]:
    start = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    wall = time.perf_counter() - start
    return wall, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataroot", type=Path)
    parser.add_argument("--preset", default="weak")
    parser.add_argument("--no-devkit", action="store_true")
    args = parser.parse_args()
    sub = args.dataroot / "detections" / f"{args.preset}_val.json"
    fsb = [sys.executable, "-m", "cli.main"]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "work"
        subprocess.run(fsb + ["build-gt", "--dataroot", str(args.dataroot), "--split", "val", "--work", str(work)],
                       check=True, capture_output=True)
        wall, peak = timed(fsb + ["score", "--work", str(work), "--pred", str(sub), "--name", "bench"])
        print(f"fsbench score --pred (import + score): {wall:.1f} s wall, {peak:.2f} GiB peak RSS (max so far)")
        wall_r, _ = timed(fsb + ["score", "--work", str(work), "--runs", "bench"])
        print(f"fsbench score --runs (score the imported run): {wall_r:.1f} s wall")
        ours = json.loads((work / "scores" / "bench" / "metrics_summary.json").read_text())
        print(f"fsbench: mAP {ours['mean_ap']:.6f} NDS {ours['nd_score']:.6f}")
        if args.no_devkit:
            return
        from tests.helpers.devkit_oracle import oracle_python

        out = Path(tmp) / "devkit"
        dk_wall, dk_peak = timed([str(oracle_python()), str(ROOT / "tests/helpers/devkit_scripts/detection_eval.py"),
                                  str(args.dataroot), "v1.0-trainval", "val", str(sub), str(out)])
        dk = json.loads((out / "metrics_summary.json").read_text())
        print(f"devkit DetectionEval: {dk_wall:.1f} s wall, {dk_peak:.2f} GiB peak RSS (max so far); "
              f"mAP {dk['mean_ap']:.6f} NDS {dk['nd_score']:.6f}")
        print(f"ratio devkit / fsbench --pred: {dk_wall / wall:.1f}x; devkit / fsbench --runs: {dk_wall / wall_r:.1f}x")
        if abs(dk["mean_ap"] - ours["mean_ap"]) > 1e-12 or abs(dk["nd_score"] - ours["nd_score"]) > 1e-12:
            raise SystemExit("mAP / NDS differ from the devkit's")


if __name__ == "__main__":
    main()
