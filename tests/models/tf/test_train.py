"""TF training on a tiny synthetic world (2 train scenes): the GT batches, the loss going down, seeding,
checkpoints (round trip, resume, other model types), and ``fsbench predict --model tf`` writing a
``track_id`` column through the CLI."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from click.testing import CliRunner

from cli.main import main
from fsbench.anchors.build import run_anchors
from fsbench.anchors.config import AnchorConfig
from fsbench.errors import ConfigError, DataError
from fsbench.models.foresight.config import ForecastDecoderConfig
from fsbench.models.foresight.train import load_anchors
from fsbench.models.tf.config import TFConfig, TFTrainConfig
from fsbench.models.tf.data import GTAgents
from fsbench.models.tf.model import TrackingForecaster
from fsbench.models.tf.train import load_checkpoint, tf_loss, train
from fsbench.predict.protocol import Output
from fsbench.predict.runner import run_predict
from fsbench.runs import read_predictions
from fsbench.runs.predictions import Predictions
from fsbench.runs.tables import predictions_from_table, predictions_table
from fsbench.synth.config import SynthConfig

WORLD = SynthConfig(train_scenes=2, val_scenes=1, samples_per_scene=8, seed=4, detector_presets=("strong",))
M_KM = 2


def tiny(epochs: int = 2, seed: int = 3, lr: float = 5e-3, batch: int = 4) -> TFConfig:
    f = ForecastDecoderConfig(width=16, heads=2, ffn=32, dropout=0.0, attn_dropout=0.0, layers=2, modes=M_KM,
                              kmeans_modes=M_KM, future_steps=12, query_layout="per_mode", temporal_anchor=False,
                              det_width=16, waypoint_pe_freqs=4, mode_pe_freqs=2)
    return TFConfig(name="tiny", width=16, gru_hidden=16, forecast=f,
                    train=TFTrainConfig(epochs=epochs, batch=batch, lr=lr, warmup_steps=1, seed=seed))


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, synth_world) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("tf_train")
    w = synth_world(WORLD)
    data, work = w.data, w.work("train", root / "work")
    run_anchors(work, AnchorConfig(modes=M_KM, seed=0, full_future_only=False), progress=False)
    anchors = work / "anchors" / "anchors.parquet"
    result = train(work, anchors, tiny(), work / "models" / "tiny", progress=False)
    return {"work": work, "anchors": anchors, "dets": data / "detections" / "strong_train.json",
            "model": work / "models" / "tiny", "seconds": result.seconds, "steps": result.steps}


def test_gt_batches_hold_movable_agents_with_a_future(world: dict[str, Path]) -> None:
    agents = GTAgents(world["work"], 4, (-51.2, -51.2, 51.2, 51.2), 12)
    assert len(agents) > 0
    assert agents.future_valid.any(1).all() and agents.valid[:, -1].all()
    assert not np.isin(agents.cls, [8, 9]).any()  # no traffic cones or barriers
    np.testing.assert_array_equal(agents.offsets[:, -1], 0.0)
    sched = agents.schedule(4, 3, 0)
    assert sorted(np.concatenate(sched).tolist()) == agents.samples_with_agents.tolist()
    assert [s.tolist() for s in sched] == [s.tolist() for s in agents.schedule(4, 3, 0)]
    batch = agents.batch(sched[0])
    n = int(np.sum(np.diff(agents.starts)[sched[0]]))
    assert int(batch.inputs.agent_valid.sum()) == n and batch.inputs.offsets.shape[:2] == batch.inputs.agent_valid.shape
    assert not batch.future_valid[~batch.inputs.agent_valid].any()


def _fixed_batch_loss(model: TrackingForecaster, config: TFConfig, work: Path) -> float:
    agents = GTAgents(work, config.history_frames, config.forecast.xy_range, 12)
    batch = agents.batch(agents.samples_with_agents)
    with torch.no_grad():
        return float(tf_loss(model.eval()(batch.inputs), batch, config)[0])


def test_training_lowers_the_loss(world: dict[str, Path], tmp_path: Path, record_property: Any) -> None:
    # batch 16 holds every sample of the split, so each step sees the same batch and the loss table is that
    # batch's loss before each update: every update must lower it (descent at a small step, a property of each
    # machine's own trajectory, not of one recorded on another CPU)
    config = tiny(epochs=12, lr=1e-2, batch=16)
    torch.manual_seed(config.train.seed)
    before = TrackingForecaster(config, load_anchors(world["anchors"], config))
    result = train(world["work"], world["anchors"], config, tmp_path / "m", progress=False)
    total = result.losses.column("total").to_numpy()
    after, was = _fixed_batch_loss(result.model, config, world["work"]), _fixed_batch_loss(before, config, world["work"])
    record_property("loss_ratio", after / was)
    record_property("smallest_decrease", float(-np.diff(total).max()))
    assert len(total) == 12 and total[0] == pytest.approx(was, rel=1e-5)
    assert (np.diff(total) < 0).all(), total
    assert after < total[-1], (after, total)


def test_the_network_overfits_one_batch(world: dict[str, Path], record_property: Any) -> None:
    # 100 Adam steps on one fixed batch of 2 samples descend smoothly (no plateau to cross), so the ratio barely
    # moves with the CPU's kernels and the margin to 0.85 holds on any machine (benchmarks/train_test_spread.py)
    config = tiny()
    torch.manual_seed(0)
    model = TrackingForecaster(config, load_anchors(world["anchors"], config))
    agents = GTAgents(world["work"], config.history_frames, config.forecast.xy_range, 12)
    batch = agents.batch(agents.samples_with_agents[:2])
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(100):
        loss = tf_loss(model(batch.inputs), batch, config)[0]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    record_property("loss_ratio", losses[-1] / losses[0])
    assert losses[-1] < 0.85 * losses[0], (losses[0], losses[-1])
    assert np.mean(losses[-20:]) < np.mean(losses[40:60]) < np.mean(losses[:20])


def test_training_writes_its_files(world: dict[str, Path]) -> None:
    config = tiny()
    _, meta = load_checkpoint(world["model"] / "checkpoint", world["anchors"])
    assert meta["format"] == "fsbench-tf-checkpoint/1" and meta["epoch"] == 2
    assert set(meta["inputs"]) == {"gt_boxes", "gt_samples", "anchors"}
    assert all(len(v["sha256"]) == 64 for v in meta["inputs"].values())
    losses = pq.read_table(world["model"] / "losses.parquet")
    assert {"step", "epoch", "lr", "total", "ce", "ade", "fde", "grad_norm"} <= set(losses.column_names)
    assert losses.column("step").to_pylist() == list(range(int(world["steps"])))
    assert (world["model"] / "losses.png").read_bytes()[:4] == b"\x89PNG"
    assert TFConfig.from_json(json.loads((world["model"] / "checkpoint" / "config.json").read_text())) == config


def test_same_seed_same_weights(world: dict[str, Path], tmp_path: Path) -> None:
    a = train(world["work"], world["anchors"], tiny(epochs=1), tmp_path / "a", progress=False).model
    b = train(world["work"], world["anchors"], tiny(epochs=1), tmp_path / "b", progress=False).model
    c = train(world["work"], world["anchors"], tiny(epochs=1, seed=4), tmp_path / "c", progress=False).model
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_resume_equals_the_uninterrupted_run(world: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "r"
    train(world["work"], world["anchors"], tiny(), out, progress=False, stop_after_epoch=1)
    with pytest.raises(ConfigError, match="exists: continue it with resume"):
        train(world["work"], world["anchors"], tiny(), out, progress=False)
    resumed = train(world["work"], world["anchors"], tiny(), out, progress=False, resume=True)
    full, _ = load_checkpoint(world["model"] / "checkpoint", world["anchors"])
    sr, sf = resumed.model.state_dict(), full.state_dict()
    assert all(torch.equal(sr[k], sf[k]) for k in sr)
    assert resumed.losses.num_rows == world["steps"]
    with pytest.raises(ConfigError, match="config differs"):
        train(world["work"], world["anchors"], tiny(lr=1e-3), out, progress=False, resume=True)


def test_checkpoint_round_trip_gives_identical_predictions(world: dict[str, Path], tmp_path: Path) -> None:
    result = train(world["work"], world["anchors"], tiny(epochs=1), tmp_path / "m", progress=False)
    loaded, _ = load_checkpoint(tmp_path / "m" / "checkpoint", world["anchors"])
    agents = GTAgents(world["work"], 4, (-51.2, -51.2, 51.2, 51.2), 12)
    for rows in (agents.samples_with_agents[:1], agents.samples_with_agents[:3]):
        batch = agents.batch(rows)
        with torch.no_grad():
            a, b = result.model.eval()(batch.inputs), loaded.eval()(batch.inputs)
        assert torch.equal(a.waypoints, b.waypoints) and torch.equal(a.logits, b.logits)


def test_predict_cli_writes_track_ids(world: dict[str, Path]) -> None:
    runner = CliRunner()
    args = ["predict", "--work", str(world["work"]), "--detections", str(world["dets"]), "--model", "tf",
            "--checkpoint", str(world["model"]), "--no-progress"]
    a = runner.invoke(main, [*args, "--name", "tf_a"])
    b = runner.invoke(main, [*args, "--name", "tf_b"])
    assert a.exit_code == 0 and b.exit_code == 0, a.output + b.output
    assert f"{M_KM} modes x 12 steps" in a.output
    runs = world["work"] / "runs"
    assert (runs / "tf_a" / "predictions.parquet").read_bytes() == (runs / "tf_b" / "predictions.parquet").read_bytes()
    table = pq.read_table(runs / "tf_a" / "predictions.parquet")
    assert str(table.schema.field("track_id").type) == "int64"
    pred, _ = read_predictions(runs / "tf_a" / "predictions.parquet", 500)
    det, _ = read_predictions(world["dets"], 500)
    assert len(pred) == len(det)  # every detection kept, its box unchanged
    np.testing.assert_array_equal(np.sort(pred.score), np.sort(det.score))
    assert pred.track_id is not None and (pred.track_id >= -1).all() and (pred.track_id >= 0).any()
    tracked = pred.track_id[pred.track_id >= 0]
    assert len(np.unique(tracked)) < len(tracked)  # tracks span samples
    np.testing.assert_allclose(pred.trajs_prob.sum(1), 1.0, atol=1e-12)
    meta = json.loads((runs / "tf_a" / "meta.json").read_text())
    assert meta["model"]["config"]["tracker"]["name"] == "centerpoint"
    # the run's tracks scored by the nuScenes tracking evaluation, as a tracker's submission would be
    s = runner.invoke(main, ["score", "--work", str(world["work"]), "--runs", "tf_a", "--profile",
                             "nuscenes-tracking", "--no-progress"])
    assert s.exit_code == 0, s.output
    summary = json.loads((world["work"] / "scores" / "nuscenes-tracking" / "tf_a" / "metrics_summary.json").read_text())
    assert summary["tp"] > 0 and 0 < summary["amota"] <= 1 and summary["gt"] > 0
    # runs of other models have no track_id column
    c = runner.invoke(main, ["predict", "--work", str(world["work"]), "--detections", str(world["dets"]), "--model",
                             "cv", "--name", "cv", "--no-progress"])
    assert c.exit_code == 0, c.output
    assert "track_id" not in pq.read_table(runs / "cv" / "predictions.parquet").column_names


def test_bad_inputs_give_clear_errors(world: dict[str, Path], tmp_path: Path) -> None:
    runner = CliRunner()
    base = ["predict", "--work", str(world["work"]), "--detections", str(world["dets"]), "--model", "tf",
            "--no-progress", "--name", "bad"]
    r = runner.invoke(main, [*base, "--checkpoint", str(tmp_path / "none")])
    assert r.exit_code != 0 and "model tf: checkpoint" in r.output and "does not exist" in r.output
    r = runner.invoke(main, base)
    assert r.exit_code != 0 and "model tf: config key checkpoint is required" in r.output
    fake = tmp_path / "fs"
    shutil.copytree(world["model"], fake)
    meta = json.loads((fake / "checkpoint" / "meta.json").read_text())
    (fake / "checkpoint" / "meta.json").write_text(json.dumps(meta | {"format": "fsbench-foresight-checkpoint/1"}))
    r = runner.invoke(main, [*base, "--checkpoint", str(fake)])
    assert r.exit_code != 0 and "a checkpoint of ForeSight" in r.output and "--model foresight" in r.output
    with pytest.raises(ConfigError, match="not of TF"):
        load_checkpoint(fake / "checkpoint", world["anchors"])
    other = tmp_path / "anchors.parquet"
    other.write_bytes(world["anchors"].read_bytes() + b"x")
    with pytest.raises(DataError, match="trained with anchors sha256"):
        load_checkpoint(world["model"] / "checkpoint", other)
    r = runner.invoke(main, ["train", "--model", "tf", "--work", str(world["work"]), "--name", "x", "--detections",
                             str(world["dets"])])
    assert r.exit_code != 0 and "--detections does not apply to --model tf" in r.output
    r = runner.invoke(main, ["train", "--work", str(world["work"]), "--name", "x"])
    assert r.exit_code != 0 and "--detections is required for --model foresight" in r.output
    r = runner.invoke(main, ["train", "--model", "tf", "--work", str(world["work"]), "--name", "x", "--config",
                             '{"max_boxes": 3}'])
    assert r.exit_code != 0 and "unknown train key 'max_boxes'" in r.output


def test_train_cli_tf(world: dict[str, Path], tmp_path: Path) -> None:
    preset = tmp_path / "tiny.json"
    preset.write_text(json.dumps(tiny().to_json()))
    r = CliRunner().invoke(main, ["train", "--model", "tf", "--work", str(world["work"]), "--name", "cli",
                                  "--preset", str(preset), "--epochs", "1", "--seed", "5", "--no-progress", "--config",
                                  json.dumps({"batch": 16, "warmup_steps": 0})])
    assert r.exit_code == 0, r.output
    assert "cli: tf, 1 epochs" in r.output
    meta = json.loads((world["work"] / "models" / "cli" / "checkpoint" / "meta.json").read_text())
    assert meta["train"]["seed"] == 5 and meta["train"]["batch"] == 16
    config = json.loads((world["work"] / "models" / "cli" / "checkpoint" / "config.json").read_text())
    assert config["name"] == "tiny" and config["model"] == "tf"
    assert dataclasses.asdict(TFConfig.from_json(config).train)["epochs"] == 1


class _SomeTracks:
    """A plug-in that gives track ids on the first sample only (refused by the runner)."""

    modes, steps = 1, 12

    def __init__(self) -> None:
        self.n = 0

    def reset(self, scene_token: str) -> None:
        pass

    def step(self, frame: Any) -> Output:
        b = frame.boxes
        self.n += 1
        trajs = np.broadcast_to(b.translation[:, None, None, :2], (len(b), 1, 12, 2))
        return Output(trajs, np.ones((len(b), 1)), track_id=np.zeros(len(b), np.int64) if self.n == 1 else None)


def some_tracks(config: dict) -> _SomeTracks:
    return _SomeTracks()


def test_track_ids_for_some_samples_only_are_refused(world: dict[str, Path]) -> None:
    with pytest.raises(DataError, match="field 'track_id' is given for some samples but not for others"):
        run_predict(world["work"], world["dets"], "tests.models.tf.test_train:some_tracks", "mixed", progress=False)


def test_track_id_column_round_trip_and_nulls(tmp_path: Path) -> None:
    n = 3
    pred = Predictions(sample_tokens=["s0", "s1"], sample=np.array([0, 0, 1]), translation=np.zeros((n, 3)),
                       size=np.ones((n, 3)), rotation=np.tile([1.0, 0, 0, 0], (n, 1)), velocity=np.zeros((n, 2)),
                       detection_class=np.zeros(n, np.int64), score=np.ones(n), attribute=np.full(n, -1),
                       num_pts=np.full(n, -1), meta={}, track_id=np.array([4, -1, 4]))
    table = predictions_table(pred)
    assert table.schema.field("track_id").type == pa.int64()
    back = predictions_from_table(table, tmp_path / "t.parquet", None, {})
    assert back.track_id.tolist() == [4, -1, 4]
    nullable = table.set_column(table.column_names.index("track_id"), "track_id", pa.array([4, None, 5], pa.int64()))
    assert predictions_from_table(nullable, tmp_path / "t.parquet", None, {}).track_id.tolist() == [4, -1, 5]
    without = predictions_table(dataclasses.replace(pred, track_id=None))
    assert "track_id" not in without.column_names
    assert predictions_from_table(without, tmp_path / "t.parquet", None, {}).track_id is None
    bad = table.set_column(table.column_names.index("track_id"), "track_id", pa.array(["a", "b", "c"]))
    with pytest.raises(DataError, match="column track_id must hold integers"):
        predictions_from_table(bad, tmp_path / "t.parquet", None, {})


@pytest.mark.parametrize(("weights", "meta", "message"), [
    ("nan", None, "holds NaN or infinite values"),
    (None, {"format": "somebody-elses/2"}, "format 'somebody-elses/2': not an fsbench checkpoint, not of TF"),
])
def test_predict_refuses_a_diverged_or_foreign_checkpoint(world: dict[str, Path], tmp_path: Path, weights: Any,
                                                          meta: Any, message: str) -> None:
    from safetensors.torch import load_file, save_file

    from tests.helpers.outputs import outputs_sha256

    work = tmp_path / "work"
    shutil.copytree(world["work"], work, symlinks=True)
    ckpt = work / "models" / "tiny" / "checkpoint"
    if weights == "nan":
        state = load_file(str(ckpt / "model.safetensors"))
        save_file({k: torch.full_like(v, float("nan")) if v.is_floating_point() else v for k, v in state.items()},
                  str(ckpt / "model.safetensors"))
    if meta is not None:
        (ckpt / "meta.json").write_text(json.dumps(json.loads((ckpt / "meta.json").read_text()) | meta))
    before = outputs_sha256(work)
    res = CliRunner().invoke(main, ["predict", "--work", str(work), "--detections", str(world["dets"]), "--model", "tf",
                                    "--checkpoint", str(work / "models" / "tiny"), "--name", "t", "--no-progress"])
    assert res.exit_code == 1 and len(res.output.strip().splitlines()) == 1, res.output
    assert message in res.output and "a bug?" not in res.output
    assert outputs_sha256(work) == before


def test_a_batch_larger_than_the_split_is_clipped_with_a_warning(world: dict[str, Path], tmp_path: Path,
                                                                 caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level("WARNING"):
        res = train(world["work"], world["anchors"], tiny(epochs=1, batch=10_000), tmp_path / "m", progress=False)
    assert "train.batch 10000 is larger than the split's" in caplog.text
    assert res.steps == 1  # one epoch, one step of every sample with agents
