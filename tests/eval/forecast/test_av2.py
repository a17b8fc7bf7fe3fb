"""The ``av2`` profile's rules (``fsbench.eval.forecast.av2``) on hand-worked values: step
scalars, motion profiles of ground truth and predictions, the min-ADE mode, and one scene scored
end to end (speed-widened thresholds, the first five modes only, false positives counted in
their own motion profile); the consecutive future and the 50 m radius."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fsbench.eval.forecast import av2
from fsbench.eval.forecast.selection import gt_future, gt_selection
from fsbench.eval.profiles import load_profile
from tests.helpers.forecast_world import (
    STEPS,
    Box,
    Pred,
    line,
    metric_rows,
    world,
)

CAR, PED = 2.36, 0.80  # av2's mean speeds of REGULAR_VEHICLE and PEDESTRIAN


def test_step_scalars():
    assert av2.step_scalars(6) == pytest.approx([0, 1 / 6, 2 / 6, 3 / 6, 4 / 6, 5 / 6, 1], abs=1e-15)


def _profiles(futures, speed, n_valid=None):
    fut = np.array(futures, dtype=float)
    valid = np.ones(fut.shape[:2], dtype=bool)
    if n_valid is not None:
        valid[:, n_valid:] = False
    return av2.gt_motion_profile(np.zeros((len(fut), 2)), fut, valid, np.full(len(fut), speed), 0.5, 1.0).tolist()


def test_gt_motion_profile():
    slow = [(0.1 * (t + 1), 0.0) for t in range(6)]  # ends 0.6 m away < 1 + 2.36
    straight = [(2.0 * (t + 1), 0.0) for t in range(6)]  # v = 4 m/s, ends on c + 3 s v
    turning = [(2.0, 0.0), (3.5, 1.0), (4.5, 2.5), (5.2, 4.0), (5.7, 5.0), (6.0, 6.0)]  # 8.5 m off both
    assert _profiles([slow, straight, turning], CAR) == [av2.STATIC, av2.LINEAR, av2.NON_LINEAR]
    # three valid steps: threshold 1 + 3/6 * 2.36 = 2.18; ends 3 m away, on c + 1.5 s v
    assert _profiles([[(1.0, 0), (2.0, 0), (3.0, 0), (9, 9), (9, 9), (9, 9)]], CAR, n_valid=3) == [av2.LINEAR]
    # a pedestrian's threshold is 1 + 0.8 = 1.8 m at 3 s
    walk = [[(x * (t + 1) / 6, 0.0) if t < 5 else (x, 0.0) for t in range(6)] for x in (1.7, 1.9)]
    walk[1][0] = (0.0, 0.0)  # no first-step velocity: the linear target is the current position too
    assert _profiles(walk, PED) == [av2.STATIC, av2.NON_LINEAR]


def test_prediction_motion_profile_uses_the_mode_count():
    # a mode ending 3 m away: static with 6 stored modes (1 + 6/6 * 2.36 = 3.36), not with 5 (2.97)
    mode = np.array([[(0.5 * (t + 1), 0.0) if t < 5 else (3.0, 0.0) for t in range(6)]])
    mode[0, 0] = (0.0, 0.0)
    c, s = np.zeros((1, 2)), np.array([CAR])
    assert av2.prediction_motion_profile(c, mode, 6, s, 0.5, 1.0).tolist() == [av2.STATIC]
    assert av2.prediction_motion_profile(c, mode, 5, s, 0.5, 1.0).tolist() == [av2.NON_LINEAR]


def test_min_ade_mode():
    err = np.array([[[1.0, 3.0], [2.0, 2.0], [0.0, 5.0]]])  # ADE 2, 2, 2.5: the first of the tie
    ade, fde = av2.min_ade_mode(err, np.array([[True, True]]))
    assert (ade.tolist(), fde.tolist()) == ([2.0], [3.0])
    ade, fde = av2.min_ade_mode(err, np.array([[True, False]]))  # one step: ADE 1, 2, 0
    assert (ade.tolist(), fde.tolist()) == ([0.0], [0.0])


def _scene():
    """A linear car at (10, 0) (2 m per step), a static car at (-10, 0); a detection 0.3 m off
    the linear car whose five most probable modes are 3 m beside the truth (its sixth, least
    probable mode is the truth); a static and a linear false positive scoring higher."""
    truth = line(10.0, 0.0, 2.0)
    boxes = [Box(0, "car", (10.0, 0.0), truth[:6]), Box(0, "car", (-10.0, 0.0), [(-10.0, 0.0)] * 6)]
    offsets = [3.0, 3.5, 4.0, 4.0, 4.0, 0.0]
    modes = [[(x, y + d) for x, y in truth] for d in offsets]
    preds = [Pred(0, "car", (10.3, 0.0), 0.9, modes, [0.5, 0.3, 0.1, 0.05, 0.04, 0.01]),
             Pred(0, "car", (30.0, 30.0), 0.97, [[(30.0, 30.0)] * STEPS] * 6),
             Pred(0, "car", (-30.0, 30.0), 0.95, [line(-30.0, 30.0, 2.0, 0.0)] * 6)]
    return boxes, preds


def _score(cfg):
    return metric_rows(*_scene(), cfg, "av2_")


def test_av2_rows_by_hand():
    cfg = load_profile("av2").forecast
    v = _score(cfg)
    # linear: [linear FP 0.95, the detection 0.9]; its chosen mode ends 3 m off: a false positive
    # at 0.5 m (3 >= 0.5 + 2.36), a true positive at 1, 2, 4 m (precision 0.5 r: AP 0.25)
    assert v[("car", "av2_map_f_linear")] == pytest.approx((0 + 3 * 0.25) / 4, abs=1e-12)
    assert v[("car", "av2_ade_linear")] == pytest.approx(3.0, abs=1e-12)
    assert v[("car", "av2_fde_linear")] == pytest.approx(3.0, abs=1e-12)
    # static: only the static false positive counts (the detection's best mode is non-linear): AP 0,
    # ADE = FDE = 50 without a true positive
    assert v[("car", "av2_map_f_static")] == 0.0
    assert v[("car", "av2_ade_static")] == v[("car", "av2_fde_static")] == 50.0
    assert np.isnan(v[("car", "av2_map_f_non_linear")])
    assert np.isnan(v[("pedestrian", "av2_map_f_linear")])
    assert v[("all", "av2_map_f")] == pytest.approx(0.1875 / 2, abs=1e-12)
    assert v[("all", "av2_ade")] == pytest.approx((50 + 3) / 2, abs=1e-12)
    assert v[("car", "av2_map_f")] == pytest.approx(0.1875 / 2, abs=1e-12)
    # the profile's score gate is for fsbench's other metrics: the av2 values take every score
    gated = _score(dataclasses.replace(cfg, score_gate=0.99))
    assert gated.keys() == v.keys() and all(np.isclose(gated[k], v[k], rtol=0, atol=0, equal_nan=True) for k in v)
    # all six modes: the exact sixth one is chosen, a true positive at every threshold
    six = _score(dataclasses.replace(cfg, av2=dataclasses.replace(cfg.av2, top_k=6)))
    assert six[("car", "av2_map_f_linear")] == pytest.approx(0.25, abs=1e-12)
    assert six[("car", "av2_ade_linear")] == 0.0
    # without the speed widening the 3 m error misses at 0.5, 1 and 2 m
    flat = _score(dataclasses.replace(cfg, av2=dataclasses.replace(
        cfg.av2, category_speed_m_s={k: 0.0 for k in cfg.av2.category_speed_m_s})))
    assert flat[("car", "av2_map_f_linear")] == pytest.approx(0.25 / 4, abs=1e-12)


def test_consecutive_future_stops_at_the_first_skipped_sample():
    gt, fgt = world([Box(0, "car", (0.0, 0.0), line(0.0, 0.0, 1.0, n=6))], 1)
    fgt.future_offset[0, :6] = [1, 2, 4, 5, 6, 7]  # the chain skips the third sample
    cfg = load_profile("av2").forecast
    xy, valid = gt_future(fgt, np.array([0]), gt.detection_class, cfg)
    assert valid[0].tolist() == [True, True, False, False, False, False]
    assert xy[0, :2].tolist() == [[1.0, 0.0], [2.0, 0.0]] and np.isnan(xy[0, 2:]).all()
    _, chain = gt_future(fgt, np.array([0]), gt.detection_class, dataclasses.replace(cfg, future="chain"))
    assert chain[0].all()


def test_radius_filter_is_strict():
    gt, fgt = world([Box(0, "car", (49.9, 0.0)), Box(0, "pedestrian", (0.0, 50.0)), Box(0, "barrier", (30.0, 0.0))], 1)
    assert gt_selection(gt, fgt, load_profile("av2").forecast, {}).tolist() == [0, 2]
