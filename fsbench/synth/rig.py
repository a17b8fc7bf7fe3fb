"""The sensor rig of the synthetic car: channels, mountings, camera intrinsics, and when each
sensor's key frames fire.

Cameras are mounted level and their calibrations are in nuScenes' optical convention (x right,
y down, z forward: :func:`fsbench.cameras.geometry.camera_rotation`); the lidar and the radars
are yaw-only rotations, as before.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from fsbench.cameras.geometry import camera_rotation, scale_intrinsic
from fsbench.geometry import yaw_to_quaternion
from fsbench.synth.tokens import stream_seed
from fsbench.synth.world import LIDAR_OFFSET_M

# channel, modality, rate (Hz), translation in the ego frame, yaw of the sensor in the ego frame
SENSORS: Final[tuple[tuple[str, str, float, tuple[float, float, float], float], ...]] = (
    ("CAM_FRONT", "camera", 12.0, (1.70, 0.02, 1.51), 0.0),
    ("CAM_FRONT_RIGHT", "camera", 12.0, (1.55, -0.49, 1.49), -0.96),
    ("CAM_BACK_RIGHT", "camera", 12.0, (1.04, -0.48, 1.56), -1.96),
    ("CAM_BACK", "camera", 12.0, (0.03, 0.00, 1.57), np.pi),
    ("CAM_BACK_LEFT", "camera", 12.0, (1.05, 0.48, 1.56), 1.96),
    ("CAM_FRONT_LEFT", "camera", 12.0, (1.52, 0.49, 1.51), 0.96),
    ("LIDAR_TOP", "lidar", 20.0, LIDAR_OFFSET_M, -np.pi / 2),
    ("RADAR_FRONT", "radar", 13.0, (3.41, 0.0, 0.5), 0.0),
    ("RADAR_FRONT_LEFT", "radar", 13.0, (2.42, 0.80, 0.78), 1.54),
    ("RADAR_FRONT_RIGHT", "radar", 13.0, (2.42, -0.80, 0.78), -1.54),
    ("RADAR_BACK_LEFT", "radar", 13.0, (-0.56, 0.61, 0.53), 3.08),
    ("RADAR_BACK_RIGHT", "radar", 13.0, (-0.56, -0.61, 0.53), -3.08),
)
CAMERA_INTRINSIC: Final[list[list[float]]] = [[1266.42, 0.0, 816.27], [0.0, 1266.42, 491.51], [0.0, 0.0, 1.0]]
CAMERA_BACK_INTRINSIC: Final[list[list[float]]] = [[809.22, 0.0, 829.22], [0.0, 809.22, 481.77], [0.0, 0.0, 1.0]]
"""CAM_BACK's wider lens (as the real car's: about 90 degrees across, the others 65)."""
CAMERA_CHANNELS: Final[tuple[str, ...]] = tuple(s[0] for s in SENSORS if s[1] == "camera")


def camera_intrinsic(channel: str, scale: float = 1.0) -> list[list[float]]:
    """The intrinsics of a camera of the rig, for images resized by ``scale``."""
    full = CAMERA_BACK_INTRINSIC if channel == "CAM_BACK" else CAMERA_INTRINSIC
    return full if scale == 1.0 else scale_intrinsic(np.array(full), scale).tolist()


def sensor_rotations() -> list[list[float]]:
    """Sensor -> ego rotations (w, x, y, z) of :data:`SENSORS` as ``calibrated_sensor.json``
    holds them (8 decimals)."""
    yaw = np.array([s[4] for s in SENSORS])
    camera = np.array([s[1] == "camera" for s in SENSORS])
    return np.round(np.where(camera[:, None], camera_rotation(yaw), yaw_to_quaternion(yaw)), 8).tolist()


def sensor_key_offsets(seed: int, k: int) -> np.ndarray:
    """Time (s) of each sensor's key frames after the sample's (LIDAR_TOP) time in scene ``k``
    (:data:`SENSORS` order): within 40 ms, the same for every sample of the scene."""
    rng = np.random.default_rng(stream_seed(seed, "sensors", k))
    return np.array([0.0 if s[0] == "LIDAR_TOP" else float(rng.uniform(-0.04, 0.04)) for s in SENSORS])


def ego_pose_values(xy: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego pose translations (n, 3) and rotations (n, 4) as ``ego_pose.json`` holds them."""
    return np.round(np.column_stack([xy, np.zeros(len(xy))]), 6), np.round(yaw_to_quaternion(yaw), 9)
