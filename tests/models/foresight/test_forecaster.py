"""``fsbench predict --model foresight``: the ForeSight forecaster (encoding shared with training, global
decoding, the CLI, byte-identical reruns, a checkpoint round trip and the bad-input errors)."""

from __future__ import annotations

import dataclasses
import json
import pickle
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cli.main import main
from fsbench.anchors.build import run_anchors
from fsbench.anchors.config import AnchorConfig
from fsbench.errors import ConfigError, DataError
from fsbench.geometry import quaternion_to_yaw
from fsbench.models.foresight.config import MapConfig
from fsbench.models.foresight.data import SceneStreams
from fsbench.models.foresight.forecaster import (
    ForeSightForecaster,
    box_attributes,
    constant_velocity_waypoints,
    decode_output,
    fast_nms,
    inherited_attributes,
    keep_rows,
)
from fsbench.models.foresight.map_encoder import MapInput
from fsbench.models.foresight.train import (
    TrainConfig,
    batch_inputs,
    load_checkpoint,
    train,
)
from fsbench.nuscenes.categories import ATTRIBUTES, DETECTION_CLASSES
from fsbench.predict import models as predict_models
from fsbench.predict.models import load_model
from fsbench.predict.protocol import ModelContext
from fsbench.predict.runner import run_predict
from fsbench.runs import read_predictions
from fsbench.synth.config import SynthConfig
from tests.models.foresight.test_train import tiny_config

WORLD = SynthConfig(train_scenes=1, val_scenes=2, samples_per_scene=6, seed=7, detector_presets=("strong",))
M_KM, P = 2, 8
QUERIES = 6 + 4  # N + K of tiny_config


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, synth_world) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("foresight_forecaster")
    w = synth_world(WORLD)
    data, work = w.data, w.work("val", root / "work")
    run_anchors(work, AnchorConfig(modes=M_KM, seed=0, full_future_only=False), progress=False)
    dets, anchors = data / "detections" / "strong_val.json", work / "anchors" / "anchors.parquet"
    model_dir = work / "models" / "tiny"
    train(work, dets, anchors, tiny_config(), TrainConfig(epochs=1, batch=2, seq_split=1, lr=2e-3, warmup_steps=1,
                                                          seed=3, max_boxes=P), model_dir, progress=False)
    return {"root": root, "work": work, "dets": dets, "train_dets": data / "detections" / "strong_train.json",
            "anchors": anchors, "model": model_dir}


def _ctx(world: dict[str, Path]) -> ModelContext:
    return ModelContext(work=world["work"], steps=12)


class _Recorder:
    """Wraps a ForeSightForecaster and keeps, per sample token, its model inputs and its output."""

    def __init__(self, inner: ForeSightForecaster) -> None:
        self.inner, self.modes, self.steps = inner, inner.modes, inner.steps
        self.seen: dict[str, Any] = {}

    def reset(self, scene_token: str) -> None:
        self.inner.reset(scene_token)

    def step(self, frame: Any) -> Any:
        first = self.inner._first
        inputs = self.inner.inputs(frame)
        out = self.inner.step(frame)
        self.seen[frame.sample_token] = (inputs, first, out)
        return out


def _recorded(world: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> _Recorder:
    loaded = load_model("foresight", {"checkpoint": str(world["model"])}, _ctx(world))
    rec = _Recorder(loaded.model)  # type: ignore[arg-type]
    monkeypatch.setitem(predict_models.BUILTINS, "recorder", lambda config, ctx: (rec, {}, {}))
    run_predict(world["work"], world["dets"], "recorder", "recorded", progress=False)
    return rec


# ---------------------------------------------------------------------------- pure functions
def test_fast_nms_by_hand() -> None:
    # 0 and 1: same class 0.5 m apart (1 drops); 2: 0.5 m from 0 but another class (kept); 3: ties 4 on
    # score 0.5 m away, the lower index wins; 5 is within 1 m of 1 only, which drops too (Fast NMS: still
    # suppresses); 6 is alone.
    xy = np.array([[0, 0], [0.5, 0], [0, 0.5], [10, 0], [10.5, 0], [1.4, 0], [30, 0]], float)
    score = np.array([0.9, 0.8, 0.7, 0.5, 0.5, 0.3, 0.1])
    cls = np.array([0, 0, 1, 0, 0, 0, 0])
    assert fast_nms(xy, score, cls, 1.0).tolist() == [True, False, True, True, False, False, True]
    assert fast_nms(xy, score, cls, 0.0).all() and fast_nms(xy[:0], score[:0], cls[:0], 1.0).shape == (0,)
    assert fast_nms(xy, score, cls, 0.4).all()                      # every pair of one class >= 0.5 m apart


def test_inherited_attributes_by_hand() -> None:
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]])
    cls = np.array([0, 0, 5, 0])
    fallback = np.array([6, 6, 4, 6])
    up_xy = np.array([[1.0, 0.0], [0.5, 0.0], [10.0, 2.0], [20.0, 0.5], [30.0, 2.01], [0.5, 0.0]])
    up_cls = np.array([0, 0, 0, 0, 0, 5])
    up_attr = np.array([7, 5, 7, 2, 5, 3])
    # 0: the nearest car (0.5 m, attribute 5; the pedestrian at the same place is another class);
    # 1: a car exactly 2 m away (inclusive); 2: the only box near it is a car: fallback; 3: 2.01 m: fallback
    got = inherited_attributes(xy, cls, fallback, up_xy, up_cls, up_attr)
    assert got.tolist() == [5, 7, 4, 6]
    assert inherited_attributes(xy, cls, fallback, up_xy[:0], up_cls[:0], up_attr[:0]).tolist() == fallback.tolist()


