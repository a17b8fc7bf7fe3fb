"""Configuration of the rendered cameras of ``fsbench synth --cameras``."""

from __future__ import annotations

import dataclasses
from typing import Any, Final

from fsbench.errors import ConfigError

NUSCENES_IMAGE_SIZE: Final[tuple[int, int]] = (1600, 900)
"""(width, height) in pixels of every nuScenes camera image."""
DEFAULT_CAMERA_SCALE: Final[float] = 0.22
"""352 x 198 images: half the 0.44 resize (704 x 396) that StreamPETR-style detectors crop to 256 x 704,
so a bottom crop of 128 x 352 is the paper's input at half resolution (docs/synth.md, "Cameras")."""


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """The six key-frame cameras of every sample, rendered at ``scale`` x 1600 x 900.

    ``masks`` also writes an instance mask per image (tests); ``jpeg_quality`` is Pillow's JPEG
    quality (1-95).
    """

    scale: float = DEFAULT_CAMERA_SCALE
    masks: bool = False
    jpeg_quality: int = 90

    def __post_init__(self) -> None:
        if not (isinstance(self.scale, (int, float)) and 0.0 < self.scale <= 1.0):
            raise ConfigError(f"camera scale must be in (0, 1], got {self.scale!r}")
        for full, name in zip(NUSCENES_IMAGE_SIZE, ("width", "height")):
            pixels = full * self.scale
            if abs(pixels - round(pixels)) > 1e-6 or round(pixels) < 16:
                raise ConfigError(
                    f"camera scale {self.scale} gives a {name} of {pixels:g} px ({full} x scale): choose a scale "
                    f"that makes both 1600 x scale and 900 x scale whole numbers of at least 16 px (any multiple "
                    f"of 0.01: 0.2 gives 320 x 180, 0.22 352 x 198, 0.5 800 x 450)")
        if isinstance(self.jpeg_quality, bool) or not (isinstance(self.jpeg_quality, int) and 1 <= self.jpeg_quality <= 95):
            raise ConfigError(f"jpeg_quality must be an integer in [1, 95], got {self.jpeg_quality!r}")

    @property
    def width(self) -> int:
        return round(NUSCENES_IMAGE_SIZE[0] * self.scale)

    @property
    def height(self) -> int:
        return round(NUSCENES_IMAGE_SIZE[1] * self.scale)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self) | {"width": self.width, "height": self.height}

