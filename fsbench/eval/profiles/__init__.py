"""Named, versioned scoring profiles: which published protocol a score reproduces.

A profile fixes everything that changes the numbers: the detection settings (every profile has
the nuScenes detection part) and, except for ``nuscenes-detection``, the forecast protocol
(classes and grouping, score gate, filters, matching, which ground-truth steps are valid, the
metric rules, the aggregation and the EPA variant). Presets are JSON files in this package
(``presets/NAME.json``), loaded into frozen dataclasses that validate every field; each cites
the code it reproduces (by name and file; docs/protocols.md describes each).
"""

from __future__ import annotations

import dataclasses
import enum
import json
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any, Final, Mapping

import fsbench.bounds as bounds
from fsbench.errors import ConfigError
from fsbench.eval.detection.config import MAX_DISTANCE_M, MAX_THRESHOLD_M, DetectionConfig
from fsbench.eval.tracking.config import TrackingConfig
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import MAX_MODES, MAX_STEPS

DEFAULT_PROFILE: Final[str] = "foresight"
MOVABLE_CLASSES: Final[tuple[str, ...]] = ("car", "truck", "bus", "trailer", "construction_vehicle",
                                           "pedestrian", "motorcycle", "bicycle")
"""Detection classes whose objects move (traffic cones and barriers do not)."""


class Matching(str, enum.Enum):
    """How predictions are paired with ground truth at t0."""

    GREEDY = "greedy"
    """By score, best first (the devkit's order); each takes the nearest untaken ground truth."""
    HUNGARIAN = "hungarian"
    """Minimum total xy distance per sample (scipy's linear_sum_assignment), then pairs beyond
    the threshold dropped."""


class Pooling(str, enum.Enum):
    """Which predictions may pair with which ground truth."""

    CLASS = "class"  # same detection class
    GROUP = "group"  # same class group (UniAD: every vehicle class is 'car')
    AGNOSTIC = "agnostic"  # any evaluated class (ViP3D)


class RangeFilter(str, enum.Enum):
    """The range filter applied to ground truth and predictions at t0."""

    CLASS = "class"  # devkit rule 4, range of the detection class
    GROUP = "group"  # devkit rule 4, range of the group's name read as a class (UniAD: 'car' 50 m)
    SQUARE = "square"  # |x|, |y| < square_half_m in the sample's LIDAR_TOP frame (ViP3D)
    RADIUS = "radius"  # ego distance < radius_m for every class (Argoverse 2: max_range_m 50)
    NONE = "none"  # every box (the prediction challenge scores every given agent)


class Agents(str, enum.Enum):
    """Which boxes carry the forecasts that are scored."""

    DETECTIONS = "detections"
    """The run's detections, paired with the ground truth by the t0 matching (``match``)."""
    GT_AGENTS = "gt_agents"
    """Given ground-truth agents (the nuScenes prediction challenge): each prediction is the
    forecast of the ground-truth box of its sample at its centre (the nearest within
    ``match.threshold_m``); no matching, no detection metrics, no EPA or forecasting AP."""


class FutureSteps(str, enum.Enum):
    """Which future steps of a ground-truth box are valid."""

    CHAIN = "chain"
    """The PredictHelper chain of build-gt: consecutive linked annotations (a valid prefix)."""
    SLOTS = "slots"
    """ViP3D: slot i is the i-th next sample of the scene; valid when the object is annotated
    there with points, inside the LIDAR_TOP square of that sample, and of a movable class."""
    CONSECUTIVE = "consecutive"
    """Argoverse 2: step i is the object in the i-th next sample of the scene, the future cut
    at the first sample where it is not annotated (a chain step that skips a sample ends it)."""


class Endpoint(str, enum.Enum):
    """Which step the final displacement error is taken at."""

    LAST_VALID = "last_valid"  # the last valid step (UniAD, SparseDrive)
    FINAL_STEP = "final_step"  # the horizon's last step, only where it is valid (ViP3D)


class MissRule(str, enum.Enum):
    """When a forecast misses (min over the K modes)."""

    MAX_ANY_STEP = "max_any_step"  # the largest error over the valid steps (UniAD, devkit)
    ENDPOINT = "endpoint"  # the final displacement error at the endpoint (ViP3D)


