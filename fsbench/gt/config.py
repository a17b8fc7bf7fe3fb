"""Configuration of the forecasting ground truth (defaults: the nuScenes prediction setting)."""

from __future__ import annotations

import dataclasses
from typing import Any, Final

from fsbench.errors import ConfigError

PREDICT_HELPER_BUFFER_S: Final[float] = 0.15
"""nuscenes-devkit ``prediction/helper.py`` BUFFER: a future/past annotation counts while its
elapsed time is below ``seconds + BUFFER``."""
PREDICT_HELPER_RATE_HZ: Final[int] = 2
"""nuscenes-devkit PredictHelper ``expected_samples_per_sec``: at most ``2 * seconds`` annotations."""
VELOCITY_MAX_GAP_S: Final[float] = 1.5
"""nuscenes-devkit ``NuScenes.box_velocity`` ``max_time_diff`` (doubled for a centred difference)."""


@dataclasses.dataclass(frozen=True)
class GtConfig:
    """What ``fsbench build-gt`` builds. Defaults: 12 future steps (6 s) and 4 past steps (2 s) at
    the 2 Hz key-frame rate, with the devkit's PredictHelper and box_velocity rules."""

    future_steps: int = 12
    past_steps: int = 4
    buffer_s: float = PREDICT_HELPER_BUFFER_S
    velocity_max_gap_s: float = VELOCITY_MAX_GAP_S
    sensor_channel: str = "LIDAR_TOP"

    def __post_init__(self) -> None:
        if not 1 <= self.future_steps <= 40:
            raise ConfigError(f"future_steps must be in [1, 40] (12 = 6 s at 2 Hz), got {self.future_steps}")
        if not 0 <= self.past_steps <= 40:
            raise ConfigError(f"past_steps must be in [0, 40] (4 = 2 s at 2 Hz), got {self.past_steps}")
        if not 0.0 <= self.buffer_s < 0.5:
            raise ConfigError(f"buffer_s must be in [0, 0.5) s (the devkit uses 0.15), got {self.buffer_s}")
        if self.velocity_max_gap_s <= 0:
            raise ConfigError(f"velocity_max_gap_s must be > 0 (the devkit uses 1.5), got {self.velocity_max_gap_s}")

    @property
    def future_horizon_s(self) -> float:
        """PredictHelper ``seconds`` for the future: steps / 2 Hz."""
        return self.future_steps / PREDICT_HELPER_RATE_HZ

    @property
    def past_horizon_s(self) -> float:
        return self.past_steps / PREDICT_HELPER_RATE_HZ

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self) | {"future_horizon_s": self.future_horizon_s,
                                           "past_horizon_s": self.past_horizon_s}
