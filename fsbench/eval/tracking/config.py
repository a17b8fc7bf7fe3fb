"""Settings of the nuScenes tracking evaluation, with the official ``tracking_nips_2019`` values
as defaults and as a named JSON preset (``configs/``), and the metric names of the devkit."""

from __future__ import annotations

import dataclasses
from types import MappingProxyType
from typing import Any, Final, Mapping

import fsbench.bounds as bounds
from fsbench.errors import ConfigError
from fsbench.eval.detection.config import MAX_BOXES_PER_SAMPLE, MAX_DISTANCE_M, MAX_THRESHOLD_M
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.presets import section, shipped_json

PRESET: Final[str] = "tracking_nips_2019"
AMOT_METRICS: Final[tuple[str, ...]] = ("amota", "amotp")
"""The metrics averaged over the recall thresholds."""
TRACKING_METRICS: Final[tuple[str, ...]] = ("amota", "amotp", "recall", "motar", "gt", "mota", "motp", "mt", "ml",
                                            "faf", "tp", "fp", "fn", "ids", "frag", "tid", "lgd")
"""Every metric of metrics_summary.json, in the devkit's order (``constants.TRACKING_METRICS``)."""
THRESHOLD_METRICS: Final[tuple[str, ...]] = tuple(m for m in TRACKING_METRICS if m not in AMOT_METRICS)
"""The metrics computed at each recall threshold (metrics_details.json), then picked at the best MOTA."""
SUMMED_METRICS: Final[frozenset[str]] = frozenset({"mt", "ml", "tp", "fp", "fn", "ids", "frag"})
"""Metrics whose value over the classes is the NaN-skipping sum; the others are the NaN-skipping mean."""
AVG_METRIC_MAP: Final[Mapping[str, str]] = MappingProxyType({"amota": "motar", "amotp": "motp"})
"""Each averaged metric and the per-threshold metric it averages."""

_DEFAULT_RANGES: Final[Mapping[str, float]] = MappingProxyType(
    {"car": 50, "truck": 50, "bus": 50, "trailer": 50, "pedestrian": 40, "motorcycle": 40, "bicycle": 40})
_DEFAULT_WORST: Final[Mapping[str, float]] = MappingProxyType(
    {"amota": 0.0, "amotp": 2.0, "recall": 0.0, "motar": 0.0, "mota": 0.0, "motp": 2.0, "mt": 0.0, "ml": -1.0,
     "faf": 500, "gt": -1, "tp": 0.0, "fp": -1.0, "fn": -1.0, "ids": -1.0, "frag": -1.0, "tid": 20, "lgd": 20})
MAX_THRESHOLDS: Final[int] = 1000
"""At most this many recall thresholds (the devkit's 40): each is a lane of the CLEAR-MOT sweep."""
MAX_WORST: Final[float] = 1e6
"""The largest ``metric_worst`` value (the devkit's largest is FAF's 500)."""
_NAMES: Final[tuple[str, ...]] = ("bicycle", "bus", "car", "motorcycle", "pedestrian", "trailer", "truck")
_PRETTY: Final[Mapping[str, str]] = MappingProxyType({n: n.capitalize() for n in _NAMES})
_COLORS: Final[Mapping[str, str]] = MappingProxyType(
    {"bicycle": "C9", "bus": "C2", "car": "C0", "motorcycle": "C6", "pedestrian": "C5", "trailer": "C3",
     "truck": "C1"})


