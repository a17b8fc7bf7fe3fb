"""Settings of the nuScenes detection evaluation, with the official ``detection_cvpr_2019``
values as defaults and as a named JSON preset."""

from __future__ import annotations

import dataclasses
from types import MappingProxyType
from typing import Any, Final, Mapping

import fsbench.bounds as bounds
from fsbench.errors import ConfigError
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.presets import shipped_json

TP_METRICS: Final[tuple[str, ...]] = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
"""The five true-positive errors, in the devkit's order (NDS sums their scores in this order)."""
TP_METRIC_NAMES: Final[Mapping[str, str]] = MappingProxyType(
    {"trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE", "attr_err": "mAAE"})
FORCED_NAN: Final[Mapping[str, tuple[str, ...]]] = MappingProxyType(
    {"traffic_cone": ("attr_err", "vel_err", "orient_err"), "barrier": ("attr_err", "vel_err")})
"""TP errors the devkit does not define for a class (they are NaN and skipped by the mean)."""
PERIOD_PI_CLASSES: Final[frozenset[str]] = frozenset({"barrier"})
"""Classes whose orientation error has period pi (a barrier looks the same both ways)."""
N_RECALL_POINTS: Final[int] = 101
MAX_DISTANCE_M: Final[float] = 1000.0
"""The largest range or radius a profile may give (m)."""
MAX_THRESHOLD_M: Final[float] = 100.0
"""The largest matching or error threshold a profile may give (m)."""
MAX_BOXES_PER_SAMPLE: Final[int] = 10_000
"""The most boxes per sample a profile may allow (the nuScenes rule: 500)."""
PRESET: Final[str] = "detection_cvpr_2019"

_DEFAULT_RANGES: Final[Mapping[str, float]] = MappingProxyType({
    "car": 50, "truck": 50, "bus": 50, "trailer": 50, "construction_vehicle": 50,
    "pedestrian": 40, "motorcycle": 40, "bicycle": 40, "traffic_cone": 30, "barrier": 30})


@dataclasses.dataclass(frozen=True)
class DetectionConfig:
    """The nuScenes detection evaluation settings; defaults are ``detection_cvpr_2019``.

    ``class_range_m`` also fixes the class order (the devkit's), which the means follow.
    """

    name: str = PRESET
    class_range_m: Mapping[str, float] = dataclasses.field(default_factory=lambda: _DEFAULT_RANGES)
    dist_fcn: str = "center_distance"
    dist_ths_m: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    dist_th_tp_m: float = 2.0
    min_recall: float = 0.1
    min_precision: float = 0.1
    max_boxes_per_sample: int = 500
    mean_ap_weight: int = 5
    source: str = "nuscenes-devkit 1.2.0, nuscenes/eval/detection/configs/detection_cvpr_2019.json"

    def __post_init__(self) -> None:
        if not isinstance(self.class_range_m, Mapping) or list(self.class_range_m) != list(DETECTION_CLASSES):
            raise ConfigError(f"class_range_m must name the 10 detection classes in the devkit's order "
                              f"({', '.join(DETECTION_CLASSES)}); got {', '.join(self.class_range_m)}")
        for c, r in self.class_range_m.items():
            bounds.number(r, f"class_range_m[{c!r}]", 0.0, MAX_DISTANCE_M, lo_open=True, hint="metres; devkit 30-50")
        if self.dist_fcn != "center_distance":
            raise ConfigError(f"dist_fcn must be 'center_distance' (the only one the devkit defines), got {self.dist_fcn!r}")
        if not self.dist_ths_m:
            raise ConfigError("dist_ths_m must list at least one distance (the devkit: 0.5, 1, 2, 4)")
        for t in self.dist_ths_m:
            bounds.number(t, "dist_ths_m", 0.0, MAX_THRESHOLD_M, lo_open=True, hint="metres; devkit 0.5, 1, 2, 4")
        if self.dist_th_tp_m not in self.dist_ths_m:
            raise ConfigError(f"dist_th_tp_m ({self.dist_th_tp_m}) must be one of dist_ths_m {self.dist_ths_m}")
        bounds.number(self.min_recall, "min_recall", 0.0, 1.0, hint="devkit 0.1")
        bounds.number(self.min_precision, "min_precision", 0.0, 1.0, hi_open=True, hint="devkit 0.1")
        bounds.integer(self.max_boxes_per_sample, "max_boxes_per_sample", 1, MAX_BOXES_PER_SAMPLE, "devkit 500")
        bounds.number(self.mean_ap_weight, "mean_ap_weight", 0.0, 100.0, hint="devkit 5")

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(self.class_range_m)

    def to_json(self) -> dict[str, Any]:
        """The fsbench form (units in the names), as in the preset files."""
        return {"name": self.name, "source": self.source, "class_range_m": dict(self.class_range_m),
                "dist_fcn": self.dist_fcn, "dist_ths_m": list(self.dist_ths_m), "dist_th_tp_m": self.dist_th_tp_m,
                "min_recall": self.min_recall, "min_precision": self.min_precision,
                "max_boxes_per_sample": self.max_boxes_per_sample, "mean_ap_weight": self.mean_ap_weight}

    def devkit_cfg(self) -> dict[str, Any]:
        """The devkit's ``DetectionConfig.serialize()`` layout (the ``cfg`` of metrics_summary.json):
        :meth:`to_json` without name and source, and without the units in the names."""
        return {k.removesuffix("_m"): v for k, v in self.to_json().items() if k not in ("name", "source")}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> DetectionConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ConfigError(f"unknown detection config fields {sorted(unknown)}; known: {sorted(known)}")
        kwargs = dict(data)
        if "class_range_m" in kwargs:
            kwargs["class_range_m"] = MappingProxyType(dict(kwargs["class_range_m"]))
        if "dist_ths_m" in kwargs:
            kwargs["dist_ths_m"] = tuple(kwargs["dist_ths_m"])
        return cls(**kwargs)

    @classmethod
    def preset(cls, name: str = PRESET) -> DetectionConfig:
        """A named preset shipped in ``fsbench/eval/detection/configs/``."""
        return cls.from_json(shipped_json("fsbench.eval.detection", "configs", name, "detection config"))
