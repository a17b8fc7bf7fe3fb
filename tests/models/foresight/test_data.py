"""ForeSight data pipeline: ego transform, top-P padding, clip schedule, seeding, split checks."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from fsbench.errors import ConfigError, DataError
from fsbench.geometry import yaw_to_quaternion
from fsbench.models.foresight.data import (
    SceneStreams,
    boxes_to_ego,
    clip_schedule,
    futures_to_ego,
    pose_matrices,
    scene_clips,
)
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.synth.config import SynthConfig

WORLD = SynthConfig(train_scenes=1, val_scenes=2, samples_per_scene=12, seed=5, detector_presets=("strong",))
CAR, PED = DETECTION_CLASSES.index("car"), DETECTION_CLASSES.index("pedestrian")


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, synth_world) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("foresight_data")
    w = synth_world(WORLD)
    data, work = w.data, w.work("val", root / "work")
    return data, work


def _box(token: str, xyz: list[float], yaw: float, vel: list[float], name: str, score: float) -> dict:
    return {"sample_token": token, "translation": xyz, "size": [2.0, 4.0, 1.5],
            "rotation": yaw_to_quaternion(np.array([yaw]))[0].tolist(), "velocity": vel, "detection_name": name,
            "detection_score": score, "attribute_name": ""}


def _submission(path: Path, results: dict[str, list[dict]]) -> Path:
    meta = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}
    path.write_text(json.dumps({"meta": meta, "results": results}))
    return path


def _samples(work: Path) -> pa.Table:
    return pq.read_table(work / "gt" / "samples.parquet")


def test_boxes_to_ego_hand_made() -> None:
    # ego at (10, 5, 1) facing +y (yaw 90 deg): global +y is ego +x, global -x is ego +y
    pose = pose_matrices(np.array([[10.0, 5.0, 1.0]]), yaw_to_quaternion(np.array([math.pi / 2])))
    c, yaw, v = boxes_to_ego(np.array([[10.0, 8.0, 1.5], [7.0, 5.0, 1.0], [0.0, 0.0, 0.0]]),
                             yaw_to_quaternion(np.array([math.pi / 2, math.pi, 0.0])),
                             np.array([[0.0, 2.0], [1.0, 0.0], [np.nan, np.nan]]), np.repeat(pose, 3, 0))
    np.testing.assert_allclose(c[:2], [[3.0, 0.0, 0.5], [0.0, 3.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(yaw, [0.0, math.pi / 2, -math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(v[:2], [[2.0, 0.0], [0.0, -1.0]], atol=1e-12)  # global +x is ego -y
    assert np.isnan(v[2]).all()  # an unknown velocity stays unknown
    d = futures_to_ego(np.array([[[10.0, 9.0], [9.0, 8.0]]]), np.array([[10.0, 8.0, 1.5]]), pose)
    np.testing.assert_allclose(d, [[[1.0, 0.0], [0.0, 1.0]]], atol=1e-12)


def test_streams_ego_frame_of_a_rotated_pose(world: tuple[Path, Path], tmp_path: Path) -> None:
    _data, work = world
    mine = tmp_path / "work"
    shutil.copytree(work / "gt", mine / "gt")
    t = _samples(mine)
    row = 3
    cols = {"ego_translation_x": 10.0, "ego_translation_y": 5.0, "ego_translation_z": 1.0,  # yaw 90 deg
            "ego_rotation_w": math.cos(math.pi / 4), "ego_rotation_x": 0.0, "ego_rotation_y": 0.0,
            "ego_rotation_z": math.sin(math.pi / 4)}
    for name, value in cols.items():
        vals = t.column(name).to_numpy().copy()
        vals[row] = value
        t = t.set_column(t.schema.get_field_index(name), name, pa.array(vals))
    pq.write_table(t, mine / "gt" / "samples.parquet")
    token = t.column("sample_token")[row].as_py()
    det = _submission(tmp_path / "det.json", {token: [_box(token, [10.0, 8.0, 1.5], math.pi / 2, [0.0, 2.0], "car",
                                                            0.8)]})
    s = SceneStreams(mine, det, max_boxes=4)
    i = s.sample_tokens.index(token)
    expected = [3.0, 0.0, 0.5, math.log(2.0), math.log(4.0), math.log(1.5), 0.0, 1.0, 2.0, 0.0]
    np.testing.assert_allclose(s.det_boxes[i, 0], expected, atol=1e-12)
    assert s.det_valid[i].tolist() == [True, False, False, False]
    np.testing.assert_allclose(s.ego_pose[i, :3, 3], [10.0, 5.0, 1.0])
    # the GT of that sample mapped back to global with the pose gives boxes.parquet's centres and futures
    gt = pq.read_table(mine / "gt" / "boxes.parquet").to_pandas()
    gt = gt[(gt.sample_token == token) & gt.detection_class.notna() & (gt.num_lidar_pts + gt.num_radar_pts > 0)]
    n = int((s.gt_class[i] >= 0).sum())
    assert n == len(gt) > 0
    pose = s.ego_pose[i]
    back = s.gt_boxes[i, :n, :3] @ pose[:3, :3].T + pose[:3, 3]
    np.testing.assert_allclose(back, gt[["translation_x", "translation_y", "translation_z"]].to_numpy(), atol=1e-9)
    fut = np.stack(gt.future_xy.to_numpy()).reshape(n, -1, 2)
    valid = np.stack(gt.future_valid.to_numpy())
    assert s.gt_future_valid[i, :n].tolist() == valid.tolist() and valid.any()
    fut_back = s.gt_future[i, :n] @ pose[:2, :2].T + gt[["translation_x", "translation_y"]].to_numpy()[:, None]
    np.testing.assert_allclose(fut_back[valid], fut[valid], atol=1e-9)
    assert (s.gt_future[i, :n][~valid] == 0).all()
    assert [DETECTION_CLASSES[c] for c in s.gt_class[i, :n]] == gt.detection_class.tolist()


def test_top_p_padding_and_scores(world: tuple[Path, Path], tmp_path: Path) -> None:
    _, work = world
    tokens = _samples(work).column("sample_token").to_pylist()
    a, b = tokens[0], tokens[1]
    det = _submission(tmp_path / "det.json", {
        a: [_box(a, [700.0, 600.0, 1.0], 0.0, [0.0, 0.0], "car", 0.2),
            _box(a, [701.0, 600.0, 1.0], 0.0, [np.nan, np.nan], "pedestrian", 0.9),
            _box(a, [702.0, 600.0, 1.0], 0.0, [0.0, 0.0], "car", 0.5)],
        b: [_box(b, [703.0, 600.0, 1.0], 0.0, [0.0, 0.0], "car", 0.7)]})
    s = SceneStreams(work, det, max_boxes=2, targets=False)
    ia, ib = s.sample_tokens.index(a), s.sample_tokens.index(b)
    assert s.det_boxes.shape == (len(s), 2, 10) and s.det_scores.shape == (len(s), 2, len(DETECTION_CLASSES))
    assert s.det_valid[ia].tolist() == [True, True] and s.det_valid[ib].tolist() == [True, False]
    assert s.det_scores[ia, 0, PED] == 0.9 and s.det_scores[ia, 1, CAR] == 0.5  # 0.2 dropped, by score
    assert s.det_scores[ia].sum() == pytest.approx(1.4) and s.det_scores[ib].sum() == pytest.approx(0.7)
    assert (s.det_boxes[ia, 0, 8:] == 0).all()  # NaN velocity -> 0
    assert (s.det_boxes[ib, 1] == 0).all() and not s.det_valid[2:].any()  # padding; samples without entry
    batch = s.frames(np.array([ia, -1, ib]))
    batch.perception.check(len(DETECTION_CLASSES))
    assert batch.active.tolist() == [True, False, True] and batch.sample.tolist() == [ia, -1, ib]
    assert batch.perception.valid.tolist() == [[True, True], [False, False], [True, False]]
    assert batch.gt_boxes is None and batch.perception.boxes.dtype == torch.float32
    assert batch.ego_pose.dtype == torch.float64 and torch.equal(batch.ego_pose[1], torch.eye(4, dtype=torch.float64))


def test_clips_cover_every_sample_once(world: tuple[Path, Path]) -> None:
    data, work = world
    s = SceneStreams(work, data / "detections" / "strong_val.json", max_boxes=16)
    assert len(s) == 24 and s.scenes == 2 and s.new_scene.sum() == 2
    clips = s.clips(2)
    assert [c.tolist() for c in clips] == [list(range(6)), list(range(6, 12)), list(range(12, 18)),
                                           list(range(18, 24))]
    starts = {int(c[0]) for c in clips}
    for epoch in range(3):
        seen = []
        for batch in s.batches(3, seq_split=2, seed=7, epoch=epoch):
            rows = batch.sample[batch.active].tolist()
            seen += rows
            assert batch.new_scene.tolist() == [bool(r in starts) for r in batch.sample.tolist()]
            assert not (batch.new_scene & ~batch.active).any()
            assert batch.gt_valid.shape == batch.gt_class.shape and batch.gt_future.shape[-2:] == (12, 2)
            assert torch.equal(batch.gt_valid, batch.gt_class >= 0)
        assert sorted(seen) == list(range(len(s)))  # every sample exactly once
        sched = s.schedule(3, 2, seed=7, epoch=epoch)
        assert sched.sample.shape == (12, 3)  # 4 clips of 6 on 3 slots: one slot walks two clips
        for slot in sched.sample.T:  # a slot walks each clip in time order
            live = slot[slot >= 0]
            follow = np.diff(live) == 1
            assert (follow | np.isin(live[1:], list(starts))).all()
    odd = scene_clips(np.array([0, 0, 0, 0, 0, 1]), 2)
    assert [c.tolist() for c in odd] == [[0, 1, 2], [3, 4], [5]]
    with pytest.raises(ConfigError, match="seq_split 0"):
        s.clips(0)


def test_same_seed_same_batches(world: tuple[Path, Path]) -> None:
    data, work = world
    s = SceneStreams(work, data / "detections" / "strong_val.json", max_boxes=16)
    one = list(s.batches(2, seq_split=3, seed=11))
    two = list(s.batches(2, seq_split=3, seed=11))
    assert len(one) == len(two) > 0
    for x, y in zip(one, two):
        assert torch.equal(x.sample, y.sample) and torch.equal(x.new_scene, y.new_scene)
        assert torch.equal(x.perception.boxes, y.perception.boxes) and torch.equal(x.gt_future, y.gt_future)
    clips = s.clips(3)
    orders = {tuple(clip_schedule(clips, 1, seed, 0).sample[:, 0].tolist()) for seed in range(5)}
    assert len(orders) > 1  # the seed changes the order
    assert (clip_schedule(clips, 1, 11, 0).sample != clip_schedule(clips, 1, 11, 1).sample).any()  # and the epoch


def test_detections_of_another_split(world: tuple[Path, Path]) -> None:
    data, work = world
    det = data / "detections" / "strong_train.json"
    with pytest.raises(DataError, match=r"strong_train\.json: \d+ sample tokens of the detections are not samples "
                                        r"of the ground truth's split \(val"):
        SceneStreams(work, det)
    with pytest.raises(ConfigError, match="max_boxes 0"):
        SceneStreams(work, data / "detections" / "strong_val.json", max_boxes=0)


def test_targets_are_the_boxes_with_points(world: tuple[Path, Path], tmp_path: Path) -> None:
    """GT of a detection class with num_lidar_pts + num_radar_pts > 0 (mmdet3d valid_flag), per sample."""
    _, work = world
    tokens = _samples(work).column("sample_token").to_pylist()
    s = SceneStreams(work, _submission(tmp_path / "none.json", {}), max_boxes=2)
    boxes = pq.read_table(work / "gt" / "boxes.parquet").to_pandas()
    points = boxes.num_lidar_pts + boxes.num_radar_pts
    assert (points == 0).any() and (points > 0).any()           # the world has both kinds
    want = boxes[boxes.detection_class.notna() & (points > 0)].groupby("sample_token").size()
    got = (s.gt_class >= 0).sum(1)
    assert [int(got[s.sample_tokens.index(t)]) for t in tokens] == [int(want.get(t, 0)) for t in tokens]
