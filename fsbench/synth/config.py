"""Configuration of ``fsbench synth``: the world and the simulated detector presets."""

from __future__ import annotations

import dataclasses
import json
from importlib import resources
from typing import Any, Final

from fsbench.errors import ConfigError
from fsbench.nuscenes.splits import VERSION_SPLITS, official_splits

LOCATIONS: Final[tuple[tuple[str, bool], ...]] = (
    ("boston-seaport", False),
    ("singapore-onenorth", True),
    ("singapore-queenstown", True),
    ("singapore-hollandvillage", True),
)
"""(map location, left-hand traffic) of the four nuScenes maps."""

DEFAULT_PRESETS: Final[tuple[str, ...]] = ("weak", "strong")

SCENE_NAME_SPLITS: Final[dict[str, tuple[str, ...]]] = {
    "v1.0-trainval": ("val", "train"),
    "v1.0-mini": ("mini_val", "mini_train"),
    "v1.0-test": ("test",),
}
"""Official splits whose scene names a synthetic world of each version takes, in that order."""


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """A synthetic world. Defaults give a quick 20-scene val world."""

    scenes: int = 20
    seed: int = 0
    version: str = "v1.0-trainval"
    samples_per_scene: int = 40
    dense_sensors: bool = False
    annotation_range_m: float = 65.0
    detector_presets: tuple[str, ...] = DEFAULT_PRESETS

    def __post_init__(self) -> None:
        if self.version not in VERSION_SPLITS:
            raise ConfigError(
                f"version {self.version!r} is not a nuScenes version; use one of {', '.join(VERSION_SPLITS)}"
            )
        limit = len(scene_name_pool(self.version))
        if not 1 <= self.scenes <= limit:
            raise ConfigError(
                f"scenes must be between 1 and {limit} for {self.version} (the number of official "
                f"scene names it has), got {self.scenes}"
            )
        if not 2 <= self.samples_per_scene <= 400:
            raise ConfigError(f"samples_per_scene must be between 2 and 400, got {self.samples_per_scene}")
        if not 10.0 <= self.annotation_range_m <= 200.0:
            raise ConfigError(f"annotation_range_m must be in [10, 200] m, got {self.annotation_range_m}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        for name in self.detector_presets:
            load_preset(name)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self) | {"detector_presets": list(self.detector_presets)}


def scene_name_pool(version: str) -> tuple[str, ...]:
    """Official scene names a synthetic world of ``version`` uses, in the order it uses them:
    the evaluation split first (val, mini_val, test), then the training split."""
    splits = official_splits()
    return tuple(name for split in SCENE_NAME_SPLITS[version] for name in splits[split])


def split_of_scenes(version: str, n_scenes: int) -> list[str]:
    """The official split of each of the first ``n_scenes`` scene names of ``version``."""
    splits = official_splits()
    names = scene_name_pool(version)[:n_scenes]
    return [next(s for s in SCENE_NAME_SPLITS[version] if n in splits[s]) for n in names]


@dataclasses.dataclass(frozen=True)
class DetectorPreset:
    """A simulated camera detector. Distances in metres, angles in radians, speeds in m/s.

    Recall is ``max_recall * sigmoid((visibility - visibility_mid) / visibility_scale) *
    sigmoid((range_mid_m - distance) / range_scale_m)``. Localisation noise is Gaussian along the
    viewing ray (depth, ``depth_sigma_m + depth_sigma_per_m * distance``) and across it
    (``lateral_sigma_m + lateral_sigma_per_m * distance``).
    """

    name: str
    description: str
    max_recall: float
    visibility_mid: float
    visibility_scale: float
    range_mid_m: float
    range_scale_m: float
    depth_sigma_m: float
    depth_sigma_per_m: float
    lateral_sigma_m: float
    lateral_sigma_per_m: float
    size_log_sigma: float
    yaw_sigma_rad: float
    yaw_flip_prob: float
    velocity_sigma_mps: float
    velocity_sigma_per_m: float
    class_confusion_prob: float
    attribute_error_prob: float
    duplicate_prob: float
    false_positives_per_sample: float
    background_boxes_per_sample: float
    score_noise: float
    max_boxes_per_sample: int = 500

    def __post_init__(self) -> None:
        for f in ("max_recall", "yaw_flip_prob", "class_confusion_prob", "attribute_error_prob", "duplicate_prob"):
            v = getattr(self, f)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"detector preset {self.name!r}: {f} must be a probability in [0, 1], got {v}")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and v < 0:
                raise ConfigError(f"detector preset {self.name!r}: {f.name} must be >= 0, got {v}")
        if self.visibility_scale <= 0 or self.range_scale_m <= 0:
            raise ConfigError(f"detector preset {self.name!r}: scales must be > 0")
        if not 1 <= self.max_boxes_per_sample <= 500:
            raise ConfigError(
                f"detector preset {self.name!r}: max_boxes_per_sample must be in [1, 500] "
                f"(the nuScenes limit), got {self.max_boxes_per_sample}"
            )

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> DetectorPreset:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ConfigError(f"detector preset: unknown fields {sorted(unknown)}; known: {sorted(known)}")
        missing = {f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING} - set(data)
        if missing:
            raise ConfigError(f"detector preset: missing fields {sorted(missing)}")
        return cls(**data)


def preset_names() -> list[str]:
    """Names of the shipped detector presets."""
    folder = resources.files("fsbench.synth").joinpath("presets")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".json"))


def load_preset(name: str) -> DetectorPreset:
    """The shipped detector preset ``name`` (``fsbench/synth/presets/<name>.json``)."""
    if name not in preset_names():
        raise ConfigError(f"unknown detector preset {name!r}; known: {', '.join(preset_names())}")
    raw = resources.files("fsbench.synth").joinpath(f"presets/{name}.json").read_text()
    return DetectorPreset.from_json(json.loads(raw))
