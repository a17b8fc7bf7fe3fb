"""Camera geometry of a nuScenes dataroot, as pure array functions.

Frames (nuScenes conventions):

- a camera's *optical* frame: x right, y down, z forward (the depth); a ``calibrated_sensor``
  row holds the camera -> ego transform (``translation``, ``rotation`` as w, x, y, z);
- the ego frame: x forward, y left, z up; an ``ego_pose`` row holds ego -> global;
- image coordinates (u, v) in pixels, ``(u, v, 1) ~ K @ X`` for a point X of the optical frame
  (the devkit's ``view_points(..., normalize=True)``). The pixel in column i and row j covers
  [i, i + 1) x [j, j + 1), its centre at (i + 0.5, j + 0.5): the convention under which resizing
  an image by a factor s multiplies the first two rows of K by s exactly.

Poses are 4 x 4 homogeneous matrices (float64) that map points of the first frame named into the
second: ``sensor2ego @ (x, y, z, 1)``.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from fsbench.geometry import quaternion_multiply, quaternion_to_matrix, yaw_to_quaternion
from fsbench.typing import FloatArray

OPTICAL_TO_EGO: Final[np.ndarray] = np.array([0.5, -0.5, 0.5, -0.5])
"""Rotation (w, x, y, z) from the optical frame of a camera looking along the ego's +x to the
ego frame: the camera's x axis is the ego's -y, its y axis the ego's -z, its z axis the ego's +x."""


def camera_rotation(yaw: FloatArray) -> FloatArray:
    """Camera -> ego rotations (N, 4) of cameras mounted level, looking along ego yaw ``yaw`` (N,)
    (counter-clockwise from the ego's +x): the mounting yaw composed with :data:`OPTICAL_TO_EGO`."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return quaternion_multiply(yaw_to_quaternion(yaw), np.broadcast_to(OPTICAL_TO_EGO, yaw.shape + (4,)))


def pose_matrix(translation: FloatArray, rotation: FloatArray) -> FloatArray:
    """Homogeneous transforms (..., 4, 4) from translations (..., 3) and unit quaternions
    (..., 4) (w, x, y, z), as the devkit's ``transform_matrix(translation, Quaternion(rotation))``."""
    translation = np.asarray(translation, dtype=np.float64)
    rot = quaternion_to_matrix(np.asarray(rotation, dtype=np.float64))
    out = np.zeros(translation.shape[:-1] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def invert_pose(pose: FloatArray) -> FloatArray:
    """Inverses (..., 4, 4) of rigid transforms (..., 4, 4): ``[R^T, -R^T t]``, as the devkit's
    ``transform_matrix(..., inverse=True)``."""
    pose = np.asarray(pose, dtype=np.float64)
    rot_t = np.swapaxes(pose[..., :3, :3], -1, -2)
    out = np.zeros_like(pose)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rot_t, pose[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def intrinsic_4x4(intrinsic: FloatArray) -> FloatArray:
    """The intrinsics (..., 3, 3) padded into the identity (..., 4, 4) (the devkit's and
    mmdet3d's ``viewpad``)."""
    intrinsic = np.asarray(intrinsic, dtype=np.float64)
    out = np.broadcast_to(np.eye(4), intrinsic.shape[:-2] + (4, 4)).copy()
    out[..., :3, :3] = intrinsic
    return out


def scale_intrinsic(intrinsic: FloatArray, scale: float) -> FloatArray:
    """Intrinsics (..., 3, 3) of the image resized by ``scale``: the first two rows times ``scale``."""
    out = np.array(intrinsic, dtype=np.float64)
    out[..., :2, :] *= scale
    return out


def lidar_to_image(lidar2ego: FloatArray, lidar_ego2global: FloatArray, camera_ego2global: FloatArray,
                   camera2ego: FloatArray, intrinsic: FloatArray) -> FloatArray:
    """``lidar2img`` (..., 4, 4): points of a key frame's LIDAR_TOP frame to homogeneous pixels
    of a camera, ``(u d, v d, d, 1) = lidar2img @ (x, y, z, 1)`` with d the depth.

    The chain of mmdet3d's nuScenes converter (``obtain_sensor2top``) and StreamPETR:
    lidar -> ego (``lidar2ego``, the lidar's calibration) -> global (``lidar_ego2global``, the
    lidar row's ego pose) -> ego at the camera's time (``camera_ego2global``, inverted) ->
    camera (``camera2ego``, inverted) -> pixels (``intrinsic`` (..., 3, 3), padded to 4 x 4).
    Every pose argument is (..., 4, 4) and broadcasts.
    """
    lidar2global = np.asarray(lidar_ego2global) @ np.asarray(lidar2ego)
    global2camera = invert_pose(camera2ego) @ invert_pose(camera_ego2global)
    return intrinsic_4x4(intrinsic) @ global2camera @ lidar2global


def transform_points(pose: FloatArray, points: FloatArray) -> FloatArray:
    """Points (..., N, 3) mapped by the rigid transforms (..., 4, 4)."""
    pose = np.asarray(pose, dtype=np.float64)
    return np.einsum("...ij,...nj->...ni", pose[..., :3, :3], points) + pose[..., None, :3, 3]


def project_points(points: FloatArray, intrinsic: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Pixels (..., N, 2) and depths (..., N) of points (..., N, 3) of the optical frame (the
    devkit's ``view_points(points.T, K, normalize=True)``; meaningless for depth <= 0)."""
    homo = np.einsum("...ij,...nj->...ni", np.asarray(intrinsic, dtype=np.float64), points)
    depth = homo[..., 2]
    return homo[..., :2] / depth[..., None], depth


__all__ = [
    "OPTICAL_TO_EGO",
    "camera_rotation",
    "intrinsic_4x4",
    "invert_pose",
    "lidar_to_image",
    "pose_matrix",
    "project_points",
    "scale_intrinsic",
    "transform_points",
]
