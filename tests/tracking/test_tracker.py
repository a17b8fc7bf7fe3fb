"""The tracker on hand-made detection sequences; every expectation is derived by hand in the
comments (gates of the centerpoint preset: car 4 m, pedestrian 1 m; max_age_frames 2; dt 0.5 s)."""

from __future__ import annotations

import numpy as np
import pytest

from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.tracking import Tracker, TrackerConfig, track_detections

CAR, TRUCK, PED, CONE = (DETECTION_CLASSES.index(c) for c in ("car", "truck", "pedestrian", "traffic_cone"))
DT = 0.5


def step(tracker: Tracker, k: int, xy, vel=None, cls=None, score=None) -> np.ndarray:
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    n = len(xy)
    vel = np.zeros((n, 2)) if vel is None else np.asarray(vel, np.float64).reshape(-1, 2)
    cls = np.full(n, CAR) if cls is None else np.asarray(cls, np.int64)
    score = np.full(n, 0.9) if score is None else np.asarray(score, np.float64)
    return tracker.step(xy, vel, cls, score, k * DT)


def test_crossing_paths_keep_their_ids_thanks_to_the_velocity():
    # A along +x at y 0, B along -x at y 0.5, 4 m/s = 2 m per frame: A x = -3, -1, 1, 3; B x = 3, 1, -1, -3.
    # Frame 2: A's detection (1, 0) is 0.5 m from B's track (1, 0.5) and 2 m from its own (-1, 0);
    # moved back by v dt = 2 m it is at (-1, 0), 0 m from its own track.
    tracker = Tracker()
    ids = []
    for k in range(4):
        ids.append(step(tracker, k, [[-3 + 2 * k, 0], [3 - 2 * k, 0.5]], vel=[[4, 0], [-4, 0]]).tolist())
    assert ids == [[0, 1]] * 4


def test_crossing_paths_without_velocity_swap_ids():
    # the same boxes with NaN velocities (no back-projection): at frame 2 the 0.5 m pairs win.
    tracker = Tracker()
    nan = np.full((2, 2), np.nan)
    ids = [step(tracker, k, [[-3 + 2 * k, 0], [3 - 2 * k, 0.5]], vel=nan).tolist() for k in range(3)]
    assert ids == [[0, 1], [0, 1], [1, 0]]


@pytest.mark.parametrize(("gap", "same"), [(1, True), (2, True), (3, False)])
def test_occlusion_gap(gap, same):
    # a car at 8 m/s (4 m per frame), missed for `gap` frames: the track coasts 4 m per missed
    # frame, so the detection after the gap is 0 m from it; it survives 2 missed frames (max_age_frames 2).
    tracker = Tracker()
    first = step(tracker, 0, [[0, 0]], vel=[[8, 0]])
    step(tracker, 1, [[4, 0]], vel=[[8, 0]])
    for missed, k in enumerate(range(2, 2 + gap), start=1):
        assert step(tracker, k, np.zeros((0, 2))).shape == (0,)
        assert tracker.num_tracks == (1 if missed <= 2 else 0)  # dies at its third missed frame
    k = 2 + gap
    again = step(tracker, k, [[4 * k, 0]], vel=[[8, 0]])
    assert (again[0] == first[0]) == same
    assert tracker.num_tracks == 1  # the old one matched, or died before the new one was born


def test_coasting_is_what_bridges_a_gap_of_a_fast_object():
    # without coasting, the detection at frame 4 moved back to (12, 0) would be 8 m from (4, 0)
    tracker = Tracker(TrackerConfig(max_age_frames=5))
    step(tracker, 0, [[0, 0]], vel=[[8, 0]])
    step(tracker, 1, [[4, 0]], vel=[[8, 0]])
    assert step(tracker, 4, [[16, 0]], vel=[[8, 0]]).tolist() == [0]


