"""The ``mfeval`` profile's rules (``fsbench.eval.forecast.mfeval``) on hand-worked values: the
best-F1 score, the AP above recall and precision 0.1, the top-K mode ties, and one sample scored
end to end (pre-filter, the 4 m forecast rule inside the AP matching, the metrics of the pairs
above the best score)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fsbench.errors import DataError
from fsbench.eval.forecast import mfeval
from fsbench.eval.profiles import load_profile
from tests.helpers.forecast_world import (
    STEPS,
    Box,
    Pred,
    line,
    metric_rows,
)


def test_best_f1_score():
    # tp 0 1 2 2, fp 1 1 1 2: precision 0, 1/2, 2/3, 1/2, recall 0, 1/3, 2/3, 2/3 (3 ground truth);
    # F1 0, 0.4, 0.667, 0.571: the third prediction's score
    is_tp = np.array([False, True, True, False])
    assert mfeval.best_f1_score(is_tp, np.array([0.9, 0.8, 0.7, 0.6]), 3, 1e-5) == 0.7
    assert mfeval.best_f1_score(np.array([False, False]), np.array([0.9, 0.8]), 3, 1e-5) == 0.9  # F1 0: the first
    assert mfeval.best_f1_score(is_tp, np.array([0.9, 0.8, 0.7, 0.6]), 0, 1e-5) == 0.0


def test_mfeval_ap():
    assert mfeval.mfeval_ap(np.array([True, True]), 2, 0.1, 0.1) == pytest.approx(1.0, abs=1e-12)
    # [FP, TP], one ground truth: p(r) = r / 2; mean over k = 11..100 of max(k / 200 - 0.1, 0)
    # = (0.005 * 4860 - 0.1 * 81) / 90 = 0.18, over 0.9: 0.2
    assert mfeval.mfeval_ap(np.array([False, True]), 1, 0.1, 0.1) == pytest.approx(0.2, abs=1e-12)
    assert mfeval.mfeval_ap(np.array([False]), 1, 0.1, 0.1) == 0.0
    assert mfeval.mfeval_ap(np.zeros(0, dtype=bool), 4, 0.1, 0.1) == 0.0


def test_top_k_modes_later_first():
    prob = np.array([[0.2, 0.5, 0.2, 0.1]])
    assert mfeval.top_k_modes_later_first(prob, 2).tolist() == [[1, 2]]
    assert mfeval.top_k_modes_later_first(prob, 3).tolist() == [[1, 2, 0]]


def _scene():
    """Sample 0: car A at (0, 0) moving 1 m per step (12 steps), car B at (20, 0) with only 5
    future steps (not evaluated, but in the pre-filter), truck C at (40, 0) standing (12 steps)."""
    truth = line(0.0, 0.0, 1.0)
    boxes = [Box(0, "car", (0.0, 0.0), truth), Box(0, "car", (20.0, 0.0), line(20.0, 0.0, 1.0, n=5)),
             Box(0, "truck", (40.0, 0.0), [(40.0, 0.0)] * STEPS)]
    off = lambda d: [(x, y + d) for x, y in truth]
    preds = [
        Pred(0, "car", (0.5, 0.0), 0.9, [off(3.0), off(5.0), off(0.0)], [0.6, 0.3, 0.1]),  # K = 2: 3 m at the end
        Pred(0, "car", (20.5, 0.0), 0.99, [off(0.0)] * 3, [0.4, 0.3, 0.3]),  # on B: dropped by the pre-filter
        Pred(0, "car", (1.0, 0.5), 0.95, [off(6.0), off(6.0), off(6.0)], [0.5, 0.3, 0.2]),  # nearest A, ends 6 m off
        Pred(0, "truck", (40.2, 0.0), 0.7, [[(40.0, 5.0)] * STEPS, [(40.0, 4.5)] * STEPS, [(40.0, 0.0)] * STEPS],
             [0.5, 0.5, 0.0]),  # the two kept modes end 5 and 4.5 m off
    ]
    return boxes, preds


def _score(cfg):
    return metric_rows(*_scene(), cfg, "mfeval_")


def test_mfeval_rows_by_hand():
    cfg = dataclasses.replace(load_profile("mfeval").forecast, modes=2)
    v = _score(cfg)
    # car: [the 6 m one (FP, A stays free), the detection (TP: 3 m < 4 m)] -> AP 0.2, best F1 at 0.9;
    # at >= 0.9 the Hungarian pairs A with the detection: minADE = minFDE = 3, no miss
    assert v[("car", "mfeval_map_f")] == pytest.approx(0.2, abs=1e-12)
    assert v[("car", "mfeval_best_score")] == 0.9
    assert (v[("car", "mfeval_min_ade")], v[("car", "mfeval_min_fde")], v[("car", "mfeval_mr")]) == (3.0, 3.0, 0.0)
    assert v[("car", "mfeval_total_gt")] == 1
    # truck: its forecast ends 4.5 m off: a false positive (AP 0), best score its own, paired: a miss
    assert v[("truck", "mfeval_map_f")] == 0.0 and v[("truck", "mfeval_best_score")] == 0.7
    assert (v[("truck", "mfeval_min_ade")], v[("truck", "mfeval_min_fde")], v[("truck", "mfeval_mr")]) == (4.5, 4.5, 1.0)
    # bus: nothing
    assert v[("bus", "mfeval_map_f")] == 0.0 and v[("bus", "mfeval_total_gt")] == 0
    assert np.isnan(v[("bus", "mfeval_min_ade")]) and v[("bus", "mfeval_best_score")] == 0.0
    assert v[("all", "mfeval_map_f")] == pytest.approx(0.2 / 3, abs=1e-12)
    assert (v[("all", "mfeval_min_ade")], v[("all", "mfeval_mr")], v[("all", "mfeval_total_gt")]) == (3.75, 0.5, 2)
    gated = _score(dataclasses.replace(cfg, score_gate=0.99))
    assert gated.keys() == v.keys() and all(np.isclose(gated[k], v[k], rtol=0, atol=0, equal_nan=True) for k in v)  # the gate is for fsbench's other metrics
    # K = 3 keeps the detection's exact mode: minADE 0
    assert _score(dataclasses.replace(cfg, modes=3))[("car", "mfeval_min_ade")] == 0.0


def test_mfeval_needs_k_modes():
    with pytest.raises(DataError, match="keeps the 10 most probable modes .* have 3"):
        _score(load_profile("mfeval").forecast)
