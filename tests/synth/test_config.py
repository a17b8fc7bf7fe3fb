"""Synth configuration and detector presets."""

from __future__ import annotations

import dataclasses
import json
from importlib import resources

import pytest

from fsbench.errors import ConfigError
from fsbench.synth.config import (
    DetectorPreset,
    SynthConfig,
    load_preset,
    preset_names,
    scene_name_pool,
)


def test_defaults() -> None:
    cfg = SynthConfig()
    assert (cfg.scenes, cfg.seed, cfg.version, cfg.samples_per_scene) == (20, 0, "v1.0-trainval", 40)
    assert cfg.detector_presets == ("weak", "strong")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"scenes": 0}, "scenes must be between 1 and 850 for v1.0-trainval"),
        ({"scenes": 11, "version": "v1.0-mini"}, "scenes must be between 1 and 10 for v1.0-mini"),
        ({"version": "v2.0"}, "version 'v2.0' is not a nuScenes version"),
        ({"samples_per_scene": 1}, "samples_per_scene must be between 2 and 400"),
        ({"seed": -1}, "seed must be >= 0"),
        ({"detector_presets": ("perfect",)}, "unknown detector preset 'perfect'; known: strong, weak"),
    ],
)
def test_invalid_configs_say_how_to_fix_them(kwargs: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        SynthConfig(**kwargs)


def test_scene_names_take_the_evaluation_split_first() -> None:
    assert scene_name_pool("v1.0-trainval")[:2] == ("scene-0003", "scene-0012")
    assert scene_name_pool("v1.0-trainval")[150] == "scene-0001"
    assert scene_name_pool("v1.0-mini")[:2] == ("scene-0103", "scene-0916")
    assert len(scene_name_pool("v1.0-test")) == 150


@pytest.mark.parametrize("name", ["weak", "strong"])
def test_presets_round_trip_through_json(name: str) -> None:
    preset = load_preset(name)
    raw = json.loads(resources.files("fsbench.synth").joinpath(f"presets/{name}.json").read_text())
    assert preset.to_json() == raw
    assert DetectorPreset.from_json(json.loads(json.dumps(preset.to_json()))) == preset


def test_shipped_presets() -> None:
    assert preset_names() == ["strong", "weak"]
    weak, strong = load_preset("weak"), load_preset("strong")
    assert strong.max_recall > weak.max_recall
    assert strong.depth_sigma_per_m < weak.depth_sigma_per_m


def test_preset_validation() -> None:
    base = load_preset("weak").to_json()
    with pytest.raises(ConfigError, match="yaw_flip_prob must be a probability in"):
        DetectorPreset.from_json(base | {"yaw_flip_prob": 1.5})
    with pytest.raises(ConfigError, match="max_boxes_per_sample must be in \\[1, 500\\]"):
        DetectorPreset.from_json(base | {"max_boxes_per_sample": 501})
    with pytest.raises(ConfigError, match="unknown fields \\['colour'\\]"):
        DetectorPreset.from_json(base | {"colour": "red"})
    missing = dict(base)
    del missing["score_noise"]
    with pytest.raises(ConfigError, match="missing fields \\['score_noise'\\]"):
        DetectorPreset.from_json(missing)


def test_configs_are_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        SynthConfig().scenes = 3  # type: ignore[misc]
