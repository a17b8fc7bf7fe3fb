"""Configuration of ``fsbench anchors``."""

from __future__ import annotations

import dataclasses
from types import MappingProxyType
from typing import Any, Final, Mapping

from fsbench.errors import ConfigError
from fsbench.nuscenes.categories import DETECTION_CLASSES

DEFAULT_GROUPS: Final[Mapping[str, tuple[str, ...]]] = MappingProxyType(
    {
        "vehicle": ("car", "truck", "bus", "trailer", "construction_vehicle"),
        "cyclist": ("motorcycle", "bicycle"),
        "pedestrian": ("pedestrian",),
    }
)
"""Class groups that get their own anchors. Traffic cones and barriers do not move."""


@dataclasses.dataclass(frozen=True)
class AnchorConfig:
    """k-means anchors: ``modes`` per class group, from full futures by default."""

    modes: int = 6
    seed: int = 0
    groups: Mapping[str, tuple[str, ...]] = dataclasses.field(default_factory=lambda: DEFAULT_GROUPS)
    full_future_only: bool = True
    n_init: int = 4
    max_iter: int = 300
    tol: float = 1e-6

    def __post_init__(self) -> None:
        if not 1 <= self.modes <= 64:
            raise ConfigError(f"modes must be in [1, 64] (the paper uses 6), got {self.modes}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        if not self.groups:
            raise ConfigError("groups must name at least one class group")
        seen: set[str] = set()
        for name, classes in self.groups.items():
            unknown = set(classes) - set(DETECTION_CLASSES)
            if unknown:
                raise ConfigError(f"group {name!r}: unknown classes {sorted(unknown)}; known: "
                                  f"{', '.join(DETECTION_CLASSES)}")
            if seen & set(classes):
                raise ConfigError(f"group {name!r}: classes {sorted(seen & set(classes))} are in two groups")
            seen |= set(classes)
        if self.n_init < 1:
            raise ConfigError(f"n_init must be >= 1, got {self.n_init}")
        if self.max_iter < 1:
            raise ConfigError(f"max_iter must be >= 1, got {self.max_iter}")

    def to_json(self) -> dict[str, Any]:
        return {"modes": self.modes, "seed": self.seed, "groups": {k: list(v) for k, v in self.groups.items()},
                "full_future_only": self.full_future_only, "n_init": self.n_init, "max_iter": self.max_iter, "tol": self.tol}
