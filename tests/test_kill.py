"""``kill -9`` at random moments of ``score``, ``predict`` and ``build-gt``: the previous outputs
stay complete and valid, and the next run and ``--compare`` work."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

from fsbench.eval.ground_truth import load_ground_truth
from fsbench.runs import Workspace, read_run
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world

ROOT = Path(__file__).resolve().parents[1]
WORLD = SynthConfig(scenes=3, seed=2, samples_per_scene=20, detector_presets=("strong",))
KILLS = 4


def _fsbench(*args: str) -> list[str]:
    return [sys.executable, "-m", "cli.main", *args]


def _run(*args: str) -> None:
    out = subprocess.run(_fsbench(*args), capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr


def _kill_at(cmd: list[str], seconds: float) -> None:
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(seconds)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)


def _duration(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    _run(*cmd[3:])
    return time.perf_counter() - t0


def _check_complete(ws: Workspace) -> None:
    gt = load_ground_truth(ws)
    assert len(gt.sample_tokens) == json.loads((ws.gt / "meta.json").read_text())["counts"]["samples"]
    for name in ("baseline", "imported"):
        pred, meta = read_run(ws, name)
        assert len(pred) > 0 and meta["name"] == name
        summary = json.loads((ws.score(name, "foresight") / "metrics_summary.json").read_text())
        assert 0 <= summary["mean_ap"] <= 1
    assert ws.run_names() == ["baseline", "imported"]


def test_kill_9_leaves_the_previous_outputs_whole(tmp_path: Path) -> None:
    data, work = tmp_path / "data", tmp_path / "work"
    write_world(WORLD, data, progress=False, workers=1)
    det = str(data / "detections" / "strong_val.json")
    ws = Workspace(work)
    commands = {
        "build-gt": _fsbench("build-gt", "--dataroot", str(data), "--split", "val", "--work", str(work)),
        "predict": _fsbench("predict", "--work", str(work), "--detections", det, "--model", "cv", "--name", "baseline",
                            "--no-progress"),
        "score": _fsbench("score", "--work", str(work), "--pred", det, "--name", "imported"),
    }
    durations = {name: _duration(cmd) for name, cmd in commands.items()}
    _run("score", "--work", str(work), "--runs", "baseline")
    _check_complete(ws)
    rng = random.Random(12)
    for name, cmd in commands.items():
        for _ in range(KILLS):
            _kill_at(cmd, rng.uniform(0.05, durations[name]))
            _check_complete(ws)
    for cmd in commands.values():  # the next runs work, crash leftovers or not
        _run(*cmd[3:])
    _run("score", "--work", str(work), "--runs", "baseline")
    _check_complete(ws)
    _run("score", "--work", str(work), "--compare", "baseline", "--bootstrap", "20")
    assert (ws.scores("foresight") / "comparison.parquet").is_file()
    hidden = [p.name for p in ws.runs.iterdir() if p.name.startswith(".")]
    assert len(hidden) == 2, hidden  # each run's current version; crash leftovers were cleaned
