"""``forecast.agents: gt_agents`` (the ``nuscenes-prediction`` profile): forecasts of given
ground-truth agents scored without matching, K in {1, 5, 10}, plain means over the predictions.
Values derived by hand: every mode is the ground truth shifted by a constant, so its ADE, FDE and
largest error all equal the shift."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from fsbench.errors import ConfigError, DataError
from fsbench.eval.detection.evaluate import pred_ego_dist
from fsbench.eval.forecast.evaluate import evaluate_forecast
from fsbench.eval.forecast.matching import at_centre
from fsbench.eval.profiles import ForecastConfig, load_profile
from tests.helpers.forecast_world import Box, Pred, line, predictions, world

PROFILE = load_profile("nuscenes-prediction")


def test_at_centre_takes_the_nearest_box_of_the_pool_without_assignment():
    gt_pool = np.array([0, 0, 1, 0])
    gt_xy = np.array([[0.0, 0.0], [0.0004, 0.0], [0.0, 0.0], [0.0, 0.0]])  # gt 3 sits on gt 0
    pred_pool = np.array([0, 0, 1, 0, 0, 0, 1])
    pred_xy = np.array([[0.0, 0.0], [0.0004, 0.0], [0.0003, 0.0], [5.0, 5.0], [0.0003, 0.0], [0.001, 0.0],
                        [0.001, 0.0]])
    got = at_centre(pred_pool, pred_xy, gt_pool, gt_xy, 0.001)
    # tie -> lower index; shared boxes (1, 4, 5 all take gt 1); pools apart; none -> -1; <= the threshold
    assert got.tolist() == [0, 1, 2, -1, 1, 1, 2]
    assert at_centre(pred_pool[:0], pred_xy[:0], gt_pool, gt_xy, 0.001).tolist() == []


def _shifted(future, shifts, axis):
    f = np.array(future)
    d = np.zeros(2)
    out = []
    for s in shifts:
        d[:] = 0
        d[axis] = s
        out.append((f + d).tolist())
    return out


def _world():
    car_future, ped_future = line(0, 0, 1.0), line(10, 0, 0.0, 1.0)
    boxes = [Box(0, "car", (0.0, 0.0), car_future), Box(0, "pedestrian", (10.0, 0.0), ped_future),
             Box(1, "car", (0.0, 0.0), line(0, 0, 1.0, n=6))]
    # car: 11 modes, most probable first; top-1 shift 3, best of the top 5: 1.5, of the top 10: 0.5 (0.1 is 11th)
    car_shifts = [3.0, 2.5, 4.0, 1.5, 2.0, 1.0, 0.75, 0.5, 3.5, 0.6, 0.1]
    car_prob = list(np.linspace(0.2, 0.01, 11))
    # pedestrian: the most probable mode exactly 2 m off (a miss: the devkit's >=), the next 1 m; the
    # other 9 (probability 0, as one array holds every box's 11 modes) 50 m off
    ped = Pred(0, "pedestrian", (10.0, 0.0), 1.0, _shifted(ped_future, [2.0, 1.0] + [50.0] * 9, 0),
               [0.7, 0.3] + [0.0] * 9)
    car = Pred(0, "car", (0.0, 0.0), 1.0, _shifted(car_future, car_shifts, 1), car_prob)
    return boxes, car, ped


def _score(boxes, preds, cfg=PROFILE.forecast, n_samples=2):
    g, fgt = world(boxes, n_samples)
    pr, trajs, pb = predictions(preds, n_samples)
    return evaluate_forecast(pr, trajs, pb, pr.sample, pred_ego_dist(pr, pr.sample, g), g, fgt, cfg,
                             dict(PROFILE.detection.class_range_m))


def test_metrics_at_k_1_5_10_are_plain_means_over_the_predictions():
    boxes, car, ped = _world()
    res = _score(boxes, [car, ped, car])  # the car twice: it counts twice, as in the devkit
    got = {(r["class"], r["metric"]): r["value"] for r in res.rows}
    expected = {"k1": (8 / 3, 1.0), "": (4 / 3, 0.0), "k10": (2 / 3, 0.0)}  # (ADE = FDE, MR)
    for k, (err, miss) in expected.items():
        suffix = f"_{k}" if k else ""
        for m in ("min_ade", "min_fde"):
            assert got[("all", m + suffix)] == pytest.approx(err, abs=1e-12)
        assert got[("all", "miss_rate" + suffix)] == miss
    assert got[("car", "min_ade")] == 1.5 and got[("pedestrian", "min_ade")] == 1.0
    assert got[("pedestrian", "min_ade_k1")] == 2.0 and got[("pedestrian", "miss_rate_k1")] == 1.0
    assert not any(m.startswith(("epa", "forecast_ap", "matched_recall")) for _, m in got)
    assert res.pairs.num_rows == 3 and res.pairs.column("gt_row").to_pylist() == [0, 1, 0]
    assert res.curve.num_rows == 0 and res.gate == {} and res.resampling == {}


def test_a_prediction_off_every_box_is_an_error():
    boxes, car, _ = _world()
    stray = Pred(0, "car", (0.5, 0.0), 1.0, car.modes, car.prob)
    with pytest.raises(DataError, match="box 1 .*lies on no evaluated ground-truth box"):
        _score(boxes, [car, stray])


def test_a_short_future_warns_and_scores_its_valid_steps(caplog):
    boxes, _, _ = _world()
    short = line(0, 0, 1.0, n=6) + [(99.0, 99.0)] * 6  # forecast steps beyond the future are not scored
    p = Pred(1, "car", (0.0, 0.0), 1.0, [[(x, y + 0.5) for x, y in short]], [1.0])
    with caplog.at_level(logging.WARNING):
        res = _score(boxes, [p])
    assert "1 of 1 agents have a future shorter than 6 s" in caplog.text
    got = {(r["class"], r["metric"]): r["value"] for r in res.rows}
    assert got[("all", "min_ade")] == 0.5 and got[("all", "min_fde")] == 0.5 and got[("all", "miss_rate")] == 0.0


def test_profile_rules():
    cfg = PROFILE.forecast
    assert cfg.modes == 5 and cfg.extra_modes == (10,) and cfg.miss_inclusive
    with pytest.raises(ConfigError, match="extra_modes"):
        ForecastConfig(modes=5, extra_modes=(5,))
    with pytest.raises(ConfigError, match="extra_modes"):
        ForecastConfig(extra_modes=(1,))
    with pytest.raises(ConfigError, match="aggregation must be 'mean'"):
        ForecastConfig(agents="gt_agents", aggregation="tp_curve")
    with pytest.raises(ConfigError, match="forecast.agents"):
        ForecastConfig(agents="detected")
