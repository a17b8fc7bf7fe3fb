"""The built-in forecasters on hand-made boxes, against hand-worked numbers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from fsbench.errors import ConfigError, DataError
from fsbench.gt.build import fixed_list
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.predict import Boxes, Frame, parse_config
from fsbench.predict.models import AnchorForecaster, ConstantVelocity, Stationary, load_model
from fsbench.predict.protocol import ModelContext

CAR, PED, BARRIER = (DETECTION_CLASSES.index(c) for c in ("car", "pedestrian", "barrier"))
H = math.sqrt(0.5)


def boxes(xy: list[tuple[float, float]], yaw_quat: list[list[float]], vel: list[tuple[float, float]],
          cls: list[int]) -> Boxes:
    n = len(xy)
    return Boxes(translation=np.array([[x, y, 1.0] for x, y in xy]), size=np.ones((n, 3)),
                 rotation=np.array(yaw_quat, dtype=float), velocity=np.array(vel, dtype=float),
                 score=np.full(n, 0.5), detection_class=np.array(cls, np.int64), attribute=np.full(n, -1, np.int64),
                 num_pts=np.full(n, -1, np.int64))


def frame(b: Boxes) -> Frame:
    return Frame(scene_token="s", scene_name="scene-0001", sample_token="t", index_in_scene=0, timestamp=0,
                 scene_time_s=0.0, ego_translation=np.zeros(3), ego_rotation=np.array([1.0, 0, 0, 0]),
                 sensor_translation=np.zeros(3), sensor_rotation=np.array([1.0, 0, 0, 0]), boxes=b, lanes=None)


YAW90 = [H, 0.0, 0.0, H]  # +90 degrees about z
YAW0 = [1.0, 0.0, 0.0, 0.0]


def test_constant_velocity_by_hand() -> None:
    b = boxes([(10.0, 20.0), (0.0, 0.0)], [YAW90, YAW0], [(1.0, 2.0), (math.nan, math.nan)], [CAR, PED])
    out = ConstantVelocity(steps=3).step(frame(b))
    assert np.asarray(out.trajs).shape == (2, 1, 3, 2)
    np.testing.assert_allclose(out.trajs[0, 0], [[10.5, 21.0], [11.0, 22.0], [11.5, 23.0]])
    np.testing.assert_allclose(out.trajs[1, 0], [[0.0, 0.0]] * 3)  # NaN velocity -> 0
    np.testing.assert_array_equal(out.probs, [[1.0], [1.0]])


def test_stationary_by_hand() -> None:
    b = boxes([(10.0, 20.0), (-3.0, 4.0)], [YAW90, YAW0], [(1.0, 2.0), (5.0, 5.0)], [CAR, PED])
    out = Stationary(steps=2).step(frame(b))
    np.testing.assert_array_equal(out.trajs, [[[[10.0, 20.0], [10.0, 20.0]]], [[[-3.0, 4.0], [-3.0, 4.0]]]])
    np.testing.assert_array_equal(out.probs, [[1.0], [1.0]])


def _anchor_model(**kw) -> AnchorForecaster:
    # one group (vehicle: car), 2 modes of 2 steps: straight ahead 1 m a step, and to the left
    anchors = np.array([[[[1.0, 0.0], [2.0, 0.0]], [[0.0, 1.0], [0.0, 2.0]]]])
    probs = np.array([[0.75, 0.25]])
    class_group = np.full(len(DETECTION_CLASSES), -1)
    class_group[CAR] = 0
    return AnchorForecaster(anchors, probs, class_group, **kw)


def test_anchors_rotated_by_yaw_and_placed_at_the_centre() -> None:
    b = boxes([(10.0, 20.0), (5.0, 5.0), (1.0, 2.0)], [YAW90, YAW0, YAW90], [(0, 0), (0, 0), (0, 0)],
              [CAR, CAR, BARRIER])
    out = _anchor_model().step(frame(b))
    # yaw +90: agent +x (ahead) is global +y, agent +y (left) is global -x
    np.testing.assert_allclose(out.trajs[0, 0], [[10.0, 21.0], [10.0, 22.0]], atol=1e-12)
    np.testing.assert_allclose(out.trajs[0, 1], [[9.0, 20.0], [8.0, 20.0]], atol=1e-12)
    # yaw 0: the anchors as they are, shifted
    np.testing.assert_allclose(out.trajs[1], [[[6.0, 5.0], [7.0, 5.0]], [[5.0, 6.0], [5.0, 7.0]]], atol=1e-12)
    np.testing.assert_allclose(out.probs[:2], [[0.75, 0.25], [0.75, 0.25]])
    # a class without a group: the stationary path in every mode, probability 1 on mode 0
    np.testing.assert_allclose(out.trajs[2], [[[1.0, 2.0]] * 2] * 2)
    np.testing.assert_array_equal(out.probs[2], [1.0, 0.0])


def test_anchors_at_yaw_150_degrees() -> None:
    yaw = math.radians(150)
    b = boxes([(0.0, 0.0)], [[math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]], [(0, 0)], [CAR])
    out = _anchor_model().step(frame(b))
    c, s = math.cos(yaw), math.sin(yaw)
    np.testing.assert_allclose(out.trajs[0, 0, 1], [2 * c, 2 * s], atol=1e-12)  # (2, 0) rotated
    np.testing.assert_allclose(out.trajs[0, 1, 1], [-2 * s, 2 * c], atol=1e-12)  # (0, 2) rotated


def test_speed_scaled_anchors() -> None:
    # anchors' mean speed: 2 m in 1 s (2 steps of 0.5 s) = 2 m/s; the box moves at |(3, 4)| = 5 m/s
    b = boxes([(10.0, 20.0), (0.0, 0.0)], [YAW90, YAW0], [(3.0, 4.0), (0.5, 0.0)], [CAR, CAR])
    out = _anchor_model(speed_scale=True).step(frame(b))
    np.testing.assert_allclose(out.trajs[0, 0], [[10.0, 22.5], [10.0, 25.0]], atol=1e-12)
    np.testing.assert_allclose(out.trajs[0, 1], [[7.5, 20.0], [5.0, 20.0]], atol=1e-12)
    # slower than min_speed_mps (1 m/s): the anchors unscaled
    np.testing.assert_allclose(out.trajs[1, 0], [[1.0, 0.0], [2.0, 0.0]], atol=1e-12)


def test_anchor_file_errors_and_unknown_models(tmp_path: Path) -> None:
    ctx = ModelContext(work=tmp_path, steps=12)
    with pytest.raises(DataError, match=r"anchors\.parquet does not exist.*run `fsbench anchors --work"):
        load_model("anchors", {}, ctx)
    with pytest.raises(ConfigError, match=r"unknown model 'kalman'; known: anchors, cv, foresight, stationary, tf, or a plug-in"):
        load_model("kalman", {}, ctx)
    with pytest.raises(ConfigError, match=r"model cv: unknown configuration keys \['speed'\]; known: steps, step_s"):
        load_model("cv", {"speed": 1}, ctx)
    with pytest.raises(ConfigError, match=r"steps must be an integer in \[1, 40\]"):
        load_model("stationary", {"steps": 0}, ctx)


def test_anchor_table_loading(tmp_path: Path) -> None:
    (tmp_path / "anchors").mkdir()
    traj = np.zeros((4, 3, 2))
    traj[1, :, 0] = [1, 2, 3]
    table = pa.table({"group": ["vehicle", "vehicle", "pedestrian", "pedestrian"], "mode": pa.array([0, 1, 0, 1], pa.int16()),
                      "count": [3, 1, 0, 0], "frequency": [0.75, 0.25, 0.0, 0.0], "fallback": [False, False, True, True],
                      "trajectory": fixed_list(traj.reshape(4, -1), pa.float64())})
    import pyarrow.parquet as pq

    pq.write_table(table, tmp_path / "anchors" / "anchors.parquet")
    loaded = load_model("anchors", {}, ModelContext(work=tmp_path, steps=12))
    assert (loaded.model.modes, loaded.model.steps) == (2, 3)
    assert loaded.config["groups"] == {"vehicle": ["car", "truck", "bus", "trailer", "construction_vehicle"],
                                       "pedestrian": ["pedestrian"]}
    assert len(loaded.inputs["anchors"]["sha256"]) == 64
    b = boxes([(0.0, 0.0), (0.0, 0.0)], [YAW0, YAW0], [(0, 0), (0, 0)], [DETECTION_CLASSES.index("truck"), PED])
    out = loaded.model.step(frame(b))
    np.testing.assert_allclose(out.trajs[0, 0], [[0, 0]] * 3)
    np.testing.assert_allclose(out.trajs[0, 1], [[1, 0], [2, 0], [3, 0]])
    np.testing.assert_allclose(out.probs, [[0.75, 0.25], [0.5, 0.5]])  # a group without trajectories: uniform


def test_parse_config(tmp_path: Path) -> None:
    assert parse_config(None) == {}
    assert parse_config('{"steps": 6}') == {"steps": 6}
    (tmp_path / "c.json").write_text('{"speed_scale": true}')
    assert parse_config(str(tmp_path / "c.json")) == {"speed_scale": True}
    with pytest.raises(ConfigError, match="not valid JSON"):
        parse_config("{steps: 6}")
    with pytest.raises(ConfigError, match="must be a JSON object"):
        parse_config(str(tmp_path / "l.json")) if (tmp_path / "l.json").write_text("[1]") else None
    with pytest.raises(ConfigError, match="neither a JSON object nor an existing .json file"):
        parse_config("nope.json")
