"""fsbench as a hostile or careless user meets it (issue 12's nine findings, one test each):
nothing lost, no crash, no wrong number, one-line errors, a lock per WORK."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.errors import ConfigError, DataError
from fsbench.gt.build import build_gt
from fsbench.io.atomic import atomic_directory
from fsbench.runs import Workspace, check_name
from fsbench.runs.submission import read_submission
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world
from tests.helpers.outputs import outputs_sha256

WORLD = SynthConfig(scenes=2, seed=5, samples_per_scene=8, detector_presets=("strong",))
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("robust")
    write_world(WORLD, base / "world", progress=False, workers=1)
    build_gt(base / "world", WORLD.version, "val", base / "gt-work")
    return base / "world", base / "gt-work"


@pytest.fixture()
def work(world: tuple[Path, Path], tmp_path: Path) -> Path:
    """A fresh WORK with the world's ground truth."""
    dst = tmp_path / "work"
    shutil.copytree(world[1] / "gt", dst / "gt")
    return dst


def _sub(world: tuple[Path, Path]) -> dict:
    return json.loads((world[0] / "detections" / "strong_val.json").read_text())


def _score(*args: str) -> tuple[int, str]:
    res = CliRunner().invoke(main, ["score", *args])
    return res.exit_code, res.output


def _one_line_error(code: int, out: str) -> str:
    assert code == 1, out
    lines = out.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "Traceback" not in out, out
    return lines[0]


# 1 --------------------------------------------------------------------------------------------
def test_failed_score_keeps_the_earlier_run(world, work: Path, tmp_path: Path) -> None:
    good = world[0] / "detections" / "strong_val.json"
    assert _score("--work", str(work), "--pred", str(good), "--name", "mine")[0] == 0
    before = (work / "runs" / "mine" / "predictions.parquet").read_bytes()
    sub = _sub(world)
    sub["results"]["f" * 32] = []
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(sub))
    line = _one_line_error(*_score("--work", str(work), "--pred", str(bad), "--name", "mine"))
    assert "not samples of the ground truth's split" in line
    assert (work / "runs" / "mine" / "predictions.parquet").read_bytes() == before
    assert sorted(p.name for p in (work / "runs").iterdir()) == ["mine"]
    versions = sorted(p.name for p in (work / ".published" / "v").iterdir())  # the run's and its scores' only
    assert versions == sorted(os.path.basename(os.readlink(p)) for p in (work / "runs" / "mine",
                                                                         work / "scores" / "foresight" / "mine"))
    assert _score("--work", str(work), "--runs", "mine")[0] == 0


def test_score_without_ground_truth_creates_nothing(world, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    line = _one_line_error(*_score("--work", str(empty), "--pred", str(world[0] / "detections" / "strong_val.json"),
                                   "--name", "x"))
    assert "gt does not exist" in line and list(empty.iterdir()) == []


# 2 --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("where", ["box", "meta", "top"])
def test_deep_nesting_is_an_error_not_a_crash(world, work: Path, tmp_path: Path, where: str) -> None:
    text = (world[0] / "detections" / "strong_val.json").read_text()
    deep = "[" * 100_000 + "]" * 100_000
    if where == "box":
        text = text.replace('"sample_token"', f'"junk": {deep}, "sample_token"', 1)
    elif where == "meta":
        text = text.replace('"meta":{', f'"meta":{{"junk": {deep}, ', 1)
    else:
        text = deep
    path = tmp_path / "deep.json"
    path.write_text(text)
    # in a child process: a stack overflow would kill it (rc 139) instead of failing a test
    code = ("import sys; from cli.main import main; "
            "sys.exit(main(['score', '--work', sys.argv[1], '--pred', sys.argv[2], '--name', 'deep'], "
            "standalone_mode=True))")
    out = subprocess.run([sys.executable, "-c", code, str(work), str(path)], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert out.returncode == 1, (out.returncode, out.stderr[-500:])
    assert "Error: " in out.stderr and "Traceback" not in out.stderr
    assert ("nested too deeply" in out.stderr) if where != "box" else ("deep.json" in out.stderr)


# 3 --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("indent", "old", "new"), [
    (2, '"translation": [\n          ', '"translation": [\n     5    '),  # a stray digit in the indentation
    (None, ', 1.6]', ', 1 1.6]'),  # a space inside a number
    (None, '"detection_score": 0', '"detection_score": .0'),
    (2, '"detection_score": 0', '"detection_score": 00'),
    (None, '"detection_score": 0', '"detection_score": +0'),
])
def test_malformed_numbers_are_refused(world, tmp_path: Path, indent: int | None, old: str, new: str) -> None:
    sub = _sub(world)
    token = next(t for t, b in sub["results"].items() if b)
    sub["results"][token][0]["size"] = [1.9, 4.5, 1.6]
    text = json.dumps(sub, indent=indent)
    assert old in text
    path = tmp_path / "num.json"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(DataError, match="not valid JSON"):
        read_submission(path)


