"""The nuScenes table schema: which fields each JSON table has and which tokens point where.

Vector fields (``translation``, ``size``, ``rotation``) become one float64 column per component in
the columnar tables (``translation_x``, ``size_w``, ``rotation_w`` ...); everything else keeps its
name.
"""

from __future__ import annotations

import dataclasses
from types import MappingProxyType
from typing import Final, Mapping

TABLE_NAMES: Final[tuple[str, ...]] = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)
"""The 13 tables the official devkit loads, in its order."""

VECTOR_COMPONENTS: Final[Mapping[str, tuple[str, ...]]] = MappingProxyType(
    {
        "translation": ("x", "y", "z"),
        "size": ("w", "l", "h"),
        "rotation": ("w", "x", "y", "z"),
    }
)
"""Vector field -> component suffixes. ``size`` is (width, length, height) in metres and
``rotation`` a (w, x, y, z) quaternion, as in nuScenes."""


@dataclasses.dataclass(frozen=True)
class Reference:
    """A field holding the token of a record of another table.

    ``optional`` references may be the empty string (``prev``/``next`` at the ends of a chain).
    ``many`` references hold a list of tokens.
    """

    field: str
    table: str
    optional: bool = False
    many: bool = False


@dataclasses.dataclass(frozen=True)
class TableSchema:
    """Fields of one nuScenes table."""

    name: str
    scalars: tuple[str, ...]
    vectors: tuple[str, ...] = ()
    lists: tuple[str, ...] = ()
    references: tuple[Reference, ...] = ()

    @property
    def fields(self) -> tuple[str, ...]:
        return self.scalars + self.vectors + self.lists

    def columns(self) -> tuple[str, ...]:
        """Column names of the columnar table (vectors expanded)."""
        vec = tuple(f"{v}_{c}" for v in self.vectors for c in VECTOR_COMPONENTS[v])
        return self.scalars + vec + self.lists


def _chain(table: str) -> tuple[Reference, Reference]:
    return Reference("prev", table, optional=True), Reference("next", table, optional=True)


SCHEMAS: Final[Mapping[str, TableSchema]] = MappingProxyType(
    {
        s.name: s
        for s in (
            TableSchema("category", ("token", "name", "description")),
            TableSchema("attribute", ("token", "name", "description")),
            TableSchema("visibility", ("token", "level", "description")),
            TableSchema(
                "instance",
                (
                    "token",
                    "category_token",
                    "nbr_annotations",
                    "first_annotation_token",
                    "last_annotation_token",
                ),
                references=(
                    Reference("category_token", "category"),
                    Reference("first_annotation_token", "sample_annotation"),
                    Reference("last_annotation_token", "sample_annotation"),
                ),
            ),
            TableSchema("sensor", ("token", "channel", "modality")),
            TableSchema(
                "calibrated_sensor",
                ("token", "sensor_token"),
                vectors=("translation", "rotation"),
                lists=("camera_intrinsic",),
                references=(Reference("sensor_token", "sensor"),),
            ),
            TableSchema("ego_pose", ("token", "timestamp"), vectors=("translation", "rotation")),
            TableSchema("log", ("token", "logfile", "vehicle", "date_captured", "location")),
            TableSchema(
                "scene",
                (
                    "token",
                    "log_token",
                    "nbr_samples",
                    "first_sample_token",
                    "last_sample_token",
                    "name",
                    "description",
                ),
                references=(
                    Reference("log_token", "log"),
                    Reference("first_sample_token", "sample"),
                    Reference("last_sample_token", "sample"),
                ),
            ),
            TableSchema(
                "sample",
                ("token", "timestamp", "prev", "next", "scene_token"),
                references=(Reference("scene_token", "scene"), *_chain("sample")),
            ),
            TableSchema(
                "sample_data",
                (
                    "token",
                    "sample_token",
                    "ego_pose_token",
                    "calibrated_sensor_token",
                    "timestamp",
                    "fileformat",
                    "is_key_frame",
                    "height",
                    "width",
                    "filename",
                    "prev",
                    "next",
                ),
                references=(
                    Reference("sample_token", "sample"),
                    Reference("ego_pose_token", "ego_pose"),
                    Reference("calibrated_sensor_token", "calibrated_sensor"),
                    *_chain("sample_data"),
                ),
            ),
            TableSchema(
                "sample_annotation",
                (
                    "token",
                    "sample_token",
                    "instance_token",
                    "visibility_token",
                    "prev",
                    "next",
                    "num_lidar_pts",
                    "num_radar_pts",
                ),
                vectors=("translation", "size", "rotation"),
                lists=("attribute_tokens",),
                references=(
                    Reference("sample_token", "sample"),
                    Reference("instance_token", "instance"),
                    Reference("visibility_token", "visibility", optional=True),
                    Reference("attribute_tokens", "attribute", many=True),
                    *_chain("sample_annotation"),
                ),
            ),
            TableSchema(
                "map",
                ("token", "category", "filename"),
                lists=("log_tokens",),
                references=(Reference("log_tokens", "log", many=True),),
            ),
        )
    }
)
"""Schema of every table in :data:`TABLE_NAMES`."""

__all__ = ["Reference", "SCHEMAS", "TABLE_NAMES", "TableSchema", "VECTOR_COMPONENTS"]
