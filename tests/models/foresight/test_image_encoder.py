"""The image scene encoder: PETR frustum geometry on a rendered world, shapes, the SceneTokens
contract with the detection decoder, masking, determinism, gradients, config refusals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fsbench.cameras.config import CameraConfig
from fsbench.cameras.geometry import invert_pose, project_points, transform_points
from fsbench.cameras.reader import CameraFrames, read_cameras
from fsbench.errors import ConfigError, DataError
from fsbench.models.foresight.augment import augment_projection
from fsbench.models.foresight.config import DetectionDecoderConfig
from fsbench.models.foresight.detection_decoder import DetectionDecoder
from fsbench.models.foresight.image_cache import ImageCache
from fsbench.models.foresight.image_encoder import (
    CameraFrame,
    ImageEncoderConfig,
    ImageSceneEncoder,
    camera_frame,
    ego_to_image,
)
from fsbench.models.foresight.petr_pe import cell_centres, lid_depths, out_of_range_mask
from fsbench.models.foresight.scene_encoder import SceneEncoder, normalise_points
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world

WORLD = SynthConfig(scenes=1, seed=5, samples_per_scene=2, cameras=CameraConfig(scale=0.1))
SMALL = ImageEncoderConfig(backbone="resnet18", width=32, depth_bins=8)
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(scope="module")
def frames(tmp_path_factory: pytest.TempPathFactory) -> CameraFrames:
    root = tmp_path_factory.mktemp("image_encoder") / "world"
    write_world(WORLD, root, progress=False)
    return read_cameras(root, WORLD.version)


def _reprojection_error(frames: CameraFrames, image_matrix: np.ndarray, h: int, w: int) -> tuple[float, float]:
    """Lift the frustum of an h x w map with the encoder (inverse of ego2img), carry the points
    to each camera's optical frame with fsbench.cameras' own chain (ego -> lidar -> camera) and
    project them with the intrinsics: (max pixel error, max depth error)."""
    enc = ImageSceneEncoder(SMALL)
    ego2img = augment_projection(ego_to_image(frames), image_matrix)
    pts = enc.frustum(torch.from_numpy(ego2img), h, w).numpy()  # (S, C, h, w, D_d, 3)
    s, c = pts.shape[:2]
    flat = pts.reshape(s, c, -1, 3)
    lidar = transform_points(invert_pose(frames.lidar2ego)[:, None], flat)
    cam = transform_points(frames.lidar2camera, lidar)
    pix, depth = project_points(cam, image_matrix @ frames.intrinsic)
    want = np.broadcast_to(cell_centres(h, w, 16).numpy()[:, :, None, :], (h, w, SMALL.depth_bins, 2))
    want_d = np.broadcast_to(lid_depths(SMALL.depth_bins, 1.0, 61.2).numpy(), (h, w, SMALL.depth_bins))
    err = np.abs(pix - want.reshape(-1, 2)).max()
    return float(err), float(np.abs(depth - want_d.reshape(-1)).max())


def test_frustum_points_project_back_to_their_pixels(frames: CameraFrames) -> None:
    # the rendered images (160 x 90: a 6 x 10 map) and the same cameras at nuScenes' 1600 x 900
    err, derr = _reprojection_error(frames, np.eye(3), 6, 10)
    assert err < 1e-4 and derr < 1e-9
    err, derr = _reprojection_error(frames, np.diag([10.0, 10.0, 1.0]), 57, 100)
    assert err < 1e-4 and derr < 1e-9


def test_ego2img_is_lidar2img_on_ego_points(frames: CameraFrames) -> None:
    rng = np.random.default_rng(0)
    ego = rng.uniform(-30, 30, (frames.lidar2img.shape[0], 5, 3))
    lidar = transform_points(invert_pose(frames.lidar2ego), ego)
    homo = lambda p: np.concatenate([p, np.ones(p.shape[:-1] + (1,))], -1)  # noqa: E731
    a = np.einsum("scij,snj->scni", ego_to_image(frames), homo(ego))
    b = np.einsum("scij,snj->scni", frames.lidar2img, homo(lidar))
    assert np.abs(a - b).max() < 1e-9


def _frame(frames: CameraFrames, cache: ImageCache, sample: int = 0) -> CameraFrame:
    paths = frames.image_paths()[sample]
    images = np.stack([cache.get(Path(p), 160, 90) for p in paths])[None]
    return camera_frame(images, ego_to_image(frames)[sample][None])


@pytest.mark.parametrize("device", DEVICES)
def test_shapes_contract_and_gradient(frames: CameraFrames, device: str) -> None:
    torch.manual_seed(0)
    enc = ImageSceneEncoder(SMALL).to(device)
    assert isinstance(enc, SceneEncoder) and enc.width == 32
    cache = ImageCache(max_bytes=1 << 24)
    a, b = _frame(frames, cache, 0), _frame(frames, cache, 1)
    frame = CameraFrame(torch.cat([a.images, b.images]).to(device), torch.cat([a.ego2img, b.ego2img]).to(device))
    out = enc(frame)
    p = 6 * 6 * 10
    assert out.tokens.shape == (2, p, 32) and out.positions.shape == (2, p, 3) and out.valid.shape == (2, p)
    assert out.valid.all() and out.boxes is None and out.scores is None
    assert torch.isfinite(out.tokens).all() and torch.isfinite(out.positions).all()
    # positions: the ray point at the mean LID depth, camera-major token order
    pts = enc.frustum(frame.ego2img, 6, 10)
    assert torch.allclose(out.positions[1, 60 * 3 + 10 * 2 + 7].double(), pts[1, 3, 2, 7].mean(0), atol=1e-5)
    # the detection decoder reads the tokens as it reads perception tokens, and its loss reaches the backbone
    dec = DetectionDecoder(DetectionDecoderConfig(width=32, heads=4, ffn=64, layers=2, queries=10,
                                                  temporal_queries=0)).to(device)
    det = dec(out)
    loss = det.boxes.square().mean() + det.logits.sigmoid().mean()
    loss.backward()
    for param in (enc.backbone.conv1.weight, enc.backbone.layer4[1].conv2.weight, enc.neck.lateral4.weight,
                  enc.position.mlp[0].weight, enc.position.gate[0].weight):
        assert param.grad is not None and float(param.grad.abs().sum()) > 0


def test_masking_zeroes_the_masked_cells(frames: CameraFrames) -> None:
    cfg = ImageEncoderConfig(backbone="resnet18", width=32, depth_bins=8, mask_out_of_range=True,
                             position_range_m=(-20.0, -20.0, -2.0, 20.0, 20.0, 2.0))
    torch.manual_seed(0)
    enc = ImageSceneEncoder(cfg).eval()
    frame = _frame(frames, ImageCache(max_bytes=0))
    with torch.no_grad():
        out = enc(frame)
    masked = out_of_range_mask(normalise_points(enc.frustum(frame.ego2img, 6, 10), cfg.position_range_m))
    assert torch.equal(out.valid, ~masked.reshape(1, -1))
    assert 0 < int(masked.sum()) < masked.numel()
    assert (out.tokens[~out.valid] == 0).all() and (out.positions[~out.valid] == 0).all()


def test_seeded_construction_and_forward_are_deterministic(frames: CameraFrames) -> None:
    frame = _frame(frames, ImageCache(max_bytes=1 << 24))
    outs = []
    for _ in range(2):
        torch.manual_seed(3)
        enc = ImageSceneEncoder(SMALL).eval()
        with torch.no_grad():
            outs.append(enc(frame).tokens)
    assert torch.equal(outs[0], outs[1])
    torch.manual_seed(4)
    with torch.no_grad():
        assert not torch.equal(ImageSceneEncoder(SMALL).eval()(frame).tokens, outs[0])


def test_bad_frames_are_refused() -> None:
    enc = ImageSceneEncoder(SMALL)
    with pytest.raises(DataError, match=r"expected \(B, N, 3, H, W\)"):
        enc(CameraFrame(torch.zeros(1, 6, 32, 32), torch.eye(4).expand(1, 6, 4, 4)))
    with pytest.raises(DataError, match=r"ego2img: expected \(1, 6, 4, 4\)"):
        enc(CameraFrame(torch.zeros(1, 6, 3, 32, 32), torch.eye(4).expand(1, 5, 4, 4)))
    bad = torch.eye(4).repeat(1, 6, 1, 1)
    bad[0, 2, 0, 0] = float("nan")
    with pytest.raises(DataError, match="non-finite"):
        enc(CameraFrame(torch.zeros(1, 6, 3, 32, 32), bad))


@pytest.mark.parametrize(("change", "message"), [
    ({"backbone": "vgg16"}, "backbone must be one of resnet18, resnet34, resnet50"),
    ({"width": 0}, "width must be an integer >= 1"),
    ({"depth_bins": 2.5}, "depth_bins must be an integer"),
    ({"depth_min_m": 0.0}, "depth_min_m must be a finite number of metres > 0"),
    ({"depth_max_m": 0.5}, "depth_max_m must exceed depth_min_m"),
    ({"position_range_m": (0.0, 0.0, 0.0, 1.0, 1.0)}, "position_range_m must be 6 finite numbers"),
    ({"position_range_m": (1.0, 0.0, 0.0, 0.0, 1.0, 1.0)}, "x0 < x1"),
    ({"pixel_std": (1.0, 0.0, 1.0)}, "pixel_std must be 3 finite numbers"),
    ({"frozen_stages": 5}, "frozen_stages must be -1"),
    ({"mask_out_of_range": 1}, "mask_out_of_range must be true or false"),
    ({"backbone_weights": ""}, "backbone_weights must be a file path or null"),
])
def test_config_refusals_say_how_to_fix(change: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        ImageEncoderConfig(**change)


def test_config_json_round_trip() -> None:
    cfg = ImageEncoderConfig(backbone="resnet18", width=64, mask_out_of_range=True)
    assert ImageEncoderConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ConfigError, match="unknown field 'depth'"):
        ImageEncoderConfig.from_json({"depth": 3})
