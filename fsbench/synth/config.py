"""Configuration of ``fsbench synth``: the world and the simulated detector presets."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable
from importlib import resources
from typing import Any, Final

from fsbench.cameras.config import CameraConfig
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


DEFAULT_SCENES: Final[int] = 20


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """A synthetic world. Defaults give a quick 20-scene val world.

    The scenes are given either by ``scenes`` (a count: the first ``scenes`` names of
    :func:`scene_name_pool`, the evaluation split first) or by ``train_scenes`` and
    ``val_scenes`` (counts of scenes named after the version's training split, ``train`` or
    ``mini_train``, and its evaluation split, ``val`` or ``mini_val``; the first names of each).
    With the split counts, ``scenes`` is left out and set to their sum.
    """

    scenes: int | None = None
    """Number of scenes; None: :data:`DEFAULT_SCENES`, or ``train_scenes + val_scenes``."""
    seed: int = 0
    version: str = "v1.0-trainval"
    samples_per_scene: int = 40
    dense_sensors: bool = False
    annotation_range_m: float = 65.0
    detector_presets: tuple[str, ...] = DEFAULT_PRESETS
    train_scenes: int | None = None
    """Scenes with official training-split names (None: ``scenes`` chooses the scenes)."""
    val_scenes: int | None = None
    """Scenes with official evaluation-split names (None: ``scenes`` chooses the scenes)."""
    cameras: CameraConfig | None = None
    """Render the six key-frame camera images of every sample (None: no images)."""

    def __post_init__(self) -> None:
        if self.version not in VERSION_SPLITS:
            raise ConfigError(
                f"version {self.version!r} is not a nuScenes version; use one of {', '.join(VERSION_SPLITS)}"
            )
        if self.train_scenes is None and self.val_scenes is None:
            if self.scenes is None:
                object.__setattr__(self, "scenes", DEFAULT_SCENES)
            limit = len(scene_name_pool(self.version))
            if not 1 <= self.scenes <= limit:
                raise ConfigError(
                    f"scenes must be between 1 and {limit} for {self.version} (the number of official "
                    f"scene names it has), got {self.scenes}"
                )
        else:
            self._check_split_counts()
        if not 2 <= self.samples_per_scene <= 400:
            raise ConfigError(f"samples_per_scene must be between 2 and 400, got {self.samples_per_scene}")
        if not 10.0 <= self.annotation_range_m <= 200.0:
            raise ConfigError(f"annotation_range_m must be in [10, 200] m, got {self.annotation_range_m}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        for name in self.detector_presets:
            load_preset(name)
        if self.cameras is not None and not isinstance(self.cameras, CameraConfig):
            raise ConfigError(f"cameras must be a CameraConfig or None, got {type(self.cameras).__name__}")

    def _check_split_counts(self) -> None:
        """Validate ``train_scenes`` / ``val_scenes`` (None counts as 0) and set ``scenes``."""
        pool = SCENE_NAME_SPLITS[self.version]
        if len(pool) < 2:
            raise ConfigError(
                f"train_scenes/val_scenes need a version with a training split; {self.version} has only "
                f"{pool[0]}: use scenes instead, or version v1.0-trainval or v1.0-mini"
            )
        train, val = self.train_scenes or 0, self.val_scenes or 0
        object.__setattr__(self, "train_scenes", train)
        object.__setattr__(self, "val_scenes", val)
        splits = official_splits()
        for field, count, split in (("train_scenes", train, pool[1]), ("val_scenes", val, pool[0])):
            if not 0 <= count <= len(splits[split]):
                raise ConfigError(
                    f"{field} must be between 0 and {len(splits[split])} for {self.version} (the "
                    f"number of official {split} scene names), got {count}"
                )
        if train + val == 0:
            raise ConfigError("train_scenes and val_scenes are both 0; give at least one scene")
        if self.scenes is not None and self.scenes != train + val:
            raise ConfigError(
                f"scenes ({self.scenes}) contradicts train_scenes + val_scenes ({train} + {val}); "
                "give either scenes or the split counts"
            )
        object.__setattr__(self, "scenes", train + val)

    @property
    def by_split(self) -> bool:
        """Whether the scenes are chosen by ``train_scenes`` / ``val_scenes``."""
        return self.train_scenes is not None

    def scene_indices(self) -> tuple[int, ...]:
        """Indices into :func:`scene_name_pool` of the world's scenes, ascending. A scene's index
        names it and keys its random streams, so a scene is the same in every world of a seed."""
        if not self.by_split:
            return tuple(range(self.scenes))
        n_eval = len(official_splits()[SCENE_NAME_SPLITS[self.version][0]])
        return tuple(range(self.val_scenes)) + tuple(range(n_eval, n_eval + self.train_scenes))

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self) | {"detector_presets": list(self.detector_presets)}
        if not self.by_split:
            # a world chosen by ``scenes`` records what it always has (synth_meta.json unchanged)
            del out["train_scenes"], out["val_scenes"]
        if self.cameras is None:  # likewise a world without images
            del out["cameras"]
        else:
            out["cameras"] = self.cameras.to_json()
        return out


def scene_name_pool(version: str) -> tuple[str, ...]:
    """Official scene names a synthetic world of ``version`` uses, in the order it uses them:
    the evaluation split first (val, mini_val, test), then the training split."""
    splits = official_splits()
    return tuple(name for split in SCENE_NAME_SPLITS[version] for name in splits[split])


def split_of_scenes(version: str, indices: Iterable[int]) -> list[str]:
    """The official split of each scene name ``scene_name_pool(version)[i]`` for ``i`` in ``indices``."""
    splits = official_splits()
    pool = scene_name_pool(version)
    return [next(s for s in SCENE_NAME_SPLITS[version] if pool[i] in splits[s]) for i in indices]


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
