"""nuScenes categories, attributes, visibility levels and the detection-class mapping.

The names and the mapping are those of the official nuScenes dataset and nuscenes-devkit 1.2.0
(``nuscenes/eval/detection/utils.py::category_to_detection_name``): 23 categories, 8 attributes,
4 visibility bins, 10 detection classes.
"""

from __future__ import annotations

import enum
from types import MappingProxyType
from typing import Final, Mapping


class DetectionClass(str, enum.Enum):
    """The 10 classes of the nuScenes detection benchmark, in the devkit's order."""

    CAR = "car"
    TRUCK = "truck"
    BUS = "bus"
    TRAILER = "trailer"
    CONSTRUCTION_VEHICLE = "construction_vehicle"
    PEDESTRIAN = "pedestrian"
    MOTORCYCLE = "motorcycle"
    BICYCLE = "bicycle"
    TRAFFIC_CONE = "traffic_cone"
    BARRIER = "barrier"


DETECTION_CLASSES: Final[tuple[str, ...]] = tuple(c.value for c in DetectionClass)

CATEGORIES: Final[tuple[str, ...]] = (
    "animal",
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.stroller",
    "human.pedestrian.wheelchair",
    "movable_object.barrier",
    "movable_object.debris",
    "movable_object.pushable_pullable",
    "movable_object.trafficcone",
    "static_object.bicycle_rack",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.car",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.motorcycle",
    "vehicle.trailer",
    "vehicle.truck",
)
"""The 23 nuScenes categories (the ``category`` table's ``name`` values)."""

CATEGORY_TO_DETECTION_CLASS: Final[Mapping[str, str]] = MappingProxyType(
    {
        "movable_object.barrier": "barrier",
        "vehicle.bicycle": "bicycle",
        "vehicle.bus.bendy": "bus",
        "vehicle.bus.rigid": "bus",
        "vehicle.car": "car",
        "vehicle.construction": "construction_vehicle",
        "vehicle.motorcycle": "motorcycle",
        "human.pedestrian.adult": "pedestrian",
        "human.pedestrian.child": "pedestrian",
        "human.pedestrian.construction_worker": "pedestrian",
        "human.pedestrian.police_officer": "pedestrian",
        "movable_object.trafficcone": "traffic_cone",
        "vehicle.trailer": "trailer",
        "vehicle.truck": "truck",
    }
)
"""Category name -> detection class. Categories not in this mapping are not evaluated
(animals, strollers, wheelchairs, personal mobility, debris, pushable_pullable, bicycle racks,
emergency vehicles)."""

BICYCLE_RACK_CATEGORY: Final[str] = "static_object.bicycle_rack"

ATTRIBUTES: Final[tuple[str, ...]] = (
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.moving",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
)
"""The 8 nuScenes attributes (the ``attribute`` table's ``name`` values)."""

CLASS_ATTRIBUTES: Final[Mapping[str, tuple[str, ...]]] = MappingProxyType(
    {
        "car": ("vehicle.moving", "vehicle.parked", "vehicle.stopped"),
        "truck": ("vehicle.moving", "vehicle.parked", "vehicle.stopped"),
        "bus": ("vehicle.moving", "vehicle.parked", "vehicle.stopped"),
        "trailer": ("vehicle.moving", "vehicle.parked", "vehicle.stopped"),
        "construction_vehicle": ("vehicle.moving", "vehicle.parked", "vehicle.stopped"),
        "pedestrian": ("pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing"),
        "motorcycle": ("cycle.with_rider", "cycle.without_rider"),
        "bicycle": ("cycle.with_rider", "cycle.without_rider"),
        "traffic_cone": (),
        "barrier": (),
    }
)
"""Attributes that are meaningful per detection class (cones and barriers have none)."""

VISIBILITY_LEVELS: Final[Mapping[str, str]] = MappingProxyType(
    {"1": "v0-40", "2": "v40-60", "3": "v60-80", "4": "v80-100"}
)
"""Visibility token -> level, as in the ``visibility`` table (fraction of the annotation visible
in all 6 camera images together, in percent bins)."""

VISIBILITY_BOUNDS: Final[tuple[float, ...]] = (0.0, 0.4, 0.6, 0.8, 1.0)
"""Lower/upper bounds of the 4 visibility bins as fractions."""


def detection_class(category: str) -> str | None:
    """Detection class of a nuScenes category name, or None when the category is not evaluated."""
    return CATEGORY_TO_DETECTION_CLASS.get(category)


__all__ = [
    "ATTRIBUTES",
    "BICYCLE_RACK_CATEGORY",
    "CATEGORIES",
    "CATEGORY_TO_DETECTION_CLASS",
    "CLASS_ATTRIBUTES",
    "DETECTION_CLASSES",
    "DetectionClass",
    "VISIBILITY_BOUNDS",
    "VISIBILITY_LEVELS",
    "detection_class",
]
