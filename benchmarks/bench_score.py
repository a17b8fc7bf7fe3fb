"""Benchmark ``fsbench score`` (detection) against the devkit's DetectionEval, in one run.

Usage::

    python benchmarks/bench_score.py DATAROOT [--preset weak] [--file SUB] [--no-devkit] [--repeat 3] [--gt WORK]
                                      [--baseline-repo DIR]

DATAROOT is a synth world (``fsbench synth --out W --scenes 150``: 6000 val samples, about 1.2M
predicted boxes per preset). Builds the val ground truth in a temporary WORK (or copies the gt/
of ``--gt WORK``), then times in subprocesses (wall time, and peak RSS of that process from
``wait4``): ``fsbench score --pred`` (JSON import and scoring), ``fsbench score --runs`` (scoring
the imported run), each ``--repeat`` times (the minimum and every run are printed, with the
phases of the fastest from ``fsbench -vv``), and, unless --no-devkit, the devkit's
DetectionEval with the oracle interpreter (tests/helpers/devkit_oracle.py). Prints the ratio and
checks that mAP and NDS agree. ``--file`` times another layout of the same submission (e.g. a
``json.dump`` or indented copy, or a Parquet table); ``--baseline-repo DIR`` also times
``score --pred`` of another checkout (e.g. a git worktree of an older commit), alternating
with this one, in the same run.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import timed  # noqa: E402


def best_of(cmd: list[str], repeat: int, label: str) -> float:
    runs = [timed(cmd) for _ in range(repeat)]
    wall, peak, log = min(runs)
    median = statistics.median(r[0] for r in runs)
    print(f"{label}: {wall:.2f} s wall (min of {repeat}; median {median:.2f}; all: {', '.join(f'{r[0]:.2f}' for r in runs)}), "
          f"{max(r[1] for r in runs):.2f} GiB peak RSS")
    for line in log.splitlines():
        if line.startswith("DEBUG") and ": " in line:
            print("    " + line.split(": ", 1)[1])
    return wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataroot", type=Path)
    parser.add_argument("--preset", default="weak")
    parser.add_argument("--no-devkit", action="store_true")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--gt", type=Path, help="a WORK whose gt/ (of the val split) to copy instead of building it")
    parser.add_argument("--file", type=Path, help="the submission to score (default: DATAROOT/detections/PRESET_val.json)")
    parser.add_argument("--baseline-repo", type=Path, help="another checkout whose score --pred to time alternately")
    args = parser.parse_args()
    sub = args.file or args.dataroot / "detections" / f"{args.preset}_val.json"
    fsb = [sys.executable, "-m", "cli.main"]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "work"
        if args.gt:
            shutil.copytree(args.gt / "gt", work / "gt")
        else:
            subprocess.run(fsb + ["build-gt", "--dataroot", str(args.dataroot), "--split", "val", "--work", str(work)],
                           check=True, capture_output=True)
        pred_cmd = fsb + ["-vv", "score", "--work", str(work), "--pred", str(sub), "--name", "bench"]
        if args.baseline_repo:
            old_work = Path(tmp) / "old"
            shutil.copytree(work / "gt", old_work / "gt")
            old_cmd = fsb + ["score", "--work", str(old_work), "--pred", str(sub), "--name", "bench"]
            new_runs, old_runs = [], []
            for _ in range(args.repeat):
                new_runs.append(timed(pred_cmd)[:2])
                old_runs.append(timed(old_cmd, cwd=args.baseline_repo)[:2])
            for label, runs in (("this checkout", new_runs), (f"{args.baseline_repo}", old_runs)):
                walls = [r[0] for r in runs]
                print(f"score --pred, {label}: min {min(walls):.2f} s, median {statistics.median(walls):.2f} s "
                      f"(all: {', '.join(f'{w:.2f}' for w in walls)}), {max(r[1] for r in runs):.2f} GiB peak")
            print(f"ratio of medians this / baseline: "
                  f"{statistics.median(r[0] for r in new_runs) / statistics.median(r[0] for r in old_runs):.2f}")
        wall = best_of(pred_cmd, args.repeat, "fsbench score --pred (import + score)")
        wall_r = best_of(fsb + ["-vv", "score", "--work", str(work), "--runs", "bench"], args.repeat,
                         "fsbench score --runs (score the imported run)")
        ours = json.loads((work / "scores" / "foresight" / "bench" / "metrics_summary.json").read_text())
        print(f"fsbench: mAP {ours['mean_ap']:.6f} NDS {ours['nd_score']:.6f}")
        if args.no_devkit:
            return
        from tests.helpers.devkit_oracle import oracle_python

        out = Path(tmp) / "devkit"
        dk_wall, dk_peak, _ = timed([str(oracle_python()), str(ROOT / "tests/helpers/devkit_scripts/detection_eval.py"),
                                  str(args.dataroot), "v1.0-trainval", "val", str(sub), str(out)])
        dk = json.loads((out / "metrics_summary.json").read_text())
        print(f"devkit DetectionEval: {dk_wall:.1f} s wall, {dk_peak:.2f} GiB peak RSS; "
              f"mAP {dk['mean_ap']:.6f} NDS {dk['nd_score']:.6f}")
        print(f"ratio devkit / fsbench --pred: {dk_wall / wall:.1f}x; devkit / fsbench --runs: {dk_wall / wall_r:.1f}x")
        if abs(dk["mean_ap"] - ours["mean_ap"]) > 1e-12 or abs(dk["nd_score"] - ours["nd_score"]) > 1e-12:
            raise SystemExit("mAP / NDS differ from the devkit's")


if __name__ == "__main__":
    main()
