"""ForeSight training: the batch glue, the schedule, seeding, safetensors checkpoints and resume."""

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
from fsbench.io.parquet import read_table
from fsbench.models.foresight.config import (
    DenoisingConfig,
    DetectionDecoderConfig,
    ForecastDecoderConfig,
    LossConfig,
    MemoryConfig,
)
from fsbench.models.foresight.data import SceneStreams
from fsbench.models.foresight.denoising import make_denoising
from fsbench.models.foresight.detection_decoder import DetectionOutput
from fsbench.models.foresight.model import ForeSightConfig, ForeSightOutput
from fsbench.models.foresight.targets import encode_boxes
from fsbench.models.foresight.train import (
    TrainConfig,
    active_rows,
    batch_inputs,
    load_checkpoint,
    train,
)
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.synth.config import SynthConfig

WORLD = SynthConfig(train_scenes=1, val_scenes=2, samples_per_scene=6, seed=5, detector_presets=("strong",))
T_F, M_KM, P = 12, 2, 8


def tiny_config(dropout: float = 0.0) -> ForeSightConfig:
    rng = (-40.0, -40.0, -3.0, 40.0, 40.0, 3.0)
    return ForeSightConfig(
        memory=MemoryConfig(history_frames=2, temporal_queries=4, future_steps=T_F),
        detection=DetectionDecoderConfig(width=16, heads=2, ffn=32, dropout=dropout, attn_dropout=dropout, layers=2,
                                         queries=6,
                                         temporal_queries=4, classes=len(DETECTION_CLASSES), pc_range=rng,
                                         pe_freqs=4),
        forecast=ForecastDecoderConfig(width=16, heads=2, ffn=32, dropout=dropout, attn_dropout=dropout, layers=1,
                                       modes=M_KM + 1,
                                       kmeans_modes=M_KM, future_steps=T_F, det_width=16, query_layout="per_mode",
                                       xy_range=(-40.0, -40.0, 40.0, 40.0), waypoint_pe_freqs=4, mode_pe_freqs=2),
        loss=LossConfig(assign_radius_m=4.0), dn=DenoisingConfig(det_groups=2, max_queries=24), name="tiny")


TRAIN = TrainConfig(epochs=2, batch=2, seq_split=2, lr=2e-3, warmup_steps=2, seed=3, max_boxes=P)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, synth_world) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("foresight_train")
    w = synth_world(WORLD)
    data, work = w.data, w.work("val", root / "work")
    run_anchors(work, AnchorConfig(modes=M_KM, seed=0, full_future_only=False), progress=False)
    return work, data / "detections" / "strong_val.json", work / "anchors" / "anchors.parquet"


