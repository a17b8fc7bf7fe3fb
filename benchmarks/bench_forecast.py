"""Benchmark the forecast part of ``fsbench score`` on a val-scale run with forecasts.

Usage::

    python benchmarks/bench_forecast.py DATAROOT [--profile foresight] [--boxes-per-sample 300] [--keep WORK]

DATAROOT is a synth world (``fsbench synth --out W --scenes 150``: 6000 val samples). The script
builds the val ground truth in a temporary WORK, writes a run of ``--boxes-per-sample`` boxes per
sample (every ground-truth box of a detection class, moved by 0.3 m, plus false positives up to
the count), each with 6 modes x 12 steps of forecasts (the ground-truth future plus random-walk
noise, constant velocity past its end) and random probabilities, then times ``fsbench -vv score
--runs bench --profile P`` in a subprocess (wall time and peak RSS from the OS) and prints the
phases it logs (the forecast metrics phase is what the issue's 15 s target is about).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import timed  # noqa: E402

from fsbench.eval.forecast.selection import load_forecast_ground_truth  # noqa: E402
from fsbench.eval.ground_truth import load_ground_truth  # noqa: E402
from fsbench.runs import Predictions, StagedRun, Workspace, publication  # noqa: E402


def make_run(work: Path, per_sample: int, seed: int = 0) -> int:
    """Write WORK/runs/bench/ and return its number of boxes."""
    rng = np.random.default_rng(seed)
    gt = load_ground_truth(work)
    fgt = load_forecast_ground_truth(work, gt)
    keep = np.flatnonzero(gt.detection_class >= 0)
    n_samples = len(gt.sample_tokens)
    counts = np.bincount(gt.sample[keep], minlength=n_samples)
    n_fp = np.maximum(per_sample - counts, 0)
    fp_sample = np.repeat(np.arange(n_samples), n_fp)
    sample = np.concatenate([gt.sample[keep], fp_sample])
    n_tp, n = len(keep), len(sample)
    xyz = np.empty((n, 3))
    xyz[:n_tp] = gt.translation[keep] + rng.normal(0, 0.3, (n_tp, 3))
    angle, dist = rng.uniform(0, 2 * np.pi, len(fp_sample)), rng.uniform(0, 55, len(fp_sample))
    xyz[n_tp:, 0] = gt.ego_xy[fp_sample, 0] + dist * np.cos(angle)
    xyz[n_tp:, 1] = gt.ego_xy[fp_sample, 1] + dist * np.sin(angle)
    xyz[n_tp:, 2] = 1.0
    cls = np.concatenate([gt.detection_class[keep], rng.integers(0, 10, len(fp_sample))])
    vel = np.concatenate([np.nan_to_num(gt.velocity[keep]), rng.normal(0, 3, (len(fp_sample), 2))])
    steps = 12
    t = 0.5 * np.arange(1, steps + 1)
    future = xyz[:, None, :2] + vel[:, None, :] * t[None, :, None]  # constant velocity
    gfut, gval = fgt.future_xy[keep, :steps], fgt.future_valid[keep, :steps]
    future[:n_tp] = np.where(gval[..., None], gfut, future[:n_tp])
    trajs = future[:, None] + rng.normal(0, 0.25, (n, 6, steps, 2)).cumsum(axis=2)
    pred = Predictions(
        sample_tokens=gt.sample_tokens.to_pylist(), sample=sample, translation=xyz,
        size=np.concatenate([gt.size[keep], np.tile([1.9, 4.5, 1.6], (len(fp_sample), 1))]),
        rotation=np.concatenate([gt.rotation[keep], np.tile([1.0, 0, 0, 0], (len(fp_sample), 1))]),
        velocity=vel, detection_class=cls, score=rng.uniform(0, 1, n),
        attribute=np.full(n, -1), num_pts=np.full(n, -1), meta={"forecast_frame": "global"},
        trajs=trajs, trajs_prob=rng.dirichlet(np.ones(6), n))
    meta = {"name": "bench", "kind": "benchmark", "source": {"path": "benchmarks/bench_forecast.py"},
            "forecast_frame": "global", "forecast": {"modes": 6, "steps": steps},
            "sample_tokens": pred.sample_tokens, "submission_meta": {}}
    with publication(Workspace(work)) as pub:
        StagedRun(pub, "bench", pred, meta)
    return n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataroot", type=Path)
    parser.add_argument("--profile", default="foresight")
    parser.add_argument("--boxes-per-sample", type=int, default=300)
    parser.add_argument("--keep", type=Path, help="Use (and keep) this WORK instead of a temporary one.")
    parser.add_argument("--make-run-only", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.make_run_only:
        start = time.perf_counter()
        n = make_run(args.keep, args.boxes_per_sample)
        print(f"wrote a run of {n:,} boxes with 6 x 12 forecasts in {time.perf_counter() - start:.1f} s")
        return
    fsb = [sys.executable, "-m", "cli.main"]
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp) / "work"
        if not (work / "gt" / "boxes.parquet").is_file():
            subprocess.run(fsb + ["build-gt", "--dataroot", str(args.dataroot), "--split", "val", "--work", str(work)],
                           check=True, capture_output=True)
        if not (Workspace(work).run("bench") / "predictions.parquet").is_file():
            # in a child process: a child forked from this one would count its pages in its peak RSS
            subprocess.run([sys.executable, __file__, str(args.dataroot), "--keep", str(work), "--make-run-only",
                            "--boxes-per-sample", str(args.boxes_per_sample)], check=True)
        wall, peak, text = timed(fsb + ["-vv", "score", "--work", str(work), "--runs", "bench", "--profile", args.profile])
        print(f"fsbench score --runs bench --profile {args.profile}: {wall:.1f} s wall, {peak:.2f} GiB peak RSS")
        for line in text.splitlines():
            if line.startswith("DEBUG") and re.search(r": [\d.]+ s( \(cpu [\d.]+ s\))?$", line):
                print("  " + line.split(": ", 1)[1])
            elif not line.startswith(("DEBUG", "INFO", "WARNING")):
                print(line)


if __name__ == "__main__":
    main()