class Aggregation(str, enum.Enum):
    """How per-agent values become a class metric."""

    MEAN = "mean"  # plain mean over matched agents
    TP_CURVE = "tp_curve"
    """nuScenes TP-metric style (UniAD): cumulative mean over score-sorted true positives,
    interpolated onto 101 recall points, mean above min_recall (1.0 when recall never gets there)."""


class NoFuture(str, enum.Enum):
    """What a matched ground-truth box without any valid future step contributes."""

    ZERO = "zero"  # errors 0, no miss (UniAD, SparseDrive)
    IGNORE = "ignore"  # left out of the forecast metrics


class EpaDenominator(str, enum.Enum):
    ALL_GT = "all_gt"  # every filtered ground-truth box of the class, with or without a future
    GT_WITH_ENDPOINT = "gt_with_endpoint"  # ground truth whose endpoint step is valid (ViP3D)


def _enum(kind: type[enum.Enum], value: Any, field: str) -> Any:
    try:
        return kind(value)
    except ValueError:
        raise ConfigError(f"{field}: {value!r} is not one of {', '.join(m.value for m in kind)}") from None


def _to_json(config: Any) -> dict[str, Any]:
    """A config dataclass in its preset form: fields in order, enums as their values, nested
    configs as theirs, tuples and the groups' tuples as lists."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if isinstance(v, enum.Enum):
            v = v.value
        elif isinstance(v, (MatchConfig, EpaConfig, Av2Config, MfevalConfig)):
            v = v.to_json()
        elif isinstance(v, Mapping):
            v = {k: list(m) if isinstance(m, tuple) else m for k, m in v.items()}
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out


@dataclasses.dataclass(frozen=True)
class MatchConfig:
    """Pairing predictions with ground truth at t0 by xy centre distance."""

    method: Matching = Matching.GREEDY
    pooling: Pooling = Pooling.CLASS
    threshold_m: float = 2.0
    inclusive: bool = False
    """Accept distance <= threshold (ViP3D's cost <= 2 m) instead of < (the devkit's rule)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "method", _enum(Matching, self.method, "match.method"))
        object.__setattr__(self, "pooling", _enum(Pooling, self.pooling, "match.pooling"))
        bounds.number(self.threshold_m, "match.threshold_m", 0.0, MAX_THRESHOLD_M, lo_open=True,
                      hint="metres; the published protocols use 1 or 2")

    to_json = _to_json


@dataclasses.dataclass(frozen=True)
class EpaConfig:
    """End-to-end prediction accuracy: (hits - fp_weight * false positives) / ground truth."""

    match: MatchConfig = dataclasses.field(default_factory=MatchConfig)
    endpoint_threshold_m: float = 2.0
    endpoint_inclusive: bool = False
    """A hit when the endpoint error is <= the threshold (ViP3D) instead of < (UniAD)."""
    endpoint: Endpoint = Endpoint.LAST_VALID
    fp_weight: float = 0.5
    denominator: EpaDenominator = EpaDenominator.ALL_GT
    epsilon: float = 0.0
    clip_at_zero: bool = False
    skip_samples_without_gt: bool = False
    """ViP3D: predictions of a sample without evaluated ground truth are not counted."""
    rejected_pair_frees_gt: bool = True
    """UniAD: a prediction whose forecast misses leaves its ground truth for later predictions
    (the trajectory test is part of the greedy matching); False: pairs from the plain matching."""
    fp_zero_without_tp: bool = False
    """UniAD / SparseDrive: a class whose plain matching has no true positive reports its false
    positives as 0 (their ``accumulate`` returns early), so its EPA is 0."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "endpoint", _enum(Endpoint, self.endpoint, "epa.endpoint"))
        object.__setattr__(self, "denominator", _enum(EpaDenominator, self.denominator, "epa.denominator"))
        if isinstance(self.match, Mapping):
            object.__setattr__(self, "match", MatchConfig(**self.match))
        bounds.number(self.endpoint_threshold_m, "epa.endpoint_threshold_m", 0.0, MAX_THRESHOLD_M, lo_open=True,
                      hint="metres; 2 in every protocol")
        bounds.number(self.fp_weight, "epa.fp_weight", 0.0, 1.0, hint="0.5 in every protocol")
        bounds.number(self.epsilon, "epa.epsilon", 0.0, 1.0, hint="UniAD adds 1e-5")

    to_json = _to_json


AV2_MOTION_PROFILES: Final[tuple[str, ...]] = ("static", "linear", "non_linear")
"""Argoverse 2's motion profiles of a ground-truth future (its ``VELOCITY_TYPES``, with
``non-linear`` spelled ``non_linear`` in fsbench's metric names)."""


