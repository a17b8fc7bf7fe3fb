"""Camera geometry: the optical convention, poses, lidar2img, hand-derived."""

from __future__ import annotations

import numpy as np

from fsbench.cameras.geometry import (
    OPTICAL_TO_EGO,
    camera_rotation,
    intrinsic_4x4,
    invert_pose,
    lidar_to_image,
    pose_matrix,
    project_points,
    scale_intrinsic,
)
from fsbench.geometry import quaternion_to_matrix, yaw_to_quaternion

K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])


def test_a_front_camera_is_the_optical_rotation() -> None:
    assert np.allclose(camera_rotation(np.array([0.0]))[0], [0.5, -0.5, 0.5, -0.5])
    assert np.allclose(OPTICAL_TO_EGO, [0.5, -0.5, 0.5, -0.5])
    rot = quaternion_to_matrix(camera_rotation(np.array([0.0])))[0]  # columns: camera axes in the ego frame
    assert np.allclose(rot[:, 0], [0, -1, 0])  # x right = ego -y
    assert np.allclose(rot[:, 1], [0, 0, -1])  # y down = ego -z
    assert np.allclose(rot[:, 2], [1, 0, 0])  # z forward = ego +x


def test_a_camera_turned_left_looks_along_the_ego_y_axis() -> None:
    rot = quaternion_to_matrix(camera_rotation(np.array([np.pi / 2])))[0]
    assert np.allclose(rot[:, 2], [0, 1, 0])  # looking left
    assert np.allclose(rot[:, 0], [1, 0, 0])  # its right is the ego's front
    assert np.allclose(rot[:, 1], [0, 0, -1])


def test_pose_matrix_and_its_inverse() -> None:
    pose = pose_matrix(np.array([1.0, 2.0, 3.0]), yaw_to_quaternion(np.array(np.pi / 2)))
    assert np.allclose(pose @ [1.0, 0.0, 0.0, 1.0], [1.0, 3.0, 3.0, 1.0])
    assert np.allclose(invert_pose(pose) @ pose, np.eye(4), atol=1e-15)
    stacked = pose_matrix(np.zeros((2, 5, 3)), np.tile([1.0, 0, 0, 0], (2, 5, 1)))
    assert stacked.shape == (2, 5, 4, 4) and np.allclose(stacked, np.eye(4))


def test_intrinsics_scale_and_pad() -> None:
    half = scale_intrinsic(K, 0.5)
    assert np.array_equal(half, [[50.0, 0.0, 25.0], [0.0, 50.0, 20.0], [0.0, 0.0, 1.0]])
    assert np.array_equal(intrinsic_4x4(K)[:3, :3], K) and np.array_equal(intrinsic_4x4(K)[3], [0, 0, 0, 1])


def _front_camera(height_m: float = 1.5) -> np.ndarray:
    return pose_matrix(np.array([1.5, 0.0, height_m]), camera_rotation(np.array([0.0]))[0])


def test_lidar2img_of_a_point_ahead() -> None:
    # lidar at the ego origin; the camera 1.5 m ahead, 1.5 m up; both ego poses the same
    ident = np.eye(4)
    l2i = lidar_to_image(ident, ident, ident, _front_camera(), K)
    # a point 10 m in front of the camera, 1 m to the left, 0.5 m below it: x = -1, y = 0.5, z = 10
    homo = l2i @ [11.5, 1.0, 1.0, 1.0]
    assert np.allclose(homo, [100 * -1 + 50 * 10, 100 * 0.5 + 40 * 10, 10.0, 1.0])
    assert np.allclose(homo[:2] / homo[2], [40.0, 45.0])
    uv, depth = project_points(np.array([[-1.0, 0.5, 10.0]]), K)
    assert np.allclose(uv, [[40.0, 45.0]]) and np.allclose(depth, [10.0])


def test_lidar2img_follows_the_ego_between_the_two_timestamps() -> None:
    # the camera fired after the ego moved 1 m forward (global +x): the point is 1 m nearer
    lidar_ego = np.eye(4)
    camera_ego = pose_matrix(np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    homo = lidar_to_image(np.eye(4), lidar_ego, camera_ego, _front_camera(), K) @ [11.5, 1.0, 1.0, 1.0]
    assert np.allclose(homo[:2] / homo[2], [50 - 100 / 9, 40 + 50 / 9]) and np.isclose(homo[2], 9.0)
    # and a lidar mounted turned by -90 degrees (its x axis along the ego's -y)
    lidar2ego = pose_matrix(np.zeros(3), yaw_to_quaternion(np.array(-np.pi / 2)))
    homo = lidar_to_image(lidar2ego, lidar_ego, lidar_ego, _front_camera(), K) @ [-1.0, 11.5, 1.0, 1.0]
    assert np.allclose(homo[:2] / homo[2], [40.0, 45.0])
