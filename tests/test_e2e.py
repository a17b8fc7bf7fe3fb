"""Every command end to end through the CLI (click's CliRunner) on a tiny synthetic world:
synth -> check -> build-gt -> anchors -> predict x3 -> score --compare; and ``fsbench demo``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

import fsbench.demo
from cli.main import main
from fsbench.synth.config import SynthConfig

TINY = SynthConfig(scenes=2, seed=11, samples_per_scene=16, detector_presets=("strong",))


def _ok(runner: CliRunner, args: list[str]) -> str:
    res = runner.invoke(main, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return res.output


def test_every_command(tmp_path: Path) -> None:
    runner = CliRunner()
    data, work = tmp_path / "data", tmp_path / "work"
    _ok(runner, ["synth", "--out", str(data), "--scenes", "2", "--seed", "11", "--samples-per-scene", "16",
                 "--detector", "strong", "--workers", "1", "--no-progress"])
    assert "all references resolved" in _ok(runner, ["check", "--dataroot", str(data), "--split", "val"])
    _ok(runner, ["build-gt", "--dataroot", str(data), "--split", "val", "--work", str(work)])
    _ok(runner, ["anchors", "--work", str(work), "--modes", "6"])
    det = str(data / "detections" / "strong_val.json")
    for model, name in (("cv", "baseline"), ("stationary", "stationary"), ("anchors", "anchors")):
        out = _ok(runner, ["predict", "--work", str(work), "--detections", det, "--model", model, "--name", name,
                           "--no-progress"])
        assert f"{name}: {model} forecasts" in out and f"wrote {work / 'runs' / name}" in out
    meta = json.loads((work / "runs" / "anchors" / "meta.json").read_text())
    assert meta["forecast"]["modes"] == 6 and meta["model"]["name"] == "anchors"
    out = _ok(runner, ["score", "--work", str(work), "--compare", "baseline", "--bootstrap", "20"])
    table = out[out.index("run "):]
    for name in ("baseline", "stationary", "anchors"):
        assert f"\n{name} " in table
    assert "minADE" in table and "EPA" in table
    assert (work / "scores" / "foresight" / "comparison.parquet").is_file()

    # predict's errors: one line, exit status 1, no run left
    res = runner.invoke(main, ["predict", "--work", str(work), "--detections", det, "--model", "kalman", "--name", "x"])
    assert res.exit_code == 1
    assert "Error: unknown model 'kalman'; known: anchors, cv, foresight, stationary, tf, or a plug-in pkg.module:factory" in res.output
    res = runner.invoke(main, ["predict", "--work", str(work), "--detections", det, "--model",
                               "tests.predict.plugin_model:factory", "--name", "x", "--config", '{"fail_at": 2}'])
    assert res.exit_code == 1 and "raised RuntimeError: the tracker lost its state" in res.output
    res = runner.invoke(main, ["predict", "--work", str(work), "--detections", det, "--model", "cv", "--name", "x",
                               "--config", "{oops"])
    assert res.exit_code == 1 and "--config: not valid JSON" in res.output
    assert not (work / "runs" / "x").exists()


def test_plugin_through_the_cli(tmp_path: Path) -> None:
    runner = CliRunner()
    data, work = tmp_path / "data", tmp_path / "work"
    _ok(runner, ["synth", "--out", str(data), "--scenes", "1", "--samples-per-scene", "14", "--detector", "strong",
                 "--workers", "1", "--no-progress"])
    _ok(runner, ["build-gt", "--dataroot", str(data), "--split", "val", "--work", str(work)])
    out = _ok(runner, ["predict", "--work", str(work), "--detections", str(data / "detections" / "strong_val.json"),
                       "--model", "tests.predict.plugin_model:factory", "--name", "torch", "--config", '{"modes": 3}',
                       "--no-progress"])
    assert "(3 modes x 12 steps)" in out
    out = _ok(runner, ["score", "--work", str(work), "--runs", "torch"])
    assert "forecast (foresight) all:" in out


def test_demo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fsbench.demo, "DEMO_WORLD", TINY)
    monkeypatch.setattr(fsbench.demo, "default_workers", lambda: 1)
    out = _ok(CliRunner(), ["demo", "--work", str(tmp_path / "demo"), "--bootstrap", "50", "--no-progress"])
    for line in ("synth: 2 scenes x 16 samples", "build-gt:", "anchors:", "predict cv -> run baseline",
                 "predict stationary -> run stationary", "predict anchors -> run anchors",
                 "minADE (m) of matched moving vehicles by motion label"):
        assert line in out
    for name in ("baseline", "stationary", "anchors"):
        assert (tmp_path / "demo" / "scores" / "foresight" / name / "forecast_pairs.parquet").is_file()
    assert (tmp_path / "demo" / "scores" / "foresight" / "report.md").is_file()


def test_help_has_examples() -> None:
    for cmd in ("predict", "demo"):
        out = _ok(CliRunner(), [cmd, "--help"])
        assert "Example:" in out and f"fsbench {cmd} " in out
