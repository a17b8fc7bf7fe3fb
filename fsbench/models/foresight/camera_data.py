"""Training / inference data of ForeSight from camera images (docs/foresight.md "Training from images").

``CameraStreams`` is ``SceneStreams`` with the six key-frame images of every sample in place of an
upstream detector's boxes: the same rows (scene by scene, in time order), ego poses, timestamps,
ground truth, futures, map lanes and clip schedule, read by the same code; each ``frames`` batch
also carries a ``CameraFrame`` (B, N, 3, H, W) with its ego2img (B, N, 4, 4). The perception
tokens of such a batch are empty (P = 1, invalid).

Images: each file decoded and resized once into an ``ImageCache`` at the largest resize the
augmentation asks for, then ``augment.apply_image_aug`` (training: random resize, bottom crop,
flip with ``rng``; evaluation, ``rng`` None: the mean resize, centre column, no flip). The resize
ratios of ``ImageAugConfig`` are of nuScenes' 1600 x 900 frame, so one preset fits a dataroot
rendered at any camera scale (a 160 x 90 image at ratio 0.11 is resized to 176 x 99, as a
1600 x 900 one is). The matrices follow the pixels:

    ego2img' = pad(A_aug A_cache) ego2img,   A_cache = diag(w_cache / w, h_cache / h, 1).

The global (rotate / scale, per clip) augmentation is not applied yet.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from fsbench.cameras.config import NUSCENES_IMAGE_SIZE
from fsbench.cameras.reader import CAMERA_CHANNELS, read_cameras
from fsbench.errors import DataError
from fsbench.models.foresight.augment import (
    ImageAugConfig,
    apply_image_aug,
    augment_projection,
    draw_image_aug,
)
from fsbench.models.foresight.config import BOX_CODE_SIZE, MapConfig
from fsbench.models.foresight.data import CLASSES, SceneStreams, StreamBatch
from fsbench.models.foresight.image_cache import ImageCache
from fsbench.models.foresight.image_encoder import CameraFrame, ego_to_image
from fsbench.runs import Workspace
from fsbench.typing import FloatArray

DEFAULT_CACHE_BYTES = 2 << 30
"""The decoded-image cache's bound (2 GiB: a 130-scene world of 192 x 108 images is ~1.2 GiB)."""


def cache_size(width_px: int, height_px: int, resize_max: float) -> tuple[int, int]:
    """(width, height) of the cached image of a (width_px, height_px) source: the source scaled by
    k = resize_max 1600 / width_px (the largest augmentation resize, as a ratio of 1600 x 900)."""
    k = resize_max * NUSCENES_IMAGE_SIZE[0] / width_px
    return max(1, round(width_px * k)), max(1, round(height_px * k))


def cached_augmentation(config: ImageAugConfig) -> ImageAugConfig:
    """The augmentation relative to the cached image (already at ``resize_max``): resize ratios
    divided by resize_max."""
    return dataclasses.replace(config, resize_min=config.resize_min / config.resize_max, resize_max=1.0)


class CameraStreams(SceneStreams):
    """The frames of one split of WORK with the camera images of ``dataroot`` (module docstring).

    ``augment``: the image sizes and training augmentation (the model config's ``augment``);
    ``channels`` the cameras in token order (mmdet3d's); ``version`` the dataroot's (default: the one
    WORK's ground truth was built from). DataError (naming the file and record) when a sample of the
    split has no key-frame image of a camera.
    """

    def __init__(self, work: Path | Workspace, dataroot: Path, augment: ImageAugConfig, *,
                 version: str | None = None, channels: tuple[str, ...] = CAMERA_CHANNELS, targets: bool = True,
                 dtype: torch.dtype = torch.float32, map_config: MapConfig | None = None,
                 cache_bytes: int = DEFAULT_CACHE_BYTES) -> None:
        self.augment, self.channels, self._version = augment, tuple(channels), version
        self.cache = ImageCache(cache_bytes)
        super().__init__(work, Path(dataroot), targets=targets, dtype=dtype, map_config=map_config)

    def _read_frames(self, path: Path, ws: Workspace) -> None:
        version = self._version or str(ws.gt_meta.get("version", ""))
        if not version:
            raise DataError(f"{ws.root}: the ground truth records no dataroot version; pass the dataroot's version")
        cams = read_cameras(path, version, channels=self.channels, sample_tokens=self.sample_tokens)
        self.dataroot = path
        self.image_paths: np.ndarray = cams.image_paths()               # (S, N)
        self.image_size = np.stack([cams.width, cams.height], -1)         # (S, N, 2)
        self.ego2img: FloatArray = ego_to_image(cams)                     # (S, N, 4, 4)
        s = len(self.sample_tokens)
        self.det_boxes = np.zeros((s, 1, BOX_CODE_SIZE))
        self.det_scores = np.zeros((s, 1, CLASSES))
        self.det_valid = np.zeros((s, 1), bool)

    def camera_arrays(self, row: int, rng: np.random.Generator | None) -> tuple[np.ndarray, FloatArray]:
        """The N images (N, H, W, 3) uint8 at the augmentation's final size and their ego2img (N, 4, 4)
        of sample ``row``: one augmentation drawn per image with ``rng`` (None: the evaluation one)."""
        rel = cached_augmentation(self.augment)
        images, mats = [], []
        for cam in range(len(self.channels)):  # six images per sample: orchestration, not a box loop
            w, h = (int(v) for v in self.image_size[row, cam])
            cw, ch = cache_size(w, h, self.augment.resize_max)
            image = self.cache.get(Path(self.image_paths[row, cam]), cw, ch)
            aug = draw_image_aug(rng, rel, cw, ch)
            images.append(apply_image_aug(image, aug))
            to_cache = np.diag([cw / w, ch / h, 1.0])
            mats.append(augment_projection(self.ego2img[row, cam], aug.matrix() @ to_cache))
        return np.stack(images), np.stack(mats)

    def frames(self, rows: np.ndarray, new_scene: np.ndarray | None = None,
               rng: np.random.Generator | None = None) -> StreamBatch:
        """``SceneStreams.frames`` plus the cameras (B, N, 3, H, W) uint8 and ego2img (B, N, 4, 4) float64;
        an idle slot (row -1) takes zero images and sample 0's matrices (it takes no loss)."""
        batch = super().frames(rows, new_scene)
        rows = np.asarray(rows, np.int64)
        a = self.augment
        images = np.zeros((len(rows), len(self.channels), a.final_height_px, a.final_width_px, 3), np.uint8)
        mats = np.broadcast_to(self.ego2img[0], (len(rows),) + self.ego2img.shape[1:]).copy()
        for i, row in enumerate(rows):
            if row >= 0:
                images[i], mats[i] = self.camera_arrays(int(row), rng)
        cams = CameraFrame(images=torch.from_numpy(images).permute(0, 1, 4, 2, 3), ego2img=torch.from_numpy(mats))
        return dataclasses.replace(batch, cameras=cams)


__all__ = ["DEFAULT_CACHE_BYTES", "CameraStreams", "cache_size", "cached_augmentation"]
