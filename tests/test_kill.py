"""``kill -9`` at random moments of ``score``, ``predict`` and ``build-gt``: the previous outputs
stay complete and valid, every published score is of the run beside it, and the next run and
``--compare`` work."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq

from cli.main import main
from fsbench.eval.ground_truth import load_ground_truth
from fsbench.gt.build import build_gt
from fsbench.runs import Workspace, current_scores, read_run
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


def _check_complete(ws: Workspace, scored: bool = False) -> None:
    """gt and both runs complete; each run's scores (``scored``: required) are of that run."""
    gt = load_ground_truth(ws)
    assert len(gt.sample_tokens) == json.loads((ws.gt / "meta.json").read_text())["counts"]["samples"]
    for name in ("baseline", "imported"):
        pred, meta = read_run(ws, name)
        assert len(pred) > 0 and meta["name"] == name
        if scored or ws.score(name, "foresight").exists():
            folder, _ = current_scores(ws, name, "foresight")  # the sha256 recorded are the run's and gt's
            summary = json.loads((folder / "metrics_summary.json").read_text())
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
    _check_complete(ws, scored=True)
    rng = random.Random(12)
    for name, cmd in commands.items():
        for _ in range(KILLS):
            _kill_at(cmd, rng.uniform(0.05, durations[name]))
            _check_complete(ws)
    for cmd in commands.values():  # the next runs work, crash leftovers or not
        _run(*cmd[3:])
    _run("score", "--work", str(work), "--runs", "baseline")
    _check_complete(ws, scored=True)
    _run("score", "--work", str(work), "--compare", "baseline", "--bootstrap", "20")
    assert (ws.scores("foresight") / "comparison.parquet").is_file()
    assert not [p.name for p in ws.runs.iterdir() if p.name.startswith(".")]
    versions = {p.name for p in (ws.published_store / "v").iterdir()}
    assert len(versions) == 4, versions  # each run's and score's current version; crash leftovers were cleaned


# ---------------------------------------------------------------------------------------------
# score --pred: the run, its scores and the comparison are one publication
PUB_WORLD = SynthConfig(scenes=2, seed=4, samples_per_scene=6, detector_presets=("strong",))
PUB_KILLS = 15
"""Kill points per variant (with and without --compare), stratified over the command's wall time."""


def _forked(args: list[str]) -> int:
    """Run ``fsbench ARGS`` in a forked child of this (already imported) interpreter; its pid."""
    pid = os.fork()
    if pid == 0:  # the child: the command, then out without the parent's cleanup
        code = 1
        try:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 1)
            os.dup2(null, 2)
            main(args, standalone_mode=False)
            code = 0
        finally:
            os._exit(code)
    return pid


def _forked_duration(args: list[str]) -> float:
    t0 = time.perf_counter()
    _, status = os.waitpid(_forked(args), 0)
    assert os.waitstatus_to_exitcode(status) == 0, args
    return time.perf_counter() - t0


def _check_published(ws: Workspace) -> None:
    """Every published run is complete and every published score is of the run beside it (the
    sha256 it records of the run's files and of gt are theirs); the comparison set is whole and
    of the scores beside it."""
    names = ws.run_names()
    assert {"base", "cmp", "plain"} <= set(names), names
    for name in names:
        pred, meta = read_run(ws, name)
        assert len(pred) and meta["name"] == name
        if ws.score(name, "foresight").exists():
            folder, _ = current_scores(ws, name, "foresight")
    folder = ws.scores("foresight")
    present = [f for f in ("comparison.parquet", "sample_deltas.parquet", "report.md", "horizons.png",
                           "epa_curve.png") if (folder / f).is_file()]
    assert len(present) == 5, present
    table = pq.read_table(folder / "comparison.parquet").to_pylist()
    for rec in (r for r in table if r["metric"] == "mAP"):
        summary = json.loads((ws.score(rec["run"], "foresight") / "metrics_summary.json").read_text())
        assert rec["value"] == summary["mean_ap"], (rec["run"], rec["value"], summary["mean_ap"])
    versions = {p.name for p in (ws.published_store / "v").iterdir()}
    live = {os.path.basename(os.readlink(p)) for p in [*ws.runs.iterdir(), *folder.iterdir()] if p.is_symlink()}
    assert live <= versions  # (what a killed command staged is removed by the next one)


def test_kill_9_of_score_publishes_run_and_scores_together(tmp_path: Path) -> None:
    data, work = tmp_path / "data", tmp_path / "work"
    write_world(PUB_WORLD, data, progress=False, workers=1)
    build_gt(data, PUB_WORLD.version, "val", work)
    ws = Workspace(work)
    sub = json.loads((data / "detections" / "strong_val.json").read_text())

    def submission(k: int) -> str:  # a different run each time: k boxes fewer per sample
        path = tmp_path / f"sub{k}.json"
        path.write_text(json.dumps(sub | {"results": {t: b[:max(len(b) - k, 1)] for t, b in sub["results"].items()}}))
        return str(path)

    def plain(k: int) -> list[str]:
        return ["score", "--work", str(work), "--pred", submission(k), "--name", "plain", "--no-progress"]

    def compared(k: int) -> list[str]:
        return ["score", "--work", str(work), "--pred", submission(k), "--name", "cmp", "--compare", "base",
                "--bootstrap", "10", "--no-progress"]

    _forked_duration(["score", "--work", str(work), "--pred", submission(0), "--name", "base", "--no-progress"])
    durations = {plain: _forked_duration(plain(0)), compared: _forked_duration(compared(0))}
    _check_published(ws)
    rng = random.Random(27)
    for command, duration in durations.items():
        for i in range(PUB_KILLS):
            pid = _forked(command(i + 1))
            time.sleep(duration * (i + rng.random()) / PUB_KILLS)  # stratified over the whole command
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            _check_published(ws)
    for command in durations:  # the next runs work, and clean what the killed ones left
        _forked_duration(command(0))
        _check_published(ws)
    live = {os.path.basename(os.readlink(p)) for p in [*ws.runs.iterdir(), *ws.scores("foresight").iterdir()]
            if p.is_symlink()}
    assert {p.name for p in (ws.published_store / "v").iterdir()} == live