@dataclasses.dataclass(frozen=True)
class Av2Config:
    """Argoverse 2's end-to-end forecasting evaluation (av2 0.3.6,
    ``av2.evaluation.forecasting.eval.evaluate``), reported next to the profile's own metrics as
    ``av2_map_f``, ``av2_ade``, ``av2_fde`` (:mod:`fsbench.eval.forecast.av2`)."""

    categories: Mapping[str, str] = dataclasses.field(default_factory=lambda: MappingProxyType({}))
    """The Argoverse 2 category of every forecast class (one category per class)."""
    category_speed_m_s: Mapping[str, float] = dataclasses.field(default_factory=lambda: MappingProxyType({}))
    """Mean speed per category (av2's ``CATEGORY_TO_VELOCITY_M_PER_S``): widens the thresholds."""
    top_k: int = 5
    """Modes ranked by probability; a matched prediction is scored with the mode of smallest ADE
    among the first ``top_k`` (1: the most probable)."""
    thresholds_m: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    tp_threshold_m: float = 2.0
    """The threshold whose matches give ADE and FDE."""
    profile_threshold_m: float = 1.0
    """Base distance of the static / linear motion-profile tests."""
    max_displacement_m: float = 50.0
    """ADE / FDE cap, and their value when no prediction is a true positive."""
    max_modes: int = 6
    """The most modes an av2 0.3.6 submission may store (its prediction motion profile indexes
    the per-step scalars by the mode count): the run's most probable modes up to this many."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "categories", MappingProxyType({str(k): str(v) for k, v in dict(self.categories).items()}))
        set_(self, "category_speed_m_s",
             MappingProxyType({str(k): float(v) for k, v in dict(self.category_speed_m_s).items()}))
        set_(self, "thresholds_m", tuple(float(t) for t in self.thresholds_m))
        cats = list(self.categories.values())
        if len(cats) != len(set(cats)):
            raise ConfigError(f"av2.categories: each class needs its own Argoverse 2 category, got {dict(self.categories)}")
        missing = sorted(set(cats) - set(self.category_speed_m_s))
        if missing:
            raise ConfigError(f"av2.category_speed_m_s has no mean speed for {missing}")
        for k, v in self.category_speed_m_s.items():
            bounds.number(v, f"av2.category_speed_m_s[{k!r}]", 0.0, 100.0, hint="m/s")
        if not self.thresholds_m:
            raise ConfigError("av2.thresholds_m must list at least one distance (av2: 0.5, 1, 2, 4)")
        for t in self.thresholds_m:
            bounds.number(t, "av2.thresholds_m", 0.0, MAX_THRESHOLD_M, lo_open=True, hint="metres; av2: 0.5, 1, 2, 4")
        bounds.integer(self.max_modes, "av2.max_modes", 1, MAX_MODES, "av2: 6")
        if self.tp_threshold_m not in self.thresholds_m:
            raise ConfigError(f"av2.tp_threshold_m {self.tp_threshold_m} must be one of av2.thresholds_m {self.thresholds_m}")
        bounds.integer(self.top_k, "av2.top_k", 1, self.max_modes, "at most max_modes; av2: 5")
        bounds.number(self.profile_threshold_m, "av2.profile_threshold_m", 0.0, MAX_THRESHOLD_M, lo_open=True,
                      hint="metres; av2: 1")
        bounds.number(self.max_displacement_m, "av2.max_displacement_m", 0.0, MAX_DISTANCE_M, lo_open=True,
                      hint="metres; av2: 50")

    to_json = _to_json


@dataclasses.dataclass(frozen=True)
class MfevalConfig:
    """valeoai/MFEval's evaluation (ICRA 2024, eval.py at 9c41e1f), reported next to the
    profile's own metrics as ``mfeval_*`` (:mod:`fsbench.eval.forecast.mfeval`). K is the
    profile's ``modes`` (MFEval's ``--modes``), the horizon its ``future_steps``."""

    prefilter_classes: tuple[str, ...] = ("car", "truck", "bus", "construction_vehicle")
    """Classes of the predictions of the pre-filter (and of its ground truth where the ground
    truth carries no category names): a prediction paired (Hungarian, <= match_threshold_m)
    with a pre-filter ground truth that is not evaluated is dropped."""
    prefilter_categories: tuple[str, ...] = ("vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "vehicle.bus.bendy",
                                             "vehicle.construction", "vehicle.emergency.police")
    """nuScenes categories of the pre-filter's ground truth (MFEval's ``kept_classes``)."""
    match_threshold_m: float = 2.0
    miss_threshold_m: float = 4.0
    """A forecast ending farther (its best mode, at the last valid step) is a false positive for
    the AP and a miss for MR."""
    min_precision: float = 0.1
    f1_epsilon: float = 1e-5
    future_float32: bool = True
    """MFEval stores the ground-truth futures as float32 (``v.astype(np.float32)`` in
    ``get_gt_agents``; the current positions stay float64): errors against futures rounded so."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "prefilter_classes", tuple(self.prefilter_classes))
        object.__setattr__(self, "prefilter_categories", tuple(self.prefilter_categories))
        bad = [c for c in self.prefilter_classes if c not in DETECTION_CLASSES]
        if bad or not self.prefilter_classes:
            raise ConfigError(f"mfeval.prefilter_classes: {bad or 'empty'}; use detection classes")
        bounds.number(self.match_threshold_m, "mfeval.match_threshold_m", 0.0, MAX_THRESHOLD_M, lo_open=True,
                      hint="metres; MFEval: 2")
        bounds.number(self.miss_threshold_m, "mfeval.miss_threshold_m", 0.0, MAX_THRESHOLD_M, lo_open=True,
                      hint="metres; MFEval: 4")
        bounds.number(self.min_precision, "mfeval.min_precision", 0.0, 1.0, hi_open=True, hint="MFEval: 0.1")
        bounds.number(self.f1_epsilon, "mfeval.f1_epsilon", 0.0, 1.0, hint="MFEval: 1e-5")

    to_json = _to_json