# 4 --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("column", "value", "message"), [
    ("translation_x", float("nan"), "translation holds a NaN or infinite value"),
    ("translation_y", None, "column translation_y is null"),
    ("size_w", 0.0, r"size must be > 0"),
    ("velocity_x", float("inf"), "velocity is infinite"),
    ("rotation_w", "zero", "rotation is the zero quaternion"),
    ("detection_score", "text", "column detection_score must hold numbers, found string"),
    ("sample_token", None, "column sample_token is null"),
])
def test_parquet_submissions_get_the_json_checks(world, work: Path, tmp_path: Path, column: str, value: object,
                                                 message: str) -> None:
    good = world[0] / "detections" / "strong_val.json"
    assert _score("--work", str(work), "--pred", str(good), "--name", "ref")[0] == 0
    table = pq.read_table(work / "runs" / "ref" / "predictions.parquet")
    if value == "zero":
        for c in ("rotation_w", "rotation_x", "rotation_y", "rotation_z"):
            col = table.column(c).to_numpy().copy()
            col[3] = 0.0
            table = table.set_column(table.column_names.index(c), c, pa.array(col))
    else:
        values = table.column(column).to_pylist()
        values[3] = value
        typ = pa.string() if isinstance(value, str) else table.schema.field(column).type
        table = table.set_column(table.column_names.index(column), column,
                                 pa.array([str(v) for v in values] if isinstance(value, str) else values, typ))
    path = tmp_path / "bad.parquet"
    pq.write_table(table, path)
    line = _one_line_error(*_score("--work", str(work), "--pred", str(path), "--name", "pq"))
    assert "bad.parquet" in line and __import__("re").search(message, line), line
    assert not (work / "runs" / "pq").exists()


# 5 --------------------------------------------------------------------------------------------
def test_leftovers_of_crashed_writes_are_ignored_and_cleaned(world, work: Path) -> None:
    good = world[0] / "detections" / "strong_val.json"
    assert _score("--work", str(work), "--pred", str(good), "--name", "baseline")[0] == 0
    runs = work / "runs"
    for junk in (".baseline.abcd1234.tmp", ".baseline.old", f".baseline.v{'0' * 32}", f".other.v{'1' * 32}"):
        (runs / junk).mkdir()
        (runs / junk / "meta.json").write_text("{}")
    assert Workspace(work).run_names() == ["baseline"]
    code, out = _score("--work", str(work), "--compare", "baseline", "--bootstrap", "10")
    assert code == 0, out
    (work / ".published" / "v" / "run-baseline-crashed").mkdir()  # a version a killed command staged
    assert _score("--work", str(work), "--pred", str(good), "--name", "baseline")[0] == 0
    assert sorted(p.name for p in runs.iterdir()) == ["baseline"]  # a new generation: the junk was not carried over
    live = {os.path.basename(os.readlink(p)) for p in (*runs.iterdir(), *(work / "scores" / "foresight").iterdir())
            if p.is_symlink()}
    assert {p.name for p in (work / ".published" / "v").iterdir()} == live
    assert [p.name for p in (work / ".published").iterdir() if p.name.startswith("g")] == [
        os.readlink(work / ".published" / "current")]


