"""Hand-worked cases of the aggregate forecast metrics (EPA, forecasting AP and mAP), with and
without the bootstrap's scene weights."""

from __future__ import annotations

import numpy as np
import pytest

from fsbench.eval.detection import algo as det
from fsbench.eval.forecast import algo

# two scenes: per-scene hits, false positives, ground truth, plain matches
HITS, FP, GT, TP = np.array([2, 1]), np.array([1, 3]), np.array([4, 2]), np.array([3, 1])


def test_epa_formula() -> None:
    # H = 3, F = 4, N = 6: (3 - 0.5 * 4) / 6 = 1/6
    assert float(algo.epa(HITS, FP, GT, TP, fp_weight=0.5)) == pytest.approx(1 / 6)
    # UniAD adds 1e-5 to the denominator: 1 / (6 + 1e-5)
    assert float(algo.epa(HITS, FP, GT, TP, fp_weight=0.5, epsilon=1e-5)) == pytest.approx(1 / (6 + 1e-5), abs=1e-15)
    # more false positives than hits: (1 - 0.5 * 3) / 2 = -0.25, 0 when clipped
    assert float(algo.epa(1, 3, 2, 1, fp_weight=0.5)) == pytest.approx(-0.25)
    assert float(algo.epa(1, 3, 2, 1, fp_weight=0.5, clip_at_zero=True)) == 0.0
    # no plain match: the false positives count 0 with fp_zero_without_tp (UniAD), so 0 / 2 = 0
    assert float(algo.epa(0, 3, 2, 0, fp_weight=0.5)) == pytest.approx(-0.75)
    assert float(algo.epa(0, 3, 2, 0, fp_weight=0.5, fp_zero_without_tp=True)) == 0.0
    # no ground truth: NaN; with an epsilon, 0 hits and 0 FP give 0 / 1e-5 = 0
    assert np.isnan(algo.epa(0, 1, 0, 0, fp_weight=0.5))
    assert float(algo.epa(0, 0, 0, 0, fp_weight=0.5, epsilon=1e-5)) == 0.0


