"""Augmentation keeps the geometry consistent: a 3-D point projects, through the augmented
matrices, to where the augmented image shows it; global rotation/scale moves boxes, projections
and ego poses together, so the ego motion between frames still maps points to points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fsbench.cameras.geometry import camera_rotation, intrinsic_4x4, invert_pose, pose_matrix
from fsbench.errors import ConfigError
from fsbench.models.foresight.augment import (
    ImageAug,
    ImageAugConfig,
    apply_image_aug,
    augment_projection,
    draw_global_aug,
    draw_image_aug,
    global_boxes,
    global_ego_pose,
    global_matrix,
    global_projection,
)

W, H = 400, 225


def _ego2img() -> np.ndarray:
    """A front camera 1.5 m up, f 300 px, principal point at the image centre."""
    k = np.array([[300.0, 0.0, W / 2], [0.0, 300.0, H / 2], [0.0, 0.0, 1.0]])
    cam2ego = pose_matrix(np.array([1.0, 0.0, 1.5]), camera_rotation(np.array(0.0)))
    return intrinsic_4x4(k) @ invert_pose(cam2ego)


def _project(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    h = m @ np.append(p, 1.0)
    return h[:2] / h[2]


def _spot(u: float, v: float, w: int = W, h: int = H, sigma: float = 3.0) -> np.ndarray:
    """A Gaussian spot centred at continuous pixel (u, v) (pixel centres at i + 0.5)."""
    x = np.arange(w) + 0.5
    y = np.arange(h) + 0.5
    g = np.exp(-((x[None, :] - u) ** 2 + (y[:, None] - v) ** 2) / (2 * sigma**2))
    img = np.round(255 * g).astype(np.uint8)
    return np.repeat(img[..., None], 3, -1)


def _centroid(img: np.ndarray) -> np.ndarray:
    g = img[..., 0].astype(np.float64)
    g = np.where(g > 20, g, 0.0)
    ys, xs = np.mgrid[: g.shape[0], : g.shape[1]]
    return np.array([(g * (xs + 0.5)).sum(), (g * (ys + 0.5)).sum()]) / g.sum()


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_point_projects_where_the_augmented_image_shows_it(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cfg = ImageAugConfig(final_height_px=96, final_width_px=160, resize_min=0.45, resize_max=0.6, flip_prob=0.5)
    m = _ego2img()
    # a point ahead whose augmented pixel stays well inside the crop
    aug = draw_image_aug(rng, cfg, W, H)
    for _ in range(100):
        p = np.array([rng.uniform(8, 20), rng.uniform(-3, 3), rng.uniform(-1, 1.5)])
        want = _project(augment_projection(m, aug.matrix()), p)
        if 12 < want[0] < 148 and 12 < want[1] < 84:
            break
    img = apply_image_aug(_spot(*_project(m, p)), aug)
    assert img.shape == (96, 160, 3) and img.dtype == np.uint8
    assert np.abs(_centroid(img) - want).max() < 0.15


def test_crop_and_flip_move_pixels_exactly() -> None:
    rng = np.random.default_rng(0)
    src = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    aug = ImageAug(W, H, W, H, 17, 40, 100, 80, True)
    out = apply_image_aug(src, aug)
    a = aug.matrix()
    for i, j in [(0, 0), (37, 11), (99, 79)]:  # augmented column i, row j: its centre comes from the source
        back = np.linalg.solve(a, np.array([i + 0.5, j + 0.5, 1.0]))
        assert np.array_equal(out[j, i], src[int(back[1]), int(back[0])])


def test_evaluation_transform_and_streampetr_sizes() -> None:
    cfg = ImageAugConfig()
    aug = draw_image_aug(None, cfg, 1600, 900)
    # mean resize 0.465: 744 x 418, bottom crop of 256 rows, centre 704 columns, no flip
    assert (aug.resized_width_px, aug.resized_height_px) == (744, 418)
    assert (aug.crop_x_px, aug.crop_y_px, aug.flip) == (20, 162, False)
    assert np.allclose(aug.matrix(), [[744 / 1600, 0, -20], [0, 418 / 900, -162], [0, 0, 1]])
    assert draw_global_aug(None, cfg) == (0.0, 1.0)
    rng = np.random.default_rng(7)
    draws = [draw_image_aug(rng, cfg, 1600, 900) for _ in range(50)]
    # below a resize of 0.44 the resized image is narrower than 704: the crop starts at 0 and the rest is black
    assert all(0 <= d.crop_x_px <= max(0, d.resized_width_px - 704) and d.resized_height_px - d.crop_y_px == 256
               for d in draws)
    narrow = next(d for d in draws if d.resized_width_px < 704)
    out = apply_image_aug(np.full((900, 1600, 3), 200, np.uint8), narrow)
    black = (out == 0).all(axis=(0, 2))
    assert out.shape == (256, 704, 3) and black.sum() == 704 - narrow.resized_width_px
    assert (out[:, ~black] == 200).all() and black[-1 if not narrow.flip else 0]
    assert 0 < sum(d.flip for d in draws) < 50
    assert draws[0] == draw_image_aug(np.random.default_rng(7), cfg, 1600, 900)


def test_global_rotation_and_scale_are_consistent() -> None:
    theta, s = math.radians(20.0), 1.04
    g = global_matrix(theta, s)
    m = _ego2img()
    p = np.array([12.0, 2.0, 0.5])
    p_aug = (g @ np.append(p, 1.0))[:3]
    # the camera sees the moved scene at the same pixel
    assert np.abs(_project(global_projection(m, theta, s), p_aug) - _project(m, p)).max() < 1e-9
    # a box: centre, size, yaw and velocity move with the frame
    c, size, yaw, vel = global_boxes(p[None], np.array([[2.0, 4.5, 1.6]]), np.array([3.0]), np.array([[1.0, -2.0]]),
                                     theta, s)
    assert np.allclose(c[0], p_aug) and np.allclose(size, [[2.08, 4.68, 1.664]])
    assert yaw[0] == pytest.approx(3.0 + theta - 2 * math.pi)
    assert np.allclose(vel[0], s * np.array([math.cos(theta) + 2 * math.sin(theta), math.sin(theta) - 2 * math.cos(theta)]))


def test_ego_motion_stays_right_under_one_clip_draw() -> None:
    theta, s = math.radians(-15.0), 0.96
    g = global_matrix(theta, s)
    poses = pose_matrix(np.array([[100.0, 50.0, 0.0], [104.0, 51.5, 0.1]]),
                        np.array([[math.cos(0.2), 0, 0, math.sin(0.2)], [math.cos(0.25), 0, 0, math.sin(0.25)]]))
    landmark = np.array([120.0, 60.0, 1.0, 1.0])  # a static global point
    local = [invert_pose(poses[i]) @ landmark for i in range(2)]  # seen in each frame
    aug = global_ego_pose(poses, theta, s)
    # the augmented poses are rigid
    for r in aug[:, :3, :3]:
        assert np.allclose(r @ r.T, np.eye(3)) and np.linalg.det(r) == pytest.approx(1.0)
    # the augmented point of frame 0, moved by the augmented ego motion, is frame 1's augmented point
    moved = invert_pose(aug[1]) @ aug[0] @ (g @ local[0])
    assert np.abs(moved - g @ local[1]).max() < 1e-9


@pytest.mark.parametrize(("change", "message"), [
    ({"final_width_px": 0}, "final_width_px must be an integer >= 1"),
    ({"resize_min": 0.7}, "resize_min <= resize_max"),
    ({"flip_prob": 1.5}, "flip_prob must be in"),
    ({"rot_max_deg": -1.0}, "rot_max_deg must be in"),
    ({"scale_min": float("nan")}, "scale_min must be a finite number"),
])
def test_config_refusals(change: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        ImageAugConfig(**change)


def test_image_of_the_wrong_size_is_refused() -> None:
    aug = draw_image_aug(None, ImageAugConfig(final_height_px=10, final_width_px=10), 100, 50)
    with pytest.raises(ValueError, match="drawn for 100 x 50"):
        apply_image_aug(np.zeros((40, 100, 3), np.uint8), aug)
