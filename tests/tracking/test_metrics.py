"""CLEAR-MOT counts on hand-made frames; expectations derived by hand in the comments."""

from __future__ import annotations

import math

import numpy as np

from fsbench.tracking import mot_counts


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
