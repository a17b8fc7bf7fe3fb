"""ForeSight trained from camera images: the image model config, the camera clip dataset and the training
loop on a tiny rendered world (160 x 90 images, one scene of four samples)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from fsbench.anchors.build import run_anchors
from fsbench.anchors.config import AnchorConfig
from fsbench.cameras.config import CameraConfig
from fsbench.errors import ConfigError
from fsbench.models.foresight.anchors import load_anchors
from fsbench.models.foresight.augment import ImageAugConfig
from fsbench.models.foresight.camera_data import CameraStreams, cache_size
from fsbench.models.foresight.config import (
    DenoisingConfig,
    DetectionDecoderConfig,
    ForecastDecoderConfig,
    LossConfig,
    MemoryConfig,
)
from fsbench.models.foresight.denoising import make_denoising
from fsbench.models.foresight.image_encoder import CameraFrame, ImageEncoderConfig, ImageSceneEncoder
from fsbench.models.foresight.loss import frame_loss
from fsbench.models.foresight.model import ForeSight, ForeSightConfig, box_denoising_tokens, load_preset
from fsbench.models.foresight.train import TrainConfig, active_rows, batch_inputs, load_checkpoint, train
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.synth.config import SynthConfig

WORLD = SynthConfig(train_scenes=1, val_scenes=1, samples_per_scene=4, seed=11, detector_presets=("strong",),
                    cameras=CameraConfig(scale=0.1))
T_F, M_KM = 12, 2
AUG = ImageAugConfig(final_height_px=48, final_width_px=80, resize_min=0.054, resize_max=0.06)


def cam_config(dropout: float = 0.0) -> ForeSightConfig:
    rng = (-40.0, -40.0, -3.0, 40.0, 40.0, 3.0)
    return ForeSightConfig(
        memory=MemoryConfig(history_frames=2, temporal_queries=4, future_steps=T_F),
        detection=DetectionDecoderConfig(width=16, heads=2, ffn=32, dropout=dropout, attn_dropout=dropout, layers=2,
                                         queries=8, temporal_queries=4, classes=len(DETECTION_CLASSES), pc_range=rng,
                                         pe_freqs=4, query_init="learned"),
        forecast=ForecastDecoderConfig(width=16, heads=2, ffn=32, dropout=dropout, attn_dropout=dropout, layers=1,
                                       modes=M_KM + 1, kmeans_modes=M_KM, future_steps=T_F, det_width=16,
                                       query_layout="per_mode", xy_range=(-40.0, -40.0, 40.0, 40.0),
                                       waypoint_pe_freqs=4, mode_pe_freqs=2),
        loss=LossConfig(assign_radius_m=4.0), dn=DenoisingConfig(det_groups=2, max_queries=24), name="tiny-cam",
        scene_encoder="images", image=ImageEncoderConfig(backbone="resnet18", width=16, depth_bins=8),
        augment=AUG)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, synth_world) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("foresight_cam")
    w = synth_world(WORLD)
    work = w.work("val", root / "work")
    run_anchors(work, AnchorConfig(modes=M_KM, seed=0, full_future_only=False), progress=False)
    return work, w.data, work / "anchors" / "anchors.parquet"


def test_config_round_trip_and_rules() -> None:
    c = cam_config()
    assert ForeSightConfig.from_json(json.loads(json.dumps(c.to_json()))) == c
    box = dataclasses.replace(c, scene_encoder="boxes", image=None, augment=None,
                              detection=dataclasses.replace(c.detection, query_init="tokens"))
    assert "image" not in box.to_json() and "scene_encoder" not in box.to_json()
    with pytest.raises(ConfigError, match="query_init learned"):
        dataclasses.replace(c, detection=dataclasses.replace(c.detection, query_init="tokens"))
    with pytest.raises(ConfigError, match="image.width"):
        dataclasses.replace(c, image=ImageEncoderConfig(backbone="resnet18", width=32))
    with pytest.raises(ConfigError, match="scene_encoder must be"):
        dataclasses.replace(c, scene_encoder="lidar")
    preset = load_preset("foresight-cam-small")
    assert preset.scene_encoder == "images" and preset.image is not None and preset.image.backbone == "resnet18"
    assert isinstance(ForeSight(preset, torch.zeros(10, 5, 12, 2)).encoder, ImageSceneEncoder)


def test_streams_yield_images_and_the_box_targets(world) -> None:
    work, data, _ = world
    streams = CameraStreams(work, data, AUG)
    assert len(streams) == 4 and streams.image_paths.shape == (4, 6)
    batch = streams.frames(np.array([0, 2, -1]))
    cams = batch.cameras
    assert cams is not None and tuple(cams.images.shape) == (3, 6, 3, 48, 80) and cams.images.dtype == torch.uint8
    assert int(cams.images[2].abs().sum()) == 0 and int(cams.images[0].float().std() > 0)
    # the targets are the box path's, read by the same code
    assert batch.gt_boxes is not None and batch.gt_valid is not None and bool(batch.gt_valid[:2].any())
    assert torch.equal(batch.ego_pose[0], torch.from_numpy(streams.ego_pose[0]))


def test_augmentation_keeps_projections_consistent(world) -> None:
    """A GT box centre in front of a camera: its pixel under the augmented ego2img is the source pixel moved by
    the drawn resize / crop / flip; the evaluation transform is the mean resize and reproducible."""
    work, data, _ = world
    streams = CameraStreams(work, data, AUG)
    batch = streams.frames(np.array([1]))
    assert batch.gt_boxes is not None and batch.gt_valid is not None
    centres = batch.gt_boxes[0, batch.gt_valid[0], :3].double().numpy()
    point = np.concatenate([centres, np.ones((len(centres), 1))], 1)
    src = point @ streams.ego2img[1].transpose(0, 2, 1)                   # (N, G, 4)
    w, h = (int(v) for v in streams.image_size[1, 0])
    cw, ch = cache_size(w, h, AUG.resize_max)
    assert (cw, ch) == (96, 54)
    for seed in range(4):
        images, mats = streams.camera_arrays(1, np.random.default_rng(seed))
        aug_px = point @ mats.transpose(0, 2, 1)
        depth = src[..., 2]
        front = depth > 1.0
        assert front.any()
        u, v = src[..., 0] / depth, src[..., 1] / depth
        u2, v2 = aug_px[..., 0] / aug_px[..., 2], aug_px[..., 1] / aug_px[..., 2]
        assert np.allclose(aug_px[..., 2], depth)      # depth unchanged
        # the same image transform for every box of one camera: u' = a u + b (a = +-cw/w * r), v' = c v + d
        for cam in range(6):
            sel = front[cam]
            if sel.sum() >= 2:
                a = np.polyfit(u[cam, sel], u2[cam, sel], 1)
                c = np.polyfit(v[cam, sel], v2[cam, sel], 1)
                assert np.allclose(np.polyval(a, u[cam, sel]), u2[cam, sel], atol=1e-6)
                assert 80 / 160 - 1e-9 <= abs(a[0]) <= 96 / 160 + 1e-9 and 48 / 90 - 1e-9 <= c[0] <= 54 / 90 + 1e-9
        assert images.shape == (6, 48, 80, 3)
    e1, m1 = streams.camera_arrays(1, None)
    e2, m2 = streams.camera_arrays(1, None)
    assert np.array_equal(e1, e2) and np.array_equal(m1, m2)
    # the evaluation transform, by hand: resize by int(96 r) / 160 with r = 0.057 / 0.06, centre column, bottom rows
    r = (AUG.resize_min + AUG.resize_max) / 2 / AUG.resize_max
    rw, rh = int(cw * r), int(ch * r)
    hand = np.array([[rw / w, 0, -((rw - 80) // 2)], [0, rh / h, -(rh - 48)], [0, 0, 1]])
    pad = np.eye(4)
    pad[:3, :3] = hand
    assert np.allclose(m1, pad @ streams.ego2img[1], atol=1e-9)


def test_denoising_tokens_are_the_noised_centres() -> None:
    """With images the denoising queries skip the scene encoder: zero content at each noised centre, padding 0."""
    labels = torch.tensor([[1, 2, 0]])
    code = torch.zeros(1, 3, 10)
    code[0, :, :3] = torch.tensor([[1.0, 2.0, 0.5], [-3.0, 4.0, 0.0], [9.0, 9.0, 9.0]])
    torch.manual_seed(0)
    dn = make_denoising(labels, code, torch.tensor([[True, True, False]]), len(DETECTION_CLASSES),
                        DenoisingConfig(det_groups=2, max_queries=24))
    tokens = box_denoising_tokens(dn, 16, torch.float32)
    assert tuple(tokens.tokens.shape) == tuple(dn.valid.shape) + (16,) and not bool(tokens.tokens.any())
    assert torch.equal(tokens.valid, dn.valid) and int(dn.valid.sum()) == 4     # 2 groups x 2 real boxes
    assert torch.equal(tokens.positions[dn.valid], dn.boxes[dn.valid][:, :3])
    assert not bool(tokens.positions[~dn.valid].any())


def _step_parts(model: ForeSight, batch, seed: int = 0):
    frame, pose, stamp, new, gt = batch_inputs(batch)
    assert isinstance(frame, CameraFrame) and gt is not None
    gt = gt.within(model.config.detection.pc_range)
    torch.manual_seed(seed)
    dn = make_denoising(gt.labels, gt.code, gt.mask, model.config.detection.classes, model.config.dn,
                        future=gt.future, future_valid=gt.future_valid)
    model.reset_memory()
    out = model(frame, pose, stamp, new, dn)
    out, gt, dn = active_rows(out, gt, batch.active, dn)
    return frame_loss(out, gt, model.config.loss, dn, model.config.dn)


def test_one_step_finite_and_reaches_the_backbone(world) -> None:
    work, data, anchors = world
    config = cam_config()
    torch.manual_seed(0)
    model = ForeSight(config, load_anchors(anchors, config))
    streams = CameraStreams(work, data, AUG)
    batch = streams.frames(np.array([0, 1]), rng=np.random.default_rng(0))
    loss, terms = _step_parts(model, batch)
    assert torch.isfinite(loss) and all(np.isfinite(float(v)) for v in terms.values())
    assert float(terms["dn"]) > 0 and float(terms["det"]) > 0  # the denoising queries took their loss
    loss.backward()
    stem = model.encoder.backbone
    grads = [p.grad for p in stem.parameters() if p.grad is not None]
    assert grads and all(bool(torch.isfinite(g).all()) for g in grads)
    assert max(float(g.abs().max()) for g in grads) > 0


def test_overfits_one_batch(world, record_property) -> None:
    """Twelve AdamW steps on one fixed batch (no augmentation, no dropout) lower the loss below 0.9 x."""
    work, data, anchors = world
    config = cam_config()
    torch.manual_seed(0)
    model = ForeSight(config, load_anchors(anchors, config))
    model.train()
    batch = CameraStreams(work, data, AUG).frames(np.array([0, 1]))
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(12):
        loss, _ = _step_parts(model, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    record_property("loss_ratio", losses[-1] / losses[0])
    assert losses[-1] < 0.9 * losses[0], losses


def test_train_and_resume_an_image_model(world, tmp_path: Path) -> None:
    work, data, anchors = world
    config = cam_config()
    tc = TrainConfig(epochs=2, batch=2, seq_split=2, lr=2e-3, warmup_steps=1, seed=3)
    full = train(work, None, anchors, config, tc, tmp_path / "full", progress=False, dataroot=data)
    assert full.steps == 4 and np.isfinite(full.losses.column("total").to_numpy()).all()
    meta = json.loads((tmp_path / "full" / "checkpoint" / "meta.json").read_text())
    assert set(meta["inputs"]) == {"gt_boxes", "anchors"}
    half = train(work, None, anchors, config, tc, tmp_path / "half", progress=False, dataroot=data,
                 stop_after_epoch=1)
    resumed = train(work, None, anchors, config, tc, tmp_path / "half", progress=False, dataroot=data, resume=True)
    assert resumed.losses.column("total").to_pylist() == full.losses.column("total").to_pylist()
    assert half.steps == 2
    loaded, _ = load_checkpoint(tmp_path / "full" / "checkpoint", anchors)
    assert loaded.config == config
    for (name, a), (_, b) in zip(full.model.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    with pytest.raises(ConfigError, match="dataroot"):
        train(work, None, anchors, config, tc, tmp_path / "none", progress=False)


def test_cli_trains_from_a_dataroot(world, tmp_path: Path) -> None:
    """``fsbench train --dataroot D --preset P.json`` trains an image model; an image preset refuses
    --detections and a box preset refuses --dataroot, each with a one-line usage error."""
    from click.testing import CliRunner

    from cli.main import main

    work, data, anchors = world
    preset = tmp_path / "cam.json"
    preset.write_text(json.dumps(cam_config().to_json()))
    cli_work = tmp_path / "w"
    shutil.copytree(work / "gt", cli_work / "gt")
    shutil.copytree(work / "anchors", cli_work / "anchors")
    args = ["train", "--work", str(cli_work), "--preset", str(preset), "--name", "cam", "--no-progress",
            "--config", json.dumps({"epochs": 1, "batch": 2, "warmup_steps": 1})]
    r = CliRunner().invoke(main, [*args, "--dataroot", str(data)])
    assert r.exit_code == 0, r.output
    assert "1 epochs, 2 steps" in r.output and (cli_work / "models" / "cam" / "checkpoint" / "model.safetensors").is_file()
    r = CliRunner().invoke(main, [*args[:-2], "--dataroot", str(data), "--detections", str(preset)])
    assert r.exit_code != 0 and "pass --dataroot" in r.output
    r = CliRunner().invoke(main, ["train", "--work", str(cli_work), "--name", "b", "--dataroot", str(data)])
    assert r.exit_code != 0 and "--dataroot needs an image preset" in r.output
