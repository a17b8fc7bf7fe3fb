"""nuScenes table layer: schema, columnar tables, splits and class mapping.

The names below load on first use (PEP 562), so that importing the light
:mod:`fsbench.nuscenes.categories` (scoring) does not import pandas and the table reader.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "ATTRIBUTES": "categories",
    "CATEGORIES": "categories",
    "CATEGORY_TO_DETECTION_CLASS": "categories",
    "DETECTION_CLASSES": "categories",
    "DetectionClass": "categories",
    "detection_class": "categories",
    "known_splits": "splits",
    "official_splits": "splits",
    "select_split": "splits",
    "split_scene_names": "splits",
    "NuScenesTables": "tables",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'fsbench.nuscenes' has no attribute {name!r}")
    return getattr(importlib.import_module(f"fsbench.nuscenes.{module}"), name)
