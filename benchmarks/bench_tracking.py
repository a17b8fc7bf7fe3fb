"""Benchmark ``fsbench score --profile nuscenes-tracking`` against the devkit's TrackingEval, in one run.

Usage::

    python benchmarks/bench_tracking.py DATAROOT [--preset strong] [--min-score 0.3] [--gt WORK] [--repeat 3]
                                        [--no-devkit] [--keep DIR]

DATAROOT is a synth world (``fsbench synth --out W --scenes 150``: 150 val scenes, 6,000 samples).
Builds the val ground truth in a temporary WORK (or copies the gt/ of ``--gt WORK``), tracks the
preset's detections with fsbench's tracker (``centerpoint``), writes the tracks of the boxes
scoring >= ``--min-score`` as a nuScenes tracking submission, then times in subprocesses (wall
time, CPU time and the process's own peak RSS): ``fsbench score --pred`` (reading the submission and
scoring it), ``fsbench score --runs`` (the imported run), each ``--repeat`` times, and, unless
--no-devkit, the devkit's ``TrackingEval`` once with the tracking oracle's interpreter
(tests/helpers/devkit_oracle.py). Prints the ratios and the largest difference between the two
sides' metrics_summary.json and metrics_details.json values. ``--keep DIR`` keeps the submission
and both outputs there.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import pyarrow.parquet as pq  # noqa: E402

from measure import timed_cpu  # noqa: E402


def tracking_submission(dataroot: Path, work: Path, preset: str, min_score: float, out: Path) -> int:
    """Track the preset's detections and write the tracks of boxes scoring >= min_score; the box count."""
    from fsbench.formats import nuscenes_tracking
    from fsbench.formats.base import Context
    from fsbench.runs import Workspace
    from tests.helpers.tracks import tracked_detections

    pred = dataclasses.replace(tracked_detections(dataroot / "detections" / f"{preset}_val.json", work, min_score),
                               meta={"use_camera": True, "use_lidar": False})
    sub = nuscenes_tracking.write(pred, Context(out, Workspace(work)))
    out.write_text(json.dumps(sub))
    return sum(map(len, sub["results"].values()))


def best_of(cmd: list[str], repeat: int, label: str) -> tuple[float, float]:
    """(wall, CPU seconds) of the fastest of ``repeat`` runs of ``cmd``, all of them printed."""
    runs = [timed_cpu(cmd) for _ in range(repeat)]
    best = min(runs, key=lambda r: r[0])
    print(f"{label}: {best[0]:.2f} s wall, {best[2]:.2f} s CPU (fastest of {repeat}; median wall "
          f"{statistics.median(r[0] for r in runs):.2f}; all: {', '.join(f'{r[0]:.2f} / {r[2]:.2f}' for r in runs)}), "
          f"{max(r[1] for r in runs):.2f} GiB peak RSS", flush=True)
    return best[0], best[2]


def largest_difference(devkit: Path, ours: Path) -> tuple[float, int, int]:
    """(largest |difference|, values compared, NaN mismatches) over both JSON files."""
    worst, n, nan_mismatch = 0.0, 0, 0

    def walk(a: object, b: object) -> None:
        nonlocal worst, n, nan_mismatch
        if isinstance(a, dict) and isinstance(b, dict):
            for k in a:
                if k not in ("eval_time", "meta", "cfg"):
                    walk(a[k], b[k])
        elif isinstance(a, list) and isinstance(b, list):
            for x, y in zip(a, b):
                walk(x, y)
        else:
            x, y = float(a), float(b)  # type: ignore[arg-type]
            n += 1
            if math.isnan(x) or math.isnan(y):
                nan_mismatch += math.isnan(x) != math.isnan(y)
            else:
                worst = max(worst, abs(x - y))

    for name in ("metrics_summary.json", "metrics_details.json"):
        walk(json.loads((devkit / name).read_text()), json.loads((ours / name).read_text()))
    return worst, n, nan_mismatch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataroot", type=Path)
    parser.add_argument("--preset", default="strong")
    parser.add_argument("--min-score", type=float, default=0.3)
    parser.add_argument("--gt", type=Path, help="a WORK whose gt/ (of the val split) to copy instead of building it")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-devkit", action="store_true")
    parser.add_argument("--keep", type=Path, help="keep the submission and both outputs in this folder")
    args = parser.parse_args()
    fsb = [sys.executable, "-m", "cli.main"]
    with tempfile.TemporaryDirectory() as tmp:
        base = args.keep or Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        work = base / "work"
        if not (work / "gt").exists():
            if args.gt:
                shutil.copytree(args.gt / "gt", work / "gt")
            else:
                subprocess.run(fsb + ["build-gt", "--dataroot", str(args.dataroot), "--split", "val", "--work",
                                      str(work)], check=True, capture_output=True)
        sub = base / "tracks.json"
        start = time.perf_counter()
        n = tracking_submission(args.dataroot, work, args.preset, args.min_score, sub)
        samples = pq.read_metadata(work / "gt" / "samples.parquet").num_rows
        print(f"submission: {n} track boxes of {samples} samples ({args.preset}, score >= {args.min_score}), "
              f"{sub.stat().st_size / 2**20:.0f} MiB, made in {time.perf_counter() - start:.1f} s", flush=True)
        score = fsb + ["score", "--work", str(work), "--profile", "nuscenes-tracking", "--no-progress"]
        pred = best_of(score + ["--pred", str(sub), "--name", "bench"], args.repeat, "fsbench score --pred")
        runs = best_of(score + ["--runs", "bench"], args.repeat, "fsbench score --runs")
        if args.no_devkit:
            return
        from tests.helpers.devkit_oracle import TRACKING, oracle_python

        out = base / "devkit"
        script = ROOT / "tests" / "helpers" / "devkit_scripts" / "tracking_eval.py"
        wall, peak, cpu, _ = timed_cpu([str(oracle_python(TRACKING)), str(script), str(args.dataroot),
                                        "v1.0-trainval", "val", str(sub), str(out)])
        print(f"devkit TrackingEval: {wall:.1f} s wall, {cpu:.1f} s CPU, {peak:.2f} GiB peak RSS")
        print(f"ratio: wall {wall / pred[0]:.1f}x (score --pred), {wall / runs[0]:.1f}x (score --runs); CPU "
              f"{cpu / pred[1]:.1f}x, {cpu / runs[1]:.1f}x")
        worst, count, nan_mismatch = largest_difference(out, work / "scores" / "nuscenes-tracking" / "bench")
        print(f"parity: {count} values, largest difference {worst:.3g}, NaN mismatches {nan_mismatch}")


if __name__ == "__main__":
    main()
