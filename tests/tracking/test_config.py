"""TrackerConfig: the centerpoint preset, JSON round trip, validation messages."""

from __future__ import annotations

import json

import pytest

from fsbench.errors import ConfigError
from fsbench.tracking import TrackerConfig, load_tracker_config, preset_names


def test_centerpoint_preset_is_the_default():
    assert "centerpoint" in preset_names()
    config = load_tracker_config("centerpoint")
    assert config == TrackerConfig()
    assert dict(config.max_dist_m) == {"car": 4.0, "truck": 4.0, "bus": 5.5, "trailer": 3.0, "pedestrian": 1.0,
                                       "motorcycle": 13.0, "bicycle": 3.0}
    assert config.max_age_frames == 2 and config.birth_score == 0.0 and config.history_frames == 4
    assert config.greedy_order == "score"
    assert config.gates().tolist() == [4.0, 4.0, 5.5, 3.0, 0.0, 1.0, 13.0, 3.0, 0.0, 0.0]


def test_json_round_trip(tmp_path):
    config = TrackerConfig(name="mine", max_dist_m={"pedestrian": 1.5, "car": 3}, birth_score=0.4, min_score=0.1,
                           max_age_frames=0, history_frames=8)
    assert list(config.max_dist_m) == ["car", "pedestrian"]  # the classes' order
    path = tmp_path / "t.json"
    path.write_text(json.dumps(config.to_json()))
    assert load_tracker_config(path) == config


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"max_dist_m": {}}, "at least one detection class"),
    ({"max_dist_m": {"lorry": 4.0}}, "unknown classes"),
    ({"max_dist_m": {"car": 0.0}}, "leave the class out"),
    ({"max_dist_m": {"car": float("nan")}}, "finite number"),
    ({"min_score": -0.1}, "min_score must be >= 0"),
    ({"min_score": 0.5, "birth_score": 0.3}, "raise birth_score or lower min_score"),
    ({"max_age_frames": -1}, "max_age_frames must be an integer >= 0"),
    ({"max_age_frames": 1.5}, "max_age_frames must be an integer"),
    ({"history_frames": 0}, "history_frames must be an integer >= 1"),
    ({"history_frames": 10 ** 9}, r"history_frames must be an integer >= 1 and <= 64 \(T_h"),
    ({"max_age_frames": 10 ** 6}, "max_age_frames must be an integer >= 0 and <= 1000"),
    ({"max_dist_m": {"car": 1e9}}, "max_dist_m\\['car'\\] must be > 0 m and <= 100 m"),
    ({"greedy_order": "hungarian"}, "greedy_order must be one of score, distance"),
])
def test_validation(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        TrackerConfig(**kwargs)


def test_unknown_key_and_preset():
    with pytest.raises(ConfigError, match="unknown key 'max_age'"):
        TrackerConfig.from_json({"max_age": 3})
    with pytest.raises(ConfigError, match="unknown tracker preset"):
        load_tracker_config("sort")