def test_one_frame_false_positive_is_born_and_dies():
    tracker = Tracker()
    car = [[0, 0]]
    assert step(tracker, 0, car).tolist() == [0]
    assert step(tracker, 1, [[0, 0], [30, 30]], cls=[CAR, PED]).tolist() == [0, 1]  # the FP starts track 1
    assert sorted(tracker.track_ids.tolist()) == [0, 1]
    step(tracker, 2, car)  # FP missed once
    step(tracker, 3, car)  # twice
    assert sorted(tracker.track_ids.tolist()) == [0, 1]
    step(tracker, 4, car)  # three times > max_age_frames 2: gone
    assert tracker.track_ids.tolist() == [0]
    assert step(tracker, 5, [[0, 0], [30, 30]], cls=[CAR, PED]).tolist() == [0, 2]


def test_class_switch_does_not_continue_the_track():
    tracker = Tracker()
    assert step(tracker, 0, [[0, 0]], cls=[CAR]).tolist() == [0]
    assert step(tracker, 1, [[0, 0]], cls=[TRUCK]).tolist() == [1]  # same place, other class: new track
    assert step(tracker, 2, [[0, 0]], cls=[CAR]).tolist() == [0]  # the car track coasted one frame
    assert step(tracker, 3, [[0, 0]], cls=[TRUCK]).tolist() == [1]


def test_untracked_classes_and_low_scores_get_minus_one():
    config = TrackerConfig(min_score=0.2, birth_score=0.5)
    tracker = Tracker(config)
    # a cone (no gate), a car below min_score, a car below birth_score, a car above
    ids = step(tracker, 0, [[0, 0], [10, 0], [20, 0], [30, 0]], cls=[CONE, CAR, CAR, CAR], score=[0.9, 0.1, 0.3, 0.6])
    assert ids.tolist() == [-1, -1, -1, 0]
    # below birth_score but above min_score: continues the existing track; below min_score: ignored
    assert step(tracker, 1, [[30, 0]], score=[0.3]).tolist() == [0]
    assert step(tracker, 2, [[30, 0]], score=[0.1]).tolist() == [-1]
    assert tracker.track_ids.tolist() == [0]


def test_gates_are_per_class_and_inclusive():
    tracker = Tracker()
    step(tracker, 0, [[0, 0], [50, 0], [100, 0]], cls=[PED, PED, CAR])
    # pedestrian 1.0 m away (on the gate) and 1.5 m away (beyond its 1 m); car 3.9 m away (within 4 m)
    ids = step(tracker, 1, [[1.0, 0], [51.5, 0], [103.9, 0]], cls=[PED, PED, CAR])
    assert ids.tolist() == [0, 3, 2]


def test_greedy_takes_the_nearest_pair_first():
    # track 0 at x 0, track 1 at x 3; detections at x 1.9 (1.9 from t0, 1.1 from t1) and x 0.5 (0.5 from t0)
    tracker = Tracker()
    step(tracker, 0, [[0, 0], [3, 0]])
    assert step(tracker, 1, [[1.9, 0], [0.5, 0]]).tolist() == [1, 0]
    # one detection between two tracks takes the nearer; the other track coasts
    tracker = Tracker()
    step(tracker, 0, [[0, 0], [3, 0]])
    assert step(tracker, 1, [[1.9, 0]]).tolist() == [1]


def test_scene_reset():
    tracker = Tracker()
    assert step(tracker, 0, [[0, 0], [5, 0]]).tolist() == [0, 1]
    with pytest.raises(ValueError, match="reset"):
        step(tracker, 0, [[0, 0]])  # time does not go forward without a reset
    tracker.reset()
    assert tracker.num_tracks == 0
    assert step(tracker, 0, [[0, 0], [5, 0]]).tolist() == [2, 3]  # new tracks; ids never reused
    assert tracker.num_tracks == 2


