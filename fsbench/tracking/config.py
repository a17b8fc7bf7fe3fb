"""Configuration of the multi-object tracker (:class:`TrackerConfig`) and its JSON presets.

A preset is ``fsbench/tracking/presets/NAME.json`` with the fields of :class:`TrackerConfig`
(``max_dist_m`` an object of class name -> metres). The shipped ``centerpoint`` preset holds
CenterPoint's nuScenes values and is also the dataclass's default.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any, Final

import numpy as np

from fsbench import presets
from fsbench.errors import ConfigError
from fsbench.nuscenes.categories import DETECTION_CLASSES

DEFAULT_PRESET: Final[str] = "centerpoint"
GREEDY_ORDERS: Final[tuple[str, ...]] = ("score", "distance")
"""How the greedy assignment orders the candidate pairs (see :class:`TrackerConfig`)."""

CENTERPOINT_MAX_DIST_M: Final[Mapping[str, float]] = MappingProxyType({
    "car": 4.0, "truck": 4.0, "bus": 5.5, "trailer": 3.0, "pedestrian": 1.0, "motorcycle": 13.0, "bicycle": 3.0})
"""CenterPoint's per-class gates (its ``NUSCENE_CLS_VELOCITY_ERROR``: the 99.9th percentile of the
velocity error over 0.5 s, used as a distance in metres) for the 7 nuScenes tracking classes;
construction vehicles, traffic cones and barriers are not tracked."""
CENTERPOINT_SOURCE: Final[str] = (
    "CenterPoint (Yin et al., CVPR 2021), tools/nusc_tracking/pub_tracker.py: NUSCENE_CLS_VELOCITY_ERROR as the "
    "per-class gates, the 7 nuScenes tracking classes, max_age 3 (a track kept while age < 3: up to 2 missed "
    "frames), every detection tracked and born, the greedy assignment walking the detections by decreasing score; "
    "history_frames is ForeSight's T_h")


def _number(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
        raise ConfigError(f"tracker: {key} must be a finite number, got {v!r}")
    return float(v)


def _integer(key: str, v: Any, lo: int, hi: int, hint: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
        raise ConfigError(f"tracker: {key} must be an integer >= {lo} and <= {hi} ({hint}), got {v!r}")
    return int(v)


MAX_GATE_M: Final[float] = 100.0
"""The largest matching gate a tracker may give (m; CenterPoint's are 0.5 to 10)."""
MAX_AGE_FRAMES: Final[int] = 1000
MAX_HISTORY_FRAMES: Final[int] = 64


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """Greedy centre-distance tracking, class-aware (see ``fsbench.tracking.tracker``).

    - ``max_dist_m``: class name -> the largest distance (m) between a detection, moved back by
      its velocity x dt, and a track's last position for the two to match; a class without an
      entry is not tracked (its detections get track id -1).
    - ``min_score``: detections below it are ignored (never matched, never born; id -1).
    - ``birth_score``: an unmatched detection at or above it starts a new track (>= min_score);
      one below it gets id -1 (it may still continue an existing track).
    - ``max_age_frames``: a track survives up to this many consecutive frames without a
      detection (it coasts on its last velocity) and dies when it misses one more; 0 ends a
      track at its first missed frame. CenterPoint's ``max_age`` 3 is 2 here.
    - ``history_frames`` (T_h): the observed positions kept per track for a history encoder.
    - ``greedy_order``: ``distance`` (allowed pairs by increasing distance) or ``score``
      (detections by decreasing score, each taking its nearest free track; CenterPoint's order).
    """

    name: str = DEFAULT_PRESET
    max_dist_m: Mapping[str, float] = dataclasses.field(default_factory=lambda: CENTERPOINT_MAX_DIST_M)
    birth_score: float = 0.0
    min_score: float = 0.0
    max_age_frames: int = 2
    history_frames: int = 4
    greedy_order: str = "score"
    source: str = CENTERPOINT_SOURCE

    def __post_init__(self) -> None:
        if not isinstance(self.max_dist_m, Mapping) or not self.max_dist_m:
            raise ConfigError("tracker: max_dist_m must map at least one detection class to a gate in metres, "
                              f"e.g. {{\"car\": 4.0}}; got {self.max_dist_m!r}")
        unknown = sorted(set(self.max_dist_m) - set(DETECTION_CLASSES))
        if unknown:
            raise ConfigError(f"tracker: max_dist_m names unknown classes {unknown}; known: {', '.join(DETECTION_CLASSES)}")
        gates = {}
        for c in DETECTION_CLASSES:  # the classes' order, whatever the input's
            if c in self.max_dist_m:
                v = _number(f"max_dist_m[{c!r}]", self.max_dist_m[c])
                if not 0 < v <= MAX_GATE_M:
                    raise ConfigError(f"tracker: max_dist_m[{c!r}] must be > 0 m and <= {MAX_GATE_M:g} m, got {v}; "
                                      "leave the class out to not track it")
                gates[c] = v
        object.__setattr__(self, "max_dist_m", MappingProxyType(gates))
        min_score = _number("min_score", self.min_score)
        birth = _number("birth_score", self.birth_score)
        if min_score < 0:
            raise ConfigError(f"tracker: min_score must be >= 0 (detection scores are >= 0), got {min_score}")
        if birth < min_score:
            raise ConfigError(f"tracker: birth_score ({birth}) must be >= min_score ({min_score}): a detection below "
                              "min_score is ignored and cannot start a track; raise birth_score or lower min_score")
        object.__setattr__(self, "min_score", min_score)
        object.__setattr__(self, "birth_score", birth)
        object.__setattr__(self, "max_age_frames", _integer("max_age_frames", self.max_age_frames, 0, MAX_AGE_FRAMES,
                                                            "consecutive missed frames a track survives"))
        object.__setattr__(self, "history_frames", _integer("history_frames", self.history_frames, 1, MAX_HISTORY_FRAMES,
                                                            "T_h, positions kept per track"))
        if self.greedy_order not in GREEDY_ORDERS:
            raise ConfigError(f"tracker: greedy_order must be one of {', '.join(GREEDY_ORDERS)}, got "
                              f"{self.greedy_order!r}")
        if not isinstance(self.name, str) or not isinstance(self.source, str):
            raise ConfigError("tracker: name and source must be strings")

    def gates(self) -> np.ndarray:
        """(C,) the gate (m) of each detection class in ``DETECTION_CLASSES`` order; 0 for the
        classes that are not tracked."""
        return np.array([self.max_dist_m.get(c, 0.0) for c in DETECTION_CLASSES], np.float64)

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "max_dist_m": dict(self.max_dist_m), "birth_score": self.birth_score,
                "min_score": self.min_score, "max_age_frames": self.max_age_frames,
                "history_frames": self.history_frames, "greedy_order": self.greedy_order, "source": self.source}

    @classmethod
    def from_json(cls, raw: Any, source: str = "tracker config") -> TrackerConfig:
        """From a dict as :meth:`to_json` writes it; missing keys take the defaults, unknown keys are refused."""
        if not isinstance(raw, dict):
            raise ConfigError(f"{source}: expected a JSON object, got {type(raw).__name__}")
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(raw) - set(known))
        if unknown:
            raise ConfigError(f"{source}: unknown key {unknown[0]!r} (known: {', '.join(known)})")
        try:
            return cls(**raw)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None


def preset_names() -> list[str]:
    """Names of the shipped presets (``fsbench/tracking/presets/<name>.json``)."""
    return presets.preset_names("fsbench.tracking")


def load_tracker_config(name_or_path: str | Path = DEFAULT_PRESET) -> TrackerConfig:
    """A shipped preset by name (``centerpoint``) or a JSON file by path."""
    raw, source = presets.read_preset("fsbench.tracking", name_or_path, "tracker")
    return TrackerConfig.from_json(raw, source)
