"""TFConfig: the shipped preset, JSON round trip, validation messages, train overrides."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from fsbench.errors import ConfigError
from fsbench.models.tf.config import TFConfig, load_preset, preset_names


def test_preset_loads_and_round_trips(tmp_path: Path) -> None:
    assert "tf-small" in preset_names()
    c = load_preset("tf-small")
    assert (c.history_frames, c.width, c.gru_hidden, c.tracker) == (4, 64, 64, "centerpoint")
    assert not c.forecast.temporal_anchor and c.forecast.modes == c.forecast.kmeans_modes == 5
    assert c.forecast.det_width == c.width
    assert TFConfig.from_json(c.to_json()) == c
    path = tmp_path / "c.json"
    path.write_text(json.dumps(c.to_json()))
    assert load_preset(path) == c


@pytest.mark.parametrize("patch, words", [
    ({"forecast": {"temporal_anchor": True, "modes": 6}}, "temporal_anchor must be false"),
    ({"forecast": {"det_width": 32}}, "must equal width"),
    ({"history_frames": 0}, "history_frames must be an integer >= 1"),
    ({"tracker": "nope"}, "unknown tracker preset 'nope'"),
    ({"colour": 1}, "unknown key 'colour'"),
    ({"train": {"lr": -1}}, "train.lr must be a number > 0"),
    ({"train": {"speed": 1}}, "unknown key train.speed"),
    ({"model": "foresight"}, "not a TF config"),
])
def test_bad_configs_say_how_to_fix(patch: dict, words: str) -> None:
    raw = load_preset("tf-small").to_json()
    for k, v in patch.items():
        raw[k] = raw[k] | v if isinstance(v, dict) and isinstance(raw.get(k), dict) else v
    with pytest.raises(ConfigError, match=words):
        TFConfig.from_json(raw, "test")


def test_train_overrides() -> None:
    c = load_preset("tf-small")
    d = c.with_train({"epochs": 3, "seed": 7})
    assert (d.train.epochs, d.train.seed) == (3, 7) and dataclasses.replace(d, train=c.train) == c
    with pytest.raises(ConfigError, match="unknown train key 'max_boxes' for model tf"):
        c.with_train({"max_boxes": 5})
    with pytest.raises(ConfigError, match="--config: tf config: train.epochs"):
        c.with_train({"epochs": 0})
