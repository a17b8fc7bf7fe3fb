"""Training-time augmentation of camera frames, with the geometry kept consistent (StreamPETR's
``ResizeCropFlipRotImage`` and ``GlobalRotScaleTransImage``), as pure functions.

Image augmentation (per image): resize by (s_x, s_y) (the exact ratios of the resized size to
the source size), crop the window at (x0, y0) of the final size, optionally flip left-right. In
the pixel convention of :mod:`fsbench.cameras.geometry` (pixel i covers [i, i + 1)) a point at
(u, v) moves to

    u' = s_x u - x0 (flipped: W_f - (s_x u - x0)),   v' = s_y v - y0,

a 3 x 3 matrix A on (u, v, 1) that multiplies the intrinsics, so ``ego2img' = pad(A) ego2img``.
The 3-D scene is unchanged: boxes, ego poses and the memory's ego motion stay as they are.

Global augmentation (per clip): the ego frame of every frame of a clip is rotated about z by
theta and scaled by s, p' = G p with G = s R_z(theta). Then ``ego2img' = ego2img G^-1``, boxes
are rotated and scaled (centres G c, sizes s, yaw + theta, velocities s R v), and the ego poses
become rigid again in a global frame scaled by s: ego2global' = (R_e R^T, s t_e) for
ego2global = (R_e, t_e). Drawing one G per clip keeps the memory's ego motion right: a static
point seen at p'_1 in one frame maps through ego2global'_1 and ego2global'_2^-1 to its p'_2 in
the next.

Shapes: ``...`` leading dimensions; images (H, W, 3) uint8.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from PIL import Image

from fsbench.errors import ConfigError
from fsbench.typing import FloatArray


@dataclasses.dataclass(frozen=True)
class ImageAugConfig:
    """StreamPETR's r50 config by default: from 1600 x 900 (any source), a resize in
    [resize_min, resize_max] (0.38-0.55), a bottom crop of final_height_px x final_width_px
    (256 x 704) at a random column, a flip with probability flip_prob; at evaluation the mean
    resize, the centre column, no flip. Global: rotation uniform in +-rot_max_deg (22.5), scale
    uniform in [scale_min, scale_max] (0.95-1.05)."""

    final_height_px: int = 256
    final_width_px: int = 704
    resize_min: float = 0.38
    resize_max: float = 0.55
    flip_prob: float = 0.5
    rot_max_deg: float = 22.5
    scale_min: float = 0.95
    scale_max: float = 1.05

    def __post_init__(self) -> None:
        for name in ("final_height_px", "final_width_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name} must be an integer >= 1 pixel (256 x 704 as StreamPETR), got {value!r}")
        for name in ("resize_min", "resize_max", "scale_min", "scale_max"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {value!r}")
        if self.resize_min > self.resize_max or self.scale_min > self.scale_max:
            raise ConfigError(f"resize_min <= resize_max and scale_min <= scale_max are required, got "
                              f"{self.resize_min}..{self.resize_max} and {self.scale_min}..{self.scale_max}")
        if not (isinstance(self.flip_prob, (int, float)) and 0 <= self.flip_prob <= 1):
            raise ConfigError(f"flip_prob must be in [0, 1] (0.5 to flip half the images), got {self.flip_prob!r}")
        if not (isinstance(self.rot_max_deg, (int, float)) and 0 <= self.rot_max_deg <= 180):
            raise ConfigError(f"rot_max_deg must be in [0, 180] degrees (22.5 as StreamPETR), got {self.rot_max_deg!r}")


@dataclasses.dataclass(frozen=True)
class ImageAug:
    """One image's draw: resized size (resized_width_px, resized_height_px) of a source
    (source_width_px, source_height_px), crop origin (crop_x_px, crop_y_px), final size, flip."""

    source_width_px: int
    source_height_px: int
    resized_width_px: int
    resized_height_px: int
    crop_x_px: int
    crop_y_px: int
    final_width_px: int
    final_height_px: int
    flip: bool

    def matrix(self) -> FloatArray:
        """A (3, 3): source pixel (u, v, 1) -> augmented pixel (u', v', 1) (module docstring)."""
        sx = self.resized_width_px / self.source_width_px
        sy = self.resized_height_px / self.source_height_px
        a = np.array([[sx, 0.0, -self.crop_x_px], [0.0, sy, -self.crop_y_px], [0.0, 0.0, 1.0]])
        if self.flip:
            a = np.array([[-1.0, 0.0, self.final_width_px], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ a
        return a


def draw_image_aug(rng: np.random.Generator | None, config: ImageAugConfig, source_width_px: int,
                   source_height_px: int) -> ImageAug:
    """One image's augmentation: random with ``rng`` (training), the evaluation transform with None
    (mean resize, centre column, no flip). Resize r, resized size (int(W r), int(H r)), bottom
    crop (y0 = resized H - final H), x0 uniform in [0, resized W - final W] (StreamPETR's
    ``_sample_augmentation`` with ``bot_pct_lim`` (0, 0))."""
    c = config
    if rng is None:
        r = (c.resize_min + c.resize_max) / 2
    else:
        r = float(rng.uniform(c.resize_min, c.resize_max))
    new_w, new_h = int(source_width_px * r), int(source_height_px * r)
    y0 = new_h - c.final_height_px
    span = max(0, new_w - c.final_width_px)
    x0 = span // 2 if rng is None else int(rng.integers(0, span + 1))
    flip = False if rng is None else bool(rng.random() < c.flip_prob)
    return ImageAug(source_width_px, source_height_px, new_w, new_h, x0, y0, c.final_width_px, c.final_height_px,
                    flip)


def apply_image_aug(image: np.ndarray, aug: ImageAug) -> np.ndarray:
    """The augmented image (final H, final W, 3) uint8 of ``image`` (H, W, 3) uint8: bilinear resize,
    crop (outside the resized image: zeros), flip."""
    if image.shape[:2] != (aug.source_height_px, aug.source_width_px):
        raise ValueError(f"image is {image.shape[1]} x {image.shape[0]}, the augmentation was drawn for "
                         f"{aug.source_width_px} x {aug.source_height_px}")
    pil = Image.fromarray(image)
    if (aug.resized_width_px, aug.resized_height_px) != (aug.source_width_px, aug.source_height_px):
        pil = pil.resize((aug.resized_width_px, aug.resized_height_px), Image.BILINEAR)
    pil = pil.crop((aug.crop_x_px, aug.crop_y_px, aug.crop_x_px + aug.final_width_px,
                    aug.crop_y_px + aug.final_height_px))
    if aug.flip:
        pil = pil.transpose(Image.FLIP_LEFT_RIGHT)
    return np.asarray(pil)


def augment_projection(frame2img: FloatArray, image_matrix: FloatArray) -> FloatArray:
    """frame2img' (..., 4, 4) = pad(A) @ frame2img for image transforms A (..., 3, 3)."""
    pad = np.broadcast_to(np.eye(4), np.shape(image_matrix)[:-2] + (4, 4)).copy()
    pad[..., :3, :3] = image_matrix
    return pad @ np.asarray(frame2img, dtype=np.float64)


