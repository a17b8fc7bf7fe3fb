"""samples.parquet (fsbench.eval.samples): hand-made worlds of 3 samples with the expected rows
written out, EPA contributions that sum to the run's EPA under every profile, the badness rank
and worst_samples, and the per-sample losses against a baseline."""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa
import pytest

from fsbench.errors import ConfigError, DataError
from fsbench.eval.detection.evaluate import evaluate
from fsbench.eval.forecast import algo
from fsbench.eval.forecast.evaluate import evaluate_forecast
from fsbench.eval.profiles import load_profile
from fsbench.eval.samples import (
    DETECTION_LOSS,
    EPA_LOSS,
    badness_rank,
    per_sample_argmax,
    per_sample_mean,
    sample_losses,
    sample_table,
    worst_samples,
)
from tests.helpers.forecast_world import Box, Pred, line, predictions, world

NAN = float("nan")


def _info(n: int) -> pa.Table:
    return pa.table({"sample_token": [f"s{i}" for i in range(n)], "scene_token": ["scene0"] * n,
                     "scene_name": ["scene-0001"] * n, "timestamp": pa.array(np.arange(n) * 500_000, pa.int64())})


def scored(profile_name: str, boxes: list[Box], preds: list[Pred], n_samples: int, **epa_overrides):
    """(samples table, forecast result or None, profile) of a hand-made world."""
    prof = load_profile(profile_name)
    if epa_overrides:
        fc_cfg = dataclasses.replace(prof.forecast, epa=dataclasses.replace(prof.forecast.epa, **epa_overrides))
        prof = dataclasses.replace(prof, forecast=fc_cfg)
    gt, fgt = world(boxes, n_samples)
    pred, trajs, prob = predictions(preds, n_samples)
    det = evaluate(pred, gt, prof.detection, source="test")
    fc = None
    if prof.forecast is not None:
        _, _, p_sample, p_dist, _ = det.context
        fc = evaluate_forecast(pred, trajs, prob, p_sample, p_dist, gt, fgt, prof.forecast,
                               dict(prof.detection.class_range_m))
    return sample_table(_info(n_samples), gt, det, fc, prof), fc, prof


def shifted(traj, dy):
    return [(x, y + dy) for x, y in traj]


# sample 0: car A found with an exact forecast (an EPA hit), pedestrian B missed;
# sample 1: car C found with a forecast 5 m off, car D found with one 3 m off (neither a hit),
#           a false positive P2 (score 0.8) and one below the 0.35 gate, P3 (score 0.1);
# sample 2: no ground truth, one false positive P4 (score 0.6)
BOXES = [Box(0, "car", (0, 0), line(0, 0, 1.0)), Box(0, "pedestrian", (10, 0), line(10, 0, 0.5)),
         Box(1, "car", (0, 5), line(0, 5, 1.0)), Box(1, "car", (30, 0), line(30, 0, 1.0))]
PREDS = [Pred(0, "car", (0.1, 0), 0.9, [line(0, 0, 1.0)]),
         Pred(1, "car", (0, 5.2), 0.7, [shifted(line(0, 5, 1.0), 5.0)]),
         Pred(1, "car", (20, 20), 0.8, [line(20, 20, 1.0)]),
         Pred(1, "car", (-20, 20), 0.1, [line(-20, 20, 1.0)]),
         Pred(2, "car", (5, 5), 0.6, [line(5, 5, 1.0)]),
         Pred(1, "car", (30.2, 0), 0.5, [shifted(line(30, 0, 1.0), 3.0)])]


