"""The public API (:mod:`fsbench.api`): docs/api.md's examples run; ``fsbench.score`` writes what
``fsbench score`` writes; ``evaluate`` gives the written numbers; runs round-trip; bad runs are
refused with one line and nothing written."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

import fsbench
from cli.main import main
from fsbench.errors import ConfigError, DataError
from fsbench.nuscenes.splits import version_of_split
from fsbench.predict import run_predict
from fsbench.runs.workspace import RESERVED_NAMES
from fsbench.synth.config import SynthConfig

ROOT = Path(__file__).resolve().parent.parent
WORLD = SynthConfig(scenes=2, samples_per_scene=20, detector_presets=("weak",))
"""The world of docs/api.md: two short val scenes and one simulated detector."""


def python_blocks(markdown: str) -> list[str]:
    """The ```python blocks of a Markdown text, in order."""
    return re.findall(r"^```python\n(.*?)^```", markdown, re.S | re.M)


def test_python_blocks_are_found() -> None:
    text = "a\n```python\nx = 1\n```\n```bash\nls\n```\n```python\ny = x\n```\n"
    assert python_blocks(text) == ["x = 1\n", "y = x\n"]


def test_docs_examples_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every example of docs/api.md, in order, in one empty folder (one namespace, as a reader
    pasting them into one session)."""
    blocks = python_blocks((ROOT / "docs" / "api.md").read_text())
    assert len(blocks) >= 5
    used = "\n".join(blocks)
    for function in fsbench.api.__all__:
        assert f"fsbench.{function}(" in used or function in ("Run", "Scores"), f"docs/api.md: no example of {function}"
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, object] = {}
    for i, block in enumerate(blocks):
        exec(compile(block, f"docs/api.md block {i + 1}", "exec"), namespace)
    assert (tmp_path / "work" / "scores" / "foresight" / "comparison.parquet").is_file()
    assert not (tmp_path / "work" / "runs" / "cv_bad").exists()


def test_import_loads_no_heavy_module() -> None:
    """``import fsbench`` gives the API without loading torch, pandas or the scorers."""
    code = ("import sys, fsbench; fsbench.score; heavy = [m for m in ('torch', 'pandas', 'pyarrow', "
            "'fsbench.eval.score') if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"
    assert sorted(fsbench.__all__) == sorted([*fsbench.api.__all__, "__version__"])


def test_version_of_split() -> None:
    assert version_of_split("mini_val") == "v1.0-mini"
    assert version_of_split("mini_train") == "v1.0-mini"
    assert version_of_split("test") == "v1.0-test"
    assert version_of_split("val") == "v1.0-trainval"
    assert version_of_split("my_custom_split") == "v1.0-trainval"


@pytest.fixture(scope="module")
def runs(synth_world, tmp_path_factory: pytest.TempPathFactory) -> tuple[fsbench.Run, fsbench.Run, Path]:
    """The ``cv`` run of the world's weak detections, that run with its forecasts slowed to half
    their displacement, and the WORK (ground truth only) that they were made in."""
    world = synth_world(WORLD)
    work = world.work("val", tmp_path_factory.mktemp("made") / "work")
    run_predict(work, world.detections("weak"), "cv", "cv", progress=False)
    cv = fsbench.read_run(work, "cv")
    start = cv.boxes[["translation_x", "translation_y"]].to_numpy()[:, None, None, :]
    return cv, dataclasses.replace(cv, trajs=start + 0.5 * (cv.trajs - start)), work


def _work_with(synth_world, dest: Path, *named: tuple[str, fsbench.Run]) -> Path:
    work = synth_world(WORLD).work("val", dest)
    for name, run in named:
        fsbench.write_run(work, name, run)
    return work


def _files(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (links to published versions followed), by relative path."""
    out = {}
    for root, _, names in os.walk(folder, followlinks=True):
        for n in names:
            path = Path(root) / n
            out[str(path.relative_to(folder))] = path.read_bytes()
    return out


def test_score_writes_what_the_cli_writes(synth_world, runs, tmp_path: Path) -> None:
    """The same runs in two WORKs, scored with a comparison by ``fsbench score`` and by
    ``fsbench.score``: the same files, every one byte for byte but metrics_summary.json's
    eval_time (a wall time; meta.json records the run's source, which both share, and no WORK
    path), and Scores holds the numbers of those files."""
    cv, slow, _ = runs
    by_cli = _work_with(synth_world, tmp_path / "cli", ("cv", cv), ("cv_slow", slow))
    by_api = _work_with(synth_world, tmp_path / "api", ("cv", cv), ("cv_slow", slow))
    result = CliRunner().invoke(main, ["score", "--work", str(by_cli), "--runs", "cv", "cv_slow", "--compare", "cv",
                                       "--bootstrap", "50", "--seed", "3", "--no-progress"])
    assert result.exit_code == 0, result.output
    scores = fsbench.score(by_api, ["cv", "cv_slow"], compare="cv", bootstrap=50, seed=3)
    assert scores.folder == by_api / "scores" / "foresight"
    cli_files, api_files = _files(by_cli / "scores" / "foresight"), _files(scores.folder)
    assert sorted(cli_files) == sorted(api_files)
    assert {"comparison.parquet", "report.md", "cv/meta.json", "cv_slow/forecast_summary.json",
            "cv_slow/detection.parquet"} <= set(api_files)
    differ = [name for name in cli_files if cli_files[name] != api_files[name]]
    assert sorted(differ) == ["cv/metrics_summary.json", "cv_slow/metrics_summary.json"]
    for name in differ:  # the devkit's layout records its evaluation's wall time (eval_time): all else equal
        cli, api = json.loads(cli_files[name]), json.loads(api_files[name])
        assert cli.pop("eval_time") >= 0 and api.pop("eval_time") >= 0
        assert cli == api
    assert _files(by_cli / "runs") == _files(by_api / "runs")

    folder = scores.folder
    for name in ("cv", "cv_slow"):
        written = json.loads((folder / name / "forecast_summary.json").read_text())["metrics"]
        detection = json.loads((folder / name / "metrics_summary.json").read_text())
        expected = {"mean_ap": detection["mean_ap"], "nd_score": detection["nd_score"], **written}
        np.testing.assert_equal(scores.summary(name), expected)
        assert np.isfinite(scores.summary(name)["epa/all"])
    _frames_equal(scores.detection, pd.concat([pd.read_parquet(folder / n / "detection.parquet") for n in ("cv", "cv_slow")]))
    _frames_equal(scores.forecast, pd.concat([pd.read_parquet(folder / n / "forecast.parquet") for n in ("cv", "cv_slow")]))
    _frames_equal(scores.comparison, pd.read_parquet(folder / "comparison.parquet"))
    with pytest.raises(ConfigError, match="was not scored here"):
        scores.summary("other")


def _frames_equal(got: pd.DataFrame, written: pd.DataFrame) -> None:
    """Equal values, column by column (the files store text columns dictionary-encoded)."""
    written = written.reset_index(drop=True)
    written = written.astype({c: object for c in written.columns if isinstance(written[c].dtype, pd.CategoricalDtype)})
    got = got.reset_index(drop=True)
    got = got.astype({c: object for c in got.columns if isinstance(got[c].dtype, pd.CategoricalDtype)})
    pd.testing.assert_frame_equal(got, written, check_dtype=False)


def test_evaluate_gives_the_written_numbers(synth_world, runs, tmp_path: Path) -> None:
    """``evaluate`` of a Run in memory: the numbers ``score`` writes for it, and nothing written."""
    _, slow, _ = runs
    work = _work_with(synth_world, tmp_path / "work", ("cv_slow", slow))
    before = _files(work)
    for profile in ("foresight", "uniad"):
        in_memory = fsbench.evaluate(work, slow, profile, name="cv_slow")
        assert _files(work) == before and in_memory.folder is None and in_memory.comparison is None
        written = fsbench.score(work, "cv_slow", profile=profile)
        np.testing.assert_equal(in_memory.summary("cv_slow"), written.summary("cv_slow"))
        _frames_equal(in_memory.detection, pd.read_parquet(written.folder / "cv_slow" / "detection.parquet"))
        _frames_equal(in_memory.forecast, pd.read_parquet(written.folder / "cv_slow" / "forecast.parquet"))
        before = _files(work)


def test_read_write_round_trip_is_lossless(runs) -> None:
    """read_run -> write_run -> read_run gives the same boxes, forecasts and meta (the name set
    to the new one); written back under its own name, the same meta.json, byte for byte."""
    cv, _, work = runs
    fsbench.write_run(work, "copy", cv)
    copy = fsbench.read_run(work, "copy")
    pd.testing.assert_frame_equal(copy.boxes, cv.boxes)
    assert copy.trajs.dtype == np.float64 and copy.trajs.shape == cv.trajs.shape
    np.testing.assert_array_equal(copy.trajs, cv.trajs)
    np.testing.assert_array_equal(copy.probs, cv.probs)
    assert copy.meta == {**cv.meta, "name": "copy"}
    written = (work / "runs" / "cv" / "meta.json").read_bytes()
    fsbench.write_run(work, "cv", copy)
    assert (work / "runs" / "cv" / "meta.json").read_bytes() == written

    boxes = cv.boxes.copy()
    boxes.loc[3, "velocity_x"] = np.nan  # an unknown velocity: allowed, and kept as NaN
    detection_only = dataclasses.replace(cv, boxes=boxes, trajs=None, probs=None)
    fsbench.write_run(work, "boxes", detection_only)
    back = fsbench.read_run(work, "boxes")
    assert back.trajs is None and back.probs is None and "forecast" not in back.meta
    pd.testing.assert_frame_equal(back.boxes, boxes)
    assert np.isnan(back.boxes.loc[3, "velocity_x"])


def _broken(run: fsbench.Run, what: str) -> fsbench.Run:
    boxes = run.boxes.copy()
    if what == "nan translation":
        boxes.loc[7, "translation_y"] = np.nan
        return dataclasses.replace(run, boxes=boxes)
    if what == "unknown class":
        boxes.loc[2, "detection_name"] = "unicorn"
        return dataclasses.replace(run, boxes=boxes)
    if what == "negative score":
        boxes.loc[4, "detection_score"] = -0.5
        return dataclasses.replace(run, boxes=boxes)
    if what == "missing column":
        return dataclasses.replace(run, boxes=boxes.drop(columns="size_w"))
    if what == "trajs rows":
        return dataclasses.replace(run, trajs=run.trajs[1:])
    if what == "trajs xy":
        return dataclasses.replace(run, trajs=run.trajs[..., :1])
    if what == "probs shape":
        return dataclasses.replace(run, probs=run.probs[:, None])
    if what == "nan trajs":
        trajs = run.trajs.copy()
        trajs[5, 0, 3, 0] = np.inf
        return dataclasses.replace(run, trajs=trajs)
    if what == "trajs alone":
        return dataclasses.replace(run, probs=None)
    if what == "meta not json":
        return dataclasses.replace(run, meta={**run.meta, "note": object()})
    raise AssertionError(what)


@pytest.mark.parametrize(("what", "error", "message"), [
    ("nan translation", DataError, "row 7 translation holds a NaN or infinite value"),
    ("unknown class", DataError, "detection_name 'unicorn' is not a detection class"),
    ("negative score", DataError, "row 4 detection_score must be finite and >= 0"),
    ("missing column", DataError, re.escape("missing columns ['size_w']")),
    ("trajs rows", DataError, r"trajs has shape \(\d+, 1, 12, 2\); it must be \(n, M, T, 2\) with n = "),
    ("trajs xy", DataError, r"trajs has shape \(\d+, 1, 12, 1\)"),
    ("probs shape", DataError, r"probs has shape \(\d+, 1, 1\); it must be \(n, M\)"),
    ("nan trajs", DataError, "row 5 trajs holds a NaN or infinite value"),
    ("trajs alone", DataError, "trajs and probs go together"),
    ("meta not json", DataError, "meta does not serialise as JSON"),
])
def test_write_run_refuses_bad_runs(runs, what: str, error: type, message: str) -> None:
    """Each refusal is one line naming the run, the box and the field, as the CLI's import gives,
    and WORK is left byte for byte as it was; ``evaluate`` refuses the same runs."""
    cv, _, work = runs
    before = _files(work)
    bad = _broken(cv, what)
    with pytest.raises(error, match=f"^run bad: {message}") as caught:
        fsbench.write_run(work, "bad", bad)
    assert "\n" not in str(caught.value)
    assert _files(work) == before and not (work / "runs" / "bad").exists()
    with pytest.raises(error, match=f"^run probe: {message}"):
        fsbench.evaluate(work, bad, name="probe")


def test_write_run_refuses_bad_names(runs) -> None:
    cv, _, work = runs
    before = _files(work)
    for name in [sorted(RESERVED_NAMES)[0], "../escape", ""]:
        with pytest.raises(ConfigError, match="^run name ") as caught:
            fsbench.write_run(work, name, cv)
        assert "\n" not in str(caught.value)
    assert _files(work) == before


def test_build_gt_refuses_unknown_options(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"^build_gt: unknown options \['future_step'\]; known: maps, progress, "):
        fsbench.build_gt(tmp_path / "data", tmp_path / "work", future_step=6)
    assert not (tmp_path / "work").exists()
