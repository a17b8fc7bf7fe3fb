"""Hand-worked cases of the detection rules that are easy to get wrong (protocols.md section 1)."""

from __future__ import annotations

import numpy as np
import pytest

from fsbench.eval.detection import algo
from fsbench.eval.detection.config import DetectionConfig


def match_one_group(pred_xy, score, gt_xy, th=(2.0,)):
    """Greedy matching of one sample and class; returns the (T, P) matched GT indices."""
    pred_xy, gt_xy = np.asarray(pred_xy, float), np.asarray(gt_xy, float)
    order = algo.score_order(np.asarray(score, float), np.arange(len(score)))
    rank = np.empty(len(score), np.int64)
    rank[order] = np.arange(len(score))
    group_p, group_g = np.zeros(len(pred_xy), np.int64), np.zeros(len(gt_xy), np.int64)
    cands = algo.candidate_pairs(group_p, pred_xy, group_g, gt_xy, max(th))
    return algo.greedy_match(rank, group_p, cands, np.array(th), len(gt_xy))


def test_equal_scores_the_later_prediction_goes_first() -> None:
    assert algo.score_order(np.array([0.5, 0.9, 0.5]), np.arange(3)).tolist() == [1, 2, 0]
    # both 0.5 predictions want the only GT; the later one (index 1) wins it
    assert match_one_group([[0, 0], [0.1, 0]], [0.5, 0.5], [[0, 0]]).tolist() == [[-1, 0]]


def test_threshold_is_strict() -> None:
    # exactly 2 m away: no match at 2 m, a match at 4 m
    assert match_one_group([[2.0, 0]], [0.9], [[0, 0]], th=(2.0, 4.0)).tolist() == [[-1], [0]]


def test_nearest_untaken_gt_and_equal_distances_take_the_earlier_gt() -> None:
    # first prediction is equidistant to GT 0 and 1: takes GT 0; the second then takes GT 1
    m = match_one_group([[0, 0], [0, 0]], [0.9, 0.8], [[1, 0], [-1, 0]])
    assert m.tolist() == [[0, 1]]
    # a prediction whose nearest free GT is beyond the threshold is a FP, even if a taken GT is near
    m = match_one_group([[0, 0], [0, 0.1]], [0.9, 0.8], [[0, 0], [0, 3]])
    assert m.tolist() == [[0, -1]]


def test_groups_do_not_interact() -> None:
    order = algo.score_order(np.array([0.9, 0.8]), np.arange(2))
    rank = np.empty(2, np.int64)
    rank[order] = [0, 1]
    groups = np.array([0, 1])
    cands = algo.candidate_pairs(groups, np.zeros((2, 2)), np.array([0, 1]), np.zeros((2, 2)), 2.0)
    assert algo.greedy_match(rank, groups, cands, np.array([2.0]), 2).tolist() == [[0, 1]]


def test_precision_has_no_envelope_and_ap_formula() -> None:
    # TP, FP, TP over 2 GT: precision 1, 0.5, 2/3 at recall 0.5, 0.5, 1; np.interp takes the last
    # of the equal recalls (0.5 at recall 0.5), and nothing makes the curve monotone (an envelope
    # would give 2/3 there)
    md = algo.accumulate(np.array([True, False, True]), np.array([0.9, 0.8, 0.7]), 2, None)
    assert md.precision[49] == 1.0 and md.precision[50] == 0.5 and md.precision[100] == pytest.approx(2 / 3)
    assert md.precision[75] == pytest.approx(0.5 + (2 / 3 - 0.5) / 2)
    expected = np.mean(np.clip(md.precision[11:] - 0.1, 0, None)) / 0.9
    assert algo.calc_ap(md, 0.1, 0.1) == pytest.approx(expected)
    # recall beyond the last TP: precision 0 (np.interp right=0)
    md = algo.accumulate(np.array([True]), np.array([0.9]), 4, None)
    assert md.precision[26:].max() == 0 and md.precision[25] == 1.0


def test_cummean_skips_nan_and_is_zero_before_the_first_value() -> None:
    np.testing.assert_allclose(algo.cummean(np.array([np.nan, 2.0, np.nan, 4.0])), [0.0, 2.0, 2.0, 3.0])
    np.testing.assert_array_equal(algo.cummean(np.array([np.nan, np.nan])), [1.0, 1.0])


def test_velocity_error_of_nan_velocity_is_skipped_not_penalised() -> None:
    is_tp = np.array([True, True])
    score = np.array([0.9, 0.8])
    errors = {m: np.array([0.5, 0.5]) for m in ("trans_err", "scale_err", "orient_err", "attr_err")}
    errors["vel_err"] = np.array([np.nan, 1.0])
    md = algo.accumulate(is_tp, score, 2, errors)
    # vel curve: cummean [0, 1]; at the highest confidence only the NaN one is in: 0, then 1
    assert md.errors["vel_err"][0] == 0.0 and md.errors["vel_err"][100] == 1.0


