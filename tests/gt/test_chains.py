"""Hand-worked chains: PredictHelper masks, box velocity, motion labels."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from fsbench.gt.chains import box_velocity, elapsed_s, follow, predict_helper_mask
from fsbench.gt.motion import LABEL_ORDER, motion_label_array, motion_label_codes

S = 1_000_000  # microseconds per second


def chain_of(times_s: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One track: rows 0..n-1 linked in order, with these sample times."""
    n = len(times_s)
    nxt = np.append(np.arange(1, n), -1)
    prv = np.append(-1, np.arange(n - 1))
    ts = (np.array(times_s) * S).round().astype(np.int64)
    return ts, nxt, prv


def test_follow_walks_the_chain_and_stops_at_its_end() -> None:
    _, nxt, _ = chain_of([0, 0.5, 1.0])
    np.testing.assert_array_equal(follow(nxt, 3), [[1, 2, -1], [2, -1, -1], [-1, -1, -1]])


def test_track_that_ends_early() -> None:
    ts, nxt, _ = chain_of([0, 0.5, 1.0, 1.5])
    rows = follow(nxt, 12)
    mask = predict_helper_mask(ts, rows, 6.0, 0.15)
    assert mask[0].tolist() == [True] * 3 + [False] * 9
    assert mask[3].tolist() == [False] * 12  # the last annotation has no future
    np.testing.assert_allclose(elapsed_s(ts, rows, mask)[0, :3], [0.5, 1.0, 1.5])


def test_full_future_is_capped_at_twelve_steps_and_six_seconds() -> None:
    ts, nxt, _ = chain_of([0.5 * k for k in range(20)])
    mask = predict_helper_mask(ts, follow(nxt, 12), 6.0, 0.15)
    assert mask[0].all()  # steps at 0.5 .. 6.0 s, all < 6.15
    # with 14 steps the cap of 2 * 6 = 12 annotations still holds
    mask14 = predict_helper_mask(ts, follow(nxt, 14), 6.0, 0.15)
    assert mask14[0].sum() == 12


def test_irregular_timestamps_cut_at_the_buffer() -> None:
    # a dropped key frame: the 4th step comes 1 s after the 3rd
    ts, nxt, _ = chain_of([0, 0.5, 1.0, 1.5, 2.5, 3.0])
    mask = predict_helper_mask(ts, follow(nxt, 4), 2.0, 0.15)  # 2 s horizon: < 2.15 s
    assert mask[0].tolist() == [True, True, True, False]  # 2.5 s is past the buffer
    mask = predict_helper_mask(ts, follow(nxt, 4), 2.0, 0.5)
    assert mask[0].tolist() == [True, True, True, False]  # 2.5 > 2.0 + 0.5 is not < 2.5
    # just inside the buffer counts: 6.149 s < 6.15 s
    ts2, nxt2, _ = chain_of([0, 6.149])
    assert predict_helper_mask(ts2, follow(nxt2, 12), 6.0, 0.15)[0, 0]
    ts3, nxt3, _ = chain_of([0, 6.15])
    assert not predict_helper_mask(ts3, follow(nxt3, 12), 6.0, 0.15)[0, 0]


def test_track_that_starts_in_the_current_sample_has_no_past() -> None:
    ts, _, prv = chain_of([0, 0.5, 1.0])
    mask = predict_helper_mask(ts, follow(prv, 4), 2.0, 0.15)
    assert mask[0].tolist() == [False] * 4
    assert mask[2].tolist() == [True, True, False, False]


def test_zero_seconds_gives_nothing() -> None:
    ts, nxt, _ = chain_of([0, 0.5])
    assert not predict_helper_mask(ts, follow(nxt, 2), 0.0, 0.15).any()


