"""``fsbench score`` with forecasts end to end (CliRunner): a submission whose boxes carry trajs
in the LIDAR_TOP frame scores exactly like the same forecasts in the global frame; --compare
prints the ablation table; bad inputs fail with clear messages and write nothing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.eval.forecast.frames import ForecastFrame, from_global
from fsbench.gt.build import sensor_frames
from fsbench.synth.config import SynthConfig

WORLD = SynthConfig(scenes=3, seed=5, samples_per_scene=16)


def _frames(work: Path):
    s = pq.read_table(work / "gt" / "samples.parquet").to_pandas()
    to_sensor, origin = sensor_frames(
        s[[f"ego_translation_{c}" for c in "xyz"]].to_numpy(), s[[f"ego_rotation_{c}" for c in "wxyz"]].to_numpy(),
        s[[f"sensor_translation_{c}" for c in "xyz"]].to_numpy(), s[[f"sensor_rotation_{c}" for c in "wxyz"]].to_numpy())
    return {t: i for i, t in enumerate(s["sample_token"])}, to_sensor, origin


def with_trajs(sub: dict, frame: ForecastFrame, work: Path, speed: float = 1.0) -> dict:
    """Constant-velocity forecasts (2 modes: the velocity and its half) written in ``frame``."""
    index, to_sensor, origin = _frames(work)
    out = {"meta": dict(sub["meta"], forecast_frame=frame.value), "results": {}}
    t = 0.5 * np.arange(1, 13)
    for token, boxes in sub["results"].items():
        if not boxes:
            out["results"][token] = []
            continue
        xyz = np.array([b["translation"] for b in boxes])
        vel = np.nan_to_num(np.array([b["velocity"] for b in boxes], dtype=float)) * speed
        modes = np.stack([xyz[:, None, :2] + vel[:, None, :] * t[None, :, None] * f for f in (1.0, 0.5)], axis=1)
        local = from_global(modes, frame, np.full(len(boxes), index[token]), xyz, to_sensor, origin)
        out["results"][token] = [dict(b, trajs=local[i].tolist(), trajs_prob=[0.6, 0.4]) for i, b in enumerate(boxes)]
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, synth_world):
    base = tmp_path_factory.mktemp("fcli")
    w = synth_world(WORLD)
    root, work = w.data, w.work("val", base / "work")
    return root, work, json.loads((root / "detections" / "strong_val.json").read_text())


def _score(args: list[str]) -> tuple[int, str]:
    res = CliRunner().invoke(main, ["score", *args])
    return res.exit_code, res.output


@pytest.mark.slow
def test_lidar_frame_scores_like_global(world, tmp_path: Path) -> None:
    _, work, sub = world
    values = {}
    for frame in (ForecastFrame.GLOBAL, ForecastFrame.LIDAR, ForecastFrame.LIDAR_OFFSETS):
        path = tmp_path / f"{frame.value}.json"
        path.write_text(json.dumps(with_trajs(sub, frame, work)))
        code, out = _score(["--work", str(work), "--pred", str(path), "--name", frame.value, "--profile", "foresight"])
        assert code == 0, out
        assert "forecast (foresight) all: EPA" in out
        t = pq.read_table(work / "scores" / "foresight" / frame.value / "forecast.parquet").to_pandas()
        values[frame] = t.set_index(["class", "metric"])["value"]
        for f in ("forecast_pairs.parquet", "forecast_scenes.parquet", "forecast_breakdown.parquet",
                  "forecast_summary.json", "metrics_summary.json", "samples.parquet"):
            assert (work / "scores" / "foresight" / frame.value / f).is_file()
        samples = pq.read_table(work / "scores" / "foresight" / frame.value / "samples.parquet")
        epa = values[frame][("all", "epa")]
        assert epa > 0 and samples.column("epa_contribution").to_numpy().sum() == pytest.approx(epa, abs=1e-12)
        meta = json.loads((work / "scores" / "foresight" / frame.value / "meta.json").read_text())
        assert meta["resolved_profile"]["name"] == "foresight" and meta["forecast_scored"]
    for frame in (ForecastFrame.LIDAR, ForecastFrame.LIDAR_OFFSETS):
        np.testing.assert_allclose(values[frame].to_numpy(), values[ForecastFrame.GLOBAL].to_numpy(),
                                   rtol=1e-9, atol=1e-9, equal_nan=True)


@pytest.mark.slow
def test_compare_prints_the_ablation_table(world, tmp_path: Path) -> None:
    _, work, sub = world
    for name, speed in (("baseline", 1.0), ("stationary", 0.0)):
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(with_trajs(sub, ForecastFrame.GLOBAL, work, speed)))
        assert _score(["--work", str(work), "--pred", str(path), "--name", name])[0] == 0
    code, out = _score(["--work", str(work), "--runs", "baseline", "--runs", "stationary", "--compare", "baseline",
                        "--bootstrap", "50"])
    assert code == 0, out
    lines = out.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("run "))
    assert "minADE ↓" in lines[header] and "EPA ↑" in lines[header]
    assert lines[header + 2].startswith("baseline") and lines[header + 3].startswith("stationary")
    assert (work / "scores" / "foresight" / "report.md").is_file() and (work / "scores" / "foresight" / "comparison.parquet").is_file()


def test_undeclared_frame_and_unknown_profile(world, tmp_path: Path) -> None:
    _, work, sub = world
    data = with_trajs(sub, ForecastFrame.GLOBAL, work)
    del data["meta"]["forecast_frame"]
    path = tmp_path / "noframe.json"
    path.write_text(json.dumps(data))
    code, out = _score(["--work", str(work), "--pred", str(path), "--name", "noframe"])
    assert code == 1 and "does not declare their frame" in out and "forecast_frame" in out
    assert not (work / "scores" / "foresight" / "noframe").exists()
    code, out = _score(["--work", str(work), "--pred", str(path), "--name", "x", "--profile", "unaid"])
    assert code == 1 and ("unknown profile 'unaid'; known: av2, foresight, mfeval, nuscenes-detection, "
                          "nuscenes-prediction, nuscenes-tracking, sparsedrive, uniad, vip3d") in out


def test_detection_only_run_under_a_forecast_profile(world) -> None:
    root, work, _ = world
    code, out = _score(["--work", str(work), "--pred", str(root / "detections" / "weak_val.json"), "--name", "det"])
    assert code == 0, out
    assert "no forecasts in run det" in out
    assert not (work / "scores" / "foresight" / "det" / "forecast.parquet").exists()


def test_parquet_predictions_declare_their_frame(world, tmp_path: Path) -> None:
    """A Parquet predictions table declares its forecast frame in the schema metadata."""
    from fsbench.runs.submission import read_submission
    from fsbench.runs.tables import FORECAST_FRAME_KEY, predictions_table

    _, work, sub = world
    path = tmp_path / "lidar.json"
    path.write_text(json.dumps(with_trajs(sub, ForecastFrame.LIDAR, work)))
    table = predictions_table(read_submission(path))
    bare = tmp_path / "bare.parquet"
    pq.write_table(table, bare)
    code, out = _score(["--work", str(work), "--pred", str(bare), "--name", "pq_bare"])
    assert code == 1 and "fsbench.forecast_frame" in out
    declared = tmp_path / "declared.parquet"
    meta = dict(table.schema.metadata or {}) | {FORECAST_FRAME_KEY.encode(): b"lidar"}
    pq.write_table(table.replace_schema_metadata(meta), declared)
    code, out = _score(["--work", str(work), "--pred", str(declared), "--name", "pq_lidar"])
    assert code == 0, out
    a = pq.read_table(work / "scores" / "foresight" / "pq_lidar" / "forecast.parquet").to_pandas().set_index(["class", "metric"])
    if not (work / "scores" / "foresight" / "lidar").exists():
        assert _score(["--work", str(work), "--pred", str(path), "--name", "lidar"])[0] == 0
    b = pq.read_table(work / "scores" / "foresight" / "lidar" / "forecast.parquet").to_pandas().set_index(["class", "metric"])
    np.testing.assert_allclose(a["value"].to_numpy(), b["value"].to_numpy(), rtol=0, atol=1e-12, equal_nan=True)


@pytest.mark.parametrize(("written", "declared"), [(ForecastFrame.LIDAR, ForecastFrame.GLOBAL),
                                                   (ForecastFrame.LIDAR_OFFSETS, ForecastFrame.LIDAR)])
def test_forecasts_in_the_wrong_frame_warn_and_strict_refuses(world, tmp_path: Path, caplog: pytest.LogCaptureFixture,
                                                              written: ForecastFrame, declared: ForecastFrame) -> None:
    _, work, sub = world
    wrong = with_trajs(sub, written, work)
    wrong["meta"]["forecast_frame"] = declared.value  # e.g. lidar positions declared global
    path = tmp_path / "wrong.json"
    path.write_text(json.dumps(wrong))
    with caplog.at_level("WARNING"):
        code, out = _score(["--work", str(work), "--pred", str(path), "--name", "wrong"])
    assert code == 0, out
    assert any("first step lies a median" in r.getMessage() and "Likely causes: a wrong forecast_frame" in r.getMessage()
               for r in caplog.records)
    code, out = _score(["--work", str(work), "--pred", str(path), "--name", "wrong2", "--strict"])
    assert code == 1 and "first step lies a median" in out and "score without --strict" in out
    assert not (work / "runs" / "wrong2").exists()
    right = tmp_path / "right.json"
    right.write_text(json.dumps(with_trajs(sub, written, work)))
    caplog.clear()
    with caplog.at_level("WARNING"):
        assert _score(["--work", str(work), "--pred", str(right), "--name", "right", "--strict"])[0] == 0
    assert not any("first step lies" in r.getMessage() for r in caplog.records)


@pytest.mark.slow
@pytest.mark.parametrize("profile", ["foresight", "uniad", "vip3d"])
def test_epa_curve_equals_scoring_with_the_gate_overridden(world, tmp_path: Path, profile: str) -> None:
    """epa_curve.parquet at five gates equals `fsbench score --profile file.json` with that gate:
    EPA of every unit, minADE / minFDE / MR of `all` (plain means over the matched pairs)."""
    from fsbench.eval.profiles import load_profile

    _, work, sub = world
    path = tmp_path / "curve.json"
    path.write_text(json.dumps(with_trajs(sub, ForecastFrame.GLOBAL, work)))
    code, out = _score(["--work", str(work), "--pred", str(path), "--name", "curve", "--profile", profile])
    assert code == 0, out
    folder = work / "scores" / profile / "curve"
    curve = pq.read_table(folder / "epa_curve.parquet").to_pandas().set_index(["gate", "unit", "level"])
    summary = json.loads((folder / "forecast_summary.json").read_text())
    gate = summary["epa_gate"]
    assert gate["profile_gate"] == 0.35 and gate["profile_epa"] == summary["metrics"]["epa/all"]
    assert gate["best_epa"] == curve.xs("all", level="unit")["epa"].max()
    assert f"(best EPA {gate['best_epa']:.4f} at gate {gate['best_gate']:.2f})" in out
    epas = []
    for g in (0.0, 0.2, 0.35, 0.5, 0.8):
        data = load_profile(profile).to_json() | {"name": f"{profile}-gate-{g:g}"}
        data["forecast"]["score_gate"] = g
        (tmp_path / "p.json").write_text(json.dumps(data))
        code, out = _score(["--work", str(work), "--runs", "curve", "--profile", str(tmp_path / "p.json")])
        assert code == 0, out
        again = work / "scores" / data["name"] / "curve"
        rows = pq.read_table(again / "forecast.parquet").to_pandas().rename(columns={"class": "unit"})
        epa = rows[rows.metric == "epa"]
        assert len(epa) == len(curve.loc[g]) and len(epa) >= 3
        for r in epa.itertuples():
            np.testing.assert_allclose(curve.loc[(g, r.unit, r.level), "epa"], r.value, rtol=0, atol=1e-12)
        pairs = pq.read_table(again / "forecast_pairs.parquet").to_pandas()
        assert curve.loc[(g, "all", "all"), "matched"] == len(pairs) > 0
        for m in ("min_ade", "min_fde", "miss_rate"):
            np.testing.assert_allclose(curve.loc[(g, "all", "all"), m], pairs[m].dropna().mean(), rtol=0, atol=1e-12)
            if profile != "uniad":  # uniad's forecast.parquet aggregates by its TP curve
                value = rows[(rows.metric == m) & (rows.unit == "all")].value.item()
                np.testing.assert_allclose(curve.loc[(g, "all", "all"), m], value, rtol=0, atol=1e-12)
        epas.append(curve.loc[(g, "all", "all"), "epa"])
    assert len(set(epas)) > 1


def test_nuscenes_prediction_scores_given_agents_without_detection(world, tmp_path: Path) -> None:
    _, work, sub = world
    boxes = pq.read_table(work / "gt" / "boxes.parquet").to_pandas()
    boxes = boxes[boxes["detection_class"].notna()].head(20)
    future = np.nan_to_num(np.stack(boxes["future_xy"].to_numpy()).reshape(len(boxes), -1, 2)[:, :12])
    recs = [{"instance": i, "sample": s, "prediction": [f.tolist(), (f + 3.0).tolist()], "probabilities": [0.4, 0.6]}
            for i, s, f in zip(boxes["instance_token"], boxes["sample_token"], future)]
    path = tmp_path / "challenge.json"
    path.write_text(json.dumps(recs))
    args = ["--work", str(work), "--pred", str(path), "--format", "nuscenes-prediction", "--profile",
            "nuscenes-prediction"]
    code, out = _score([*args, "--name", "given"])  # no --missing-samples-empty: no detection part
    assert code == 0, out
    assert "detection not scored" in out and "MinADEK: k=1" in out and "(20 agents)" in out
    folder = work / "scores" / "nuscenes-prediction" / "given"
    metrics = json.loads((folder / "prediction_metrics.json").read_text())
    # k = 1 takes the 0.6 mode (3 m off on both axes where the future is valid), k = 5 and 10 both modes
    assert metrics["MissRateTopK_2"]["RowMean"][1:] == [0.0, 0.0] and metrics["MinADEK"]["RowMean"][1] == 0.0
    for f in ("metrics_summary.json", "detection.parquet", "matches.parquet", "samples.parquet", "pr_curves.png"):
        assert not (folder / f).exists(), f
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["detection_scored"] is False and "not scored" in meta["detection"] and meta["forecast_scored"]
    code, out = _score([*args, "--name", "again", "--compare", "given"])
    assert code == 2 and "does not cover yet" in out
    from fsbench.compare import compare
    from fsbench.errors import ConfigError

    with pytest.raises(ConfigError, match="scores given ground-truth agents"):
        compare(work, ["given"], "given", "nuscenes-prediction")
    # detections are no given agents: refused, naming the box
    det = tmp_path / "det.json"
    det.write_text(json.dumps(with_trajs(sub, ForecastFrame.GLOBAL, work)))
    code, out = _score(["--work", str(work), "--pred", str(det), "--name", "det", "--profile", "nuscenes-prediction"])
    assert code == 1 and "lies on no evaluated ground-truth box" in out


def test_nuscenes_prediction_off_road_needs_the_agents_drivable_area(world, tmp_path: Path) -> None:
    """OffRoadRate is in the outputs; without the drivable area of an agent's location (a WORK/gt
    built before it was kept, or without maps) the profile stops, naming the location and the file."""
    import shutil

    _, work, _ = world
    boxes = pq.read_table(work / "gt" / "boxes.parquet").to_pandas()
    boxes = boxes[boxes["detection_class"].notna()].head(10)
    future = np.nan_to_num(np.stack(boxes["future_xy"].to_numpy()).reshape(len(boxes), -1, 2)[:, :12])
    # mode 0 on the agent's own future (on the road), mode 1 off the canvas: 0.5 each
    recs = [{"instance": i, "sample": s, "prediction": [f.tolist(), (f - 1e5).tolist()], "probabilities": [0.4, 0.6]}
            for i, s, f in zip(boxes["instance_token"], boxes["sample_token"], future)]
    path = tmp_path / "challenge.json"
    path.write_text(json.dumps(recs))
    copy = tmp_path / "work"
    shutil.copytree(work / "gt", copy / "gt")
    args = ["--pred", str(path), "--format", "nuscenes-prediction", "--profile", "nuscenes-prediction"]
    code, out = _score(["--work", str(copy), *args, "--name", "ok"])
    assert code == 0, out
    assert "OffRoadRate: " in out
    metrics = json.loads((copy / "scores" / "nuscenes-prediction" / "ok" / "prediction_metrics.json").read_text())
    assert list(metrics)[-1] == "OffRoadRate" and 0.5 <= metrics["OffRoadRate"]["RowMean"][0] <= 1.0
    pairs = pq.read_table(copy / "scores" / "nuscenes-prediction" / "ok" / "forecast_pairs.parquet").to_pandas()
    assert ((pairs["off_road_rate"] == 0.5) | (pairs["off_road_rate"] == 1.0)).all()
    meta = json.loads((copy / "gt" / "meta.json").read_text())
    for location in meta["map"]["locations"]:
        (copy / "gt" / "map" / location / "drivable_area.parquet").unlink()
    code, out = _score(["--work", str(copy), *args, "--name", "old"])
    assert code == 1
    assert any(f"map/{loc}/drivable_area.parquet: no drivable area for location '{loc}'" in out
               for loc in meta["map"]["locations"]), out
    meta["map"] = None  # a ground truth built without maps
    (copy / "gt" / "meta.json").write_text(json.dumps(meta))
    code, out = _score(["--work", str(copy), *args, "--name", "nomap"])
    assert code == 1 and "has no HD map for its location" in out and "maps/expansion/<location>.json" in out


def _modes(sub: dict, n: int) -> dict:
    """Global constant-velocity forecasts with n modes (the velocity scaled 0.5..1.5), probabilities
    falling with the mode index."""
    t = 0.5 * np.arange(1, 13)
    scale = np.linspace(0.5, 1.5, n)
    prob = (np.arange(n, 0, -1) / np.arange(n, 0, -1).sum()).tolist()
    out = {"meta": dict(sub["meta"], forecast_frame="global"), "results": {}}
    for token, boxes in sub["results"].items():
        out["results"][token] = []
        for b in boxes:
            xy, vel = np.array(b["translation"][:2]), np.nan_to_num(np.array(b["velocity"], dtype=float))
            modes = xy[None, None] + scale[:, None, None] * vel[None, None] * t[None, :, None]
            out["results"][token].append(dict(b, trajs=modes.tolist(), trajs_prob=prob))
    return out


@pytest.mark.slow
@pytest.mark.parametrize(("profile", "title", "metrics"), [
    ("av2", "Argoverse 2 (av2) all: mAP_F", ["av2_map_f", "av2_ade", "av2_fde", "av2_map_f_linear"]),
    ("mfeval", "MFEval (mfeval) all: mAPf", ["mfeval_map_f", "mfeval_min_ade", "mfeval_mr", "mfeval_total_gt"]),
])
def test_av2_and_mfeval_profiles_score(world, tmp_path: Path, profile: str, title: str, metrics: list[str]) -> None:
    _, work, sub = world
    path = tmp_path / "ten.json"
    path.write_text(json.dumps(_modes(sub, 10)))
    code, out = _score(["--work", str(work), "--pred", str(path), "--name", "ten", "--profile", profile])
    assert code == 0, out
    assert title in out and f"forecast ({profile}) all: EPA" in out
    folder = work / "scores" / profile / "ten"
    rows = pq.read_table(folder / "forecast.parquet").to_pandas().set_index(["class", "metric"])["value"]
    for m in metrics:
        assert np.isfinite(rows[("all", m)]), m
    assert 0 < rows[("all", metrics[0])] < 1
    summary = json.loads((folder / "forecast_summary.json").read_text())["metrics"]
    assert summary[f"{metrics[0]}/all"] == rows[("all", metrics[0])]
    code, out = _score(["--work", str(work), "--runs", "ten", "--profile", profile, "--compare", "ten",
                        "--bootstrap", "20"])
    assert code == 0, out
    if profile == "mfeval":  # MFEval needs k >= K modes
        path.write_text(json.dumps(_modes(sub, 6)))
        code, out = _score(["--work", str(work), "--pred", str(path), "--name", "six", "--profile", profile])
        assert code == 1 and "keeps the 10 most probable modes" in out and "have 6" in out
