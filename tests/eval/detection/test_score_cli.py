"""Reading submissions (fast reader = exact reader), bad inputs with clear errors and nothing written
under WORK/runs/NAME or WORK/scores/PROFILE/NAME, and ``fsbench score`` end to end with CliRunner."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.errors import DataError
from fsbench.runs import submission as sb
from fsbench.synth.config import SynthConfig

WORLD = SynthConfig(scenes=2, seed=4, samples_per_scene=10)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, synth_world) -> tuple[Path, Path, dict]:
    base = tmp_path_factory.mktemp("score")
    w = synth_world(WORLD)
    root = w.data
    w.work("val", base / "work")
    sub = json.loads((root / "detections" / "weak_val.json").read_text())
    return root, base / "work", sub


def test_fast_reader_equals_exact_reader(world, tmp_path: Path) -> None:
    root, _, sub = world
    path = root / "detections" / "weak_val.json"
    buf = path.read_bytes()
    a = sb._read_fast(path, buf, 500)
    assert a is not None
    b = sb._columns(path, *sb._read_exact(path, buf), 500)
    for field in ("sample", "translation", "size", "rotation", "velocity", "detection_class", "score",
                  "attribute", "num_pts"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert a.sample_tokens == b.sample_tokens and a.meta == b.meta
    # NaN literals (Python's json.dump) keep NaN velocities
    sub2 = copy.deepcopy(sub)
    first = next(t for t, b in sub2["results"].items() if b)
    sub2["results"][first][0]["velocity"] = [float("nan"), 1.0]
    p = tmp_path / "nan.json"
    p.write_text(json.dumps(sub2))
    assert sb._read_fast(p, p.read_bytes(), 500) is not None
    pred = sb.read_submission(p)
    assert np.isnan(pred.velocity[0, 0]) and pred.velocity[0, 1] == 1.0


def _bad(sub: dict, edit) -> dict:
    out = copy.deepcopy(sub)
    edit(out)
    return out


def _first(sub: dict) -> tuple[str, list]:
    token = next(t for t, b in sub["results"].items() if b)
    return token, sub["results"][token]


CASES = {
    "too many boxes": (lambda s: _first(s)[1].extend([_first(s)[1][0]] * 501), r"has \d+ boxes; at most 500"),
    "nan score": (lambda s: _first(s)[1][0].update(detection_score=float("nan")), r"\]\[0\]\.detection_score must be a number, found nan"),
    "negative score": (lambda s: _first(s)[1][0].update(detection_score=-0.5), r"\]\[0\]\.detection_score must be finite and >= 0.*crashes on negative.*found -0.5"),
    "unknown class": (lambda s: _first(s)[1][0].update(detection_name="tram"), r"\.detection_name = 'tram' is not a detection class; known: car"),
    "unknown attribute": (lambda s: _first(s)[1][0].update(attribute_name="x.y"), r"\.attribute_name = 'x.y' is not a nuScenes attribute"),
    "wrong length": (lambda s: _first(s)[1][0].update(translation=[1.0, 2.0]), r"\$\.results\[\"[0-9a-f]+\"\]\[0\]\.translation: Expected `array` of length 3, got 2"),
    "missing field": (lambda s: _first(s)[1][0].pop("velocity"), r"\$\.results\[\"[0-9a-f]+\"\]\[0\]: Object missing required field `velocity`"),
    "token not in split": (lambda s: s["results"].update({"f" * 32: []}), r"1 sample tokens are not samples of the ground truth's split"),
    "missing sample": (lambda s: s["results"].pop(next(iter(s["results"]))), r"1 samples of the split have no entry in the submission"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_a_clear_error_and_writes_nothing(world, tmp_path: Path, case: str) -> None:
    _, work, sub = world
    edit, message = CASES[case]
    path = tmp_path / f"{case.replace(' ', '_')}.json"
    path.write_text(json.dumps(_bad(sub, edit)))
    result = CliRunner().invoke(main, ["score", "--work", str(work), "--pred", str(path), "--name", "bad"])
    assert result.exit_code == 1, result.output
    assert str(path) in result.output or case in ("token not in split", "missing sample")
    import re
    assert re.search(message, result.output), result.output
    assert not (work / "scores" / "foresight" / "bad").exists() and not (work / "runs" / "bad").exists()


def test_malformed_json(world, tmp_path: Path) -> None:
    _, work, _ = world
    path = tmp_path / "broken.json"
    path.write_text('{"meta": {}, "results": {"a": [')
    with pytest.raises(DataError, match="broken.json: not valid JSON"):
        sb.read_submission(path)


def test_missing_samples_flag_treats_them_as_empty(world, tmp_path: Path) -> None:
    _, work, sub = world
    s = copy.deepcopy(sub)
    s["results"].pop(next(iter(s["results"])))
    path = tmp_path / "partial.json"
    path.write_text(json.dumps(s))
    result = CliRunner().invoke(main, ["score", "--work", str(work), "--pred", str(path), "--name", "partial",
                                       "--missing-samples-empty"])
    assert result.exit_code == 0, result.output


def test_score_pred_then_runs(world, tmp_path: Path) -> None:
    root, work, _ = world
    runner = CliRunner()
    res = runner.invoke(main, ["score", "--work", str(work), "--pred", str(root / "detections" / "weak_val.json"),
                               "--name", "weak"])
    assert res.exit_code == 0, res.output
    assert "weak: mAP" in res.output and "NDS" in res.output
    out = work / "scores" / "foresight" / "weak"
    summary = json.loads((out / "metrics_summary.json").read_text())
    assert set(summary) == {"label_aps", "mean_dist_aps", "mean_ap", "label_tp_errors", "tp_errors", "tp_scores",
                            "nd_score", "eval_time", "cfg", "meta"}
    assert set(summary["label_aps"]["car"]) == {"0.5", "1.0", "2.0", "4.0"}
    details = json.loads((out / "metrics_details.json").read_text())
    assert "car:0.5" in details and len(details["car:0.5"]["precision"]) == 101
    det = pq.read_table(out / "detection.parquet").to_pandas()
    assert {"run", "profile", "class", "threshold_m", "metric", "value", "count"} <= set(det.columns)
    assert det.query("metric == 'NDS'")["value"].item() == pytest.approx(summary["nd_score"])
    matches = pq.read_table(out / "matches.parquet")
    assert matches.num_rows > 0 and matches.schema.field("is_tp").type.list_size == 4
    bd = pq.read_table(out / "breakdown.parquet").to_pandas()
    assert set(bd["breakdown"]) == {"distance", "visibility", "motion"}
    assert (out / "pr_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # samples.parquet: one row per sample in the ground truth's order; no forecasts, so detection
    # columns only, the false positives above foresight's 0.35 gate, unmatched at 2 m (index 2)
    samples = pq.read_table(out / "samples.parquet").to_pandas()
    gt_samples = pq.read_table(work / "gt" / "samples.parquet").to_pandas()
    assert list(samples.columns) == ["sample_token", "scene_token", "scene_name", "timestamp", "gt", "pred",
                                     "missed_gt", "false_positives", "badness"]
    assert samples["sample_token"].tolist() == gt_samples["sample_token"].tolist()
    assert samples["scene_name"].tolist() == gt_samples["scene_name"].tolist()
    m = matches.to_pandas()
    tp2 = np.array([flags[2] for flags in m["is_tp"]])
    assert samples["pred"].sum() == len(m)
    assert samples["gt"].sum() == det.query("metric == 'mAP'")["count"].item()
    assert samples["missed_gt"].sum() == samples["gt"].sum() - tp2.sum()
    assert samples["false_positives"].sum() == ((m["score"].to_numpy() >= 0.35) & ~tp2).sum()
    per_sample_pred = m.groupby("sample_token").size()
    assert samples.set_index("sample_token")["pred"].loc[per_sample_pred.index].tolist() == per_sample_pred.tolist()
    assert sorted(samples["badness"]) == list(range(1, len(samples) + 1))
    worst = samples.sort_values("badness").iloc[0]
    assert worst["missed_gt"] + worst["false_positives"] == (samples["missed_gt"] + samples["false_positives"]).max()
    # the imported run scores the same
    res2 = runner.invoke(main, ["score", "--work", str(work), "--runs", "weak"])
    assert res2.exit_code == 0, res2.output
    again = json.loads((out / "metrics_summary.json").read_text())
    assert again["nd_score"] == summary["nd_score"] and again["label_aps"] == summary["label_aps"]
    res3 = runner.invoke(main, ["score", "--work", str(work), "--runs", "nope"])
    assert res3.exit_code == 1 and "runs under" in res3.output and "weak" in res3.output
    res4 = runner.invoke(main, ["score", "--work", str(work), "--runs", "weak", "--profile", "x"])
    assert res4.exit_code == 1 and "unknown profile 'x'; known: av2, foresight, mfeval, nuscenes-detection" in res4.output


def test_parquet_predictions_score_like_the_json(world, tmp_path: Path) -> None:
    root, work, _ = world
    runner = CliRunner()
    assert runner.invoke(main, ["score", "--work", str(work), "--pred", str(root / "detections" / "weak_val.json"),
                                "--name", "json"]).exit_code == 0
    table = pq.read_table(work / "runs" / "json" / "predictions.parquet")
    path = tmp_path / "preds.parquet"
    pq.write_table(table, path)
    res = runner.invoke(main, ["score", "--work", str(work), "--pred", str(path), "--name", "pq"])
    assert res.exit_code == 0, res.output
    a = json.loads((work / "scores" / "foresight" / "json" / "metrics_summary.json").read_text())
    b = json.loads((work / "scores" / "foresight" / "pq" / "metrics_summary.json").read_text())
    assert a["label_aps"] == b["label_aps"] and a["nd_score"] == b["nd_score"]
    bad = table.set_column(table.column_names.index("detection_name"), "detection_name",
                           pa.array(["tram"] * table.num_rows))
    pq.write_table(bad, tmp_path / "bad.parquet")
    res = runner.invoke(main, ["score", "--work", str(work), "--pred", str(tmp_path / "bad.parquet"), "--name", "pqbad"])
    assert res.exit_code == 1 and "detection_name 'tram' is not a detection class" in res.output
    assert not (work / "scores" / "foresight" / "pqbad").exists() and not (work / "runs" / "pqbad").exists()


def test_ground_truth_loader_loads_once(world, tmp_path: Path) -> None:
    from fsbench.eval.ground_truth import load_ground_truth
    from fsbench.eval.score import GroundTruthLoader

    _, work, _ = world
    loader = GroundTruthLoader(work)
    first = loader.start()
    assert loader.start() is first  # one load, however often started
    gt, direct = loader.result(), load_ground_truth(work)
    np.testing.assert_array_equal(gt.translation, direct.translation)
    assert gt.sample_tokens.equals(direct.sample_tokens)
    missing = GroundTruthLoader(tmp_path / "no-work")
    with pytest.raises(DataError, match="run `fsbench build-gt` first"):
        missing.result()


def test_read_table_names_a_missing_column(world) -> None:
    from fsbench.io.parquet import read_table

    _, work, _ = world
    with pytest.raises(DataError, match=r"samples.parquet has no column 'nope'"):
        read_table(work / "gt" / "samples.parquet", columns=["sample_token", "nope"])
    table = read_table(work / "gt" / "samples.parquet", columns=["sample_token"])
    assert table.column_names == ["sample_token"]
