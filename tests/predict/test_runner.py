"""``fsbench predict`` on a tiny synthetic world: runs readable and scorable, streaming order,
plug-ins (a torch module), and every bad input with its message and no run directory left."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from fsbench.anchors.build import run_anchors
from fsbench.anchors.config import AnchorConfig
from fsbench.errors import ConfigError, DataError
from fsbench.eval.score import ScoreOptions, score_run
from fsbench.predict import run_predict
from fsbench.runs import import_run, read_run
from fsbench.synth.config import SynthConfig
from tests.predict import plugin_model

WORLD = SynthConfig(scenes=2, seed=3, samples_per_scene=16, detector_presets=("strong",))
PLUGIN = "tests.predict.plugin_model:factory"


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, synth_world) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("predict")
    w = synth_world(WORLD)
    data, work = w.data, w.work("val", root / "work")
    run_anchors(work, AnchorConfig(modes=6))
    return work, data / "detections" / "strong_val.json"


@pytest.fixture
def fresh(world: tuple[Path, Path], tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the work folder (gt and anchors) that a test may spoil."""
    work, det = world
    dst = tmp_path / "work"
    shutil.copytree(work / "gt", dst / "gt")
    shutil.copytree(work / "anchors", dst / "anchors")
    return dst, det


def _no_run_left(work: Path, name: str) -> None:
    runs = work / "runs"
    assert not (runs / name).exists()
    assert not list(runs.glob(f".{name}*")) if runs.is_dir() else True