def draw_global_aug(rng: np.random.Generator | None, config: ImageAugConfig) -> tuple[float, float]:
    """(theta rad, scale) of one clip: uniform in +-rot_max_deg and [scale_min, scale_max]; (0, 1)
    with None (evaluation)."""
    if rng is None:
        return 0.0, 1.0
    theta = math.radians(float(rng.uniform(-config.rot_max_deg, config.rot_max_deg)))
    return theta, float(rng.uniform(config.scale_min, config.scale_max))


def global_matrix(theta_rad: float, scale: float) -> FloatArray:
    """G (4, 4) = s R_z(theta) on (x, y, z, 1): p' = G p."""
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    g = np.eye(4)
    g[:3, :3] = scale * np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return g


def global_projection(frame2img: FloatArray, theta_rad: float, scale: float) -> FloatArray:
    """frame2img' (..., 4, 4) = frame2img @ G^-1."""
    return np.asarray(frame2img, dtype=np.float64) @ np.linalg.inv(global_matrix(theta_rad, scale))


def global_boxes(centres: FloatArray, sizes: FloatArray, yaw: FloatArray, velocity: FloatArray, theta_rad: float,
                 scale: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Boxes under G: centres (..., 3) -> G c, sizes (..., 3) -> s sizes, yaw (...) -> yaw + theta
    (wrapped to [-pi, pi)), velocities (..., 2) in x, y -> s R v."""
    g = global_matrix(theta_rad, scale)
    centres = np.asarray(centres, dtype=np.float64) @ g[:3, :3].T
    vel = np.asarray(velocity, dtype=np.float64) @ g[:2, :2].T
    yaw = np.mod(np.asarray(yaw, dtype=np.float64) + theta_rad + math.pi, 2 * math.pi) - math.pi
    return centres, np.asarray(sizes, dtype=np.float64) * scale, yaw, vel


def global_ego_pose(ego2global: FloatArray, theta_rad: float, scale: float) -> FloatArray:
    """ego2global' (..., 4, 4) = S ego2global G^-1 = (R_e R^T, s t_e): rigid poses in a global
    frame scaled by s, under which the ego motion between two frames of a clip maps augmented
    points to augmented points (module docstring)."""
    pose = np.array(ego2global, dtype=np.float64)
    rot_inv = global_matrix(-theta_rad, 1.0)[:3, :3]
    pose[..., :3, :3] = pose[..., :3, :3] @ rot_inv
    pose[..., :3, 3] *= scale
    return pose


__all__ = ["ImageAug", "ImageAugConfig", "apply_image_aug", "augment_projection", "draw_global_aug",
           "draw_image_aug", "global_boxes", "global_ego_pose", "global_matrix", "global_projection"]
