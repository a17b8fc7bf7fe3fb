"""The ForeSight config objects: defaults of docs/foresight.md and the messages of bad values."""

from __future__ import annotations

import pytest

from fsbench.errors import ConfigError
from fsbench.models.foresight.config import LossConfig, MemoryConfig


def test_defaults_are_the_papers() -> None:
    m = MemoryConfig()
    assert (m.history_frames, m.temporal_queries, m.future_steps) == (4, 128, 12)
    assert (m.conf_decay, m.max_gap_s, m.temporal_select) == (0.6, 2.0, "all_frames")
    loss = LossConfig()
    assert loss.code_weights == (2.0, 2.0) + (1.0,) * 8
    assert (loss.lambda_det, loss.lambda_forecast, loss.assign_radius_m) == (1.0, 2.0, 2.0)
    assert (loss.forecast_ce_weight, loss.forecast_ade_weight, loss.forecast_fde_weight) == (0.5, 0.5, 0.25)
    assert LossConfig(code_weights=[1] * 10).to_json()["code_weights"] == [1.0] * 10


@pytest.mark.parametrize("kwargs, words", [
    ({"temporal_select": "newest"}, "temporal_select must be one of all_frames, last_frame"),
    ({"conf_decay": 0.0}, "conf_decay must be in (0, 1]"),
    ({"history_frames": -1}, "history_frames must be an integer >= 0"),
    ({"temporal_queries": 2.5}, "temporal_queries must be an integer"),
    ({"step_dt_s": 0}, "step_dt_s must be a finite number > 0"),
    ({"max_gap_s": float("nan")}, "max_gap_s"),
])
def test_memory_config_rejects(kwargs: dict, words: str) -> None:
    with pytest.raises(ConfigError, match=words.replace("(", r"\(").replace("]", r"\]")):
        MemoryConfig(**kwargs)


@pytest.mark.parametrize("kwargs, words", [
    ({"code_weights": (1.0,) * 9}, "code_weights must hold 10 values"),
    ({"code_weights": (1.0,) * 9 + (-1.0,)}, r"code_weights\[9\]"),
    ({"focal_alpha": 1.5}, "focal_alpha must be in"),
    ({"assign_radius_m": 0}, "assign_radius_m must be a finite number > 0"),
    ({"lambda_forecast": -2}, "lambda_forecast must be a finite number >= 0"),
])
def test_loss_config_rejects(kwargs: dict, words: str) -> None:
    with pytest.raises(ConfigError, match=words):
        LossConfig(**kwargs)
