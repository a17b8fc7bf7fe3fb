"""Track histories by hand: the GT layout, the tracker's, and the ego-frame offsets."""

from __future__ import annotations

import numpy as np

from fsbench.models.foresight.data import pose_matrices
from fsbench.models.tf.history import ego_offsets, gt_history, tracker_history
from fsbench.tracking import Tracker, TrackerConfig, TrackHistory

NAN = np.nan


def test_gt_history_is_chronological_and_right_aligned() -> None:
    # agent 0: 2 valid past steps of 3 (newest first); agent 1: none
    past_xy = np.array([[[9.0, 0.0], [8.0, 0.0], [0.0, 0.0]], [[NAN, NAN]] * 3])
    past_valid = np.array([[True, True, False], [False, False, False]])
    past_t = np.array([[-0.5, -1.0, NAN], [NAN] * 3])
    xy, t, valid = gt_history(past_xy, past_valid, past_t, np.array([[10.0, 0.0], [5.0, 5.0]]), frames=4)
    assert valid.tolist() == [[False, True, True, True], [False, False, False, True]]
    np.testing.assert_array_equal(xy[0, 1:], [[8.0, 0.0], [9.0, 0.0], [10.0, 0.0]])
    np.testing.assert_array_equal(t[0, 1:], [-1.0, -0.5, 0.0])
    assert np.isnan(xy[0, 0]).all() and np.isnan(t[1, :3]).all()
    np.testing.assert_array_equal(xy[1, 3], [5.0, 5.0])
    # T_h = 1: the current position only; T_h > P + 1: the extra slots invalid
    assert gt_history(past_xy, past_valid, past_t, np.zeros((2, 2)), frames=1)[2].tolist() == [[True], [True]]
    assert gt_history(past_xy, past_valid, past_t, np.zeros((2, 2)), frames=6)[2][0].tolist() == \
        [False, False, False, True, True, True]


def test_tracker_history_relative_times_and_untracked() -> None:
    tr = Tracker(TrackerConfig(max_dist_m={"car": 2.0}, history_frames=3))
    cls = np.array([0, 0])  # car
    tr.step(np.array([[0.0, 0.0], [50.0, 0.0]]), np.zeros((2, 2)), cls, np.ones(2), 10.0)
    ids = tr.step(np.array([[1.0, 0.0], [80.0, 0.0]]), np.zeros((2, 2)), cls, np.ones(2), 10.5)
    assert ids[0] == 0 and ids[1] == 2  # the second detection starts a new track
    xy, t, valid = tracker_history(tr.history(), np.array([[1.0, 0.0], [80.0, 0.0]]), 10.5)
    assert valid.tolist() == [[False, True, True], [False, False, True]]
    np.testing.assert_array_equal(xy[0, 1:], [[0.0, 0.0], [1.0, 0.0]])
    np.testing.assert_array_equal(t[0, 1:], [-0.5, 0.0])
    # an untracked detection (id -1): its current position alone
    hist = TrackHistory(np.array([-1]), np.full((1, 3, 2), NAN), np.full((1, 3), NAN), np.zeros((1, 3), bool))
    xy, t, valid = tracker_history(hist, np.array([[3.0, 4.0]]), 2.0)
    assert valid.tolist() == [[False, False, True]]
    np.testing.assert_array_equal(xy[0, 2], [3.0, 4.0])
    assert t[0, 2] == 0.0


def test_ego_offsets_by_hand() -> None:
    # ego at (100, 50) facing +y (yaw 90 deg): global +y is ego +x, global -x is ego +y
    q = np.array([[np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]])
    pose = pose_matrices(np.array([[100.0, 50.0, 0.0]]), q)
    xy = np.array([[[NAN, NAN], [110.0, 57.0], [111.0, 60.0]]])   # the agent moved 1 m -x and 3 m +y
    valid = np.array([[False, True, True]])
    off = ego_offsets(xy, valid, np.array([[111.0, 60.0, 1.0]]), pose)
    np.testing.assert_allclose(off[0], [[0.0, 0.0], [-3.0, 1.0], [0.0, 0.0]], atol=1e-12)
