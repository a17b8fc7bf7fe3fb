"""Benchmark ``fsbench synth``: wall time and peak memory of writing a world.

Usage::

    python benchmarks/bench_synth.py --scenes 150 [--dense-sensors] [--workers 2] [--out DIR]
    python benchmarks/bench_synth.py --train-scenes 100 --val-scenes 30

Prints the wall time, the peak resident memory of the main process and of the worker processes,
and the record counts. The world is written to a temporary folder (removed afterwards) unless
--out is given.
"""

from __future__ import annotations

import argparse
import resource
import shutil
import tempfile
import time
from pathlib import Path

from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import default_workers, write_world


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=150)
    parser.add_argument("--train-scenes", type=int, default=None, help="instead of --scenes, with --val-scenes")
    parser.add_argument("--val-scenes", type=int, default=None, help="instead of --scenes, with --train-scenes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dense-sensors", action="store_true")
    parser.add_argument("--workers", type=int, default=default_workers())
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    by_split = args.train_scenes is not None or args.val_scenes is not None
    chosen = ({"train_scenes": args.train_scenes or 0, "val_scenes": args.val_scenes or 0} if by_split
              else {"scenes": args.scenes})
    config = SynthConfig(**chosen, seed=args.seed, dense_sensors=args.dense_sensors)
    out = args.out or Path(tempfile.mkdtemp(prefix="fsbench-bench-synth-")) / "world"
    start = time.perf_counter()
    meta = write_world(config, out, progress=False, workers=args.workers, overwrite=True)
    wall = time.perf_counter() - start
    main_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    worker_mib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    size_mib = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 2**20
    counts = meta["table_counts"]
    print(f"scenes={config.scenes} train_scenes={config.train_scenes} val_scenes={config.val_scenes} "
          f"dense_sensors={config.dense_sensors} workers={args.workers}")
    print(f"wall {wall:.1f} s; peak RSS main {main_mib:.0f} MiB, largest worker {worker_mib:.0f} MiB; "
          f"{size_mib:.0f} MiB on disk")
    print(f"samples {counts['sample']}, annotations {counts['sample_annotation']}, "
          f"instances {counts['instance']}, sample_data {counts['sample_data']}, "
          f"ego_pose {counts['ego_pose']}")
    if args.out is None:
        shutil.rmtree(out.parent)


if __name__ == "__main__":
    main()
