"""Scene simulation and the simulated detector."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fsbench.nuscenes.categories import CATEGORIES, CATEGORY_TO_DETECTION_CLASS
from fsbench.synth.config import SynthConfig, load_preset
from fsbench.synth.detector import detect_scene
from fsbench.synth.world import SceneData, generate_scene
from fsbench.synth.writer import network

CFG = SynthConfig(scenes=2, seed=11, samples_per_scene=40)


@pytest.fixture(scope="module")
def scene() -> SceneData:
    return generate_scene(CFG, 0, network(CFG.seed, 0))


def test_scene_is_a_function_of_seed_and_index(scene: SceneData) -> None:
    again = generate_scene(CFG, 0, network(CFG.seed, 0))
    np.testing.assert_array_equal(again.translation, scene.translation)
    other = generate_scene(dataclasses.replace(CFG, seed=12), 0, network(12, 0))
    assert other.translation.shape != scene.translation.shape or not np.allclose(other.translation, scene.translation)


def test_annotation_rows_form_chains(scene: SceneData) -> None:
    order = np.lexsort((scene.sample, scene.agent))
    np.testing.assert_array_equal(order, np.arange(len(order)))
    assert 0 not in scene.agent  # the ego is never annotated
    assert set(scene.category) <= set(CATEGORIES)


def test_samples_are_half_a_second_apart(scene: SceneData) -> None:
    dt = np.diff(scene.sample_time_s)
    assert np.all((dt > 0.46) & (dt < 0.54))


@pytest.fixture(scope="module")
def scenes() -> list[SceneData]:
    return [generate_scene(CFG, k, network(CFG.seed, k % 4)) for k in range(4)]


def test_world_has_the_expected_cast(scenes: list[SceneData]) -> None:
    cats = set(np.concatenate([sc.category for sc in scenes]))
    scene = scenes[0]
    for needed in ("vehicle.car", "human.pedestrian.adult", "movable_object.barrier",
                   "movable_object.trafficcone"):
        assert needed in cats
    attrs = set(scene.attribute)
    assert {"vehicle.moving", "vehicle.parked"} <= attrs
    assert np.any(scene.num_lidar_pts + scene.num_radar_pts == 0), "some boxes must have no points"
    assert set(scene.visibility_token) <= {"1", "2", "3", "4"}


def test_instances_enter_and_leave(scene: SceneData) -> None:
    _, counts = np.unique(scene.agent, return_counts=True)
    assert counts.min() < 12 and counts.max() == 40


def test_moving_vehicles_turn_at_intersections(scenes: list[SceneData]) -> None:
    """Futures are multi-modal: across scenes some vehicles turn by more than 60 degrees."""
    turned = straight = 0
    for sc in scenes:
        moving = sc.attribute == "vehicle.moving"
        for a in np.unique(sc.agent[moving]):
            yaw = np.unwrap(sc.yaw[(sc.agent == a)])
            if len(yaw) >= 20:
                change = abs(yaw[-1] - yaw[0])
                turned += change > np.radians(60)
                straight += change < np.radians(10)
    assert turned >= 3 and straight >= 10


def test_attribute_follows_motion(scene: SceneData) -> None:
    moving = scene.attribute == "vehicle.moving"
    rows = np.flatnonzero(moving[1:] & (scene.agent[1:] == scene.agent[:-1])) + 1
    step = np.linalg.norm(scene.translation[rows, :2] - scene.translation[rows - 1, :2], axis=1)
    assert np.median(step) > 1.0  # > 2 m/s over half a second


@pytest.mark.parametrize("preset", ["weak", "strong"])
def test_detector_limits_and_fields(scene: SceneData, preset: str) -> None:
    det = detect_scene(scene, load_preset(preset), CFG.seed)
    per_sample = np.bincount(det.sample)
    assert per_sample.max() <= 500
    assert np.all((det.score > 0) & (det.score < 1))
    assert np.all(np.diff(det.sample) >= 0)
    assert set(det.detection_name) <= set(CATEGORY_TO_DETECTION_CLASS.values())
    assert np.all(det.attribute_name[np.isin(det.detection_name, ["traffic_cone", "barrier"])] == "")


def test_stronger_preset_finds_more_and_places_them_better(scene: SceneData) -> None:
    stats = {}
    for name in ("weak", "strong"):
        det = detect_scene(scene, load_preset(name), CFG.seed)
        good = det.score > 0.3
        # distance of each confident box to the nearest GT box of its sample
        d = []
        for k in np.unique(det.sample[good]):
            gt = scene.translation[scene.sample == k, :2]
            boxes = det.translation[good & (det.sample == k), :2]
            d.append(np.min(np.linalg.norm(boxes[:, None] - gt[None], axis=2), axis=1))
        stats[name] = (good.sum(), np.median(np.concatenate(d)))
    assert stats["strong"][0] > stats["weak"][0]
    assert stats["strong"][1] < stats["weak"][1]


def test_detector_never_looks_at_the_future(scene: SceneData) -> None:
    """Dropping every annotation after sample k leaves the detections of samples <= k unchanged."""
    k = 15
    keep = scene.sample <= k
    cut = dataclasses.replace(
        scene,
        **{f.name: getattr(scene, f.name)[keep] for f in dataclasses.fields(scene)
           if isinstance(getattr(scene, f.name), np.ndarray) and getattr(scene, f.name).shape[:1] == keep.shape},
    )
    preset = load_preset("strong")
    full, part = detect_scene(scene, preset, 1), detect_scene(cut, preset, 1)
    sel = full.sample <= k
    np.testing.assert_array_equal(part.sample[part.sample <= k], full.sample[sel])
    np.testing.assert_array_equal(part.translation[part.sample <= k], full.translation[sel])
    np.testing.assert_array_equal(part.velocity[part.sample <= k], full.velocity[sel])
    np.testing.assert_array_equal(part.score[part.sample <= k], full.score[sel])
