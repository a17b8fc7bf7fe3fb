"""How many of ForeSight's K temporal queries are copies of one object: a diagnostic for docs/benchmarks.md
(its history-length table).

Runs a checkpoint over the validation split as ``fsbench predict`` does and records, at every frame, the K
temporal queries the memory selects (``StreamingMemory.select``: top-K by decayed score over the K * T_h
forecast-to-now candidates). A selected query is a *duplicate* when another selected query of an older
entry lies within ``--radius-m`` of it (BEV): two copies of one object pushed at different frames. Prints,
per checkpoint, the mean number of valid selected queries per frame, of duplicates, and of distinct
objects (valid minus duplicates), and the ages of the selected queries.

    python benchmarks/memory_duplicates.py --work WV --detections dets_val.json --anchors A \\
        --checkpoints WT/models/abl-th1 WT/models/abl-full [--radius-m 1.0]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from fsbench.models.foresight import memory as memory_module
from fsbench.predict.runner import run_predict


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--detections", type=Path, required=True)
    ap.add_argument("--anchors", type=Path, required=True)
    ap.add_argument("--checkpoints", type=Path, nargs="+", required=True)
    ap.add_argument("--radius-m", type=float, default=1.0)
    args = ap.parse_args()
    original = memory_module.StreamingMemory.select
    for ckpt in args.checkpoints:
        frames: list[tuple[int, int, np.ndarray]] = []

        def select(self: memory_module.StreamingMemory, tokens: memory_module.TemporalTokens | None = None,
                   _frames: list = frames) -> memory_module.TemporalTokens:
            out = original(self, tokens)
            valid = out.valid[0].cpu().numpy()
            xy = out.centre[0, :, :2].cpu().numpy()[valid]
            age = out.age[0].cpu().numpy()[valid]
            d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
            older = age[None, :] > age[:, None]
            dup = ((d < args.radius_m) & older).any(1)
            _frames.append((int(valid.sum()), int(dup.sum()), age))
            return out

        memory_module.StreamingMemory.select = select  # type: ignore[method-assign]
        try:
            with tempfile.TemporaryDirectory() as tmp, torch.inference_mode():
                work = Path(tmp) / "w"
                work.mkdir()
                (work / "gt").symlink_to((args.work / "gt").resolve())
                run_predict(work, args.detections, "foresight", "dup",
                            {"checkpoint": str(ckpt), "anchors": str(args.anchors), "nms_radius_m": 2.0},
                            progress=False)
        finally:
            memory_module.StreamingMemory.select = original  # type: ignore[method-assign]
        if not frames:
            print(f"{ckpt}: no memory (propagation none)")
            continue
        valid = np.array([f[0] for f in frames])
        dup = np.array([f[1] for f in frames])
        ages = np.concatenate([f[2] for f in frames])
        share = np.bincount(ages, minlength=int(ages.max()) + 1)[1:] / max(len(ages), 1)
        print(f"{ckpt}: {len(frames)} frames; valid selected {valid.mean():.1f}, duplicates {dup.mean():.1f} "
              f"({dup.sum() / max(valid.sum(), 1):.1%}), distinct {(valid - dup).mean():.1f}; ages 1.. "
              + " / ".join(f"{s:.1%}" for s in share))


if __name__ == "__main__":
    main()