@dataclasses.dataclass(frozen=True)
class TrackingConfig:
    """The nuScenes tracking evaluation settings (the devkit's ``TrackingConfig``); the defaults
    are ``tracking_nips_2019``.

    ``metric_worst``: the value a metric takes at a recall threshold that is never reached (AMOTA
    and AMOTP average them in); -1 means "derived" (ML: every object, GT and FN: every box, FP,
    IDS and FRAG: NaN), as in the devkit."""

    name: str = PRESET
    tracking_names: tuple[str, ...] = _NAMES
    pretty_tracking_names: Mapping[str, str] = dataclasses.field(default_factory=lambda: _PRETTY)
    tracking_colors: Mapping[str, str] = dataclasses.field(default_factory=lambda: _COLORS)
    class_range_m: Mapping[str, float] = dataclasses.field(default_factory=lambda: _DEFAULT_RANGES)
    dist_fcn: str = "center_distance"
    dist_th_tp_m: float = 2.0
    min_recall: float = 0.1
    max_boxes_per_sample: int = 500
    metric_worst: Mapping[str, float] = dataclasses.field(default_factory=lambda: _DEFAULT_WORST)
    num_thresholds: int = 40
    source: str = "nuscenes-devkit 1.2.0, nuscenes/eval/tracking/configs/tracking_nips_2019.json"

    def __post_init__(self) -> None:
        object.__setattr__(self, "tracking_names", tuple(self.tracking_names))
        for field in ("pretty_tracking_names", "tracking_colors", "class_range_m", "metric_worst"):
            object.__setattr__(self, field, MappingProxyType(dict(getattr(self, field))))
        unknown = [n for n in self.tracking_names if n not in DETECTION_CLASSES]
        if unknown or not self.tracking_names:
            raise ConfigError(f"tracking_names must be detection classes ({', '.join(DETECTION_CLASSES)}); "
                              f"unknown: {unknown or 'none given'}")
        if set(self.class_range_m) != set(self.tracking_names):
            raise ConfigError(f"class_range_m must give a range for exactly the tracking_names "
                              f"({', '.join(self.tracking_names)}); got {', '.join(self.class_range_m)}")
        for c, r in self.class_range_m.items():
            bounds.number(r, f"class_range_m[{c!r}]", 0.0, MAX_DISTANCE_M, lo_open=True, hint="metres; devkit 40-50")
        if self.dist_fcn != "center_distance":
            raise ConfigError(f"dist_fcn must be 'center_distance' (the devkit's tracking evaluation hard-codes "
                              f"it), got {self.dist_fcn!r}")
        bounds.number(self.dist_th_tp_m, "dist_th_tp_m", 0.0, MAX_THRESHOLD_M, lo_open=True, hint="metres; devkit 2")
        bounds.number(self.min_recall, "min_recall", 0.0, 1.0, hint="devkit 0.1")
        bounds.integer(self.max_boxes_per_sample, "max_boxes_per_sample", 1, MAX_BOXES_PER_SAMPLE, "devkit 500")
        bounds.integer(self.num_thresholds, "num_thresholds", 1, MAX_THRESHOLDS, "devkit 40")
        missing = [m for m in TRACKING_METRICS if m not in self.metric_worst]
        if missing:
            raise ConfigError(f"metric_worst must give a value for every metric; missing: {', '.join(missing)}")
        unknown = [m for m in self.metric_worst if m not in TRACKING_METRICS]
        if unknown:
            raise ConfigError(f"metric_worst: unknown metrics {', '.join(unknown)}; known: {', '.join(TRACKING_METRICS)}")
        for m, v in self.metric_worst.items():
            bounds.number(v, f"metric_worst[{m!r}]", -1.0, MAX_WORST, hint="-1: derived, as in the devkit")

    @property
    def class_names(self) -> tuple[str, ...]:
        """The evaluated classes, sorted (the devkit's ``class_names``): the order of every output."""
        return tuple(sorted(self.class_range_m))

    def to_json(self) -> dict[str, Any]:
        """The fsbench form (units in the names), as in the preset files."""
        return {"name": self.name, "source": self.source, "tracking_names": list(self.tracking_names),
                "pretty_tracking_names": dict(self.pretty_tracking_names),
                "tracking_colors": dict(self.tracking_colors), "class_range_m": dict(self.class_range_m),
                "dist_fcn": self.dist_fcn, "dist_th_tp_m": self.dist_th_tp_m, "min_recall": self.min_recall,
                "max_boxes_per_sample": self.max_boxes_per_sample, "metric_worst": dict(self.metric_worst),
                "num_thresholds": self.num_thresholds}

    def devkit_cfg(self) -> dict[str, Any]:
        """The devkit's ``TrackingConfig.serialize()`` layout (the ``cfg`` of metrics_summary.json)."""
        out = {k.removesuffix("_m"): v for k, v in self.to_json().items() if k not in ("name", "source")}
        return {k: out[k] for k in ("tracking_names", "pretty_tracking_names", "tracking_colors", "class_range",
                                    "dist_fcn", "dist_th_tp", "min_recall", "max_boxes_per_sample", "metric_worst",
                                    "num_thresholds")}

    @classmethod
    def from_json(cls, data: Mapping[str, Any], source: str = "tracking config") -> TrackingConfig:
        """From the fsbench form (:meth:`to_json`); unknown keys refused, missing ones the defaults."""
        try:
            return section("tracking", cls, dict(data) if isinstance(data, Mapping) else data, source)
        except TypeError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def preset(cls, name: str = PRESET) -> TrackingConfig:
        """A named preset shipped in ``fsbench/eval/tracking/configs/``."""
        return cls.from_json(shipped_json("fsbench.eval.tracking", "configs", name, "tracking config"))
