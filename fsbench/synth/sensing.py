"""Visibility and lidar/radar point counts from distance and bird's-eye-view occlusion.

For each annotated box, ``RAYS`` rays from the lidar sweep its angular extent; along a ray, a
nearer box hides the part of the box below the line from the sensor over the nearer box's top.
The visible fraction drives the lidar point count (proportional to the apparent area over
distance), the radar count (metal objects only) and the camera visibility bin.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from fsbench.geometry import box_corners_2d, wrap_angle
from fsbench.nuscenes.categories import VISIBILITY_BOUNDS

RAYS: Final[int] = 12
LIDAR_DENSITY: Final[float] = 9000.0
"""Points per (metre of height x radian of extent) at 1 m, before the distance fall-off."""
LIDAR_MAX_RANGE_M: Final[float] = 80.0
SENSOR_HEIGHT_M: Final[float] = 1.84


def visible_fraction(sensor_xy: np.ndarray, center: np.ndarray, size: np.ndarray,
                     yaw: np.ndarray, opacity: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Occlusion of boxes seen from ``sensor_xy`` (2,).

    ``center`` (N, 2), ``size`` (N, 3) as (w, l, h), ``yaw`` (N,), ``opacity`` (N,) the share of
    rays a box stops where it is in the way (vehicles have windows). Returns the visible fraction
    (N,), the distance (N,) and the angular half-extent (N,) in radians.
    """
    n = len(center)
    rel = center - sensor_xy[None]
    dist = np.linalg.norm(rel, axis=1)
    bearing = np.arctan2(rel[:, 1], rel[:, 0])
    corners = box_corners_2d(center, size[:, 1], size[:, 0], yaw) - sensor_xy[None, None]
    corner_bearing = np.arctan2(corners[..., 1], corners[..., 0])
    half = np.abs(wrap_angle(corner_bearing - bearing[:, None])).max(axis=1)
    half = np.where(dist < 0.5, np.pi, half)
    if n == 0:
        return np.zeros(0), dist, half
    near = np.linalg.norm(corners, axis=2).min(axis=1)  # nearest corner distance
    offsets = np.linspace(-0.9, 0.9, RAYS)
    rays = (bearing[:, None] + half[:, None] * offsets[None]).ravel()  # (N*R,)
    # a ray is inside box j's angular extent when cos(ray - bearing_j) > cos(half_j)
    ray_dir = np.stack([np.cos(rays), np.sin(rays)], 1)
    box_dir = np.stack([np.cos(bearing), np.sin(bearing)], 1)
    covers = ((ray_dir @ box_dir.T) > np.cos(np.minimum(half, np.pi))[None]).reshape(n, RAYS, n)
    # occluder j (centre nearer than i's nearest corner) hides i below the height where the line
    # from the sensor over j's top meets i: a low box hides only the bottom of a tall one
    closer = (dist[None, :] < near[:, None]) & ~np.eye(n, dtype=bool)  # (N, N)
    h_i, h_j = size[:, None, 2], size[None, :, 2]
    shadow = SENSOR_HEIGHT_M + (h_j - SENSOR_HEIGHT_M) * dist[:, None] / np.maximum(dist[None, :], 0.5)
    hidden = np.where(closer, np.clip(shadow / h_i, 0.0, 1.0), 0.0) * opacity[None, :]  # (N, N)
    blocked = (covers * hidden[:, None, :]).max(axis=2)  # (N, R)
    return 1.0 - blocked.mean(axis=1), dist, half


def point_counts(rng: np.random.Generator, visible: np.ndarray, dist: np.ndarray, half: np.ndarray,
                 height: np.ndarray, is_vehicle: np.ndarray, speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lidar and radar point counts (N,) each, Poisson around the expected counts."""
    d = np.maximum(dist, 1.0)
    lam = LIDAR_DENSITY * height * 2.0 * half * visible / d * np.exp(-d / 150.0)
    lam = np.where(dist < LIDAR_MAX_RANGE_M, lam, 0.0)
    lidar = rng.poisson(lam)
    lam_r = np.where(is_vehicle & (dist < 100.0), (1.0 + 3.0 * (speed > 0.5)) * visible, 0.0)
    radar = rng.poisson(lam_r)
    return lidar.astype(np.int64), radar.astype(np.int64)


def camera_visibility(rng: np.random.Generator, visible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera visible fraction (N,) and its nuScenes visibility token ('1'..'4') (N,)."""
    # the six cameras look from several points around the car, so they see more of a partly
    # hidden object than the single lidar does: a square-root calibration of the lidar fraction
    cam = np.clip(np.sqrt(visible) + rng.normal(0.0, 0.07, len(visible)), 0.0, 1.0)
    return cam, visibility_tokens(cam)


def visibility_tokens(fraction: np.ndarray) -> np.ndarray:
    """nuScenes visibility tokens (N,) '1'..'4' of visible fractions (N,): [0, 0.4), [0.4, 0.6),
    [0.6, 0.8), [0.8, 1]."""
    bins = np.digitize(fraction, VISIBILITY_BOUNDS[1:-1], right=False) + 1
    return bins.astype(str).astype(object)