def test_cv_run_is_readable_scorable_and_keeps_the_detections(world: tuple[Path, Path]) -> None:
    work, det = world
    res = run_predict(work, det, "cv", "cv-run", progress=False)
    pred, meta = read_run(work, "cv-run")
    samples = pq.read_table(work / "gt" / "samples.parquet").column("sample_token").to_pylist()
    assert meta["kind"] == "predict" and meta["forecast_frame"] == "global"
    assert meta["forecast"] == {"modes": 1, "steps": 12, "step_s": 0.5}
    assert meta["model"] == {"name": "cv", "kind": "builtin", "config": {"steps": 12, "step_s": 0.5}, "modes": 1,
                             "steps": 12}
    assert meta["sample_tokens"] == samples
    assert meta["submission_meta"]["fsbench_detector_preset"] == "strong"
    assert len(meta["source"]["sha256"]) == 64 and meta["source"]["path"] == str(det)
    assert res.samples == len(samples) == WORLD.scenes * WORLD.samples_per_scene
    # the boxes are the detections', in the same order; the forecasts are constant velocity
    imported = import_run(work, "det", det)
    assert len(pred) == len(imported) == res.boxes
    for f in ("translation", "size", "rotation", "score", "detection_class", "attribute"):
        np.testing.assert_array_equal(getattr(pred, f), getattr(imported, f))
    assert [pred.sample_tokens[i] for i in pred.sample] == [imported.sample_tokens[i] for i in imported.sample]
    v = np.nan_to_num(imported.velocity)
    expect = imported.translation[:, None, :2] + v[:, None, :] * (0.5 * np.arange(1, 13))[None, :, None]
    np.testing.assert_allclose(pred.trajs[:, 0], expect, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(pred.trajs_prob, 1.0)
    # scored: the detection part equals the detections' own, the forecast part exists
    s = score_run(work, "cv-run", pred, meta, ScoreOptions())
    d = score_run(work, "det", *read_run(work, "det"), ScoreOptions())
    assert s.detection.mean_ap == d.detection.mean_ap and s.detection.nd_score == d.detection.nd_score
    assert s.forecast is not None and np.isfinite(s.forecast.summary["min_ade/all"])


def test_anchors_run_and_parquet_detections(world: tuple[Path, Path], tmp_path: Path) -> None:
    work, det = world
    run_predict(work, det, "cv", "for-parquet", progress=False)
    table = pq.read_table(work / "runs" / "for-parquet" / "predictions.parquet")
    pq.write_table(table, tmp_path / "dets.parquet")
    run_predict(work, tmp_path / "dets.parquet", "anchors", "anc", progress=False)
    pred, meta = read_run(work, "anc")
    assert pred.trajs.shape[1:] == (6, 12, 2) and meta["forecast"]["modes"] == 6
    assert meta["anchors"]["sha256"] == meta["inputs"]["anchors"]["sha256"]
    assert meta["submission_meta"] == {}
    np.testing.assert_allclose(pred.trajs_prob[pred.detection_class == 0].sum(axis=1), 1.0)


def test_streaming_order_lanes_and_torch_plugin(world: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    work, det = world
    made: list[plugin_model.TorchForecaster] = []
    seen_lanes: list[object] = []
    near: list[tuple[np.ndarray, np.ndarray]] = []

    def recording(config: dict) -> plugin_model.TorchForecaster:
        model = plugin_model.TorchForecaster(config)
        original = model.step

        def step(frame):  # type: ignore[no-untyped-def]
            seen_lanes.append(frame.lanes)
            near.append(frame.nearby_lanes(30.0))
            return original(frame)

        model.step = step  # type: ignore[method-assign]
        made.append(model)
        return model

    monkeypatch.setattr(plugin_model, "recording", recording, raising=False)
    run_predict(work, det, "tests.predict.plugin_model:recording", "torch-run", {"tensor": True}, progress=False)
    calls = made[0].calls
    samples = pq.read_table(work / "gt" / "samples.parquet").to_pandas()
    resets = [c for c in calls if c[0] == "reset"]
    assert [c[1] for c in resets] == list(dict.fromkeys(samples["scene_token"]))
    for scene, group in samples.groupby("scene_token", sort=False):
        at = calls.index(("reset", scene, -1))
        steps = calls[at + 1:at + 1 + len(group)]
        assert [c[2] for c in steps] == list(range(len(group)))  # every sample, in time order
        assert [c[1] for c in steps] == group.sort_values("index_in_scene")["sample_token"].tolist()
    assert all(lanes is not None and len(lanes.poses) > 0 for lanes in seen_lanes)
    # the ego drives on a lane: nodes within 30 m, nearest first, the nearest within a lane width
    assert all(len(ids) and (np.diff(d) >= 0).all() and d[0] < 3.0 and d[-1] <= 30.0 for ids, d in near)
    pred, meta = read_run(work, "torch-run")
    assert meta["model"]["kind"] == "plugin" and meta["model"]["config"]["tensor"] is True
    assert pred.trajs.shape[1:] == (2, 12, 2)
    v = np.nan_to_num(pred.velocity)
    np.testing.assert_allclose(pred.trajs[:, 1, -1], pred.translation[:, :2] + 0.5 * 6.0 * v, atol=1e-9)


def test_plugin_checkpoint_and_dropped_boxes(world: tuple[Path, Path], tmp_path: Path) -> None:
    work, det = world
    head = plugin_model.VelocityHead(2, 12)
    with torch.no_grad():
        head.linear.weight.zero_()  # a checkpoint that makes every box stationary
    torch.save(head.state_dict(), tmp_path / "head.pt")
    run_predict(work, det, PLUGIN, "ckpt", {"checkpoint": str(tmp_path / "head.pt"), "drop_half": True},
                progress=False)
    pred, _ = read_run(work, "ckpt")
    np.testing.assert_allclose(pred.trajs, np.broadcast_to(pred.translation[:, None, None, :2], pred.trajs.shape))
    counts = np.bincount(pred.sample, minlength=len(pred.sample_tokens))
    dets = json.loads(det.read_text())["results"]
    assert counts.tolist() == [len(dets.get(t, [])) // 2 for t in pred.sample_tokens]


@pytest.mark.parametrize(("config", "message"), [
    ({"fail_at": 3}, r"model tests\.predict\.plugin_model:factory: step\(\) at sample \w+ \(scene scene-\d+, index 3\) "
                     r"raised RuntimeError: the tracker lost its state"),
    ({"bad_shape": True}, r"model tests\.predict\.plugin_model:factory: sample \w+ \(scene scene-\d+, index 0\) field "
                          r"'trajs' has shape \(\d+, 1, 12, 2\), expected \(\d+, 2, 12, 2\) \(boxes, modes, steps, xy\)"),
    ({"nan": True}, r"sample \w+ \(scene scene-\d+, index 0\) field 'trajs' holds nan at \(0, 0, 3, 1\); values must "
                    r"be finite"),
])
def test_bad_plugin_outputs(fresh: tuple[Path, Path], config: dict, message: str) -> None:
    work, det = fresh
    with pytest.raises(DataError, match=message):
        run_predict(work, det, PLUGIN, "bad", config, progress=False)
    _no_run_left(work, "bad")


def test_bad_models(fresh: tuple[Path, Path]) -> None:
    work, det = fresh
    cases = [
        ("kalman", ConfigError, r"unknown model 'kalman'; known: anchors, cv, foresight, stationary, tf, or a plug-in pkg\.module:factory"),
        ("no_such_pkg.mod:factory", ConfigError, r"model no_such_pkg\.mod:factory: cannot import module 'no_such_pkg\.mod'"),
        ("tests.predict.plugin_model:nothing", ConfigError, r"has no callable 'nothing'"),
        ("tests.predict.plugin_model:broken_factory", DataError,
         r"model tests\.predict\.plugin_model:broken_factory: the factory raised ValueError: no weights given"),
        ("tests.predict.plugin_model:not_a_model", DataError,
         r"object is not a Forecaster \(needs attributes modes and steps and methods reset\(scene_token\) and step"),
    ]
    for model, exc, message in cases:
        with pytest.raises(exc, match=message):
            run_predict(work, det, model, "bad", progress=False)
        _no_run_left(work, "bad")
    shutil.rmtree(work / "anchors")
    with pytest.raises(DataError, match=r"anchors\.parquet does not exist: the anchors model needs k-means anchors; "
                                        r"run `fsbench anchors --work .*` first"):
        run_predict(work, det, "anchors", "bad", progress=False)
    _no_run_left(work, "bad")


def test_bad_detections(fresh: tuple[Path, Path], tmp_path: Path) -> None:
    work, det = fresh
    sub = json.loads(det.read_text())
    token = next(iter(sub["results"]))
    sub["results"]["not-a-sample"] = []
    bad = tmp_path / "extra.json"
    bad.write_text(json.dumps(sub))
    with pytest.raises(DataError, match=r"extra\.json: 1 sample tokens of the detections are not samples of the ground "
                                        r"truth's split \(val, .*; first: not-a-sample\)"):
        run_predict(work, bad, "cv", "bad", progress=False)
    _no_run_left(work, "bad")
    del sub["results"]["not-a-sample"]
    sub["results"][token][0]["size"] = [1.0, -2.0, 1.0]
    bad.write_text(json.dumps(sub))
    with pytest.raises(DataError, match=rf'\$\.results\["{token}"\]\[0\]\.size must be > 0'):
        run_predict(work, bad, "cv", "bad", progress=False)
    with pytest.raises(DataError, match=r"missing\.json does not exist"):
        run_predict(work, tmp_path / "missing.json", "cv", "bad", progress=False)
    with pytest.raises(ConfigError, match="run name"):
        run_predict(work, det, "cv", "../escape", progress=False)
    _no_run_left(work, "bad")
    shutil.rmtree((work / "gt").resolve())
    with pytest.raises(DataError, match=r"gt does not exist or is incomplete: run `fsbench build-gt --work"):
        run_predict(work, det, "cv", "bad", progress=False)
    _no_run_left(work, "bad")


def test_bad_boxes_from_a_model(fresh: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    work, det = fresh
    from fsbench.predict import Output

    class Shrinker:
        modes, steps = 1, 12

        def reset(self, scene_token: str) -> None:
            pass

        def step(self, frame):  # type: ignore[no-untyped-def]
            b = frame.boxes
            size = b.size.copy()
            size[:, 0] = 0.0
            refined = type(b)(**{**{f: getattr(b, f) for f in b.__dataclass_fields__}, "size": size})
            return Output(np.zeros((len(b), 1, 12, 2)), np.ones((len(b), 1)), refined)

    monkeypatch.setattr(plugin_model, "shrinker", lambda config: Shrinker(), raising=False)
    with pytest.raises(DataError, match=r"model tests\.predict\.plugin_model:shrinker: sample \w+ .* field 'boxes\.size' "
                                        r"holds 0\.0; sizes must be > 0"):
        run_predict(work, det, "tests.predict.plugin_model:shrinker", "bad", progress=False)
    _no_run_left(work, "bad")


def test_no_lane_map_without_lane_files(fresh: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    work, det = fresh
    meta = json.loads((work / "gt" / "meta.json").read_text())
    assert meta["map"]["scene_location"]
    meta["map"] = None  # as build-gt writes it for a dataroot without maps/expansion
    (work / "gt" / "meta.json").write_text(json.dumps(meta))
    seen: list[object] = []
    model = plugin_model.TorchForecaster({})
    original = model.step
    model.step = lambda frame: (seen.append(frame.lanes), original(frame))[1]  # type: ignore[method-assign]
    monkeypatch.setattr(plugin_model, "same_model", lambda config: model, raising=False)
    run_predict(work, det, "tests.predict.plugin_model:same_model", "no-lanes", progress=False)
    assert seen and all(lanes is None for lanes in seen)
    assert read_run(work, "no-lanes")[1]["sample_tokens"] == meta_tokens(work)


def meta_tokens(work: Path) -> list[str]:
    return pq.read_table(work / "gt" / "samples.parquet").column("sample_token").to_pylist()
