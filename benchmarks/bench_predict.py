"""Benchmark ``fsbench predict``: samples per second of each built-in model.

Usage::

    python benchmarks/bench_predict.py [--work /tmp/work150] [--detections /tmp/w150/detections/strong_val.json]
                                       [--models cv stationary anchors] [--repeat 2]

WORK holds the val ground truth of a 150-scene synth world (``fsbench synth --out /tmp/w150
--scenes 150`` then ``fsbench build-gt --dataroot /tmp/w150 --split val --work /tmp/work150``:
6,000 samples, about 1.2M detected boxes); the anchors are built there first if missing. Each
model runs ``--repeat`` times as ``fsbench predict`` in a subprocess (wall time of the whole
command, including the interpreter start, the JSON read and the Parquet write; peak RSS from
``wait4``); the fastest run is reported, with the runner's own loop time from its log, into the
run ``bench-<model>`` under WORK/runs.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import timed  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/work150"))
    parser.add_argument("--detections", type=Path, default=Path("/tmp/w150/detections/strong_val.json"))
    parser.add_argument("--models", nargs="+", default=["cv", "stationary", "anchors"])
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()
    fsbench = [sys.executable, "-m", "cli.main"]
    if not (args.work / "anchors" / "anchors.parquet").is_file() and "anchors" in args.models:
        wall, _, _ = timed([*fsbench, "anchors", "--work", str(args.work)])
        print(f"built the anchors first ({wall:.1f} s)")
    print(f"detections: {args.detections} ({args.detections.stat().st_size / 2**20:.0f} MiB); gt: {args.work / 'gt'}")
    for model in args.models:
        cmd = [*fsbench, "-v", "predict", "--work", str(args.work), "--detections", str(args.detections),
               "--model", model, "--name", f"bench-{model}", "--no-progress"]
        runs = [timed(cmd) for _ in range(args.repeat)]
        wall, _, text = min(runs)
        m = re.search(r"(\d+) samples, (\d+) boxes in ([\d.]+) s .*model\.step ([\d.]+) s, output checks ([\d.]+) s",
                      text)
        if m is None:
            raise SystemExit(f"no timing line in the output of {' '.join(cmd)}:\n{text}")
        samples, boxes, loop = int(m.group(1)), int(m.group(2)), float(m.group(3))
        step_s, check_s = float(m.group(4)), float(m.group(5))
        print(f"{model:<11} {samples / wall:7.0f} samples/s over the whole command ({wall:.2f} s wall; runs: "
              f"{', '.join(f'{r[0]:.2f}' for r in runs)}), {samples / loop:7.0f} samples/s in run_predict "
              f"({loop:.2f} s: read, model loop, write), {boxes} boxes of {samples} samples, "
              f"{max(r[1] for r in runs):.2f} GiB peak RSS; model.step alone {samples / step_s:.0f} samples/s "
              f"({step_s:.2f} s), output checks {check_s:.2f} s")
        print("    " + " ".join(cmd[1:]))


if __name__ == "__main__":
    main()
