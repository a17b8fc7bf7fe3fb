"""Planar and quaternion geometry, vectorised over boxes.

Quaternions are (w, x, y, z) as in nuScenes. Yaw is the heading of the box's x axis (its length
direction) in the x-y plane, in radians, counter-clockwise from +x.
"""

from __future__ import annotations

import numpy as np

from fsbench.typing import FloatArray


def wrap_angle(angle: FloatArray) -> FloatArray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def yaw_to_quaternion(yaw: FloatArray) -> FloatArray:
    """Quaternions (N, 4) of pure rotations about +z by ``yaw`` (N,)."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    zeros = np.zeros_like(half)
    return np.stack([np.cos(half), zeros, zeros, np.sin(half)], axis=-1)


def quaternion_to_yaw(q: FloatArray) -> FloatArray:
    """Yaw (N,) of quaternions (N, 4): the heading of the rotated x axis, as the devkit's
    ``quaternion_yaw`` computes it."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_to_matrix(q: FloatArray) -> FloatArray:
    """Rotation matrices (N, 3, 3) of unit quaternions (N, 4)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quaternion_multiply(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton products a * b (N, 4) of quaternions (N, 4) (w, x, y, z): the rotation b, then a,
    as pyquaternion's ``a * b``."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quaternion_conjugate(q: FloatArray) -> FloatArray:
    """Conjugates (N, 4) of quaternions (N, 4): the inverse rotation of unit quaternions."""
    return np.asarray(q, dtype=np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def rotate_2d(xy: FloatArray, yaw: FloatArray) -> FloatArray:
    """Rotate points (..., 2) by ``yaw`` (broadcast to ...) counter-clockwise."""
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def box_corners_2d(center: FloatArray, length: FloatArray, width: FloatArray,
                   yaw: FloatArray) -> FloatArray:
    """Bird's-eye-view corners (N, 4, 2) of boxes with centres (N, 2), sizes (N,), yaw (N,)."""
    half = np.stack([length, width], axis=-1)[:, None, :] * 0.5
    signs = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    local = half * signs[None]
    return center[:, None, :] + rotate_2d(local, np.asarray(yaw)[:, None])


def points_in_boxes(points: FloatArray, center: FloatArray, size: FloatArray,
                    rotation: FloatArray) -> np.ndarray:
    """Whether each 3-D point (N, 3) lies in its box (centre (N, 3), size (N, 3) as (w, l, h),
    quaternion (N, 4)), bounds included: the rule of the devkit's ``points_in_box`` (projections on
    the three box edges from one corner, compared with the squared edge lengths)."""
    rot = quaternion_to_matrix(rotation)  # (N, 3, 3)
    wid, length, hgt = size[:, 0], size[:, 1], size[:, 2]
    # corners 0 (+l,+w,+h), 4 (-l,+w,+h), 1 (+l,-w,+h) and 3 (+l,+w,-h), halves of the box extent
    local = np.stack(
        [np.stack([length, wid, hgt], -1), np.stack([-length, wid, hgt], -1),
         np.stack([length, -wid, hgt], -1), np.stack([length, wid, -hgt], -1)], axis=1) * 0.5
    corners = np.einsum("nij,nkj->nki", rot, local) + center[:, None, :]
    p1 = corners[:, 0]
    edges = corners[:, 1:] - p1[:, None, :]  # (N, 3, 3): i, j, k
    v = points - p1
    proj = np.einsum("nkj,nj->nk", edges, v)
    length2 = np.einsum("nkj,nkj->nk", edges, edges)
    return np.all((proj >= 0) & (proj <= length2), axis=1)


__all__ = [
    "box_corners_2d",
    "points_in_boxes",
    "quaternion_conjugate",
    "quaternion_multiply",
    "quaternion_to_matrix",
    "quaternion_to_yaw",
    "rotate_2d",
    "wrap_angle",
    "yaw_to_quaternion",
]


def points_in_group_boxes(point_group: np.ndarray, points: FloatArray, box_group: np.ndarray,
                          center: FloatArray, size: FloatArray, rotation: FloatArray) -> np.ndarray:
    """Whether each point (N, 3) lies in any box (M, ...) of its own group (N,) / (M,) integer
    ids, e.g. a sample (:func:`points_in_boxes` rule). Pairs come from a sorted merge of the
    group ids, not a loop."""
    out = np.zeros(len(point_group), dtype=bool)
    if len(point_group) == 0 or len(box_group) == 0:
        return out
    srt = np.argsort(box_group, kind="stable")
    sorted_groups = box_group[srt]
    lo = np.searchsorted(sorted_groups, point_group, "left")
    n = np.searchsorted(sorted_groups, point_group, "right") - lo
    point = np.repeat(np.arange(len(point_group)), n)
    box = srt[np.repeat(lo, n) + np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)]
    inside = points_in_boxes(points[point], center[box], size[box], rotation[box])
    out[point[inside]] = True
    return out
