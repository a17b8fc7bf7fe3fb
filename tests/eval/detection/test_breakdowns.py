"""Hand-worked breakdowns: AP and recall by distance bin, recall by visibility and motion label."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from fsbench.eval.detection.config import DetectionConfig
from fsbench.eval.detection.evaluate import distance_breakdown, evaluate, recall_breakdowns
from fsbench.eval.ground_truth import EvalGroundTruth
from fsbench.runs import Predictions

CAR = 0


def ground_truth() -> EvalGroundTruth:
    """One sample, ego at the origin: a car 10 m away (visibility 0-40 %, static) and a car 25 m
    away (visibility 80-100 %, linear)."""
    xyz = np.array([[10.0, 0, 0], [25.0, 0, 0]])
    unit_q = np.tile([1.0, 0, 0, 0], (2, 1))
    return EvalGroundTruth(
        sample_tokens=pa.array(["s0"]), ego_xy=np.zeros((1, 2)), token=pa.array(["near", "far"]),
        sample=np.zeros(2, np.int64), detection_class=np.full(2, CAR), is_rack=np.zeros(2, bool),
        translation=xyz, size=np.ones((2, 3)), rotation=unit_q, velocity=np.zeros((2, 2)),
        num_pts=np.full(2, 5), attribute=np.full(2, -1), num_attributes=np.zeros(2, np.int64),
        ego_dist=np.array([10.0, 25.0]), in_bike_rack=np.zeros(2, bool),
        visibility=np.array(["1", "4"], dtype=object), motion_label=np.array(["static", "linear"], dtype=object),
        checksum_source=Path("gt"))


def predictions() -> Predictions:
    """One car prediction 0.3 m from the near car."""
    return Predictions(
        sample_tokens=["s0"], sample=np.zeros(1, np.int64), translation=np.array([[10.3, 0, 0]]),
        size=np.ones((1, 3)), rotation=np.array([[1.0, 0, 0, 0]]), velocity=np.zeros((1, 2)),
        detection_class=np.array([CAR]), score=np.array([0.9]), attribute=np.array([-1]),
        num_pts=np.array([-1]), meta={})


@pytest.fixture()
def result():
    return evaluate(predictions(), ground_truth(), DetectionConfig(), source="test")


def test_overall(result) -> None:
    # 1 TP of 2 GT: precision 1 up to recall 0.5, then 0 -> AP = mean(clip(p[11:] - 0.1)) / 0.9
    assert result.npos["car"] == 2
    assert result.label_aps["car"][2.0] == pytest.approx((40 * 0.9) / 90 / 0.9)


def test_distance_bins(result) -> None:
    rows = {(r["bin"], r["metric"], r["threshold_m"]): r for r in distance_breakdown(result, ground_truth())
            if r["class"] == "car"}
    # 0-20 m: the near car alone, found: recall 1, AP 1 (precision 1 at every recall)
    assert rows[("0-20m", "ap", None)]["value"] == pytest.approx(1.0) and rows[("0-20m", "ap", None)]["count"] == 1
    assert rows[("0-20m", "recall", 2.0)]["value"] == 1.0
    # 20-30 m: the far car, no prediction in the bin: recall 0, AP 0
    assert rows[("20-30m", "ap", None)]["value"] == 0.0 and rows[("20-30m", "recall", 0.5)]["value"] == 0.0
    # 30-40 m: no ground truth of the class: recall undefined
    assert np.isnan(rows[("30-40m", "recall", 1.0)]["value"]) and rows[("30-40m", "recall", 1.0)]["count"] == 0


def test_visibility_and_motion_recall(result) -> None:
    rows = {(r["breakdown"], r["bin"], r["metric"], r["threshold_m"]): r
            for r in recall_breakdowns(result, ground_truth()) if r["class"] == "car"}
    # the prediction is 0.3 m off: a hit at every threshold
    assert rows[("visibility", "0-40", "average_recall", None)]["value"] == 1.0
    assert rows[("visibility", "80-100", "average_recall", None)]["value"] == 0.0
    assert rows[("motion", "static", "recall", 0.5)]["value"] == 1.0
    assert rows[("motion", "linear", "recall", 4.0)]["value"] == 0.0 and rows[("motion", "linear", "recall", 4.0)]["count"] == 1
