"""The filters and bins shared by the detection and forecast evaluations."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from fsbench.eval import filters
from fsbench.nuscenes.categories import DETECTION_CLASSES


def test_distance_bins_and_labels() -> None:
    d = np.array([0.0, 19.99, 20.0, 35.0, 49.9, 50.0, 80.0])
    assert filters.distance_bins(d).tolist() == ["0-20m", "0-20m", "20-30m", "30-40m", "40-50m", ">=50m", ">=50m"]
    assert [filters.distance_bin_label(lo, hi) for lo, hi in filters.DISTANCE_BINS_M][1] == "20-30m"


def test_visibility_and_motion_labels() -> None:
    visibility = np.array(["1", "4", "", None], dtype=object)
    assert filters.relabel(visibility, filters.VISIBILITY_BINS).tolist() == ["0-40", "80-100", "unknown", "unknown"]
    motion = np.array(["linear", "", None], dtype=object)
    assert filters.relabel(motion, {}, keep=True).tolist() == ["linear", "unknown", "unknown"]


def test_class_range_is_strict() -> None:
    ranges = {c: 40.0 for c in DETECTION_CLASSES} | {"car": 50.0}
    car, ped = DETECTION_CLASSES.index("car"), DETECTION_CLASSES.index("pedestrian")
    cls = np.array([car, car, ped, ped])
    inside = filters.in_class_range(cls, np.array([49.9, 50.0, 39.9, 40.0]), ranges)
    assert inside.tolist() == [True, False, True, False]


def test_only_kept_cycles_in_a_rack_are_dropped() -> None:
    # one 4 m rack at the origin of sample 0; a bicycle and a car inside it, a bicycle outside
    # and a bicycle in sample 1 (no rack there)
    gt = SimpleNamespace(is_rack=np.array([True]), sample=np.array([0]), translation=np.zeros((1, 3)),
                         size=np.full((1, 3), 4.0), rotation=np.array([[1.0, 0, 0, 0]]))
    bike, car = DETECTION_CLASSES.index("bicycle"), DETECTION_CLASSES.index("car")
    cls = np.array([bike, car, bike, bike, bike])
    sample = np.array([0, 0, 0, 1, 0])
    xyz = np.array([[0.5, 0, 0], [0.5, 0, 0], [9, 0, 0], [0.5, 0, 0], [0.5, 0, 0]])
    keep = np.array([True, True, True, True, False])
    out = filters.outside_bike_racks(keep, cls, sample, xyz, gt)
    assert out.tolist() == [False, True, True, True, False] and keep.tolist() == [True, True, True, True, False]
