"""How long a reader of WORK can see a new run beside the old run's scores during ``fsbench score --pred``.

Usage::

    python benchmarks/publication_window.py DATAROOT GT_WORK [--repeat 3] [--baseline-repo DIR]

DATAROOT is a synth world and GT_WORK a WORK with its val gt/. Each repeat copies GT_WORK and runs
``score --pred DATAROOT/detections/strong_val.json`` in a subprocess of this checkout, which
reports the wall time of each rename that changes what readers of WORK/runs and WORK/scores see
(the window: the run and its scores appear in the same rename, so it is that rename's duration).
``--baseline-repo DIR`` runs the same in a checkout of an fsbench that published the run and then
wrote the scores (before issue 27), alternating with this one, and reports the seconds between the
run's publication and the scores' (the run visible beside the old run's scores, or none).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CHILD = r'''
import json, sys, time
mode, work, pred = sys.argv[1:4]
stamps = {"renames_s": []}
if mode == "old":
    import fsbench.runs.store as store, fsbench.eval.score as score
    publish, write = store.StagedRun.publish, score.write_scores
    def pub(self):
        out = publish(self); stamps["run"] = time.perf_counter(); return out
    def ws(*a, **k):
        out = write(*a, **k); stamps["scores"] = time.perf_counter(); return out
    store.StagedRun.publish, score.write_scores = pub, ws
else:
    import fsbench.runs.publish as publication
    point = publication._point
    def timed(*a):
        t0 = time.perf_counter(); point(*a); stamps["renames_s"].append(time.perf_counter() - t0)
    publication._point = timed
from cli.main import main
t0 = time.perf_counter()
main(["score", "--work", work, "--pred", pred, "--name", "r", "--no-progress"], standalone_mode=False)
total = time.perf_counter() - t0
window = stamps["scores"] - stamps["run"] if mode == "old" else max(stamps["renames_s"])
print(json.dumps({"window_s": window, "total_s": total}))
'''


def measure(repo: Path, mode: str, gt_work: Path, pred: Path) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "work"
        shutil.copytree(gt_work / "gt", work / "gt", symlinks=True)
        env = dict(os.environ, PYTHONPATH=str(repo))
        out = subprocess.run([sys.executable, "-c", CHILD, mode, str(work), str(pred)], cwd=tmp, env=env,
                             capture_output=True, text=True, check=True)
        return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataroot", type=Path)
    ap.add_argument("gt_work", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--baseline-repo", type=Path)
    args = ap.parse_args()
    pred = args.dataroot / "detections" / "strong_val.json"
    for i in range(args.repeat):
        if args.baseline_repo is not None:
            old = measure(args.baseline_repo, "old", args.gt_work, pred)
            print(f"baseline: run beside the old scores for {old['window_s']:.3f} s of {old['total_s']:.2f} s")
        new = measure(ROOT, "new", args.gt_work, pred)
        print(f"this checkout: longest publishing rename {new['window_s'] * 1e6:.0f} us of {new['total_s']:.2f} s")


if __name__ == "__main__":
    main()