def test_epa_under_scene_weights() -> None:
    w = np.array([[2.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    # scene 0 twice: H = 4, F = 2, N = 8 -> 3/8; scene 1: H = 1, F = 3, N = 2 -> -1/4; both: 1/6
    np.testing.assert_allclose(algo.epa(HITS, FP, GT, TP, fp_weight=0.5, weights=w), [3 / 8, -1 / 4, 1 / 6])
    np.testing.assert_allclose(algo.epa(HITS, FP, GT, TP, fp_weight=0.5, clip_at_zero=True, weights=w),
                               [3 / 8, 0.0, 1 / 6])
    # plain matches only in scene 1: the resample of scene 0 alone has M = 0, so F = 0 -> 4 / 8
    tp = np.array([0, 1])
    np.testing.assert_allclose(algo.epa(HITS, FP, GT, tp, fp_weight=0.5, fp_zero_without_tp=True, weights=w),
                               [1 / 2, -1 / 4, 1 / 6])
    # a resample without ground truth: NaN
    assert np.isnan(algo.epa(HITS, FP, GT, TP, fp_weight=0.5, weights=np.zeros((1, 2))))[0]


def test_epa_unit_weights_equal_the_unweighted_value() -> None:
    rng = np.random.default_rng(0)
    counts = [rng.integers(0, 20, 9) for _ in range(4)]
    for rules in ({}, {"epsilon": 1e-5, "clip_at_zero": True}, {"fp_zero_without_tp": True}):
        plain = algo.epa(*counts, fp_weight=0.5, **rules)
        weighted = algo.epa(*counts, fp_weight=0.5, weights=np.ones((3, 9)), **rules)
        np.testing.assert_array_equal(weighted, np.full(3, plain))


# TP, FP, TP over 3 ground truth: precision 1, 1/2, 2/3 at recall 1/3, 1/3, 2/3. On the grid
# r_k = k/100: 1 for k = 0..33 (below the first recall); for k = 34..66 the line from the last
# point of recall 1/3 (1/2) to (2/3, 2/3): 1/2 + (r - 1/3) / 2, whose sum is
# 33/2 + (16.5 - 11) / 2 = 19.25; 0 for k = 67..100 (beyond the highest recall).
# AP = (34 + 19.25) / 101.
IS_TP = np.array([True, False, True])
AP_TFT_OF_3 = 53.25 / 101


def test_forecast_ap_formula() -> None:
    assert algo.forecast_ap(IS_TP, 3) == pytest.approx(AP_TFT_OF_3, abs=1e-15)
    # the same ground truth given per scene
    assert algo.forecast_ap(IS_TP, np.array([1, 2])) == pytest.approx(AP_TFT_OF_3, abs=1e-15)
    # AV2's AP is the mean over all 101 points (no min-recall cut): one TP finding the only GT is 1
    assert algo.forecast_ap(np.array([True]), 1) == 1.0
    # no true positive: 0; no ground truth: NaN
    assert algo.forecast_ap(np.array([False, False]), 2) == 0.0
    assert algo.forecast_ap(np.zeros(0, bool), 2) == 0.0
    assert np.isnan(algo.forecast_ap(np.array([False]), 0))


def test_forecast_ap_under_scene_weights() -> None:
    scene = np.array([0, 1, 1])
    npos = np.array([1, 2])
    w = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.0, 0.0]])
    ap = algo.forecast_ap(IS_TP, npos, scene=scene, weights=w)
    # scene 0 alone: its one TP finds its one GT, precision 1 at recall 1: AP 1.
    # scene 1 alone: FP then TP over 2 GT: (0, 0) then (1/2, 1/2); p(r) = r up to 1/2, then 0:
    # sum_{k=0}^{50} k / 100 = 12.75, AP = 12.75 / 101. Both scenes: the unweighted value.
    # No scene: no ground truth, NaN.
    np.testing.assert_allclose(ap[:3], [1.0, 12.75 / 101, AP_TFT_OF_3], rtol=0, atol=1e-12)
    assert np.isnan(ap[3])
    # no TP in any resample: 0 where there is ground truth
    np.testing.assert_array_equal(algo.forecast_ap(np.zeros(3, bool), npos, scene=scene, weights=w[:3]), 0.0)


def test_forecast_ap_unit_weights_equal_the_unweighted_value() -> None:
    rng = np.random.default_rng(1)
    for _ in range(10):
        n, s = int(rng.integers(1, 300)), int(rng.integers(1, 8))
        is_tp = rng.random(n) < 0.5
        scene = rng.integers(0, s, n)
        npos = np.bincount(scene[is_tp], minlength=s) + rng.integers(0, 4, s)
        plain = algo.forecast_ap(is_tp, npos)
        weighted = algo.forecast_ap(is_tp, npos, scene=scene, weights=np.ones((2, s)))
        np.testing.assert_allclose(weighted, [plain, plain], rtol=0, atol=1e-12)


def test_forecast_ap_is_the_devkit_precision_mean() -> None:
    # the AP reads the devkit's interpolated precision curve (all 101 points)
    md = det.accumulate(IS_TP, np.array([0.9, 0.8, 0.7]), 3, None)
    assert algo.forecast_ap(IS_TP, 3) == float(np.mean(md.precision))


def test_forecast_map_skips_classes_without_ground_truth() -> None:
    assert float(algo.forecast_map(np.array([0.2, np.nan, 0.4]))) == pytest.approx(0.3)
    assert np.isnan(algo.forecast_map(np.array([np.nan, np.nan])))
    np.testing.assert_allclose(algo.forecast_map(np.array([[0.2, np.nan], [np.nan, np.nan], [0.1, 0.3]])),
                               [0.2, np.nan, 0.2])


def test_scene_total() -> None:
    x = np.array([1.0, 2.0, 4.0])
    assert algo.scene_total(x) == 7.0
    np.testing.assert_array_equal(algo.scene_total(x, np.array([[1.0, 0, 2], [0, 3, 0]])), [9.0, 6.0])
