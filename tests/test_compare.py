"""``--compare``: paired bootstrap intervals that contain 0 for runs that differ only by noise
and exclude it for runs that differ clearly; the ablation table and report; profile mismatch."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from fsbench.compare import compare, terminal_table
from fsbench.errors import ConfigError, DataError
from fsbench.eval.profiles import load_profile
from fsbench.eval.score import ScoreOptions, score_run
from fsbench.gt.build import build_gt
from fsbench.runs.submission import read_submission
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world

pytestmark = pytest.mark.slow

WORLD = SynthConfig(scenes=16, seed=11, samples_per_scene=20)


def with_forecasts(pred, speed_scale: float, noise_m: float, seed: int):
    """Constant-velocity forecasts from each box's velocity (times ``speed_scale``), 6 modes
    with random-walk noise; probabilities uniform."""
    rng = np.random.default_rng(seed)
    n = len(pred)
    t = 0.5 * np.arange(1, 13)
    vel = np.nan_to_num(pred.velocity) * speed_scale
    base = pred.translation[:, None, None, :2] + vel[:, None, None, :] * t[None, None, :, None]
    trajs = base + rng.normal(0, noise_m, (n, 6, 12, 2)).cumsum(axis=2)
    return dataclasses.replace(pred, trajs=trajs, trajs_prob=np.full((n, 6), 1 / 6))


@pytest.fixture(scope="module")
def scored(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("compare")
    root, work = base / "world", base / "work"
    write_world(WORLD, root, progress=False, workers=1)
    build_gt(root, WORLD.version, "val", work)
    pred = read_submission(root / "detections" / "strong_val.json")
    opts = ScoreOptions(profile=load_profile("foresight"))
    runs = {"baseline": with_forecasts(pred, 1.0, 0.05, 1), "noise": with_forecasts(pred, 1.0, 0.05, 13),
            "stationary": with_forecasts(pred, 0.0, 0.05, 3)}
    for name, p in runs.items():
        score_run(work, name, p, {"forecast_frame": "global"}, opts)
    return work


def _row(table, run, metric, unit="all"):
    recs = [r for r in table.to_pylist() if r["run"] == run and r["metric"] == metric and r["class"] == unit]
    assert len(recs) == 1, (run, metric, unit)
    return recs[0]


def test_noise_contains_zero_clear_difference_does_not(scored: Path) -> None:
    # golden seeds: with forecast-noise seeds 1 (baseline) and 13 (noise) every interval of the
    # noise run contains 0 (over 8 other noise seeds, 15 of 16 minADE intervals did)
    table = compare(scored, ["baseline", "noise", "stationary"], "baseline", "foresight", n_resamples=300, seed=0)
    for metric in ("min_ade", "min_fde", "epa", "mAP", "NDS"):
        r = _row(table, "noise", metric)
        assert r["ci_low"] <= 0 <= r["ci_high"], r
    stat = _row(table, "stationary", "min_ade")
    assert stat["delta"] > 0 and stat["ci_low"] > 0, stat
    # stationary forecasts hit the many parked cars that noisy velocities miss: EPA clearly differs
    epa = _row(table, "stationary", "epa")
    assert epa["ci_low"] > 0 or epa["ci_high"] < 0, epa
    # identical detections: the detection deltas are exactly 0
    assert _row(table, "stationary", "mAP")["delta"] == 0.0
    base = _row(table, "baseline", "min_ade")
    assert base["delta"] == 0 and base["ci_low"] == 0 == base["ci_high"]
    report = (scored / "scores" / "foresight" / "report.md").read_text()
    assert "| run | mAP ↑ | NDS ↑ | EPA ↑" in report and "minADE ↓" in report
    assert (scored / "scores" / "foresight" / "horizons.png").read_bytes()[:4] == b"\x89PNG"
    # per-class forecast tables: every class's row holds each run's value from comparison.parquet
    section = report.split("### minADE (m) per class ↓", 1)[1].split("###", 1)[0]
    car = next(line for line in section.splitlines() if line.startswith("| car |")).split(" | ")
    assert car[1] == f"{_row(table, 'baseline', 'min_ade', 'car')['value']:.4f}"
    noise = _row(table, "noise", "min_ade", "car")
    assert car[2].startswith(f"{noise['value']:.4f} ({noise['delta']:+.4f} [{noise['ci_low']:+.4f}, ")
    assert "| vehicle (group) |" in report and report.count("| pedestrian |") == 5  # a class and a group: once
    assert "![minADE and minFDE against the horizon, per run](horizons.png)" in report
    assert "[forecasting PR curves](noise/forecast_pr_curves.png)" in report
    gate = json.loads((scored / "scores" / "foresight" / "noise" / "forecast_summary.json").read_text())["epa_gate"]
    assert f"| noise | {gate['profile_epa']:.4f} | {gate['best_gate']:g} | {gate['best_epa']:.4f} |" in report
    assert (scored / "scores" / "foresight" / "epa_curve.png").read_bytes()[:4] == b"\x89PNG"
    text = terminal_table(table, load_profile("foresight"))
    assert text.splitlines()[2].startswith("baseline")


def test_bootstrap_is_deterministic(scored: Path) -> None:
    out = scored / "scores" / "foresight" / "comparison.parquet"
    compare(scored, ["baseline", "noise"], "baseline", "foresight", n_resamples=50, seed=3)
    first = out.read_bytes()
    compare(scored, ["baseline", "noise"], "baseline", "foresight", n_resamples=50, seed=3)
    assert out.read_bytes() == first
    compare(scored, ["baseline", "noise"], "baseline", "foresight", n_resamples=50, seed=4)
    assert out.read_bytes() != first


def test_different_profiles_are_never_compared(scored: Path, tmp_path: Path) -> None:
    pred = with_forecasts(read_submission(next((scored.parent / "world" / "detections").glob("weak_val.json"))),
                          1.0, 0.05, 9)
    score_run(scored, "other", pred, {"forecast_frame": "global"}, ScoreOptions(profile=load_profile("uniad")))
    assert (scored / "scores" / "uniad" / "other" / "meta.json").is_file()  # kept apart from foresight's
    with pytest.raises(DataError, match="score run other under profile foresight first"):
        compare(scored, ["baseline", "other"], "baseline", "foresight", n_resamples=10)
    (scored / "scores" / "foresight" / "other").symlink_to((scored / "scores" / "uniad" / "other").resolve())
    with pytest.raises(ConfigError, match="different profiles are never compared"):
        compare(scored, ["baseline", "other"], "baseline", "foresight", n_resamples=10)
    (scored / "scores" / "foresight" / "other").unlink()


def test_tp_curve_and_forecast_ap_intervals(scored: Path) -> None:
    pred = read_submission(scored.parent / "world" / "detections" / "strong_val.json")
    opts = ScoreOptions(profile=load_profile("uniad"))
    for name, p in {"u_base": with_forecasts(pred, 1.0, 0.05, 1), "u_noise": with_forecasts(pred, 1.0, 0.05, 13),
                    "u_stat": with_forecasts(pred, 0.0, 0.05, 3)}.items():
        score_run(scored, name, p, {"forecast_frame": "global"}, opts)
    table = compare(scored, ["u_base", "u_noise", "u_stat"], "u_base", "uniad", n_resamples=200, seed=0)
    for metric, unit in (("min_ade", "car"), ("min_fde", "car"), ("miss_rate", "car"), ("forecast_map", "all"),
                         ("forecast_ap", "car"), ("epa", "car")):
        r = _row(table, "u_noise", metric, unit)
        assert not np.isnan(r["ci_low"]) and r["ci_low"] <= r["delta"] <= r["ci_high"], r
        assert r["ci_low"] <= 0 <= r["ci_high"], r
    r = _row(table, "u_stat", "min_ade", "car")
    assert r["ci_low"] > 0, r
    r = _row(table, "u_stat", "forecast_map")
    assert r["ci_high"] < 0 or r["ci_low"] > 0, r


def test_few_scenes_warn(scored: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    import fsbench.compare

    with caplog.at_level("WARNING"):
        compare(scored, ["baseline", "noise"], "baseline", "foresight", n_resamples=10, seed=0)
    assert not any("bootstrap intervals" in r.getMessage() for r in caplog.records)  # this world has enough
    monkeypatch.setattr(fsbench.compare, "MIN_SCENES_FOR_INTERVALS", 10_000)
    with caplog.at_level("WARNING"):
        compare(scored, ["baseline", "noise"], "baseline", "foresight", n_resamples=10, seed=0)
    assert any("bootstrap intervals rest on" in r.getMessage() and "fewer than 10000" in r.getMessage()
               for r in caplog.records)
    caplog.clear()
    with caplog.at_level("WARNING"):
        compare(scored, ["baseline", "noise"], "baseline", "foresight", n_resamples=0)
    assert not any("bootstrap intervals" in r.getMessage() for r in caplog.records)


def test_sample_deltas_find_the_worse_sample(scored: Path) -> None:
    import pyarrow.parquet as pq

    # "worse" has the baseline's forecasts except on the sample where the baseline has the most EPA
    # hits, where every forecast is moved 30 m away: it loses exactly those hits there, nowhere else
    folder = scored / "scores" / "foresight"
    base = pq.read_table(folder / "baseline" / "samples.parquet").to_pandas()
    target = base.loc[base["epa_hits"].idxmax()]
    assert target["epa_hits"] >= 2
    pred = with_forecasts(read_submission(scored.parent / "world" / "detections" / "strong_val.json"), 1.0, 0.05, 1)
    trajs = pred.trajs.copy()
    trajs[np.asarray(pred.sample_tokens)[pred.sample] == target["sample_token"]] += 30.0
    score_run(scored, "worse", dataclasses.replace(pred, trajs=trajs), {"forecast_frame": "global"},
              ScoreOptions(profile=load_profile("foresight")))
    compare(scored, ["baseline", "noise", "worse"], "baseline", "foresight", n_resamples=0)
    deltas = pq.read_table(folder / "sample_deltas.parquet").to_pandas()
    worse = deltas[deltas["run"] == "worse"]
    den = base["epa_gt"].sum()
    assert len(worse) == 1
    row = worse.iloc[0]
    assert (row["rank"], row["sample_token"], row["scene_token"], row["measure"]) == (
        1, target["sample_token"], target["scene_token"], "epa_contribution")
    assert row["loss"] == pytest.approx(target["epa_hits"] / den, abs=1e-12)
    assert row["baseline_value"] == target["epa_contribution"]
    assert row["value"] == pytest.approx(target["epa_contribution"] - target["epa_hits"] / den, abs=1e-12)
    assert row["missed_gt"] == row["baseline_missed_gt"] == target["missed_gt"]
    noise = deltas[deltas["run"] == "noise"]
    assert 1 <= len(noise) <= 10 and (noise["loss"] > 0).all() and noise["loss"].is_monotonic_decreasing
    assert set(deltas["baseline"]) == {"baseline"} and "baseline" not in set(deltas["run"])
    report = (folder / "report.md").read_text()
    section = report.split("## Where `worse` loses most against `baseline`")[1]
    assert f"| 1 | `{target['sample_token']}` | {target['scene_name']} |" in section
    assert "## Where `noise` loses most against `baseline`" in report
