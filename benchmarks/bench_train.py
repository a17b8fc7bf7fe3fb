"""Benchmark ForeSight on this machine: training and inference throughput (samples/s) and peak memory.

Usage::

    python benchmarks/bench_train.py [--root /tmp/bench-train] [--train-scenes 20] [--val-scenes 10]
                                     [--preset foresight-small] [--detector weak] [--epochs 1] [--threads N]

Makes (once, under ROOT) a synthetic world with the chosen train / val scenes (``fsbench synth
--train-scenes --val-scenes``), ``build-gt`` of both splits into ROOT/train and ROOT/val, and the
5 k-means modes of the training split (``fsbench anchors --modes 5``: with the temporal-anchor mode,
6 modes). Then it times, each as one subprocess (wall time of the whole command: interpreter start,
reading the world and writing the checkpoint included; peak RSS from ``wait4``):

- ``fsbench train`` for ``--epochs`` epochs on the training split (samples/s = samples x epochs /
  wall; the command's own line gives the loop's rate, without start-up and data loading), and
- ``fsbench predict --model foresight`` from that checkpoint over the val split (the command's own
  samples/s line and the wall rate).

``--threads`` sets ``OMP_NUM_THREADS`` for both (default: torch's own choice, the core count).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
from pathlib import Path

import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import timed


def _world(root: Path, args: argparse.Namespace, fsbench: list[str]) -> None:
    data = root / "data"
    if (root / "train" / "anchors").is_dir() and (root / "val" / "gt").is_dir():
        return
    steps = [[*fsbench, "synth", "--out", str(data), "--train-scenes", str(args.train_scenes), "--val-scenes",
              str(args.val_scenes), "--overwrite"],
             [*fsbench, "build-gt", "--dataroot", str(data), "--split", "train", "--work", str(root / "train"),
              "--no-progress"],
             [*fsbench, "build-gt", "--dataroot", str(data), "--split", "val", "--work", str(root / "val"),
              "--no-progress"],
             [*fsbench, "anchors", "--work", str(root / "train"), "--modes", "5", "--no-progress"]]
    for cmd in steps:
        wall, _, _ = timed(cmd, cwd=ROOT)
        print(f"  {wall:6.1f} s  {' '.join(cmd[2:4])}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("/tmp/bench-train"))
    parser.add_argument("--train-scenes", type=int, default=20)
    parser.add_argument("--val-scenes", type=int, default=10)
    parser.add_argument("--preset", default="foresight-small")
    parser.add_argument("--detector", default="weak")
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads is not None:
        os.environ["OMP_NUM_THREADS"] = str(args.threads)
    fsbench = [sys.executable, "-m", "cli.main"]
    root = args.root
    _world(root, args, fsbench)
    dets = root / "data" / "detections"
    name = f"bench-{args.preset}"
    train_cmd = [*fsbench, "train", "--work", str(root / "train"), "--detections",
                 str(dets / f"{args.detector}_train.json"), "--preset", args.preset, "--name", name, "--epochs",
                 str(args.epochs), "--no-progress"]
    shutil.rmtree(root / "train" / "models" / name, ignore_errors=True)
    wall, rss, text = timed(train_cmd, cwd=ROOT)
    steps = pq.read_metadata(root / "train" / "models" / name / "losses.parquet").num_rows
    samples = pq.read_metadata(root / "train" / "gt" / "samples.parquet").num_rows
    m = re.search(r"\(([\d.]+) samples/s\)", text)
    loop = f"the loop alone {m.group(1)} samples/s" if m else "no rate line"
    print(f"train  {args.preset} on {samples} samples x {args.epochs} epoch(s), {steps} steps: "
          f"{wall:.1f} s whole command ({samples * args.epochs / wall:.1f} samples/s; {loop}), "
          f"peak RSS {rss:.2f} GiB")
    predict_cmd = [*fsbench, "predict", "--work", str(root / "val"), "--detections",
                   str(dets / f"{args.detector}_val.json"), "--model", "foresight", "--checkpoint",
                   str(root / "train" / "models" / name), "--config",
                   '{"anchors": "' + str(root / "train" / "anchors" / "anchors.parquet") + '"}',
                   "--name", name, "--no-progress"]
    wall, rss, text = timed(predict_cmd, cwd=ROOT)
    val = pq.read_metadata(root / "val" / "gt" / "samples.parquet").num_rows
    m = re.search(r"\((\d+) samples/s\)", text)
    own = f"{m.group(1)} samples/s in the model loop" if m else "no rate line"
    print(f"predict foresight on {val} samples: {wall:.1f} s whole command ({val / wall:.1f} samples/s; {own}), "
          f"peak RSS {rss:.2f} GiB")
    print("    " + " ".join(train_cmd[2:]))
    print("    " + " ".join(predict_cmd[2:]))


if __name__ == "__main__":
    main()