def test_a_published_directory_is_always_complete(tmp_path: Path) -> None:
    target = tmp_path / "out"
    with atomic_directory(target) as tmp:
        (tmp / "a").write_text("1")
    assert target.is_symlink() and (target / "a").read_text() == "1"
    with pytest.raises(RuntimeError), atomic_directory(target, overwrite=True) as tmp:
        (tmp / "a").write_text("2")
        raise RuntimeError("crash while writing")
    assert (target / "a").read_text() == "1" and len(list(tmp_path.iterdir())) == 2
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / "a").write_text("old")
    with atomic_directory(legacy, overwrite=True) as tmp:  # a plain directory of an older fsbench
        (tmp / "a").write_text("new")
    assert (legacy / "a").read_text() == "new" and len(list(tmp_path.iterdir())) == 4


# 6 --------------------------------------------------------------------------------------------
def test_a_second_command_on_the_same_work_fails_clearly(world, work: Path) -> None:
    good = world[0] / "detections" / "strong_val.json"
    with Workspace(work).lock("fsbench score (test)"):
        line = _one_line_error(*_score("--work", str(work), "--pred", str(good), "--name", "x"))
    assert f"{work} is in use by pid {os.getpid()} (fsbench score (test)" in line and "wait for it" in line
    assert not (work / "runs").exists()
    assert _score("--work", str(work), "--pred", str(good), "--name", "x")[0] == 0  # freed


# 7 --------------------------------------------------------------------------------------------
def test_one_line_errors(world, work: Path, tmp_path: Path) -> None:
    good = world[0] / "detections" / "strong_val.json"
    sub = _sub(world)
    token = next(t for t, b in sub["results"].items() if b)
    sub["results"][token][0]["detection_score"] = 10 ** 400
    huge = tmp_path / "huge.json"
    huge.write_text(json.dumps(sub))
    assert "[0].detection_score: the integer 1000" in _one_line_error(
        *_score("--work", str(work), "--pred", str(huge), "--name", "x"))
    assert "use at most 100 letters" in _one_line_error(
        *_score("--work", str(work), "--pred", str(good), "--name", "n" * 300))
    (work / "gt" / "meta.json").resolve().write_text("[1, 2]")
    assert "expected a JSON object, found a list" in _one_line_error(
        *_score("--work", str(work), "--pred", str(good), "--name", "x"))


def test_build_gt_into_a_file_is_one_line(world, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    res = CliRunner().invoke(main, ["build-gt", "--dataroot", str(world[0]), "--work", str(blocker / "sub")])
    assert "a file is in the way" in _one_line_error(res.exit_code, res.output)


def test_wrong_run_meta_type_and_null_token(world, work: Path, tmp_path: Path) -> None:
    good = world[0] / "detections" / "strong_val.json"
    assert _score("--work", str(work), "--pred", str(good), "--name", "r")[0] == 0
    meta = (work / "runs" / "r" / "meta.json").resolve()
    saved = meta.read_text()
    meta.write_text('"a string"')
    assert "expected a JSON object, found a str" in _one_line_error(*_score("--work", str(work), "--runs", "r"))
    meta.write_text(saved)
    table = pq.read_table(work / "runs" / "r" / "predictions.parquet")
    tokens = table.column("sample_token").to_pylist()
    tokens[0] = None
    table = table.set_column(0, "sample_token", pa.array(tokens, pa.string()))
    path = tmp_path / "null.parquet"
    pq.write_table(table, path)
    assert "row 0 column sample_token is null" in _one_line_error(
        *_score("--work", str(work), "--pred", str(path), "--name", "n"))


def test_plugin_that_raises_at_import(world, work: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "broken_plugin.py").write_text("raise RuntimeError('bad plug-in')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    res = CliRunner().invoke(main, ["predict", "--work", str(work), "--detections",
                                    str(world[0] / "detections" / "strong_val.json"), "--model",
                                    "broken_plugin:factory", "--name", "p", "--no-progress"])
    assert "importing module 'broken_plugin' raised RuntimeError: bad plug-in" in _one_line_error(
        res.exit_code, res.output)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_read_only_work(world, work: Path) -> None:
    work.chmod(0o555)
    try:
        line = _one_line_error(*_score("--work", str(work), "--pred", str(world[0] / "detections" / "strong_val.json"),
                                       "--name", "x"))
        assert "cannot write there" in line
    finally:
        work.chmod(0o755)


