"""nuScenes table layer: schema, columnar tables, splits and class mapping."""

from fsbench.nuscenes.categories import (
    ATTRIBUTES,
    CATEGORIES,
    CATEGORY_TO_DETECTION_CLASS,
    DETECTION_CLASSES,
    DetectionClass,
    detection_class,
)
from fsbench.nuscenes.splits import (
    known_splits,
    official_splits,
    select_split,
    split_scene_names,
)
from fsbench.nuscenes.tables import NuScenesTables

__all__ = [
    "ATTRIBUTES",
    "CATEGORIES",
    "CATEGORY_TO_DETECTION_CLASS",
    "DETECTION_CLASSES",
    "DetectionClass",
    "NuScenesTables",
    "detection_class",
    "known_splits",
    "official_splits",
    "select_split",
    "split_scene_names",
]
