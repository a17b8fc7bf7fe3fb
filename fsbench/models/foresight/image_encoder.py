"""The image scene encoder: N camera images of a frame -> PETR 3-D position-aware tokens behind
the ``SceneEncoder`` seam.

    F = Neck(ResNet(normalise(I)))                          (B N, D, h, w), stride 16
    p = frustum points of every cell, lifted by ego2img^-1  (B, N, h, w, D_d, 3) metres, ego frame
    PE = MLP(inverse_sigmoid((p - lo) / (hi - lo)))          (B, N, h, w, D)  (``petr_pe``)
    tokens = F + PE, flattened camera-major                 (B, N h w, D)

as PETR (Liu et al., ECCV 2022) and StreamPETR build their keys. The tokens carry their position
embedding already added, as ``SceneTokens`` asks (the detection decoder's scene cross-attention
uses them as keys and values); ``positions`` is each cell's ray point at the mean LID depth
(metres, ego frame), ``valid`` False for a cell PETR's position-range rule masks when
``mask_out_of_range`` is on (tokens and positions of such cells are 0). The tokens are no boxes:
``boxes`` and ``scores`` are None, so ``query_init`` must be ``learned``.

Shapes: B batch, N cameras, 3 x H x W images, h x w = ceil(H / 16) x ceil(W / 16) cells,
D_d depth bins, D width.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch
from torch import Tensor, nn

from fsbench.cameras.geometry import invert_pose
from fsbench.cameras.reader import CameraFrames
from fsbench.errors import ConfigError, DataError
from fsbench.models.foresight.backbone import BACKBONES, ResNet, StrideNeck
from fsbench.models.foresight.petr_pe import (
    PositionEmbedding3D,
    cell_centres,
    frustum_points,
    lid_depths,
    out_of_range_mask,
)
from fsbench.models.foresight.scene_encoder import SceneTokens, normalise_points
from fsbench.models.foresight.weights import load_weights
from fsbench.typing import FloatArray

STRIDE_PX: Final[int] = 16
"""The stride of the feature map the tokens come from (the neck's output, ResNet's C4)."""


@dataclasses.dataclass(frozen=True)
class ImageEncoderConfig:
    """The image scene encoder. Defaults are StreamPETR's r50 config (ResNet-50, D 256, 64 LID bins
    from 1 m to 61.2 m, position range +-61.2 m x +-61.2 m x +-10 m, featurized PE, ImageNet
    pixel statistics in 0-255 units, RGB).

    ``backbone_weights``: a local .safetensors or torch state-dict file (read with
    ``weights_only=True``) loaded into the backbone, with ``backbone_weights_prefix`` stripped from
    its keys (``img_backbone.`` for a StreamPETR checkpoint; "" for torchvision's); None keeps the
    random initialisation. ``norm_eval`` freezes BatchNorm statistics (StreamPETR does, with
    pretrained weights); ``frozen_stages`` k >= 0 freezes the stem and the first k stages.
    """

    backbone: str = "resnet50"
    width: int = 256
    depth_bins: int = 64
    depth_min_m: float = 1.0
    depth_max_m: float = 61.2
    position_range_m: tuple[float, ...] = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
    mask_out_of_range: bool = False
    featurized_pe: bool = True
    norm_eval: bool = False
    frozen_stages: int = -1
    pixel_mean: tuple[float, float, float] = (123.675, 116.28, 103.53)
    pixel_std: tuple[float, float, float] = (58.395, 57.12, 57.375)
    channels_last: bool = False
    backbone_weights: str | None = None
    backbone_weights_prefix: str = ""

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ConfigError(f"backbone must be one of {', '.join(BACKBONES)} (resnet18 for the CPU, resnet50 as "
                              f"the paper), got {self.backbone!r}")
        for name, lo in (("width", 1), ("depth_bins", 1), ("frozen_stages", -1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < lo:
                raise ConfigError(f"{name} must be an integer >= {lo}, got {value!r}")
        if self.frozen_stages > 4:
            raise ConfigError(f"frozen_stages must be -1 (none) to 4 (every stage), got {self.frozen_stages!r}")
        for name in ("depth_min_m", "depth_max_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a finite number of metres > 0 (PETR: 1 and 61.2), got {value!r}")
        if self.depth_max_m <= self.depth_min_m:
            raise ConfigError(f"depth_max_m must exceed depth_min_m (PETR: 61.2 > 1), got {self.depth_max_m!r} <= "
                              f"{self.depth_min_m!r}")
        rng = tuple(self.position_range_m)
        if len(rng) != 6 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in rng) \
                or not all(rng[i] < rng[i + 3] for i in range(3)):
            raise ConfigError(f"position_range_m must be 6 finite numbers [x0, y0, z0, x1, y1, z1] in metres with "
                              f"x0 < x1, y0 < y1, z0 < z1 (PETR: [-61.2, -61.2, -10, 61.2, 61.2, 10]), got {rng!r}")
        object.__setattr__(self, "position_range_m", tuple(float(v) for v in rng))
        for name in ("pixel_mean", "pixel_std"):
            values = tuple(getattr(self, name))
            if len(values) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values) \
                    or (name == "pixel_std" and min(values) <= 0):
                raise ConfigError(f"{name} must be 3 finite numbers (R, G, B, 0-255 units{'; > 0' * (name == 'pixel_std')}"
                                  f"; ImageNet's by default), got {values!r}")
            object.__setattr__(self, name, tuple(float(v) for v in values))
        for name in ("mask_out_of_range", "featurized_pe", "norm_eval", "channels_last"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.backbone_weights is not None and not (isinstance(self.backbone_weights, str) and self.backbone_weights):
            raise ConfigError(f"backbone_weights must be a file path or null (random initialisation), got "
                              f"{self.backbone_weights!r}")
        if not isinstance(self.backbone_weights_prefix, str):
            raise ConfigError(f"backbone_weights_prefix must be a string ('' or e.g. 'img_backbone.'), got "
                              f"{self.backbone_weights_prefix!r}")

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        for name in ("position_range_m", "pixel_mean", "pixel_std"):
            out[name] = list(out[name])
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ImageEncoderConfig:
        """The config of a JSON object (``to_json``); an unknown field is a ConfigError naming it."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"image encoder: unknown field {unknown[0]!r}; fields are {', '.join(sorted(known))}")
        values = dict(data)
        for name in ("position_range_m", "pixel_mean", "pixel_std"):
            if isinstance(values.get(name), list):
                values[name] = tuple(values[name])
        return cls(**values)


@dataclasses.dataclass(frozen=True)
class CameraFrame:
    """The camera images of one frame, batched: images (B, N, 3, H, W) uint8 or float in 0-255
    units (RGB), ego2img (B, N, 4, 4) the current ego frame -> homogeneous pixels
    (u d, v d, d, 1) of each (augmented) input image, last row (0, 0, 0, 1)."""

    images: Tensor
    ego2img: Tensor

    def check(self) -> None:
        """Raise ``DataError`` on inconsistent shapes or non-finite matrices."""
        im, m = self.images, self.ego2img
        if im.ndim != 5 or im.shape[2] != 3:
            raise DataError(f"camera images: expected (B, N, 3, H, W), got {tuple(im.shape)}")
        if m.shape != im.shape[:2] + (4, 4):
            raise DataError(f"camera ego2img: expected {tuple(im.shape[:2]) + (4, 4)}, got {tuple(m.shape)}")
        if not bool(torch.isfinite(m).all()):
            raise DataError("camera ego2img: a matrix has a non-finite value")


def ego_to_image(frames: CameraFrames) -> FloatArray:
    """ego2img (S, C, 4, 4) of ``read_cameras``' frames: points of the key frame's ego frame (the
    LIDAR_TOP row's ego pose, the frame fsbench's boxes are in) -> homogeneous pixels,
    ``lidar2img @ lidar2ego^-1``."""
    return frames.lidar2img @ invert_pose(frames.lidar2ego)[:, None]


class ImageSceneEncoder(nn.Module):
    """``CameraFrame`` -> ``SceneTokens`` (module docstring); ``width`` = ``config.width``."""

    def __init__(self, config: ImageEncoderConfig) -> None:
        super().__init__()
        self.config, self.width = config, config.width
        self.backbone = ResNet(config.backbone, norm_eval=config.norm_eval, frozen_stages=config.frozen_stages)
        if config.backbone_weights is not None:
            load_weights(self.backbone, Path(config.backbone_weights), prefix=config.backbone_weights_prefix)
        self.neck = StrideNeck(self.backbone.channels, config.width)
        self.position = PositionEmbedding3D(config.depth_bins, config.width, config.featurized_pe)
        self.register_buffer("pixel_mean", torch.tensor(config.pixel_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(config.pixel_std).view(1, 3, 1, 1), persistent=False)
        if config.channels_last:
            self.backbone.to(memory_format=torch.channels_last)

    def features(self, images: Tensor) -> Tensor:
        """Images (B, N, 3, H, W) 0-255 -> stride-16 features (B, N, D, h, w)."""
        b, n = images.shape[:2]
        x = (images.flatten(0, 1).to(self.pixel_mean.dtype) - self.pixel_mean) / self.pixel_std
        if self.config.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        feat = self.neck(*self.backbone(x))
        return feat.reshape(b, n, *feat.shape[1:])

    def frustum(self, ego2img: Tensor, height: int, width: int) -> Tensor:
        """Frustum points (B, N, h, w, D_d, 3) float64 metres in the ego frame of an h x w stride-16
        map of images whose ego -> image matrices are ``ego2img`` (B, N, 4, 4)."""
        c, dev = self.config, ego2img.device
        img2ego = torch.linalg.inv(ego2img.to(torch.float64))
        centres = cell_centres(height, width, STRIDE_PX, device=dev)
        depths = lid_depths(c.depth_bins, c.depth_min_m, c.depth_max_m, device=dev)
        return frustum_points(img2ego, centres, depths)

    def forward(self, frame: CameraFrame) -> SceneTokens:
        """``CameraFrame`` (B, N, 3, H, W), (B, N, 4, 4) -> ``SceneTokens`` (B, N h w, D), (B, N h w, 3),
        (B, N h w)."""
        frame.check()
        c = self.config
        feat = self.features(frame.images).permute(0, 1, 3, 4, 2)  # (B, N, h, w, D)
        b, n, h, w, d = feat.shape
        points = self.frustum(frame.ego2img, h, w)
        unit = normalise_points(points, c.position_range_m)
        pe = self.position(unit, feat if c.featurized_pe else None)
        tokens = (feat + pe).reshape(b, n * h * w, d)
        positions = points.mean(-2).to(tokens.dtype).reshape(b, n * h * w, 3)
        if c.mask_out_of_range:
            valid = ~out_of_range_mask(unit).reshape(b, n * h * w)
            tokens = torch.where(valid[..., None], tokens, torch.zeros((), dtype=tokens.dtype, device=tokens.device))
            positions = torch.where(valid[..., None], positions, torch.zeros((), dtype=positions.dtype,
                                                                           device=positions.device))
        else:
            valid = torch.ones(b, n * h * w, dtype=torch.bool, device=tokens.device)
        return SceneTokens(tokens=tokens, positions=positions, valid=valid)


def camera_frame(images: np.ndarray, ego2img: FloatArray, device: torch.device | str = "cpu") -> CameraFrame:
    """A ``CameraFrame`` of uint8 images (B, N, H, W, 3) (as decoded) and ego2img (B, N, 4, 4)."""
    im = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 1, 4, 2, 3).to(device)
    return CameraFrame(images=im, ego2img=torch.as_tensor(np.asarray(ego2img, dtype=np.float64), device=device))


__all__ = ["STRIDE_PX", "CameraFrame", "ImageEncoderConfig", "ImageSceneEncoder", "camera_frame", "ego_to_image"]