@pytest.mark.parametrize("n", [0, 1, 2, 7, 250])
def test_batch_sizes(n):
    # n cars on a 10 m grid, each at its own constant velocity (< 4 m/s): every id kept for 5 frames,
    # whatever the order the detections come in
    rng = np.random.default_rng(n)
    start = np.stack(np.divmod(np.arange(n), 16), axis=1) * 10.0
    vel = rng.uniform(-4, 4, size=(n, 2))
    cls = np.full(n, CAR)
    tracker = Tracker()
    first = tracker.step(start, vel, cls, np.full(n, 0.9), 0.0)
    assert first.tolist() == list(range(n))
    for k in range(1, 5):
        perm = rng.permutation(n)
        xy = start + vel * k * DT
        ids = tracker.step(xy[perm], vel[perm], cls, np.full(n, 0.9), k * DT)
        assert ids.tolist() == first[perm].tolist()
        h = tracker.history()
        assert h.xy.shape == (n, 4, 2) and h.valid.shape == (n, 4)
        np.testing.assert_allclose(h.xy[:, -1], xy[perm])
    assert tracker.num_tracks == n


def test_history():
    tracker = Tracker(TrackerConfig(history_frames=3))
    step(tracker, 0, [[0, 0]])
    h = tracker.history()
    assert h.valid.tolist() == [[False, False, True]]
    assert np.isnan(h.xy[0, :2]).all() and h.xy[0, 2].tolist() == [0, 0] and h.time_s[0, 2] == 0.0
    step(tracker, 1, [[1, 0]])
    step(tracker, 3, [[3, 0], [50, 50]])  # frame 2 missed; a new track at (50, 50)
    h = tracker.history()
    assert h.track_id.tolist() == [0, 1]
    assert h.valid.tolist() == [[True, True, True], [False, False, True]]
    assert h.xy[0, :, 0].tolist() == [0, 1, 3]
    assert h.time_s[0].tolist() == [0.0, 0.5, 1.5]  # the gap shows in the times
    step(tracker, 4, [[4, 0], [0, 0]], cls=[CAR, CONE])
    h = tracker.history()
    assert h.xy[0, :, 0].tolist() == [1, 3, 4]  # the oldest dropped at T_h
    assert h.track_id.tolist() == [0, -1] and not h.valid[1].any() and np.isnan(h.xy[1]).all()


def test_bad_inputs():
    tracker = Tracker()
    with pytest.raises(ValueError, match="xy"):
        tracker.step(np.zeros((2, 3)), np.zeros((2, 2)), np.zeros(2, int), np.zeros(2), 0.0)
    with pytest.raises(ValueError, match="DETECTION_CLASSES"):
        tracker.step(np.zeros((1, 2)), np.zeros((1, 2)), np.array([10]), np.zeros(1), 0.0)
    with pytest.raises(ValueError, match="finite"):
        tracker.step(np.full((1, 2), np.nan), np.zeros((1, 2)), np.array([0]), np.zeros(1), 0.0)


def test_track_detections_over_scenes():
    # scene 7: samples 2 (t 0) and 0 (t 0.5); scene 3: sample 1 (t 0); boxes listed out of order.
    # Scene 3 is visited first; the box at the same place in scene 7 starts a new track.
    sample = np.array([0, 1, 2, 2])
    xy = np.array([[0.2, 0], [0, 0], [0, 0], [20, 0]])
    ids = track_detections(sample, xy, np.zeros((4, 2)), np.full(4, CAR), np.full(4, 0.9),
                           sample_scene=np.array([7, 3, 7]), sample_time_s=np.array([0.5, 0.0, 0.0]))
    assert ids.tolist() == [1, 0, 1, 2]


@pytest.mark.parametrize(("order", "expected"), [("score", [1, 0]), ("distance", [0, 1])])
def test_greedy_order(order, expected):
    # track 0 at x 0; detection A at x 0.5 (score 0.4), B at x 1.0 (score 0.9): by score B takes
    # the track first and A starts track 1; by distance A (0.5 m) takes it and B starts track 1
    tracker = Tracker(TrackerConfig(greedy_order=order))
    step(tracker, 0, [[0, 0]])
    assert step(tracker, 1, [[0.5, 0], [1.0, 0]], score=[0.4, 0.9]).tolist() == expected