_VEHICLE_GROUP: Final[tuple[str, ...]] = ("car", "truck", "bus", "trailer", "construction_vehicle",
                                          "motorcycle", "bicycle")


@dataclasses.dataclass(frozen=True)
class ForecastConfig:
    """The forecast protocol of a profile (defaults: the ``foresight`` profile's choices)."""

    classes: tuple[str, ...] = MOVABLE_CLASSES
    """Ground-truth classes evaluated (and predictions of these classes)."""
    prediction_classes: tuple[str, ...] | None = None
    """Predicted classes kept, when they differ from ``classes`` (UniAD writes no
    construction_vehicle forecasts while its 'car' ground truth includes them)."""
    groups: Mapping[str, tuple[str, ...]] = dataclasses.field(
        default_factory=lambda: MappingProxyType({"vehicle": _VEHICLE_GROUP, "pedestrian": ("pedestrian",)}))
    """Class groups reported next to the classes (and the pooling unit with pooling 'group')."""
    score_gate: float = 0.0
    score_gate_inclusive: bool = True
    range_filter: RangeFilter = RangeFilter.CLASS
    """Applied to the ground truth, and to the predictions unless ``range_filter_predictions`` is off."""
    range_filter_predictions: bool = True
    pred_writer_range: bool = False
    """Also drop predictions farther than the range of their own detection class (kept when
    <=): the filter UniAD's and ViP3D's result writers apply before their evaluators."""
    square_half_m: float = 51.2
    radius_m: float = 50.0
    """The ego distance of ``range_filter: radius`` (strict <)."""
    bike_rack_filter: bool = True
    gt_min_points: int = 1
    match: MatchConfig = dataclasses.field(default_factory=lambda: MatchConfig(threshold_m=1.0))
    future_steps: int = 12
    step_s: float = 0.5
    future: FutureSteps = FutureSteps.CHAIN
    modes: int = 6
    extra_modes: tuple[int, ...] = ()
    """Further K reported as ``min_ade_kK``, ``min_fde_kK``, ``miss_rate_kK`` (K = 1 always is)."""
    agents: Agents = Agents.DETECTIONS
    miss_threshold_m: float = 2.0
    miss_rule: MissRule = MissRule.MAX_ANY_STEP
    miss_inclusive: bool = False
    """A miss when the error is >= the threshold (the devkit's MissRateTopK) instead of >."""
    endpoint: Endpoint = Endpoint.LAST_VALID
    aggregation: Aggregation = Aggregation.MEAN
    min_recall: float = 0.1
    no_future: NoFuture = NoFuture.IGNORE
    epa: EpaConfig = dataclasses.field(default_factory=EpaConfig)
    horizons_s: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    forecast_map_thresholds_m: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    av2: Av2Config | None = None
    """Also report Argoverse 2's forecasting metrics (the ``av2`` profile)."""
    mfeval: MfevalConfig | None = None
    """Also report MFEval's metrics (the ``mfeval`` profile)."""
    off_road: bool = False
    """Also report ``off_road_rate``, the devkit's OffRoadRate (``agents: gt_agents`` only; the
    ``nuscenes-prediction`` profile): the fraction of each agent's modes that leave the drivable
    area of its map (:mod:`fsbench.map.drivable`)."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name, kind in (("range_filter", RangeFilter), ("future", FutureSteps), ("miss_rule", MissRule),
                           ("endpoint", Endpoint), ("aggregation", Aggregation), ("no_future", NoFuture),
                           ("agents", Agents)):
            set_(self, name, _enum(kind, getattr(self, name), f"forecast.{name}"))
        if isinstance(self.match, Mapping):
            set_(self, "match", MatchConfig(**self.match))
        if isinstance(self.epa, Mapping):
            set_(self, "epa", EpaConfig(**self.epa))
        if isinstance(self.av2, Mapping):
            set_(self, "av2", Av2Config(**self.av2))
        if isinstance(self.mfeval, Mapping):
            set_(self, "mfeval", MfevalConfig(**self.mfeval))
        set_(self, "classes", tuple(self.classes))
        if self.prediction_classes is not None:
            set_(self, "prediction_classes", tuple(self.prediction_classes))
            bad = [c for c in self.prediction_classes if c not in self.classes]
            if bad:
                raise ConfigError(f"forecast.prediction_classes {bad} must be among forecast.classes")
        set_(self, "groups", MappingProxyType({k: tuple(v) for k, v in dict(self.groups).items()}))
        set_(self, "horizons_s", tuple(float(h) for h in self.horizons_s))
        bounds.integer(self.modes, "forecast.modes (K)", 1, MAX_MODES, "6 in every protocol")
        set_(self, "extra_modes", tuple(bounds.integer(k, "forecast.extra_modes", 2, MAX_MODES) for k in self.extra_modes))
        bad_k = [k for k in self.extra_modes if k == self.modes]
        if bad_k or len(set(self.extra_modes)) != len(self.extra_modes):
            raise ConfigError(f"forecast.extra_modes {list(self.extra_modes)}: distinct K in [2, 64] other than "
                              f"modes ({self.modes}); K = 1 is always reported")
        if self.agents is Agents.GT_AGENTS and self.aggregation is not Aggregation.MEAN:
            raise ConfigError("forecast.agents 'gt_agents' scores given agents without detection scores: "
                              "aggregation must be 'mean'")
        set_(self, "forecast_map_thresholds_m", tuple(float(t) for t in self.forecast_map_thresholds_m))
        unknown = [c for c in self.classes if c not in DETECTION_CLASSES]
        if unknown or not self.classes:
            raise ConfigError(f"forecast.classes: {unknown or 'empty'}; use detection classes: {', '.join(DETECTION_CLASSES)}")
        for g, members in self.groups.items():
            if g in DETECTION_CLASSES and members != (g,) and self.range_filter is not RangeFilter.GROUP:
                raise ConfigError(f"forecast.groups: group {g!r} is named like a detection class; rename it")
            outside = set(members) - set(self.classes)
            if outside or not members:
                raise ConfigError(f"forecast.groups[{g!r}]: {sorted(outside) or 'empty'}; a group's classes must be "
                                  f"among forecast.classes {list(self.classes)}")
        grouped = [c for m in self.groups.values() for c in m]
        if len(grouped) != len(set(grouped)):
            raise ConfigError("forecast.groups: a class is in two groups")
        if self.match.pooling is Pooling.GROUP and set(grouped) != set(self.classes):
            raise ConfigError("forecast.groups must cover forecast.classes when match.pooling is 'group'")
        if self.range_filter is RangeFilter.GROUP:
            bad = [g for g in self.groups if g not in DETECTION_CLASSES]
            if bad:
                raise ConfigError(f"range_filter 'group' reads each group's name as a detection class for its range; "
                                  f"groups {bad} are not class names")
        bounds.number(self.score_gate, "forecast.score_gate", 0.0, 1.0, hint="UniAD 0.35, SparseDrive 0.2")
        bounds.number(self.square_half_m, "forecast.square_half_m", 0.0, MAX_DISTANCE_M, lo_open=True,
                      hint="metres; ViP3D: 51.2")
        bounds.integer(self.gt_min_points, "forecast.gt_min_points", 0, 1_000_000,
                       "the devkit drops boxes without points: 1")
        bounds.integer(self.future_steps, "forecast.future_steps", 1, MAX_STEPS, "12 = 6 s at 2 Hz")
        bounds.number(self.step_s, "forecast.step_s", 0.0, 10.0, lo_open=True, hint="0.5 s at the 2 Hz key-frame rate")
        bounds.number(self.miss_threshold_m, "forecast.miss_threshold_m", 0.0, MAX_THRESHOLD_M, lo_open=True,
                      hint="metres; 2 in every protocol")
        bounds.number(self.min_recall, "forecast.min_recall", 0.0, 1.0, hi_open=True, hint="the nuScenes value is 0.1")
        horizon = self.horizon_s
        bad_h = [h for h in self.horizons_s if not (0 < h <= horizon + 1e-9 and abs(h / self.step_s - round(h / self.step_s)) < 1e-9)]
        if bad_h:
            raise ConfigError(f"forecast.horizons_s {bad_h}: each must be a multiple of step_s ({self.step_s} s) "
                              f"within the horizon ({horizon:g} s)")
        if not self.forecast_map_thresholds_m:
            raise ConfigError("forecast.forecast_map_thresholds_m must list at least one distance (0.5, 1, 2, 4)")
        for t in self.forecast_map_thresholds_m:
            bounds.number(t, "forecast.forecast_map_thresholds_m", 0.0, MAX_THRESHOLD_M, lo_open=True, hint="metres")
        bounds.number(self.radius_m, "forecast.radius_m", 0.0, MAX_DISTANCE_M, lo_open=True,
                      hint="metres; Argoverse 2: 50")
        if (self.av2 is not None or self.mfeval is not None) and self.agents is not Agents.DETECTIONS:
            raise ConfigError("forecast.av2 / forecast.mfeval score detections: forecast.agents must be 'detections'")
        if self.av2 is not None:
            unmapped = [c for c in self.classes if c not in self.av2.categories]
            extra = [c for c in self.av2.categories if c not in self.classes]
            if unmapped or extra:
                raise ConfigError(f"forecast.av2.categories must map exactly forecast.classes to Argoverse 2 categories; "
                                  f"unmapped {unmapped}, not a forecast class {extra}")
            if self.av2.max_modes > self.future_steps:
                raise ConfigError(f"forecast.av2.max_modes ({self.av2.max_modes}) must be <= future_steps "
                                  f"({self.future_steps}): av2 indexes its per-step scalars by the mode count")
        if self.off_road and self.agents is not Agents.GT_AGENTS:
            raise ConfigError("forecast.off_road (the prediction challenge's OffRoadRate) scores given agents: "
                              "forecast.agents must be 'gt_agents'")
        if self.mfeval is not None:
            outside = [c for c in self.classes if c not in self.mfeval.prefilter_classes]
            if outside:
                raise ConfigError(f"forecast.mfeval.prefilter_classes must include every forecast class; missing {outside}")

    @property
    def horizon_s(self) -> float:
        return self.future_steps * self.step_s

    def to_json(self) -> dict[str, Any]:
        """The preset form; the fields added for the av2 and mfeval profiles are left out where
        unused, so the resolved form of the other profiles (meta.json, which ``--compare``
        checks) is what it was before them."""
        out = _to_json(self)
        for name in ("av2", "mfeval"):
            if out[name] is None:
                del out[name]
        if not self.off_road:
            del out["off_road"]
        if self.range_filter is not RangeFilter.RADIUS and self.radius_m == 50.0:
            del out["radius_m"]
        return out


@dataclasses.dataclass(frozen=True)
class Profile:
    """A named scoring protocol: detection settings plus (optionally) the forecast protocol."""

    name: str
    version: int
    description: str
    cites: tuple[str, ...]
    detection: DetectionConfig = dataclasses.field(default_factory=DetectionConfig)
    forecast: ForecastConfig | None = None
    choices: Mapping[str, str] = dataclasses.field(default_factory=lambda: MappingProxyType({}))
    """Settings the cited source leaves open, and what this profile chose (the foresight profile)."""
    tracking: TrackingConfig | None = None
    """The nuScenes tracking evaluation (``nuscenes-tracking``): a profile with it scores the
    run's tracks and nothing else (no detection or forecast part)."""

    def __post_init__(self) -> None:
        if not self.name or not self.description or not self.cites:
            raise ConfigError(f"profile {self.name!r}: name, description and cites are required")
        if self.tracking is not None and self.forecast is not None:
            raise ConfigError(f"profile {self.name!r}: a tracking profile scores tracks only; set forecast to null "
                              "(score the forecasts under another profile)")
        bounds.integer(self.version, f"profile {self.name!r}: version", 1, 1_000_000)
        object.__setattr__(self, "cites", tuple(self.cites))
        object.__setattr__(self, "choices", MappingProxyType(dict(self.choices)))

    def to_json(self) -> dict[str, Any]:
        """The preset form; ``from_json(to_json())`` gives an equal profile."""
        return {"name": self.name, "version": self.version, "description": self.description,
                "cites": list(self.cites), "detection": self.detection.to_json(),
                "forecast": None if self.forecast is None else self.forecast.to_json(),
                "choices": dict(self.choices),
                **({} if self.tracking is None else {"tracking": self.tracking.to_json()})}

    @classmethod
    def from_json(cls, data: Mapping[str, Any], source: str = "profile") -> Profile:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ConfigError(f"{source}: unknown fields {sorted(unknown)}; known: {sorted(known)}")
        kwargs = dict(data)
        try:
            det = kwargs.get("detection")
            if isinstance(det, str):
                kwargs["detection"] = DetectionConfig.preset(det)
            elif isinstance(det, Mapping):
                kwargs["detection"] = DetectionConfig.from_json(det)
            fc = kwargs.get("forecast")
            if isinstance(fc, Mapping):
                fields = {f.name for f in dataclasses.fields(ForecastConfig)}
                bad = set(fc) - fields
                if bad:
                    raise ConfigError(f"unknown forecast fields {sorted(bad)}; known: {sorted(fields)}")
                kwargs["forecast"] = ForecastConfig(**fc)
            tr = kwargs.get("tracking")
            if isinstance(tr, str):
                kwargs["tracking"] = TrackingConfig.preset(tr)
            elif isinstance(tr, Mapping):
                kwargs["tracking"] = TrackingConfig.from_json(tr)
            return cls(**kwargs)
        except (TypeError, ConfigError) as exc:
            raise ConfigError(f"{source}: {exc}") from None


def _preset_folder() -> Any:
    return resources.files("fsbench.eval.profiles") / "presets"


def profile_names() -> list[str]:
    """The names of the shipped presets."""
    return sorted(p.name.removesuffix(".json") for p in _preset_folder().iterdir() if p.name.endswith(".json"))


def load_profile(name_or_path: str | Path) -> Profile:
    """A shipped preset by name, or a profile JSON file by path."""
    path = Path(name_or_path)
    if str(name_or_path).endswith(".json") and path.is_file():
        try:
            return Profile.from_json(json.loads(path.read_text()), str(path))
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{path}: not valid JSON: {exc}") from None
    names = profile_names()
    if name_or_path not in names:
        raise ConfigError(f"unknown profile {str(name_or_path)!r}; known: {', '.join(names)} (or a path to a profile .json)")
    return Profile.from_json(json.loads((_preset_folder() / f"{name_or_path}.json").read_text()), f"preset {name_or_path}")