def test_hand_made_rows_foresight():
    table, fc, _ = scored("foresight", BOXES, PREDS, 3)
    rows = table.to_pylist()
    # EPA (ViP3D's rule): hits s0 1; false positives s1 1 (P2; P3 is gated out), s2 0 (no ground
    # truth there: skipped); ground truth with a step 12: 2 + 2 + 0 = 4.
    # EPA = (1 - 0.5 * 1) / 4 = 0.125; contributions 1/4, -0.5/4, 0
    common = {"scene_token": "scene0", "scene_name": "scene-0001"}
    expected = [
        {"sample_token": "s0", "timestamp": 0, "gt": 2, "pred": 1, "missed_gt": 1, "false_positives": 0,
         "matched": 1, "min_ade_mean": 0.0, "worst_min_ade": 0.0, "worst_annotation_token": "a0",
         "epa_hits": 1, "epa_fp": 0, "epa_gt": 2, "epa_contribution": 0.25, "badness": 3},
        {"sample_token": "s1", "timestamp": 500_000, "gt": 2, "pred": 4, "missed_gt": 0, "false_positives": 1,
         "matched": 2, "min_ade_mean": 4.0, "worst_min_ade": 5.0, "worst_annotation_token": "a2",
         "epa_hits": 0, "epa_fp": 1, "epa_gt": 2, "epa_contribution": -0.125, "badness": 1},
        {"sample_token": "s2", "timestamp": 1_000_000, "gt": 0, "pred": 1, "missed_gt": 0, "false_positives": 1,
         "matched": 0, "min_ade_mean": NAN, "worst_min_ade": NAN, "worst_annotation_token": None,
         "epa_hits": 0, "epa_fp": 0, "epa_gt": 0, "epa_contribution": 0.0, "badness": 2},
    ]
    assert table.column_names == ["sample_token", "scene_token", "scene_name", "timestamp", "gt", "pred", "missed_gt",
                                  "false_positives", "matched", "min_ade_mean", "worst_min_ade",
                                  "worst_annotation_token", "epa_hits", "epa_fp", "epa_gt", "epa_contribution",
                                  "badness"]
    for got, want in zip(rows, expected):
        want = common | want
        assert set(got) == set(want)
        for k, v in want.items():
            if isinstance(v, float) and np.isnan(v):
                assert np.isnan(got[k]), k
            else:
                assert got[k] == pytest.approx(v, abs=1e-12) if isinstance(v, float) else got[k] == v, (k, got[k], v)
    epa_all = next(r["value"] for r in fc.rows if r["metric"] == "epa" and r["class"] == "all")
    assert epa_all == pytest.approx(0.125, abs=1e-15)
    assert sum(r["epa_contribution"] for r in rows) == pytest.approx(epa_all, abs=1e-15)
    assert worst_samples(table, 2) == ["s1", "s2"]
    assert worst_samples(table.to_pandas(), 10) == ["s1", "s2", "s0"]
    assert worst_samples(table, 0) == []


def test_hand_made_rows_detection_only():
    # nuscenes-detection has no forecast part: every unmatched evaluated prediction is a false
    # positive (P3 below 0.35 too), no forecast columns; badness by missed + FP: s1 (0 + 2) first,
    # then s0 (1 + 0) before s2 (0 + 1) on the most missed ground truth
    table, fc, _ = scored("nuscenes-detection", BOXES, PREDS, 3)
    assert fc is None
    assert table.column_names == ["sample_token", "scene_token", "scene_name", "timestamp", "gt", "pred",
                                  "missed_gt", "false_positives", "badness"]
    assert table.column("false_positives").to_pylist() == [0, 2, 1]
    assert table.column("missed_gt").to_pylist() == [1, 0, 0]
    assert table.column("badness").to_pylist() == [2, 1, 3]
    assert worst_samples(table, 3) == ["s1", "s0", "s2"]


def test_uniad_gate_and_epa_rules():
    # uniad: greedy per merged class < 2 m, conditional EPA, (hits - 0.5 FP) / (GT + 1e-5), no
    # sample skipped: P4 in s2 is an EPA false positive too; D's forecast 3 m off fails
    table, fc, _ = scored("uniad", BOXES, PREDS, 3)
    assert table.column("epa_hits").to_pylist() == [1, 0, 0]
    assert table.column("epa_fp").to_pylist() == [0, 1, 1]
    assert table.column("epa_gt").to_pylist() == [2, 2, 0]
    den = 4 + 1e-5
    np.testing.assert_allclose(table.column("epa_contribution").to_numpy(), [1 / den, -0.5 / den, -0.5 / den],
                               rtol=0, atol=1e-15)
    epa_all = next(r["value"] for r in fc.rows if r["metric"] == "epa" and r["class"] == "all")
    assert table.column("epa_contribution").to_numpy().sum() == pytest.approx(epa_all, abs=1e-15)
    # s1 and s2 tie on the contribution; s1 has no missed ground truth either, but its worst
    # minADE (5 m) beats s2's none
    assert table.column("badness").to_pylist() == [3, 1, 2]


