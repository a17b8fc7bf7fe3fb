"""Benchmark ``fsbench render --scene``: one 40-sample scene drawn frame by frame, plus its GIF.

Usage::

    python benchmarks/bench_render.py [--work /tmp/bench-render-demo] [--run anchors] [--scene scene-0003]
                                      [--repeat 3]

WORK is the demo's (``fsbench demo --work WORK --bootstrap 0``, made first when it is missing:
8 scenes x 40 samples, about 200 detected boxes per sample, run ``anchors`` with 6 modes, scored
under foresight, so every layer is drawn: lanes, ground truth and futures, boxes, modes, marks).
Each repeat runs ``fsbench render`` as a subprocess (wall time of the whole command, the
interpreter start and the reads included; peak RSS from ``wait4``) into a fresh ``--out``; the
fastest is reported with the command's own split (frames: drawing, encoding the PNGs and the GIF).
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench-render-demo"))
    parser.add_argument("--run", default="anchors")
    parser.add_argument("--scene", default="scene-0003")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    fsbench = [sys.executable, "-m", "cli.main"]
    if not (args.work / "scores" / "foresight" / args.run).is_dir():
        wall, _, _ = timed([*fsbench, "demo", "--work", str(args.work), "--bootstrap", "0", "--no-progress"], cwd=ROOT)
        print(f"made the demo WORK first ({wall:.1f} s)")
    runs = []
    for _ in range(args.repeat):
        out = Path(tempfile.mkdtemp(prefix="bench-render-"))
        cmd = [*fsbench, "render", "--work", str(args.work), "--run", args.run, "--scene", args.scene, "--out",
               str(out)]
        try:
            wall, rss, text = timed(cmd, cwd=ROOT)
            pngs = sorted(out.glob("*.png"))
            size = sum(p.stat().st_size for p in pngs) / 2**20
            gif = (out / f"{args.scene}.gif").stat().st_size / 2**20
        finally:
            shutil.rmtree(out, ignore_errors=True)
        m = re.search(r"drew (\d+) samples in ([\d.]+) s \(frames ([\d.]+) s\)", text)
        if m is None:
            raise SystemExit(f"no timing line in the output of {' '.join(cmd)}:\n{text}")
        runs.append((wall, rss, int(m.group(1)), float(m.group(2)), float(m.group(3)), len(pngs), size, gif))
    wall, rss, n, inside, frames, files, size, gif = min(runs)
    print(f"{n} samples of {args.scene} (run {args.run}): {wall:.2f} s whole command (runs: "
          f"{', '.join(f'{r[0]:.2f}' for r in runs)}), {inside:.2f} s in render(), frames {frames:.2f} s "
          f"({frames / max(n, 1) * 1000:.0f} ms each, GIF included); {files} PNGs {size:.1f} MiB, GIF {gif:.1f} MiB; "
          f"{max(r[1] for r in runs):.2f} GiB peak RSS")
    print("    fsbench render --work " + f"{args.work} --run {args.run} --scene {args.scene} --out DIR")


if __name__ == "__main__":
    main()
