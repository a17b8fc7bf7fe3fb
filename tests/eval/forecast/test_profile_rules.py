"""Hand-worked cases for every forecast rule that differs between the profiles.

Each world is a few boxes (tests/helpers/forecast_world.py: ego at the origin, no rotation);
the expected values are worked out by hand in the comments.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fsbench.eval.detection.evaluate import pred_ego_dist
from fsbench.eval.forecast.agent_errors import pair_errors
from fsbench.eval.forecast.evaluate import evaluate_forecast
from fsbench.eval.profiles import Aggregation, load_profile
from tests.helpers.forecast_world import STEPS, Box, Pred, line, predictions, world


def score(profile: str, boxes: list[Box], preds: list[Pred], **overrides):
    prof = load_profile(profile)
    cfg = dataclasses.replace(prof.forecast, **overrides) if overrides else prof.forecast
    gt, fgt = world(boxes)
    pred, trajs, prob = predictions(preds, len(gt.sample_tokens))
    res = evaluate_forecast(pred, trajs, prob, pred.sample, pred_ego_dist(pred, pred.sample, gt), gt, fgt, cfg,
                            dict(prof.detection.class_range_m))
    return {(r["metric"], r["class"]): r["value"] for r in res.rows}, {(r["metric"], r["class"]): r["count"] for r in res.rows}


GT_LINE = line(0, 0, 1.0)  # x = 1, 2, ..., 12


def bump(traj, step, dy):
    out = list(traj)
    out[step] = (out[step][0], out[step][1] + dy)
    return out


def test_miss_any_step_vs_final_step():
    # one mode, exact except 3 m off at step 5: the largest error is 3 m (a miss for the any-step
    # rule of foresight / uniad), the final error 0 (no miss for vip3d's endpoint rule);
    # minADE = 3 / 12 = 0.25, minFDE = 0
    boxes = [Box(0, "car", (0, 0), GT_LINE)]
    preds = [Pred(0, "car", (0.1, 0), 0.9, [bump(GT_LINE, 5, 3.0)])]
    v, _ = score("foresight", boxes, preds)
    assert v[("miss_rate", "all")] == 1.0
    assert v[("min_ade", "all")] == pytest.approx(0.25)
    assert v[("min_fde", "all")] == 0.0
    v, _ = score("vip3d", boxes, preds)
    assert v[("miss_rate", "all")] == 0.0
    assert v[("min_fde", "all")] == 0.0


@pytest.mark.parametrize(("err", "inclusive", "miss"), [(2.0, False, 0.0), (2.0, True, 1.0), (2.0001, False, 1.0)])
def test_miss_threshold_strict_or_inclusive(err, inclusive, miss):
    boxes = [Box(0, "car", (0, 0), GT_LINE)]
    preds = [Pred(0, "car", (0.0, 0), 0.9, [bump(GT_LINE, 11, err)])]
    v, _ = score("foresight", boxes, preds, miss_inclusive=inclusive)
    assert v[("miss_rate", "all")] == miss


def test_endpoint_last_valid_vs_final_step():
    # ground truth with 6 valid steps; the forecast is 1 m off at step 6 (index 5):
    # last-valid endpoint (foresight) -> minFDE 1.0; final-step endpoint (vip3d) -> undefined, not counted
    boxes = [Box(0, "car", (0, 0), GT_LINE[:6])]
    preds = [Pred(0, "car", (0.0, 0), 0.9, [bump(GT_LINE, 5, 1.0)])]
    v, c = score("foresight", boxes, preds)
    assert v[("min_fde", "all")] == pytest.approx(1.0)
    v, c = score("vip3d", boxes, preds)
    assert np.isnan(v[("min_fde", "all")]) and c[("min_fde", "all")] == 0
    assert v[("min_ade", "all")] == pytest.approx(1.0 / 6)  # vip3d averages the valid slots


def test_no_future_counted_as_zero_in_uniad():
    # two matched cars: A without any future (score 0.9), B with minADE 0.25 (score 0.8).
    # foresight ignores A: minADE = 0.25.
    # uniad counts A as 0 and aggregates on the TP curve: cummean over [0, 0.25] = [0, 0.125],
    # TP scores [0.9, 0.8] at recall [0.5, 1]; the interpolated error is 0 up to recall 0.5 and
    # 0.25 * (r - 0.5) after; calc_tp = mean over r = 0.11..1.00 = 0.25 * 0.01 * (1 + ... + 50) / 90
    boxes = [Box(0, "car", (0, 0), []), Box(0, "car", (10, 0), line(10, 0, 1.0))]
    preds = [Pred(0, "car", (0, 0), 0.9, [line(0, 0, 1.0)]),
             Pred(0, "car", (10, 0), 0.8, [bump(line(10, 0, 1.0), 5, 3.0)])]
    v, c = score("foresight", boxes, preds)
    assert v[("min_ade", "all")] == pytest.approx(0.25) and c[("min_ade", "all")] == 1
    v, _ = score("uniad", boxes, preds)
    assert v[("min_ade", "car")] == pytest.approx(0.25 * 0.01 * 1275 / 90)
    v, _ = score("uniad", boxes, preds, aggregation=Aggregation.MEAN)
    assert v[("min_ade", "car")] == pytest.approx(0.125)  # (0 + 0.25) / 2


def test_pair_errors_no_future_zero_or_nan():
    trajs = np.zeros((1, 1, STEPS, 2))
    gt_xy = np.full((1, STEPS, 2), np.nan)
    valid = np.zeros((1, STEPS), dtype=bool)
    uni = pair_errors(trajs, np.ones((1, 1)), gt_xy, valid, load_profile("uniad").forecast)
    fs = pair_errors(trajs, np.ones((1, 1)), gt_xy, valid, load_profile("foresight").forecast)
    assert uni["min_ade"][0] == 0 and uni["min_fde"][0] == 0 and uni["miss_rate"][0] == 0
    assert np.isnan(fs["min_ade"][0]) and np.isnan(fs["miss_rate"][0])


def test_k1_takes_the_most_probable_mode():
    good, bad = GT_LINE, [(x, y + 4.0) for x, y in GT_LINE]  # bad: 4 m off everywhere
    boxes = [Box(0, "car", (0, 0), GT_LINE)]
    v, _ = score("foresight", boxes, [Pred(0, "car", (0, 0), 0.9, [bad, good], [0.3, 0.7])])
    assert v[("min_ade", "all")] == 0.0 and v[("min_ade_k1", "all")] == 0.0
    v, _ = score("foresight", boxes, [Pred(0, "car", (0, 0), 0.9, [bad, good], [0.7, 0.3])])
    assert v[("min_ade", "all")] == 0.0 and v[("min_ade_k1", "all")] == pytest.approx(4.0)
    assert v[("miss_rate_k1", "all")] == 1.0
    # Brier-minFDE = minFDE + (1 - p)^2 with p the normalised probability of the best mode
    assert v[("brier_min_fde", "all")] == pytest.approx(0.0 + (1 - 0.3) ** 2)


@pytest.mark.parametrize(("profile", "scores", "matched"), [
    ("uniad", [0.34, 0.35], 1),  # gate >= 0.35
    ("uniad", [0.2, 0.35], 1),
    ("sparsedrive", [0.2, 0.35], 2),  # gate >= 0.2: both pass
    ("sparsedrive", [0.19, 0.35], 1),
    ("foresight", [0.349, 0.35], 1),
])
def test_score_gates(profile, scores, matched):
    boxes = [Box(0, "car", (0, 0), GT_LINE), Box(0, "car", (20, 0), line(20, 0, 1.0))]
    preds = [Pred(0, "car", (0, 0), scores[0], [GT_LINE]), Pred(0, "car", (20, 0), scores[1], [line(20, 0, 1.0)])]
    v, _ = score(profile, boxes, preds)
    unit = "car" if profile in ("uniad", "sparsedrive") else "all"
    assert v[("matched_recall", unit)] == pytest.approx(matched / 2)


def test_hungarian_pairs_where_greedy_does_not():
    # GT at x=0 and x=1.5; predictions at 0.8 (score 0.9) and 2.6 (score 0.8).
    # greedy: 0.8 takes the nearer GT (1.5, 0.7 m away); 2.6 is then 2.6 m from the free GT: unmatched.
    # Hungarian (vip3d): 0.8 -> 0 (0.8 m) and 2.6 -> 1.5 (1.1 m), total 1.9 m: both matched.
    boxes = [Box(0, "car", (0, 0), GT_LINE), Box(0, "car", (1.5, 0), line(1.5, 0, 1.0))]
    preds = [Pred(0, "car", (0.8, 0), 0.9, [GT_LINE]), Pred(0, "car", (2.6, 0), 0.8, [line(1.5, 0, 1.0)])]
    v, _ = score("vip3d", boxes, preds)
    assert v[("matched_recall", "all")] == 1.0
    assert v[("min_ade", "all")] == pytest.approx(0.0)
    v, _ = score("foresight", boxes, preds, match=dataclasses.replace(load_profile("foresight").forecast.match,
                                                                        threshold_m=2.0))
    assert v[("matched_recall", "all")] == 0.5


def test_epa_clip_and_denominators():
    # one car with a full future, hit by a good forecast; four false positives far away.
    # vip3d: (1 - 0.5 * 4) / 1 = -1 -> clipped to 0; uniad: (1 - 2) / (1 + 1e-5), not clipped;
    # sparsedrive: (1 - 2) / 1
    boxes = [Box(0, "car", (0, 0), GT_LINE)]
    fps = [Pred(0, "car", (30 + 5 * i, 0), 0.9, [line(30 + 5 * i, 0, 1.0)]) for i in range(4)]
    preds = [Pred(0, "car", (0, 0), 0.95, [GT_LINE])] + fps
    v, _ = score("vip3d", boxes, preds)
    assert v[("epa", "all")] == 0.0
    v, _ = score("uniad", boxes, preds)
    assert v[("epa", "car")] == pytest.approx(-1 / (1 + 1e-5))
    v, _ = score("sparsedrive", boxes, preds)
    assert v[("epa", "car")] == pytest.approx(-1.0)


def test_epa_denominator_with_endpoint_only():
    # two cars, one with a full future (hit), one whose future ends after 6 steps.
    # vip3d counts ground truth with a valid 12th slot: 1 hit / 1 = 1.0 (the pair with the short
    # future is neither a hit nor a false positive). uniad: 1 hit + (last-valid-step endpoint: the
    # short one is a hit too) -> 2 / (2 + 1e-5).
    boxes = [Box(0, "car", (0, 0), GT_LINE), Box(0, "car", (20, 0), line(20, 0, 1.0, n=6))]
    preds = [Pred(0, "car", (0, 0), 0.9, [GT_LINE]), Pred(0, "car", (20, 0), 0.8, [line(20, 0, 1.0)])]
    v, c = score("vip3d", boxes, preds)
    assert v[("epa", "all")] == 1.0 and c[("epa", "all")] == 1
    v, _ = score("uniad", boxes, preds)
    assert v[("epa", "car")] == pytest.approx(2 / (2 + 1e-5))


def test_epa_rejected_pair_leaves_ground_truth_free_in_uniad():
    # GT A at x=0 (future along +x), GT B at x=1.2 (future along -y). Prediction P1 (score 0.9) at
    # x=0.1 forecasts B's motion; P2 (score 0.8) at x=0.3 forecasts A's motion.
    # uniad: P1's nearest free GT is A, its forecast misses A's endpoint -> rejected, A stays free;
    # P2 takes A with a hit: hits 1, no detection FP (the plain matching pairs P1-A, P2-B): EPA 1/2.
    # With the pairs of the plain matching (rejected_pair_frees_gt off): P1-A misses, P2-B misses:
    # EPA 0.
    a, b = GT_LINE, line(1.2, 0, 0.0, -1.0)
    boxes = [Box(0, "car", (0, 0), a), Box(0, "car", (1.2, 0), b)]
    preds = [Pred(0, "car", (0.1, 0), 0.9, [line(0.1, 0, 0.0, -1.0)]), Pred(0, "car", (0.3, 0), 0.8, [a])]
    v, _ = score("uniad", boxes, preds)
    assert v[("epa", "car")] == pytest.approx(1 / (2 + 1e-5))
    cfg = load_profile("uniad").forecast
    v, _ = score("uniad", boxes, preds, epa=dataclasses.replace(cfg.epa, rejected_pair_frees_gt=False))
    assert v[("epa", "car")] == 0.0


def test_epa_samples_without_ground_truth_skipped_in_vip3d():
    # sample 0: one car, hit. sample 1: no ground truth, two predictions.
    # vip3d skips sample 1: EPA 1.0; foresight has the same rule; uniad counts them: (1 - 1) / 1
    boxes = [Box(0, "car", (0, 0), GT_LINE), Box(1, "barrier", (5, 5), [])]
    preds = [Pred(0, "car", (0, 0), 0.9, [GT_LINE]), Pred(1, "car", (3, 0), 0.9, [GT_LINE]),
             Pred(1, "car", (9, 0), 0.9, [GT_LINE])]
    v, _ = score("vip3d", boxes, preds)
    assert v[("epa", "all")] == 1.0
    v, _ = score("uniad", boxes, preds)
    assert v[("epa", "car")] == pytest.approx(0.0, abs=1e-9)


def test_epa_zero_without_detection_tp_in_uniad():
    # no prediction within 2 m of the only car: UniAD's accumulate returns early with 0 FPs -> EPA 0;
    # sparsedrive counts the FP: -0.5
    boxes = [Box(0, "car", (0, 0), GT_LINE)]
    preds = [Pred(0, "car", (10, 0), 0.9, [GT_LINE])]
    v, _ = score("uniad", boxes, preds)
    assert v[("epa", "car")] == 0.0
    v, _ = score("sparsedrive", boxes, preds)
    assert v[("epa", "car")] == -0.5


def test_uniad_merges_vehicle_classes_and_drops_construction_predictions():
    # a bicycle predicted as a car still matches in uniad (both 'car'), not in foresight (per class);
    # uniad ignores construction_vehicle predictions (its writer drops them) while counting their GT
    boxes = [Box(0, "bicycle", (0, 0), GT_LINE), Box(0, "construction_vehicle", (20, 0), line(20, 0, 1.0))]
    preds = [Pred(0, "car", (0, 0), 0.9, [GT_LINE]), Pred(0, "construction_vehicle", (20, 0), 0.9, [line(20, 0, 1.0)])]
    v, c = score("uniad", boxes, preds)
    assert v[("matched_recall", "car")] == 0.5 and c[("matched_recall", "car")] == 2
    v, _ = score("foresight", boxes, preds)
    assert v[("matched_recall", "all")] == 0.0


def test_vip3d_slots_skip_missing_frames():
    # the object is not annotated 3 samples ahead: with the PredictHelper chain (foresight) the
    # 3rd future step is the 4th sample ahead; vip3d keeps slots aligned (slot 3 invalid)
    fut = GT_LINE
    valid = [True] * STEPS
    valid[2] = False
    boxes = [Box(0, "car", (0, 0), fut, valid=valid)]
    # forecast exact on the slot grid
    preds = [Pred(0, "car", (0, 0), 0.9, [fut])]
    v, _ = score("vip3d", boxes, preds)
    assert v[("min_ade", "all")] == pytest.approx(0.0)