def test_calc_tp_cut_off() -> None:
    # one TP out of 20 GT: recall 0.05 < min_recall 0.1, so every TP error is 1
    md = algo.accumulate(np.array([True]), np.array([0.9]), 20, {m: np.array([0.3]) for m in
                                                                 ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")})
    assert algo.max_recall_index(md.confidence) == 5
    assert algo.calc_tp(md, 0.1, "trans_err") == 1.0
    # with 5 GT the recall reaches 0.2: mean of points 11..20
    md = algo.accumulate(np.array([True]), np.array([0.9]), 5, {m: np.array([0.3]) for m in
                                                                ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")})
    assert algo.max_recall_index(md.confidence) == 20 and algo.calc_tp(md, 0.1, "trans_err") == pytest.approx(0.3)


def test_angle_and_scale_and_yaw() -> None:
    assert algo.angle_diff(np.array(0.1), np.array(-0.1 + np.pi), np.array(np.pi)) == pytest.approx(0.2)
    assert abs(algo.angle_diff(np.array(3.0), np.array(-3.0), np.array(2 * np.pi))) == pytest.approx(2 * np.pi - 6)
    assert algo.scale_iou(np.array([[1.0, 2, 3]]), np.array([[1.0, 1, 3]]))[0] == pytest.approx(0.5)
    half = np.pi / 8
    q = np.array([[np.cos(half), 0, 0, np.sin(half)]]) * 3.0  # not normalised
    assert algo.quaternion_yaw(q)[0] == pytest.approx(np.pi / 4)


def test_nds() -> None:
    errors = {"trans_err": 0.5, "scale_err": 0.25, "orient_err": 1.5, "vel_err": 1.0, "attr_err": 0.0}
    assert algo.nd_score(0.4, errors, 5) == pytest.approx((5 * 0.4 + 0.5 + 0.75 + 0 + 0 + 1.0) / 10)


def test_config_preset_round_trip_and_validation() -> None:
    cfg = DetectionConfig.preset("detection_cvpr_2019")
    assert cfg == DetectionConfig() and DetectionConfig.from_json(cfg.to_json()) == cfg
    assert cfg.devkit_cfg()["class_range"]["pedestrian"] == 40
    from fsbench.errors import ConfigError
    with pytest.raises(ConfigError, match="dist_th_tp_m"):
        DetectionConfig(dist_th_tp_m=3.0)
    with pytest.raises(ConfigError, match="unknown detection config 'x'; known: detection_cvpr_2019"):
        DetectionConfig.preset("x")


@pytest.mark.parametrize("seed", range(6))
def test_candidate_pairs_in_strips_equal_all_pairs(seed: int) -> None:
    """The x-strip search finds exactly the pairs of the full per-group search."""
    rng = np.random.default_rng(seed)
    n_p, n_g = int(rng.integers(0, 300)), int(rng.integers(0, 300))
    pg, gg = rng.integers(0, 5, n_p), rng.integers(0, 5, n_g)
    pxy, gxy = rng.uniform(-30, 30, (n_p, 2)), rng.uniform(-30, 30, (n_g, 2))
    for max_dist in (0.5, 4.0, 100.0):
        a = algo.candidate_pairs(pg, pxy, gg, gxy, max_dist)
        b = algo.candidate_pairs_in_strips(pg, pxy, gg, gxy, max_dist)
        key_a = sorted(zip(a.pred.tolist(), a.gt.tolist(), a.dist.tolist()))
        key_b = sorted(zip(b.pred.tolist(), b.gt.tolist(), b.dist.tolist()))
        assert key_a == key_b


def test_curve_metrics_of_a_batch_equal_those_of_each_curve() -> None:
    # the bootstrap calls AP, TP error and NDS on (B, 101) curves: each row gives exactly the
    # one-curve value (the same floating-point operations)
    rng = np.random.default_rng(5)
    mds = []
    for b in range(40):
        n = int(rng.integers(1, 200))
        is_tp = rng.random(n) < rng.random()
        errs = {"x": rng.random(int(is_tp.sum()))}
        mds.append(algo.accumulate(is_tp, np.sort(rng.random(n))[::-1], int(rng.integers(1, 150)), errs))
    mds = [md for md in mds if "x" in md.errors]
    prec = np.stack([md.precision for md in mds])
    conf = np.stack([md.confidence for md in mds])
    err = np.stack([md.errors["x"] for md in mds])
    ap = algo.average_precision(prec, 0.1, 0.1)
    tp = algo.mean_tp_error(conf, err, 0.1)
    assert len(set(algo.max_recall_index(conf).tolist())) > 5  # several cut-offs, 1.0 included
    assert (tp == 1.0).any() and (tp != 1.0).any()
    assert ap.tolist() == [algo.calc_ap(md, 0.1, 0.1) for md in mds]
    assert tp.tolist() == [algo.calc_tp(md, 0.1, "x") for md in mds]
    tp_errors = {m: rng.random(len(mds)) * 1.5 for m in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")}
    tp_errors["attr_err"][0] = np.nan  # scores 0, as the devkit's max(0, 1 - nan)
    nds = algo.nd_score(ap, tp_errors, 5)
    assert nds.tolist() == [algo.nd_score(float(ap[i]), {m: float(v[i]) for m, v in tp_errors.items()}, 5)
                            for i in range(len(mds))]
    assert nds[0] == algo.nd_score(float(ap[0]), {m: float(v[0]) for m, v in tp_errors.items()} | {"attr_err": 1.0}, 5)
