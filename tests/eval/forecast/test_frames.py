"""Forecast frames: the conversions to the global frame, by hand and as exact inverses."""

from __future__ import annotations

import numpy as np
import pytest

from fsbench.errors import DataError
from fsbench.eval.forecast.frames import (
    ForecastFrame,
    from_global,
    parse_frame,
    to_global,
)
from fsbench.geometry import quaternion_to_matrix


def _frames(rng: np.random.Generator, n: int):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    to_sensor = np.transpose(quaternion_to_matrix(q), (0, 2, 1))  # a full 3-D rotation, not level
    return to_sensor, rng.normal(0, 100, (n, 3))


def test_lidar_frame_by_hand():
    # sensor at (10, 20, 2) turned by +90 degrees about z: sensor x points along global y
    to_sensor = np.array([[[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]]])  # global -> sensor
    origin = np.array([[10.0, 20, 2]])
    trajs = np.array([[[[1.0, 0.0], [2.0, 1.0]]]])  # (1, 1, 2, 2)
    box = np.array([[10.0, 21.0, 0.5]])
    out = to_global(trajs, ForecastFrame.LIDAR, np.array([0]), box, to_sensor, origin)
    np.testing.assert_allclose(out[0, 0], [[10.0, 21.0], [9.0, 22.0]])
    offsets = np.array([[[[1.0, 0.0], [1.0, 1.0]]]])  # cumsum: (1, 0), (2, 1) in the sensor's axes
    out = to_global(offsets, ForecastFrame.LIDAR_OFFSETS, np.array([0]), box, to_sensor, origin)
    np.testing.assert_allclose(out[0, 0], [[10.0, 22.0], [9.0, 23.0]])


@pytest.mark.parametrize("frame", list(ForecastFrame))
def test_round_trip_with_tilted_sensors(frame):
    rng = np.random.default_rng(3)
    to_sensor, origin = _frames(rng, 4)
    sample = rng.integers(0, 4, 7)
    box = rng.normal(0, 50, (7, 3))
    xy = box[:, None, None, :2] + rng.normal(0, 5, (7, 6, 12, 2))
    back = to_global(from_global(xy, frame, sample, box, to_sensor, origin), frame, sample, box, to_sensor, origin)
    np.testing.assert_allclose(back, xy, atol=1e-9)


def test_undeclared_or_unknown_frame():
    with pytest.raises(DataError, match="does not declare their frame"):
        parse_frame(None, "sub.json")
    with pytest.raises(DataError, match="'ego' is not one of global, lidar, lidar_offsets"):
        parse_frame("ego", "sub.json")