def test_box_attributes_by_class_and_speed() -> None:
    names = ["car", "bus", "bus", "pedestrian", "pedestrian", "bicycle", "motorcycle", "barrier", "trailer"]
    cls = np.array([DETECTION_CLASSES.index(n) for n in names])
    speed = np.array([0.21, 0.2, 3.0, 0.0, 1.0, 2.0, 0.1, 5.0, 0.0])   # 0.2 m/s itself is not moving
    velocity = np.stack([speed * 0.6, speed * 0.8], 1)
    want = ["vehicle.moving", "vehicle.stopped", "vehicle.moving", "pedestrian.standing", "pedestrian.moving",
            "cycle.with_rider", "cycle.without_rider", None, "vehicle.parked"]
    got = box_attributes(cls, velocity)
    assert [ATTRIBUTES[i] if i >= 0 else None for i in got] == want


def test_decode_output_hand_values() -> None:
    """A yawed ego at (10, 20, 1): an ego box at (1, 0, 0.5) heading +y, moving 2 m/s along ego +x."""
    yaw_e = np.pi / 2
    pose = np.eye(4)
    pose[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    pose[:3, 3] = [10, 20, 1]
    code = np.array([[1, 0, 0.5, np.log(2), np.log(4), np.log(1.5), np.sin(yaw_e), np.cos(yaw_e), 2, 0]])
    logits = np.array([[-1.0, 3.0] + [-5.0] * 8])
    wp = np.array([[[[2.0, 0.0], [3.0, 1.0]]]])  # (1, 1, 2, 2) absolute ego xy
    boxes, trajs, probs = decode_output(code, logits, wp, np.array([[0.0]]), pose)
    np.testing.assert_allclose(boxes.translation, [[10, 21, 1.5]], atol=1e-12)
    np.testing.assert_allclose(boxes.size, [[2, 4, 1.5]])
    np.testing.assert_allclose(quaternion_to_yaw(boxes.rotation), [np.pi], atol=1e-12)  # +y in ego -> -x global
    np.testing.assert_allclose(boxes.velocity, [[0, 2]], atol=1e-12)
    np.testing.assert_allclose(trajs, [[[[10, 22], [9, 23]]]], atol=1e-12)
    assert boxes.detection_class.tolist() == [1] and boxes.attribute.tolist() == [5]  # truck at 2 m/s: vehicle.moving
    np.testing.assert_allclose(boxes.score, [1 / (1 + np.exp(-3))])
    np.testing.assert_allclose(probs, [[1.0]])


def test_keep_rows() -> None:
    s = np.array([0.2, 0.05, 0.9, 0.2, 0.5])
    assert keep_rows(s, 0.0).tolist() == [0, 1, 2, 3, 4]
    assert keep_rows(s, 0.2).tolist() == [0, 2, 3, 4]
    assert keep_rows(s, 0.0, limit=3).tolist() == [0, 2, 4]  # top 3, ties stable (0 before 3), query order


# ---------------------------------------------------------------------------- against training
def test_perception_frame_equals_scene_streams(world: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    rec = _recorded(world, monkeypatch)
    streams = SceneStreams(world["work"], world["dets"], max_boxes=P, targets=False)
    assert set(rec.seen) == set(streams.sample_tokens)
    assert streams.det_valid.sum(1).max() == P  # the top-P cut is exercised
    for row, token in enumerate(streams.sample_tokens):
        (frame, pose, stamp, new), first, _ = rec.seen[token]
        b = streams.frames(np.array([row]))
        assert torch.equal(frame.boxes, b.perception.boxes) and frame.boxes.dtype == b.perception.boxes.dtype
        assert torch.equal(frame.scores, b.perception.scores)
        assert torch.equal(frame.valid, b.perception.valid)
        assert torch.equal(pose, b.ego_pose) and torch.equal(stamp, b.stamp_s)
        assert torch.equal(new, b.new_scene) and first == bool(streams.new_scene[row])


def test_round_trip_equals_direct_forward(world: dict[str, Path]) -> None:
    """The written run's boxes and trajs of every scene equal a direct ForeSight forward over
    SceneStreams' frames of that scene (checkpoint loaded by train.load_checkpoint), decoded by hand."""
    runner = CliRunner()
    res = runner.invoke(main, ["predict", "--work", str(world["work"]), "--detections", str(world["dets"]),
                               "--model", "foresight", "--name", "rt", "--checkpoint", str(world["model"]),
                               "--no-progress"])
    assert res.exit_code == 0, res.output
    pred, _ = read_predictions(world["work"] / "runs" / "rt" / "predictions.parquet", 500)
    model, _ = load_checkpoint(world["model"] / "checkpoint", world["anchors"])
    model.eval()
    streams = SceneStreams(world["work"], world["dets"], max_boxes=P, targets=False)
    checked = 0
    for scene in range(streams.scenes):
        model.reset_memory()
        for batch in streams.scene_batches(scene):
            frame, pose, stamp, new, _ = batch_inputs(batch)
            with torch.no_grad():
                out = model(frame, pose, stamp, new)
            token = streams.sample_tokens[int(batch.sample[0])]
            rows = np.flatnonzero(np.asarray(pred.sample_tokens)[pred.sample] == token)
            r, t = pose[0, :3, :3].numpy(), pose[0, :3, 3].numpy()
            code = out.final_boxes[0].double().numpy()
            centre = code[:, :3] @ r.T + t
            yaw = np.arctan2(code[:, 6], code[:, 7]) + np.arctan2(r[1, 0], r[0, 0])  # synth egos are level
            wp = out.final_waypoints[0].double().numpy()
            trajs = np.einsum("ij,amtj->amti", r[:2, :2], wp - code[:, None, None, :2]) + centre[:, None, None, :2]
            probs = torch.softmax(out.final_mode_logits[0].double(), -1).numpy()
            score = out.final_logits[0].double().sigmoid().amax(-1).numpy()
            assert len(rows) == QUERIES
            np.testing.assert_allclose(pred.translation[rows], centre, atol=1e-9)
            np.testing.assert_allclose(pred.size[rows], np.exp(code[:, 3:6]), rtol=1e-9)
            d = (quaternion_to_yaw(pred.rotation[rows]) - yaw + np.pi) % (2 * np.pi) - np.pi
            np.testing.assert_allclose(d, 0, atol=1e-9)
            np.testing.assert_allclose(pred.trajs[rows], trajs, atol=1e-9)
            np.testing.assert_allclose(pred.trajs_prob[rows], probs, atol=1e-9)
            np.testing.assert_allclose(pred.score[rows], score, atol=1e-9)
            assert pred.detection_class[rows].tolist() == out.final_logits[0].argmax(-1).tolist()
            checked += 1
    assert checked == len(streams)
    np.testing.assert_allclose(streams.ego_pose[:, 2, :3], [[0, 0, 1]] * len(streams), atol=1e-12)  # level egos


def test_cli_run_is_the_models_and_reproducible(world: dict[str, Path]) -> None:
    runner = CliRunner()
    base = ["predict", "--work", str(world["work"]), "--detections", str(world["dets"]), "--model", "foresight",
            "--no-progress"]
    a = runner.invoke(main, [*base, "--name", "fs_a", "--checkpoint", str(world["model"])])
    b = runner.invoke(main, [*base, "--name", "fs_b", "--config", json.dumps({"checkpoint": str(world["model"])})])
    assert a.exit_code == 0 and b.exit_code == 0, a.output + b.output
    assert "3 modes x 12 steps" in a.output
    runs = world["work"] / "runs"
    assert (runs / "fs_a" / "predictions.parquet").read_bytes() == (runs / "fs_b" / "predictions.parquet").read_bytes()
    pred, _ = read_predictions(runs / "fs_a" / "predictions.parquet", 500)
    det, _ = read_predictions(world["dets"], 500)
    per_sample = np.bincount(pred.sample, minlength=len(pred.sample_tokens))
    assert per_sample.tolist() == [QUERIES] * len(pred.sample_tokens)
    assert len(det) != len(pred)  # not the detector's boxes
    assert pred.trajs.shape[1:] == (M_KM + 1, 12, 2)
    np.testing.assert_allclose(pred.trajs_prob.sum(1), 1.0, atol=1e-12)
    meta = json.loads((runs / "fs_a" / "meta.json").read_text())
    assert meta["model"]["name"] == "foresight" and meta["model"]["config"]["max_boxes"] == P
    assert meta["model"]["config"]["threads"] == 1 and torch.get_num_threads() == 1
    assert set(meta["inputs"]) == {"checkpoint", "checkpoint_config", "anchors"}
    assert len(meta["inputs"]["checkpoint"]["sha256"]) == 64


def test_score_threshold_drops_queries(world: dict[str, Path]) -> None:
    loaded = load_model("foresight", {"checkpoint": str(world["model"]), "score_threshold": 1.0}, _ctx(world))
    run_predict(world["work"], world["dets"], "foresight", "none", {"checkpoint": str(world["model"]),
                                                                    "score_threshold": 1.0}, progress=False)
    pred, _ = read_predictions(world["work"] / "runs" / "none" / "predictions.parquet", 500)
    assert loaded.config["score_threshold"] == 1.0 and len(pred) == 0


# ---------------------------------------------------------------------------- bad input
def _copy_checkpoint(world: dict[str, Path], name: str) -> Path:
    dst = world["root"] / name
    shutil.copytree(world["model"], dst)
    return dst


def test_checkpoint_errors(world: dict[str, Path], tmp_path: Path) -> None:
    ctx = _ctx(world)
    with pytest.raises(ConfigError, match="config key checkpoint is required"):
        load_model("foresight", {}, ctx)
    with pytest.raises(ConfigError, match="unknown configuration keys"):
        load_model("foresight", {"checkpoint": str(world["model"]), "epochs": 1}, ctx)
    with pytest.raises(DataError, match="does not exist"):
        load_model("foresight", {"checkpoint": str(tmp_path / "nope")}, ctx)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="model.safetensors does not exist"):
        load_model("foresight", {"checkpoint": str(tmp_path / "empty")}, ctx)
    bad = _copy_checkpoint(world, "badconfig")
    cfg = bad / "checkpoint" / "config.json"
    cfg.write_text(json.dumps(json.loads(cfg.read_text()) | {"extra": 1}))
    with pytest.raises(ConfigError, match=r"config\.json: unknown key 'extra'"):
        load_model("foresight", {"checkpoint": str(bad)}, ctx)


class _Bomb:
    """Unpickling it would write the marker file: proof that nothing is unpickled."""

    marker = ""

    def __reduce__(self) -> tuple[Any, ...]:
        return (Path(self.marker).write_text, ("unpickled",))


def test_pickles_are_never_loaded(world: dict[str, Path], tmp_path: Path) -> None:
    ctx = _ctx(world)
    bomb = _Bomb()
    bomb.marker = str(tmp_path / "marker")
    pt = tmp_path / "model.pt"
    pt.write_bytes(pickle.dumps(bomb))
    with pytest.raises(ConfigError, match=r"model\.pt is a file.*never loaded"):
        load_model("foresight", {"checkpoint": str(pt)}, ctx)
    disguised = _copy_checkpoint(world, "disguised")
    (disguised / "checkpoint" / "model.safetensors").write_bytes(pickle.dumps(bomb))
    with pytest.raises(DataError, match="is not a safetensors file"):
        load_model("foresight", {"checkpoint": str(disguised)}, ctx)
    assert not (tmp_path / "marker").exists()


def test_anchor_errors(world: dict[str, Path], tmp_path: Path) -> None:
    ctx = _ctx(world)
    with pytest.raises(DataError, match=r"anchors file .*missing\.parquet does not exist"):
        load_model("foresight", {"checkpoint": str(world["model"]), "anchors": str(tmp_path / "missing.parquet")}, ctx)
    other = tmp_path / "anchors" / "anchors.parquet"
    other.parent.mkdir()
    other.write_bytes(world["anchors"].read_bytes() + b"\0")
    from fsbench.models.foresight.train import sha256

    was, now = sha256(world["anchors"])[:12], sha256(other)[:12]
    with pytest.raises(DataError, match=f"trained with anchors sha256 {was}, but {other} has {now}"):
        load_model("foresight", {"checkpoint": str(world["model"]), "anchors": str(other)}, ctx)


def test_detections_of_another_split(world: dict[str, Path]) -> None:
    with pytest.raises(DataError, match="not samples of the ground truth's split"):
        run_predict(world["work"], world["train_dets"], "foresight", "wrong", {"checkpoint": str(world["model"])},
                    progress=False)


def test_cli_checkpoint_conflict(world: dict[str, Path]) -> None:
    res = CliRunner().invoke(main, ["predict", "--work", str(world["work"]), "--detections", str(world["dets"]),
                                    "--model", "foresight", "--name", "x", "--checkpoint", str(world["model"]),
                                    "--config", '{"checkpoint": "elsewhere"}', "--no-progress"])
    assert res.exit_code != 0 and "--checkpoint" in res.output and "differ" in res.output


def test_cv_does_not_import_torch() -> None:
    code = ("import sys; from fsbench.predict.models import BUILTINS; from fsbench.predict import runner; "
            "assert 'foresight' in BUILTINS; print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[3])
    assert out.stdout.strip() == "False"


def test_threads_must_be_positive(world: dict[str, Path]) -> None:
    with pytest.raises(ConfigError, match=r"threads must be an integer in \[1, 256\] \(torch threads\), got 0"):
        load_model("foresight", {"checkpoint": str(world["model"]), "threads": 0}, _ctx(world))


def test_map_model_trains_and_predicts_on_the_lanes_training_read(world: dict[str, Path], tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """map.enabled: training reads WORK/gt/map through SceneStreams; predict --model foresight cuts the same lane
    nodes from Frame.lanes (compared sample by sample), and the checkpoint carries the map encoder."""
    cfg = dataclasses.replace(tiny_config(), map=MapConfig(enabled=True, nodes=8, poses_per_node=6, n_nearest=4,
                                                           gru_hidden=8, gat_layers=1))
    out_dir = tmp_path / "map"
    train(world["work"], world["dets"], world["anchors"], cfg, TrainConfig(epochs=1, batch=2, seq_split=1, lr=2e-3,
                                                                            warmup_steps=1, seed=3, max_boxes=P),
          out_dir, progress=False)
    model, _ = load_checkpoint(out_dir / "checkpoint", world["anchors"])
    assert model.map_encoder is not None and model.config.map.enabled
    streams = SceneStreams(world["work"], world["dets"], max_boxes=P, targets=False, map_config=cfg.map)
    loaded = load_model("foresight", {"checkpoint": str(out_dir)}, _ctx(world))
    fc = loaded.model
    seen: dict[str, MapInput] = {}
    plain = fc.lanes

    def spy(frame: Any, pose: torch.Tensor) -> MapInput | None:
        m = plain(frame, pose)
        assert m is not None
        seen[frame.sample_token] = m
        return m

    monkeypatch.setattr(fc, "lanes", spy)
    monkeypatch.setitem(predict_models.BUILTINS, "maprec", lambda config, ctx: (fc, {}, {}))
    run_predict(world["work"], world["dets"], "maprec", "maprec", progress=False)
    assert len(seen) == len(streams)
    for i in range(0, len(streams), 7):
        want = streams.frames(np.array([i])).lanes
        assert want is not None and bool(want.node_valid.any())
        got = seen[streams.sample_tokens[i]]
        for f in dataclasses.fields(MapInput):
            torch.testing.assert_close(getattr(got, f.name), getattr(want, f.name), atol=1e-5, rtol=0)
    pred, _ = read_predictions(world["work"] / "runs" / "maprec" / "predictions.parquet", 500)
    assert len(pred.sample_tokens) == len(streams) and np.isfinite(pred.trajs).all()


def test_constant_velocity_waypoints_by_hand() -> None:
    code = np.zeros((2, 10))
    code[0, :2], code[0, 8:10] = (1.0, 2.0), (2.0, -1.0)
    code[1, :2] = (-3.0, 0.5)  # at rest
    wp, logits = constant_velocity_waypoints(code, 3, 0.5)
    assert wp.shape == (2, 1, 3, 2) and logits.shape == (2, 1) and not logits.any()
    np.testing.assert_allclose(wp[0, 0], [[2.0, 1.5], [3.0, 1.0], [4.0, 0.5]])
    np.testing.assert_allclose(wp[1, 0], [[-3.0, 0.5]] * 3)
