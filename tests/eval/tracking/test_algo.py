"""The tracking evaluation's pure functions on hand-worked values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fsbench.eval.tracking import algo
from fsbench.eval.tracking.config import SUMMED_METRICS, TrackingConfig
from fsbench.errors import ConfigError


def test_track_scores_are_the_devkits_np_mean_in_frame_order() -> None:
    rng = np.random.default_rng(0)
    n_tracks, rows = 40, []
    for t in range(n_tracks):
        frames = np.sort(rng.choice(60, int(rng.integers(1, 41)), replace=False))
        rows += [(t, int(f), float(rng.random())) for f in frames]
    order = rng.permutation(len(rows))
    track = np.array([rows[i][0] for i in order])
    frame = np.array([rows[i][1] for i in order])
    score = np.array([rows[i][2] for i in order])
    got = algo.track_mean_scores(track, frame, score)
    for t in range(n_tracks):
        own = [s for tt, _, s in rows if tt == t]  # frame order, as the devkit lists them
        assert (got[track == t] == np.mean(own)).all()  # bit for bit: same pairwise summation


def test_gap_rows_and_the_devkits_reversed_interpolation_weight() -> None:
    track = np.array([1, 0, 1, 0, 1])
    frame = np.array([1, 0, 2, 3, 5])
    left, right, at = algo.gap_rows(track, frame)
    assert at.tolist() == [1, 2, 3, 4] and left.tolist() == [1, 1, 2, 2] and right.tolist() == [3, 3, 4, 4]
    # a frame a quarter of the way from the box before: the devkit gives the box after 3/4 of the weight
    r = algo.right_ratio(np.array([0]), np.array([1_000]), np.array([4_000]))
    assert r.tolist() == [0.75]
    xy = algo.interpolate(np.array([[0.0, 0.0]]), np.array([[4.0, 8.0]]), r)
    assert xy.tolist() == [[3.0, 6.0]]
    assert algo.interpolate(np.array([0.5]), np.array([0.5]), np.array([0.3])).tolist() == [(1 - 0.3) * 0.5 + 0.3 * 0.5]


def test_recall_thresholds_by_hand() -> None:
    thr, rec = algo.recall_thresholds(np.array([0.7, 0.9, 0.6, 0.8]), 10, 0.1, 4)
    # recalls 0.1, 0.4, 0.7, 1.0 (reported highest first); 4 matches of 10 reach 0.4 at most
    assert rec.tolist() == [1.0, 0.7, 0.4, 0.1]
    assert np.isnan(thr[:2]).all() and thr[2:].tolist() == [0.6, 0.9]
    # tied scores: recalls 0.1, 0.325, 0.55 share one threshold; 0.775 and 1 are beyond 3 of 4
    thr, rec = algo.recall_thresholds(np.array([0.5, 0.5, 0.5]), 4, 0.1, 5)
    assert np.isnan(thr[:2]).all() and (thr[2:] == 0.5).all()
    thr, rec = algo.recall_thresholds(np.zeros(0), 4, 0.1, 3)
    assert np.isnan(thr).all() and np.isnan(rec).all()


def test_threshold_values_repeat_and_pad() -> None:
    thr = np.array([np.nan, np.nan, 0.6, 0.6, 0.9])
    out = algo.threshold_values(thr, np.array([0.6, 0.9]), np.array([[1.0, 2.0], [3.0, 4.0]]))
    assert np.isnan(out[:, :2]).all() and out[:, 2:].tolist() == [[1.0, 1.0, 2.0], [3.0, 3.0, 4.0]]


def test_lane_metrics_by_hand() -> None:
    a = lambda v: np.array([v])  # noqa: E731
    m = algo.lane_metrics(tp=a(6), fn=a(3), fp=a(2), ids=a(1), gt=a(10), d_sum=a(3.5), frames=a(4), mt=a(1), ml=a(0),
                          frag=a(1), tid_frames=a(2), lgd_frames=a(3), tracked_objects=a(2))
    # recall counts the switch; MOTAR's recall does not: r = 0.6, (3 + 1 + 2 - 0.4 * 10) / 6
    assert m["recall"][0] == 0.7 and m["motar"][0] == pytest.approx(1 - 2 / 6, abs=1e-15)
    assert m["mota"][0] == pytest.approx(0.4, abs=1e-15) and m["motp"][0] == 0.5 and m["faf"][0] == 50.0
    assert m["tid"][0] == 0.5 and m["lgd"][0] == 0.75 and m["tp"][0] == 6 and m["ids"][0] == 1
    # clipped at 0; NaN without matches
    m = algo.lane_metrics(tp=a(0), fn=a(10), fp=a(50), ids=a(0), gt=a(10), d_sum=a(0.0), frames=a(5), mt=a(0),
                          ml=a(1), frag=a(0), tid_frames=a(0), lgd_frames=a(0), tracked_objects=a(0))
    assert m["mota"][0] == 0 and math.isnan(m["motar"][0]) and math.isnan(m["motp"][0])
    assert math.isnan(m["tid"][0]) and math.isnan(m["lgd"][0]) and m["recall"][0] == 0


def test_picks_means_and_unreached_values() -> None:
    assert algo.best_threshold(np.array([np.nan, 0.2, 0.5, 0.5])) == 2 and algo.best_threshold(np.full(3, np.nan)) is None
    assert algo.averaged(np.array([np.nan, 0.5, 1.0]), 0.0) == 0.5 and math.isnan(algo.averaged(np.full(2, np.nan), 0))
    assert algo.over_classes("ids", np.array([1.0, np.nan, 2.0]), SUMMED_METRICS) == 3.0
    assert algo.over_classes("mota", np.array([0.5, np.nan, 1.0]), SUMMED_METRICS) == 0.75
    assert math.isnan(algo.over_classes("mota", np.full(2, np.nan), SUMMED_METRICS))
    assert algo.over_classes("fp", np.full(2, np.nan), SUMMED_METRICS) == 0.0
    worst = TrackingConfig().metric_worst
    assert algo.unreached_values("ml", worst["ml"], 7, 30) == 7 and algo.unreached_values("fn", worst["fn"], 7, 30) == 30
    assert math.isnan(algo.unreached_values("ids", worst["ids"], 7, 30))
    assert algo.unreached_values("faf", worst["faf"], 7, 30) == 500 and algo.unreached_values("motp", 2.0, 7, 30) == 2
    mt, ml = algo.ratio_flags(np.array([4, 1, 0]), np.array([5, 5, 3]))
    assert mt.tolist() == [True, False, False] and ml.tolist() == [False, False, True]


def test_config_preset_and_checks() -> None:
    cfg = TrackingConfig.preset()
    assert cfg == TrackingConfig() and cfg.class_names == ("bicycle", "bus", "car", "motorcycle", "pedestrian",
                                                          "trailer", "truck")
    assert cfg.devkit_cfg()["class_range"]["pedestrian"] == 40 and cfg.devkit_cfg()["dist_th_tp"] == 2.0
    assert TrackingConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ConfigError, match="tracking_names must be detection classes"):
        TrackingConfig(tracking_names=("car", "spaceship"))
    with pytest.raises(ConfigError, match="class_range_m must give a range for exactly"):
        TrackingConfig(class_range_m={"car": 50})
    with pytest.raises(ConfigError, match="metric_worst must give a value for every metric; missing: amota"):
        TrackingConfig(metric_worst={k: v for k, v in cfg.metric_worst.items() if k != "amota"})
    with pytest.raises(ConfigError, match="tracking config: unknown key tracking.colour"):
        TrackingConfig.from_json({"colour": 1})


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"class_range_m": {**TrackingConfig().class_range_m, "car": 0}},
     r"class_range_m\['car'\] must be a number in \(0, 1000\]"),
    ({"class_range_m": {**TrackingConfig().class_range_m, "bus": float("nan")}}, r"class_range_m\['bus'\]"),
    ({"dist_th_tp_m": 1e9}, r"dist_th_tp_m must be a number in \(0, 100\] \(metres; devkit 2\), got 1000000000.0"),
    ({"dist_th_tp_m": True}, r"dist_th_tp_m must be a number"),
    ({"min_recall": 1.5}, r"min_recall must be a number in \[0, 1\]"),
    ({"max_boxes_per_sample": 10**9}, r"max_boxes_per_sample must be an integer in \[1, 10000\]"),
    ({"num_thresholds": 0}, r"num_thresholds must be an integer in \[1, 1000\] \(devkit 40\), got 0"),
    ({"num_thresholds": 40.0}, r"num_thresholds must be an integer"),
    ({"metric_worst": {**TrackingConfig().metric_worst, "faf": 1e300}}, r"metric_worst\['faf'\] must be a number in "
                                                                         r"\[-1, 1e\+06\]"),
    ({"metric_worst": {**TrackingConfig().metric_worst, "tid": -2}}, r"metric_worst\['tid'\]"),
    ({"metric_worst": {**TrackingConfig().metric_worst, "speed": 1}}, r"metric_worst: unknown metrics speed"),
])
def test_config_bounds(kwargs: dict[str, object], message: str) -> None:
    """Every number of the tracking config is range-checked (fsbench.bounds), before anything is
    allocated from it (num_thresholds lanes, max_boxes_per_sample)."""
    with pytest.raises(ConfigError, match=message):
        TrackingConfig(**kwargs)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=message):
        TrackingConfig.from_json({**TrackingConfig().to_json(), **kwargs})