def _weights(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_train_config_refusals() -> None:
    with pytest.raises(ConfigError, match="batch"):
        TrainConfig(batch=0)
    with pytest.raises(ConfigError, match="device"):
        TrainConfig(device="tpu")
    with pytest.raises(ConfigError, match="threads must be an integer >= 1"):
        TrainConfig(threads=0)


def test_batch_inputs_shapes_padding_and_targets(world) -> None:
    work, det, _ = world
    s = SceneStreams(work, det, max_boxes=P)
    rows = np.array([0, -1, 3])
    batch = s.frames(rows)
    frame, pose, stamp, new, gt = batch_inputs(batch)
    assert gt is not None
    g = gt.mask.shape[1]
    assert frame.boxes.shape == (3, P, 10) and frame.scores.shape == (3, P, len(DETECTION_CLASSES))
    assert pose.shape == (3, 4, 4) and stamp.shape == (3,) and new.tolist() == [True, False, False]
    assert gt.labels.shape == (3, g) and gt.code.shape == (3, g, 10) and gt.future.shape == (3, g, T_F, 2)
    assert gt.future_valid.shape == (3, g, T_F) and gt.labels.dtype == torch.long
    assert not gt.mask[1].any() and (gt.labels >= 0).all() and not gt.future_valid[1].any()
    # a box's target is its encoded box (ego frame) and its future the GT centre plus the displacement
    r = 3
    i = int(np.flatnonzero(s.gt_class[r] >= 0)[0])
    assert gt.mask[2, i]
    assert gt.labels[2, i] == s.gt_class[r, i]
    code = torch.from_numpy(s.gt_boxes[r, i]).float()
    assert torch.equal(gt.code[2, i].nan_to_num(7.0), code.nan_to_num(7.0))
    centre, size = code[:3], code[3:6].exp()
    yaw = torch.atan2(code[6], code[7])
    assert torch.allclose(encode_boxes(centre, size, yaw, code[8:10]).nan_to_num(7.0), code.nan_to_num(7.0),
                          atol=1e-5)
    want = torch.from_numpy(s.gt_future[r, i]).float() + code[:2]
    assert torch.allclose(gt.future[2, i], want)


def test_active_rows_drops_idle_slots(world) -> None:
    work, det, _ = world
    s = SceneStreams(work, det, max_boxes=P)
    batch = s.frames(np.array([0, -1]))
    _, _, _, _, gt = batch_inputs(batch)
    assert gt is not None

    out = ForeSightOutput(boxes=torch.zeros(2, 1, 3, 10), logits=torch.zeros(2, 1, 3, 4), waypoints=None,
                          mode_logits=None, centre=torch.arange(2.0)[:, None, None].expand(2, 3, 3), anchors=None,
                          reset=torch.ones(2, dtype=torch.bool),
                          detection=DetectionOutput(*(torch.zeros(2, 3, 1),) * 6, dn_boxes=torch.arange(2.0)[:, None],
                                                    dn_logits=torch.zeros(2, 1)), forecast=None)
    dn = make_denoising(gt.labels, gt.code, gt.mask, 4, DenoisingConfig(det_groups=2))
    assert dn is not None
    o, g, d = active_rows(out, gt, batch.active, dn)
    assert o.boxes.shape[0] == 1 and g.mask.shape[0] == 1 and o.centre[0, 0, 0] == 0.0
    assert d is not None and d.valid.shape[0] == 1 and o.detection.dn_boxes is not None
    assert o.detection.dn_boxes[0, 0] == 0.0 and torch.equal(d.target, dn.target[:1])


def test_training_lowers_loss_and_writes_table(world, tmp_path, record_property) -> None:
    work, det, anchors = world
    cfg = TrainConfig(epochs=4, batch=2, seq_split=1, lr=1e-2, warmup_steps=1, seed=0, max_boxes=P)
    before = torch.get_num_threads()
    res = train(work, det, anchors, tiny_config(), cfg, tmp_path / "m", progress=False)
    assert torch.get_num_threads() == before                      # threads (1 while training) restored
    t = read_table(tmp_path / "m" / "losses.parquet").to_pandas()
    assert len(t) == res.steps and list(t["step"]) == list(range(res.steps))
    for col in ("epoch", "lr", "total", "det", "forecast", "det.l0.cls", "det.l1.l1", "dn", "dn.l1.cls",
                "forecast.l0.ade", "grad_norm"):
        assert col in t.columns
    per_epoch = t.groupby("epoch")[["total", "det"]].mean()  # each epoch sees every sample once
    record_property("det_ratio", per_epoch["det"].iloc[-1] / per_epoch["det"].iloc[0])
    # the margin to 0.9 is several times the spread of this ratio across CPU kernels and thread counts
    # (benchmarks/train_test_spread.py)
    assert per_epoch["det"].iloc[-1] < 0.9 * per_epoch["det"].iloc[0]
    assert per_epoch["total"].iloc[-1] < per_epoch["total"].iloc[0]
    ckpt = tmp_path / "m" / "checkpoint"
    for name in ("model.safetensors", "optimizer.safetensors", "optimizer.json", "rng.safetensors", "config.json",
                 "meta.json", "losses.parquet"):
        assert (ckpt / name).is_file()
    meta = json.loads((ckpt / "meta.json").read_text())
    assert meta["epoch"] == 4 and set(meta["inputs"]) == {"gt_boxes", "anchors", "detections"}
    assert not any(p.suffix in (".pt", ".pkl", ".pth") for p in ckpt.iterdir())
    assert (tmp_path / "m" / "losses.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_same_seed_same_weights(world, tmp_path) -> None:
    work, det, anchors = world
    one = TrainConfig(epochs=1, batch=2, seed=4, max_boxes=P, warmup_steps=1)
    a = train(work, det, anchors, tiny_config(0.1), one, tmp_path / "a", progress=False)
    b = train(work, det, anchors, tiny_config(0.1), one, tmp_path / "b", progress=False)
    c = train(work, det, anchors, tiny_config(0.1), TrainConfig(epochs=1, batch=2, seed=5, max_boxes=P,
                                                                warmup_steps=1), tmp_path / "c", progress=False)
    assert _equal(_weights(a.model), _weights(b.model))
    assert not _equal(_weights(a.model), _weights(c.model))


def test_checkpoint_round_trip_same_outputs(world, tmp_path) -> None:
    work, det, anchors = world
    res = train(work, det, anchors, tiny_config(), TrainConfig(epochs=1, batch=2, max_boxes=P), tmp_path / "m",
                progress=False)
    loaded, meta = load_checkpoint(tmp_path / "m" / "checkpoint", anchors)
    assert loaded.config == res.model.config and meta["step"] == res.steps
    s = SceneStreams(work, det, max_boxes=P)
    outs = []
    for model in (res.model, loaded):
        model.eval()
        model.reset_memory()
        with torch.no_grad():
            outs.append([model(*batch_inputs(b)[:4]) for b in s.scene_batches(0)])
    for x, y in zip(*outs):
        assert torch.equal(x.boxes, y.boxes) and torch.equal(x.logits, y.logits)
        assert torch.equal(x.waypoints, y.waypoints) and torch.equal(x.mode_logits, y.mode_logits)


def test_resume_equals_straight_training(world, tmp_path) -> None:
    work, det, anchors = world
    straight = train(work, det, anchors, tiny_config(0.1), TRAIN, tmp_path / "s", progress=False)
    part = train(work, det, anchors, tiny_config(0.1), TRAIN, tmp_path / "r", progress=False, stop_after_epoch=1)
    assert part.epochs == 1 and part.steps < straight.steps
    resumed = train(work, det, anchors, tiny_config(0.1), TRAIN, tmp_path / "r", progress=False, resume=True)
    assert resumed.steps == straight.steps
    assert _equal(_weights(straight.model), _weights(resumed.model))
    a = read_table(tmp_path / "s" / "losses.parquet").to_pandas()
    b = read_table(tmp_path / "r" / "losses.parquet").to_pandas()
    assert a.equals(b)


def test_resume_refusals(world, tmp_path) -> None:
    work, det, anchors = world
    with pytest.raises(DataError, match="nothing to resume"):
        train(work, det, anchors, tiny_config(), TRAIN, tmp_path / "none", progress=False, resume=True)
    train(work, det, anchors, tiny_config(), TRAIN, tmp_path / "m", progress=False, stop_after_epoch=1)
    with pytest.raises(ConfigError, match="train config"):
        train(work, det, anchors, tiny_config(), TrainConfig(epochs=3, batch=2, seq_split=2, lr=2e-3, warmup_steps=2,
                                                             seed=3, max_boxes=P), tmp_path / "m", progress=False,
              resume=True)
    other = tmp_path / "alt" / "anchors.parquet"  # the same table, other bytes (no compression)
    other.parent.mkdir()
    pq.write_table(pq.read_table(anchors), other, compression="none")
    shutil.copy(anchors.parent / "meta.json", other.parent / "meta.json")
    with pytest.raises(DataError, match="anchors sha256"):
        train(work, det, other, tiny_config(), TRAIN, tmp_path / "m", progress=False, resume=True)
    with pytest.raises(DataError, match="anchors sha256"):
        load_checkpoint(tmp_path / "m" / "checkpoint", other)


def test_cli_train_and_resume(world, tmp_path) -> None:
    from click.testing import CliRunner

    from cli.main import main

    work, det, _ = world
    preset = tmp_path / "tiny.json"
    preset.write_text(json.dumps(tiny_config().to_json()))
    args = ["train", "--work", str(work), "--detections", str(det), "--preset", str(preset), "--name", "tiny",
            "--config", json.dumps({"batch": 2, "max_boxes": P, "warmup_steps": 1}), "--epochs", "1", "--seed", "2",
            "--no-progress"]
    runner = CliRunner()
    res = runner.invoke(main, args)
    assert res.exit_code == 0, res.output
    folder = work / "models" / "tiny"
    assert "wrote" in res.output and (folder / "checkpoint" / "model.safetensors").is_file()
    meta = json.loads((folder / "checkpoint" / "meta.json").read_text())
    assert meta["train"]["seed"] == 2 and meta["train"]["epochs"] == 1 and meta["train"]["batch"] == 2
    again = runner.invoke(main, args)
    assert again.exit_code == 1 and "--resume" in again.output and "\n" not in again.output.strip()
    resumed = runner.invoke(main, [*args, "--resume"])
    assert resumed.exit_code == 0, resumed.output
    bad = runner.invoke(main, [*args[:-1], "--config", '{"batchsize": 2}', "--no-progress"])
    assert bad.exit_code == 1 and "batchsize" in bad.output
    shutil.rmtree(work / "models")


def test_a_batch_larger_than_the_split_is_an_error(world, tmp_path) -> None:
    work, det, anchors = world
    with pytest.raises(ConfigError, match=r"train config: batch 10000 is larger than the split \(\d+ samples in "):
        train(work, det, anchors, tiny_config(), TrainConfig(epochs=1, batch=10_000, max_boxes=P), tmp_path / "m",
              progress=False)
    assert not (tmp_path / "m").exists()