def _random_world(seed: int, n_samples: int = 6):
    rng = np.random.default_rng(seed)
    boxes, preds = [], []
    for s in range(n_samples):
        for _ in range(rng.integers(0, 6)):
            x, y = rng.uniform(-30, 30, 2)
            cls = str(rng.choice(["car", "pedestrian", "truck", "bicycle"]))
            n_fut = int(rng.integers(0, 13))
            fut = line(x, y, *rng.normal(0, 1, 2), n=n_fut)
            boxes.append(Box(s, cls, (x, y), fut, scene=s // 3))
            if rng.random() < 0.8:  # found, forecasts near or far
                off = rng.choice([0.1, 1.5, 4.0])
                modes = [shifted(line(x, y, *rng.normal(0, 1, 2)), off) for _ in range(2)]
                preds.append(Pred(s, cls, (x + rng.normal(0, 0.4), y + rng.normal(0, 0.4)), float(rng.random()), modes))
        for _ in range(rng.integers(0, 3)):  # false positives
            x, y = rng.uniform(-30, 30, 2)
            preds.append(Pred(s, "car", (x, y), float(rng.random()), [line(x, y, 1.0)] * 2))
    return boxes, preds


@pytest.mark.parametrize("profile", ["foresight", "uniad", "sparsedrive", "vip3d"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_contributions_sum_to_the_run_epa(profile, seed):
    boxes, preds = _random_world(seed)
    table, fc, prof = scored(profile, boxes, preds, 6)
    epa_all = next(r["value"] for r in fc.rows if r["metric"] == "epa" and r["class"] == "all")
    total = table.column("epa_contribution").to_numpy().sum()
    # the per-sample counts are the run's: they add up to the unit's per-scene counts
    scenes = fc.scene_stats.to_pandas()
    scenes = scenes[scenes["unit"] == "all"]
    for k in ("epa_hits", "epa_fp", "epa_gt"):
        assert table.column(k).to_numpy().sum() == scenes[k].sum()
    if prof.forecast.epa.clip_at_zero:
        assert epa_all == pytest.approx(max(total, 0.0), abs=1e-12)
    else:
        assert epa_all == pytest.approx(total, abs=1e-12)
    assert sorted(table.column("badness").to_pylist()) == list(range(1, 7))


def test_clipped_epa_contributions_keep_the_unclipped_sum():
    # foresight clips EPA at 0: only false positives next to one ground truth -> EPA 0, while the
    # contributions keep the losses (-0.5 each over 1 ground truth)
    boxes = [Box(0, "car", (0, 0), line(0, 0, 1.0))]
    preds = [Pred(0, "car", (10, 10), 0.9, [line(10, 10, 1.0)]), Pred(0, "car", (-10, 10), 0.8, [line(0, 0, 1.0)])]
    table, fc, _ = scored("foresight", boxes, preds, 1)
    epa_all = next(r["value"] for r in fc.rows if r["metric"] == "epa" and r["class"] == "all")
    assert epa_all == 0.0
    assert table.column("epa_contribution").to_pylist() == [-1.0]
    table, fc, _ = scored("foresight", boxes, preds, 1, clip_at_zero=False)
    epa_all = next(r["value"] for r in fc.rows if r["metric"] == "epa" and r["class"] == "all")
    assert epa_all == table.column("epa_contribution").to_pylist()[0] == -1.0


def test_epa_contributions_algo():
    hits, fp, gt, tp = np.array([2, 0, 1]), np.array([1, 3, 0]), np.array([3, 1, 0]), np.array([2, 0, 1])
    c = algo.epa_contributions(hits, fp, gt, tp, fp_weight=0.5)
    np.testing.assert_array_equal(c, [1.5 / 4, -1.5 / 4, 1 / 4])
    assert c.sum() == algo.epa(hits, fp, gt, tp, fp_weight=0.5)
    # without any plain match UniAD's accumulate counts no false positive
    z = np.zeros(3)
    np.testing.assert_array_equal(algo.epa_contributions(z, fp, gt, z, fp_weight=0.5, fp_zero_without_tp=True), z)
    assert np.isnan(algo.epa_contributions(hits, fp, z, tp, fp_weight=0.5)).all()


def test_per_sample_reductions():
    sample = np.array([2, 0, 2, 2, 0])
    values = np.array([1.0, NAN, 3.0, 3.0, 2.0])
    np.testing.assert_array_equal(per_sample_mean(sample, values, 4), [2.0, NAN, 7 / 3, NAN])
    np.testing.assert_array_equal(per_sample_argmax(sample, values, 4), [4, -1, 2, -1])  # tie 2/3: the lower index
    np.testing.assert_array_equal(per_sample_argmax(sample, np.full(5, NAN), 4), [-1] * 4)


def test_badness_rank_keys():
    missed, fp = np.array([0, 3, 3, 0, 1]), np.array([0, 0, 1, 5, 0])
    # detection only: missed + FP 0, 3, 4, 5, 1 -> 3, 2, 1 then 4 ... ; ties on the sum by missed, then order
    assert badness_rank(missed, fp).tolist() == [5, 3, 2, 1, 4]
    contribution = np.array([0.1, -0.2, -0.2, NAN, -0.2])
    worst = np.array([1.0, 2.0, 2.0, 9.0, NAN])
    # -0.2 x3: missed 3, 3, 1 -> samples 1, 2 tie on missed and worst minADE, sample 2 has more FP;
    # then sample 4; then NaN (read as 0) before 0.1
    assert badness_rank(missed, fp, contribution, worst).tolist() == [5, 2, 1, 4, 3]


def test_worst_samples_errors():
    with pytest.raises(ConfigError, match=">= 0"):
        worst_samples(pa.table({"sample_token": ["a"], "badness": [1]}), -1)
    with pytest.raises(DataError, match="no column 'badness'"):
        worst_samples(pa.table({"sample_token": ["a"]}), 1)


def test_sample_losses():
    base, _, _ = scored("foresight", BOXES, PREDS, 3)
    # the run misses car A's forecast (no hit in s0) and adds a false positive in s2 (no EPA
    # effect there: no ground truth) -> it loses only s0: 0.25 -> 0
    preds = list(PREDS)
    preds[0] = dataclasses.replace(PREDS[0], modes=[shifted(line(0, 0, 1.0), 9.0)])
    preds.append(Pred(2, "car", (-5, -5), 0.9, [line(-5, -5, 1.0)]))
    run, _, _ = scored("foresight", BOXES, preds, 3)
    losses = sample_losses(run, base)
    assert losses.to_pylist() == [{
        "rank": 1, "sample_token": "s0", "scene_token": "scene0", "scene_name": "scene-0001", "timestamp": 0,
        "measure": EPA_LOSS, "value": 0.0, "baseline_value": 0.25, "delta": -0.25, "loss": 0.25,
        "missed_gt": 1, "baseline_missed_gt": 1, "false_positives": 0, "baseline_false_positives": 0}]
    # the detection measure when a side has no forecasts: s2 gains a false positive
    det_base = base.drop_columns(["epa_contribution"])
    losses = sample_losses(run, det_base)
    assert losses.column("measure").to_pylist() == [DETECTION_LOSS]
    assert losses.column("sample_token").to_pylist() == ["s2"]
    assert losses.column("loss").to_pylist() == [1.0] and losses.column("false_positives").to_pylist() == [2]
    assert sample_losses(base, base).num_rows == 0
    with pytest.raises(DataError, match="different samples"):
        sample_losses(run.slice(0, 2), base)
