"""Profiles: every preset loads, round-trips, cites its source; bad fields give clear errors."""

from __future__ import annotations

import dataclasses
import json

import pytest

from fsbench.errors import ConfigError
from fsbench.eval.profiles import (
    DEFAULT_PROFILE,
    ForecastConfig,
    MatchConfig,
    Profile,
    load_profile,
    profile_names,
)


def test_presets():
    assert profile_names() == ["av2", "foresight", "mfeval", "nuscenes-detection", "nuscenes-prediction",
                               "sparsedrive", "uniad", "vip3d"]
    assert DEFAULT_PROFILE == "foresight"


@pytest.mark.parametrize("name", ["av2", "foresight", "mfeval", "nuscenes-detection", "nuscenes-prediction",
                                  "sparsedrive", "uniad", "vip3d"])
def test_round_trip(name, tmp_path):
    p = load_profile(name)
    assert p.name == name and p.cites
    assert Profile.from_json(p.to_json()) == p
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(p.to_json()))
    assert load_profile(str(path)) == p
    assert (p.forecast is None) == (name == "nuscenes-detection")


def test_foresight_states_every_open_choice():
    p = load_profile("foresight")
    for key in ("score_gate", "ADE", "MR", "EPA", "association", "matched ground truth without a future"):
        assert key in p.choices


def test_unknown_profile_lists_known():
    with pytest.raises(ConfigError, match="unknown profile 'unaid'; known: av2, foresight, mfeval, nuscenes-detection, "
                                          "nuscenes-prediction, sparsedrive"):
        load_profile("unaid")


@pytest.mark.parametrize(("change", "message"), [
    ({"score_gate": 1.5}, "score_gate must be in"),
    ({"classes": ("car", "spaceship")}, "forecast.classes"),
    ({"miss_rule": "sometimes"}, "forecast.miss_rule: 'sometimes' is not one of max_any_step, endpoint"),
    ({"horizons_s": (1.0, 7.0)}, "horizons_s"),
    ({"modes": 0}, "modes"),
    ({"groups": {"vehicle": ("car",), "more": ("car",)}}, "a class is in two groups"),
])
def test_bad_forecast_fields(change, message):
    with pytest.raises(ConfigError, match=message):
        dataclasses.replace(ForecastConfig(), **change)


def test_bad_match_and_unknown_fields():
    with pytest.raises(ConfigError, match="threshold_m must be > 0"):
        MatchConfig(threshold_m=0)
    data = load_profile("uniad").to_json()
    data["forecast"]["typo"] = 1
    with pytest.raises(ConfigError, match="unknown forecast fields"):
        Profile.from_json(data)