# 8 --------------------------------------------------------------------------------------------
def test_duplicate_keys_are_refused(world, tmp_path: Path) -> None:
    text = (world[0] / "detections" / "strong_val.json").read_text()
    token = next(t for t, b in _sub(world)["results"].items() if b)
    twice = tmp_path / "twice.json"
    twice.write_text(text.replace('"results":{', f'"results":{{"{token}":[],', 1))
    with pytest.raises(DataError, match=f"the key '{token}' is given twice in one object"):
        read_submission(twice)
    inner = tmp_path / "inner.json"
    inner.write_text(text.replace('"detection_score":', '"detection_score":0.99,"detection_score":', 1))
    with pytest.raises(DataError, match="the key 'detection_score' is given twice"):
        read_submission(inner)


def test_demo_refuses_a_work_dir_it_did_not_make(work: Path) -> None:
    res = CliRunner().invoke(main, ["demo", "--work", str(work), "--no-progress"])
    assert "holds files the demo did not make" in _one_line_error(res.exit_code, res.output)
    assert sorted(p.name for p in work.iterdir()) == ["gt"]
    assert main.commands["demo"].params[0].default == Path("fsbench-demo")


def test_names_with_a_newline_are_refused() -> None:
    with pytest.raises(ConfigError):
        check_name("run\n")
    with pytest.raises(ConfigError):
        check_name("x" * 101)
    assert check_name("a.b-c_1") == "a.b-c_1"


def test_outputs_follow_the_umask(world, work: Path) -> None:
    assert _score("--work", str(work), "--pred", str(world[0] / "detections" / "strong_val.json"), "--name", "u")[0] == 0
    umask = os.umask(0)
    os.umask(umask)
    folder = (work / "runs" / "u").resolve()
    assert stat.S_IMODE(folder.stat().st_mode) == 0o777 & ~umask
    assert stat.S_IMODE((folder / "meta.json").stat().st_mode) == 0o666 & ~umask


# 9 --------------------------------------------------------------------------------------------
def test_scores_are_kept_per_profile(world, work: Path) -> None:
    good = world[0] / "detections" / "strong_val.json"
    assert _score("--work", str(work), "--pred", str(good), "--name", "d", "--profile", "foresight")[0] == 0
    assert _score("--work", str(work), "--runs", "d", "--profile", "nuscenes-detection")[0] == 0
    for profile in ("foresight", "nuscenes-detection"):
        meta = json.loads((work / "scores" / profile / "d" / "meta.json").read_text())
        assert meta["profile"] == profile
    a = json.loads((work / "scores" / "foresight" / "d" / "metrics_summary.json").read_text())
    b = json.loads((work / "scores" / "nuscenes-detection" / "d" / "metrics_summary.json").read_text())
    assert np.isclose(a["mean_ap"], b["mean_ap"])