def test_box_velocity_rules() -> None:
    # positions along x: 0, 1, 3 at 0, 0.5, 1.0 s; then a lone box
    xyz = np.array([[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0], [9.0, 9, 9]])
    ts = np.array([0, S // 2, S, 5 * S], dtype=np.int64)
    prv = np.array([-1, 0, 1, -1])
    nxt = np.array([1, 2, -1, -1])
    v = box_velocity(xyz, ts, prv, nxt)
    np.testing.assert_allclose(v[0], [2.0, 0, 0])  # forward difference
    np.testing.assert_allclose(v[1], [3.0, 0, 0])  # centred: (3 - 0) / 1.0
    np.testing.assert_allclose(v[2], [4.0, 0, 0])  # backward
    assert np.isnan(v[3]).all()  # neither neighbour


def test_box_velocity_gap_limits() -> None:
    xyz = np.zeros((3, 3))
    # one-sided gap 1.6 s > 1.5 s -> NaN; centred gap 2.9 s <= 3.0 s -> estimate; last: 1.3 s
    ts = np.array([0, int(1.6 * S), int(2.9 * S)], dtype=np.int64)
    v = box_velocity(xyz, ts, np.array([-1, 0, 1]), np.array([1, 2, -1]))
    assert np.isnan(v[0]).all() and not np.isnan(v[1]).any() and not np.isnan(v[2]).any()
    ts = np.array([0, int(1.5 * S), int(3.1 * S)], dtype=np.int64)
    v = box_velocity(xyz, ts, np.array([-1, 0, 1]), np.array([1, 2, -1]))
    assert not np.isnan(v[0]).any()  # exactly 1.5 s is allowed (strict >)
    assert np.isnan(v[1]).all()  # centred 3.1 s > 3.0 s


@pytest.mark.parametrize(
    ("last_xy", "velocity", "expected"),
    [
        ((1.0, 0.0), (0.0, 0.0), "static"),  # moved 1 m < max(w, l) = 4.5 m
        ((30.0, 0.0), (5.0, 0.0), "linear"),  # 5 m/s for 6 s = 30 m
        ((30.0, 0.0), (4.5, 0.0), "linear"),  # CV forecast 27 m, 3 m off < 4.5
        ((30.0, 0.0), (4.0, 0.0), "non-linear"),  # CV forecast 24 m, 6 m off
        ((20.0, 20.0), (5.0, 0.0), "non-linear"),  # a turn
        ((30.0, 0.0), (np.nan, np.nan), "non-linear"),  # no velocity estimate
    ],
)
def test_motion_labels(last_xy, velocity, expected) -> None:
    fut = np.full((1, 12, 2), np.nan)
    valid = np.zeros((1, 12), dtype=bool)
    t = np.full((1, 12), np.nan)
    fut[0, 11] = last_xy
    fut[0, 0] = (0.1, 0.0)
    valid[0, [0, 11]] = True
    t[0, 0], t[0, 11] = 0.5, 6.0
    codes = motion_label_codes(np.zeros((1, 2)), np.array([velocity]), fut, t, valid,
                               np.array([[1.9, 4.5, 1.7]]))
    assert motion_label_array(codes).to_pylist() == [expected]


def test_no_future_no_label() -> None:
    codes = motion_label_codes(np.zeros((1, 2)), np.zeros((1, 2)), np.full((1, 12, 2), np.nan),
                               np.full((1, 12), np.nan), np.zeros((1, 12), dtype=bool), np.ones((1, 3)))
    assert codes.tolist() == [-1]
    assert motion_label_array(codes).to_pylist() == [None]


def test_motion_label_codes_and_arrow_labels_agree() -> None:
    rng = np.random.default_rng(3)
    n = 200
    valid = np.logical_and.accumulate(rng.random((n, 12)) < 0.9, axis=1)
    t = np.where(valid, np.arange(1, 13) * 0.5, np.nan)
    xy, vel = rng.normal(0, 1, (n, 2)), rng.normal(0, 3, (n, 2))
    fut = np.where(valid[..., None], rng.normal(0, 20, (n, 12, 2)), np.nan)
    fut[::3] = xy[::3, None] + vel[::3, None] * t[::3, :, None]  # constant velocity: linear or static
    vel[::7] = np.nan
    args = (xy, vel, fut, t, valid, rng.uniform(0.5, 5, (n, 3)))
    codes = motion_label_codes(*args)
    assert set(codes.tolist()) == {-1, 0, 1, 2}
    assert motion_label_array(codes).type == pa.string()
    assert motion_label_array(codes).to_pylist() == [LABEL_ORDER[c] if c >= 0 else None for c in codes]
