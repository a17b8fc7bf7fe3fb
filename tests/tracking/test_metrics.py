"""CLEAR-MOT counts on hand-made frames; expectations derived by hand in the comments."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.tracking import Tracker, mot_counts


def counts(gt, tracks, radius_m=2.0):
    """gt / tracks: lists of (frame, id, x, y, cls)."""
    def cols(rows):
        a = np.array(rows, dtype=object).reshape(-1, 5)
        return (a[:, 0].astype(int), a[:, 1].astype(int), a[:, 2:4].astype(float), a[:, 4].astype(str))
    return mot_counts(*cols(gt), *cols(tracks), radius_m=radius_m)


def test_one_id_switch_one_fragment_one_false_positive():
    # object 1 (car) at x = frame, frames 0..5. Track 10 covers frames 0, 1, (miss at 2), 3; track 11
    # frames 4, 5 (an ID switch at 4); track 12 at frame 5 is 100 m away (a FP).
    gt = [(f, 1, f, 0, "car") for f in range(6)]
    tracks = [(0, 10, 0.1, 0, "car"), (1, 10, 1.2, 0, "car"), (3, 10, 3, 0.3, "car"),
              (4, 11, 4, 0, "car"), (5, 11, 5, 0, "car"), (5, 12, 100, 0, "car")]
    c = counts(gt, tracks)
    assert (c.gt, c.predictions, c.matches, c.misses, c.false_positives, c.id_switches, c.fragments) == \
        (6, 6, 5, 1, 1, 1, 1)
    assert math.isclose(c.mota, 1 - (1 + 1 + 1) / 6)  # 0.5
    assert math.isclose(c.motp_m, (0.1 + 0.2 + 0.3) / 5)
    assert c.to_json()["mota"] == c.mota


def test_previous_match_is_kept_within_the_radius():
    # frame 1: track A (last match) 1.5 m away, track B 0.1 m away: A is kept, B is a FP, no switch
    gt = [(0, 1, 0, 0, "car"), (1, 1, 0, 0, "car")]
    tracks = [(0, 1, 0.2, 0, "car"), (1, 1, 1.5, 0, "car"), (1, 2, 0.1, 0, "car")]
    c = counts(gt, tracks)
    assert (c.matches, c.false_positives, c.id_switches) == (2, 1, 0)
    # beyond the radius the match is not kept: B takes over, an ID switch
    tracks[1] = (1, 1, 2.5, 0, "car")
    c = counts(gt, tracks)
    assert (c.matches, c.false_positives, c.id_switches) == (2, 1, 1)


def test_class_aware_and_hungarian():
    # a pedestrian track on a car: no match (1 FN, 1 FP)
    c = counts([(0, 1, 0, 0, "car")], [(0, 5, 0, 0, "pedestrian")])
    assert (c.matches, c.misses, c.false_positives) == (0, 1, 1)
    # objects at x 0 and 2, tracks at x 1 (1 m from both) and -1.5 (1.5 m from the first only):
    # the Hungarian assignment pairs (0, -1.5) and (2, 1): 2 matches (a greedy pass could take (0, 1) first)
    c = counts([(0, 1, 0, 0, "car"), (0, 2, 2, 0, "car")], [(0, 7, 1, 0, "car"), (0, 8, -1.5, 0, "car")])
    assert (c.matches, c.misses, c.false_positives) == (2, 0, 0)
    assert math.isclose(c.motp_m, (1 + 1.5) / 2)


def test_untracked_rows_are_left_out_and_empty_input():
    c = counts([(0, 1, 0, 0, "car")], [(0, -1, 0, 0, "car")])
    assert (c.predictions, c.matches, c.misses, c.false_positives) == (0, 0, 1, 0)
    assert c.mota == 0.0
    c = counts([], [])
    assert c.gt == 0 and math.isnan(c.mota) and math.isnan(c.motp_m)


def test_fragment_needs_a_resumed_match():
    # matched, missed, missed (end): no fragment; an object absent from frames (not annotated) is no gap
    gt = [(0, 1, 0, 0, "car"), (1, 1, 0, 0, "car"), (2, 1, 0, 0, "car")]
    assert counts(gt, [(0, 3, 0, 0, "car")]).fragments == 0
    gt = [(0, 1, 0, 0, "car"), (2, 1, 0, 0, "car")]
    assert counts(gt, [(0, 3, 0, 0, "car"), (2, 3, 0, 0, "car")]).fragments == 0


def test_tracker_output_after_a_long_gap_is_one_switch_and_one_fragment():
    # a car at 8 m/s detected at frames 0-1 and 5-7 (a 3-frame gap > max_age_frames 2): the tracker
    # starts a new track after the gap, so the object (present in all 8 frames) has 3 misses,
    # 1 ID switch and 1 fragment: MOTA = 1 - (3 + 0 + 1) / 8
    car = DETECTION_CLASSES.index("car")
    tracker = Tracker()
    gt, tracks = [], []
    for f in range(8):
        x = 4.0 * f
        gt.append((f, 1, x, 0, car))
        if f in (0, 1, 5, 6, 7):
            (tid,) = tracker.step(np.array([[x, 0.0]]), np.array([[8.0, 0.0]]), np.array([car]), np.array([0.9]),
                                  0.5 * f)
            tracks.append((f, tid, x, 0, car))
        else:
            tracker.step(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0), 0.5 * f)
    assert [t[1] for t in tracks] == [0, 0, 1, 1, 1]
    c = counts(gt, tracks)
    assert (c.matches, c.misses, c.false_positives, c.id_switches, c.fragments) == (5, 3, 0, 1, 1)
    assert math.isclose(c.mota, 1 - 4 / 8)


def test_row_order_does_not_matter():
    rng = np.random.default_rng(0)
    gt = [(f, o, o * 10 + 0.1 * f, 0, "car") for f in range(5) for o in range(4)]
    tracks = [(f, o + 100 * (f > 2 and o == 1), o * 10 + 0.1 * f + 0.3, 0, "car") for f in range(5) for o in range(4)]
    a = counts(gt, tracks)
    b = counts([gt[i] for i in rng.permutation(len(gt))], [tracks[i] for i in rng.permutation(len(tracks))])
    assert dataclasses.replace(a, distance_sum_m=0.0) == dataclasses.replace(b, distance_sum_m=0.0)
    assert math.isclose(a.distance_sum_m, b.distance_sum_m)
    assert a.id_switches == 1 and a.matches == 20