# ----------------------------------------------------------------------------------------------
# A failed command leaves every earlier output byte for byte: runs, scores, gt, anchors and the
# comparison set (tests.helpers.outputs.outputs_sha256 before and after).
@pytest.fixture(scope="module")
def published_template(world, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A WORK with gt, runs base and other scored under foresight, their comparison, and anchors."""
    dst = tmp_path_factory.mktemp("published") / "work"
    shutil.copytree(world[1] / "gt", dst / "gt")
    good = world[0] / "detections" / "strong_val.json"
    assert _score("--work", str(dst), "--pred", str(good), "--name", "base")[0] == 0
    sub = _sub(world)
    fewer = dst.parent / "fewer.json"
    fewer.write_text(json.dumps(sub | {"results": {t: b[:-1] for t, b in sub["results"].items()}}))
    code, out = _score("--work", str(dst), "--pred", str(fewer), "--name", "other", "--compare", "base",
                       "--bootstrap", "10")
    assert code == 0, out
    res = CliRunner().invoke(main, ["anchors", "--work", str(dst), "--no-progress"])
    assert res.exit_code == 0, res.output
    return dst


@pytest.fixture()
def published(published_template: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "work"
    shutil.copytree(published_template, dst, symlinks=True)
    return dst


def _refused(work: Path, args: list[str], message: str) -> str:
    """Run ``fsbench ARGS``: rc 1, one line containing ``message``, every earlier output unchanged."""
    before = outputs_sha256(work)
    assert any(k.startswith("scores/foresight/comparison") for k in before) and "anchors/anchors.parquet" in before
    res = CliRunner().invoke(main, args)
    line = _one_line_error(res.exit_code, res.output)
    assert message in line, line
    assert outputs_sha256(work) == before
    return line


def test_import_format_holes_are_one_line(world, published: Path, tmp_path: Path) -> None:
    from fsbench.formats import export_run

    good = tmp_path / "good.json"
    res = CliRunner().invoke(main, ["predict", "--work", str(published), "--detections",
                                    str(world[0] / "detections" / "strong_val.json"), "--model", "cv", "--name", "cv",
                                    "--no-progress"])
    assert res.exit_code == 0, res.output
    export_run(published, "cv", "uniad", good)
    text = good.read_text()
    doc = json.loads(text)
    token, boxes = next((t, b) for t, b in doc["results"].items() if len(b) > 1)
    twice = text.replace('"results": {', f'"results": {{"{token}": [], ', 1)
    cases = {
        "twice": (twice, f"the key '{token}' is given twice in one object"),
        "string": (text.replace('"detection_score": ', '"detection_score": "0.95", "x": ', 1),
                   "detection_score"),
        "bool": (text.replace('"detection_score": ', '"detection_score": true, "x": ', 1), "detection_score"),
        "huge": (text.replace('"detection_score": ', '"detection_score": 1e400, "x": ', 1), "detection_score"),
    }
    for case, (body, message) in cases.items():
        bad = tmp_path / f"{case}.json"
        bad.write_text(body)
        line = _refused(published, ["score", "--work", str(published), "--pred", str(bad), "--format", "uniad",
                                    "--name", "base"], message)
        assert str(bad) in line, line


def test_replacing_a_run_drops_its_scores_and_comparison_together(world, published: Path) -> None:
    from fsbench.runs.publish import current_scores

    assert current_scores(published, "base", "foresight")[1]["inputs"]["run_sha256"]
    res = CliRunner().invoke(main, ["predict", "--work", str(published), "--detections",
                                    str(world[0] / "detections" / "strong_val.json"), "--model", "cv", "--name", "base",
                                    "--no-progress"])
    assert res.exit_code == 0, res.output
    folder = published / "scores" / "foresight"
    assert not (folder / "base").exists() and (folder / "other").is_dir()
    assert not any((folder / f).exists() for f in ("comparison.parquet", "report.md", "horizons.png"))


def test_stale_scores_are_refused_by_every_consumer(world, published: Path, tmp_path: Path) -> None:
    from fsbench.compare import compare

    meta = published / "scores" / "foresight" / "base" / "meta.json"
    recorded = json.loads(meta.read_text())["inputs"]
    assert set(recorded["run_sha256"]) == {"predictions.parquet", "meta.json"}
    assert set(recorded["gt_sha256"]) == {"samples.parquet", "boxes.parquet"}
    res = CliRunner().invoke(main, ["build-gt", "--dataroot", str(world[0]), "--work", str(published),
                                    "--future-steps", "6", "--no-progress"])
    assert res.exit_code == 0, res.output  # a new ground truth: every score is of the old one
    rescore = f"rescore: `fsbench score --work {published} --runs base --profile foresight`"
    sample = pq.read_table(published / "gt" / "samples.parquet").column("sample_token")[0].as_py()
    _refused(published, ["render", "--work", str(published), "--run", "base", "--sample", sample, "--out",
                         str(tmp_path / "r")], rescore)
    line = _refused(published, ["render", "--work", str(published), "--run", "base", "--worst", "1", "--out",
                                str(tmp_path / "r")], rescore)
    assert "WORK/gt changed since it was scored" in line
    before = outputs_sha256(published)  # (score --compare rescores what it compares; the library's compare reads)
    with pytest.raises(DataError, match="is stale: WORK/gt changed since it was scored") as err:
        compare(published, ["other"], "base", "foresight", n_resamples=10)
    assert rescore in str(err.value) and outputs_sha256(published) == before
    assert not (tmp_path / "r").exists()
    assert _score("--work", str(published), "--runs", "base", "other", "--compare", "base", "--bootstrap", "10")[0] == 0


def test_scores_of_an_older_fsbench_are_stale(published: Path, tmp_path: Path) -> None:
    meta = (published / "scores" / "foresight" / "base" / "meta.json").resolve()
    data = json.loads(meta.read_text())
    del data["inputs"]["run_sha256"]
    meta.write_text(json.dumps(data))
    _refused(published, ["render", "--work", str(published), "--run", "base", "--worst", "1", "--out",
                         str(tmp_path / "r")], "scored by an older fsbench")


@pytest.mark.parametrize("name", ["comparison.parquet", "report.md", "epa_curve.png", "Horizons.PNG",
                                  "sample_deltas.parquet"])
def test_run_names_of_files_beside_the_scores_are_refused(world, published: Path, name: str) -> None:
    good = str(world[0] / "detections" / "strong_val.json")
    message = f"run name {name!r}: fsbench writes a file of that name beside the runs' scores"
    _refused(published, ["score", "--work", str(published), "--pred", good, "--name", name], message)
    _refused(published, ["import", good, "--work", str(published), "--name", name], message)
    _refused(published, ["predict", "--work", str(published), "--detections", good, "--model", "cv", "--name", name,
                         "--no-progress"], message)


def test_demo_takes_the_lock_before_writing(work: Path) -> None:
    empty = work.parent / "empty"
    empty.mkdir()
    with Workspace(empty).lock("fsbench build-gt (test)"):
        res = CliRunner().invoke(main, ["demo", "--work", str(empty), "--no-progress"])
        assert "is in use by" in _one_line_error(res.exit_code, res.output)
    assert [p.name for p in empty.iterdir()] == [".fsbench.lock"]  # no marker: the WORK is not the demo's


def test_a_marker_does_not_make_a_real_work_the_demos(world, published: Path) -> None:
    from fsbench.demo import MARKER

    (published / MARKER).write_text("made by fsbench demo\n")  # left by a demo killed before it wrote anything
    _refused(published, ["demo", "--work", str(published), "--no-progress"], "holds files the demo did not make")


@pytest.mark.parametrize(("config", "message"), [
    ('{"steps": 1000000}', "model cv: steps must be an integer in [1, 40] (forecast steps), got 1000000"),
    ('{"steps": true}', "model cv: steps must be an integer in [1, 40]"),
    ('{"step_s": 1e300}', "model cv: step_s must be a number in (0, 10]"),
])
def test_model_options_out_of_range(world, published: Path, config: str, message: str) -> None:
    _refused(published, ["predict", "--work", str(published), "--detections",
                         str(world[0] / "detections" / "strong_val.json"), "--model", "cv", "--name", "base",
                         "--config", config, "--no-progress"], message)


def test_profile_options_out_of_range(world, published: Path, tmp_path: Path) -> None:
    from fsbench.eval.profiles import load_profile

    data = load_profile("foresight").to_json()
    data["forecast"]["future_steps"] = 10 ** 9
    path = tmp_path / "huge.json"
    path.write_text(json.dumps(data))
    _refused(published, ["score", "--work", str(published), "--runs", "base", "--profile", str(path)],
             "forecast.future_steps must be an integer in [1, 40]")


def test_parquet_integers_beyond_the_schema_are_refused(world, published: Path, tmp_path: Path) -> None:
    table = pq.read_table(published / "runs" / "base" / "predictions.parquet")
    for column in ("num_pts", "track_id"):
        values = pa.array([2 ** 63] + [1] * (table.num_rows - 1), pa.uint64())
        t = table.drop_columns([c for c in (column,) if c in table.column_names]).append_column(column, values)
        path = tmp_path / f"{column}.parquet"
        pq.write_table(t, path)
        _refused(published, ["score", "--work", str(published), "--pred", str(path), "--name", "base"],
                 f"row 0 {column} 9223372036854775808 does not fit the schema's int64")


@pytest.mark.parametrize(("value", "message"), [
    ("123456789012345678901234567890", "beyond 64 bits"),
    ('"\\ud800"', "lone surrogate"),
])
def test_submission_meta_beyond_json(world, published: Path, tmp_path: Path, value: str, message: str) -> None:
    text = (world[0] / "detections" / "strong_val.json").read_text()
    bad = tmp_path / "meta.json"
    bad.write_text(text.replace('"meta":{', f'"meta":{{"extra":{value},', 1))
    assert bad.read_text() != text
    line = _refused(published, ["score", "--work", str(published), "--pred", str(bad), "--name", "base"], "meta")
    assert str(bad) in line and "a bug?" not in line


def test_a_work_path_that_is_not_utf8(world, tmp_path: Path) -> None:
    work = os.fsdecode(os.fsencode(str(tmp_path)) + b"/w\xff")
    line = _one_line_error(*_score("--work", work, "--pred", str(world[0] / "detections" / "strong_val.json"),
                                   "--name", "x"))
    assert "the path is not valid UTF-8" in line and "a bug?" not in line


def test_disk_full_names_the_file(world, published: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    import fsbench.io.atomic

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(fsbench.io.atomic.os, "fsync", full)
    line = _refused(published, ["score", "--work", str(published), "--pred",
                                str(world[0] / "detections" / "strong_val.json"), "--name", "base"],
                    "No space left on device (writing): ")
    assert str(published / ".published") in line


def test_anchors_hint_names_the_work_given(world, published: Path, tmp_path: Path) -> None:
    elsewhere = tmp_path / "elsewhere" / "anchors" / "anchors.parquet"
    _refused(published, ["predict", "--work", str(published), "--detections",
                         str(world[0] / "detections" / "strong_val.json"), "--model", "anchors", "--name", "a",
                         "--config", json.dumps({"anchors": str(elsewhere)}), "--no-progress"],
             f"run `fsbench anchors --work {published}` first")


def test_ablate_given_one_work_twice_does_not_lock_itself_out(published: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    import fsbench.ablate.run

    def reached(options: object) -> None:
        raise DataError("reached the ablation under both locks")

    monkeypatch.setattr(fsbench.ablate.run, "ablate", reached)
    dets = str(published / "gt" / "meta.json")
    res = CliRunner().invoke(main, ["ablate", "--work-train", str(published), "--work-val", str(published),
                                    "--detections-train", dets, "--detections-val", dets, "--table", "5",
                                    "--no-progress"])
    assert "reached the ablation under both locks" in _one_line_error(res.exit_code, res.output)


def test_check_lists_no_hidden_version_folders(world, tmp_path: Path) -> None:
    root = tmp_path / "data"
    shutil.copytree(world[0] / WORLD.version, root / WORLD.version)
    shutil.copytree(world[0] / WORLD.version, root / f".{WORLD.version}.partial")
    res = CliRunner().invoke(main, ["check", "--dataroot", str(root), "--version", "v9"])
    line = _one_line_error(res.exit_code, res.output)
    assert f"(found: {WORLD.version});" in line and ".partial" not in line
