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
                               "nuscenes-tracking", "sparsedrive", "uniad", "vip3d"]
    assert DEFAULT_PROFILE == "foresight"


@pytest.mark.parametrize("name", ["av2", "foresight", "mfeval", "nuscenes-detection", "nuscenes-prediction",
                                  "nuscenes-tracking", "sparsedrive", "uniad", "vip3d"])
def test_round_trip(name, tmp_path):
    p = load_profile(name)
    assert p.name == name and p.cites
    assert Profile.from_json(p.to_json()) == p
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(p.to_json()))
    assert load_profile(str(path)) == p
    assert (p.forecast is None) == (name in ("nuscenes-detection", "nuscenes-tracking"))
    assert (p.tracking is None) == (name != "nuscenes-tracking")


def test_foresight_states_every_open_choice():
    p = load_profile("foresight")
    for key in ("score_gate", "ADE", "MR", "EPA", "association", "matched ground truth without a future"):
        assert key in p.choices


def test_unknown_profile_lists_known():
    with pytest.raises(ConfigError, match="unknown profile 'unaid'; known: av2, foresight, mfeval, nuscenes-detection, "
                                          "nuscenes-prediction, nuscenes-tracking, sparsedrive"):
        load_profile("unaid")


@pytest.mark.parametrize(("change", "message"), [
    ({"score_gate": 1.5}, r"score_gate must be a number in \[0, 1\]"),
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
    with pytest.raises(ConfigError, match=r"threshold_m must be a number in \(0, 100\]"):
        MatchConfig(threshold_m=0)
    data = load_profile("uniad").to_json()
    data["forecast"]["typo"] = 1
    with pytest.raises(ConfigError, match="unknown forecast fields"):
        Profile.from_json(data)


def test_av2_and_mfeval_presets():
    a = load_profile("av2").forecast
    assert a.av2 is not None and a.future_steps == 6 and a.future.value == "consecutive"
    assert a.av2.categories["car"] == "REGULAR_VEHICLE" and a.av2.category_speed_m_s["PEDESTRIAN"] == 0.80
    assert set(a.av2.categories) == set(a.classes)
    m = load_profile("mfeval").forecast
    assert m.mfeval is not None and m.classes == ("car", "truck", "bus") and m.modes == 10
    assert (m.mfeval.match_threshold_m, m.mfeval.miss_threshold_m) == (2.0, 4.0)
    # the other profiles' resolved form (meta.json, checked by --compare) has none of their fields
    assert not {"av2", "mfeval", "radius_m"} & set(load_profile("foresight").to_json()["forecast"])


@pytest.mark.parametrize(("change", "message"), [
    ({"categories": {"car": "REGULAR_VEHICLE", "truck": "REGULAR_VEHICLE"}}, "each class needs its own"),
    ({"category_speed_m_s": {"REGULAR_VEHICLE": 2.36}}, r"no mean speed for \['BICYCLE', 'BUS'"),
    ({"tp_threshold_m": 3.0}, "tp_threshold_m 3.0 must be one of"),
    ({"top_k": 7}, r"top_k must be an integer in \[1, 6\] \(at most max_modes"),
    ({"thresholds_m": (0.5, -1.0)}, r"thresholds_m must be a number in \(0, 100\]"),
])
def test_bad_av2_fields(change, message):
    data = load_profile("av2").to_json()
    data["forecast"]["av2"].update(change)
    with pytest.raises(ConfigError, match=message):
        Profile.from_json(data, "mine.json")


def test_bad_av2_and_mfeval_combinations(tmp_path):
    data = load_profile("av2").to_json()
    data["forecast"]["classes"] = ["car", "pedestrian"]
    with pytest.raises(ConfigError, match=r"map exactly forecast.classes .* not a forecast class \['truck'"):
        Profile.from_json(data)
    data = load_profile("av2").to_json()
    data["forecast"]["future_steps"], data["forecast"]["horizons_s"] = 4, [1.0, 2.0]
    with pytest.raises(ConfigError, match=r"max_modes \(6\) must be <= future_steps \(4\)"):
        Profile.from_json(data)
    data = load_profile("mfeval").to_json()
    data["forecast"]["mfeval"]["miss_threshold_m"] = 0
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match=r"bad.json: mfeval.miss_threshold_m must be a number in \(0, 100\]"):
        load_profile(str(path))
    data = load_profile("mfeval").to_json()
    data["forecast"]["classes"] = ["car", "pedestrian"]
    with pytest.raises(ConfigError, match=r"prefilter_classes must include every forecast class; missing \['pedestrian'"):
        Profile.from_json(data)
    data = load_profile("mfeval").to_json()
    data["forecast"]["mfeval"]["typo"] = 1
    with pytest.raises(ConfigError, match="unexpected keyword argument 'typo'"):
        Profile.from_json(data)
