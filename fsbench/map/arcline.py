"""The nuScenes map expansion's arcline paths, discretised as the devkit does
(``nuscenes.map_expansion.arcline_path_utils.discretize_lane``), for every path of a map at once.

An arcline path is a start pose (x, y, yaw) followed by three segments of lengths l0, l1, l2
(``segment_length``) whose curvatures are kappa_i = sigma_i / radius, sigma_i = +1 for an ``L``
(left), 0 for an ``S``, -1 for an ``R`` letter of its Dubins ``shape`` (the devkit's
``compute_segment_sign`` for the six Dubins words). Advancing a pose by arc length t on a
segment of curvature kappa:

    (dx, dy) = (sin(kappa t) / kappa, (1 - cos(kappa t)) / kappa)      (|kappa| >= 1e-6)
    (dx, dy) = (t, 0)                                                  (|kappa| <  1e-6)
    x' = x + cos(yaw) dx - sin(yaw) dy,  y' = y + sin(yaw) dx + cos(yaw) dy,
    yaw' = wrap(yaw + kappa t) into [-pi, pi)

A path of length L = l0 + l1 + l2 at resolution r gets n = max(ceil(L / r) + 1, 2) poses at
s = k h, k = 0 .. n - 1, h = L / (n - 1) (both ends included); a lane's poses are its paths'
poses one path after the other, so consecutive paths repeat their shared end pose, as the devkit
does.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from fsbench.typing import FloatArray, IntArray

DUBINS_WORDS: Final[tuple[str, ...]] = ("LSL", "LSR", "RSL", "RSR", "LRL", "RLR")
"""The six words the devkit's ``compute_segment_sign`` knows."""
LETTER_SIGN: Final[dict[str, int]] = {"L": 1, "S": 0, "R": -1}
STRAIGHT_KAPPA: Final[float] = 1e-6
"""Below this |curvature| a segment advances in a straight line (the devkit's threshold)."""


def segment_signs(shape: str) -> tuple[int, int, int]:
    """(sigma_0, sigma_1, sigma_2) of a Dubins word; ValueError for any other shape."""
    if shape not in DUBINS_WORDS:
        raise ValueError(shape)
    return LETTER_SIGN[shape[0]], LETTER_SIGN[shape[1]], LETTER_SIGN[shape[2]]


def wrap_angle(a: FloatArray) -> FloatArray:
    """Angles (any shape) wrapped into [-pi, pi) as the devkit's ``principal_value``:
    (a + pi) mod 2 pi - pi."""
    return np.mod(a + math.pi, 2 * math.pi) - math.pi


def advance(pose: FloatArray, kappa: FloatArray, t: FloatArray) -> FloatArray:
    """The poses (N, 3) reached from ``pose`` (N, 3) after arc length ``t`` (N,) on segments of
    curvature ``kappa`` (N,) (module docstring)."""
    theta = kappa * t
    curved = np.abs(kappa) >= STRAIGHT_KAPPA
    safe = np.where(curved, kappa, 1.0)
    dx = np.where(curved, np.sin(theta) / safe, t)
    dy = np.where(curved, (1.0 - np.cos(theta)) / safe, 0.0)
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    return np.stack([c * dx - s * dy + pose[:, 0], s * dx + c * dy + pose[:, 1], wrap_angle(pose[:, 2] + theta)], 1)


def poses_per_path(length: FloatArray, resolution_m: float) -> IntArray:
    """(P,) poses of each path of length ``length`` (P,): max(ceil(L / r) + 1, 2), written as the
    devkit writes it, int(max(ceil(L / r) + 1.5, 2))."""
    return np.maximum(np.ceil(length / resolution_m) + 1.5, 2).astype(np.int64)


def path_end_poses(start: FloatArray, kappa: FloatArray, seg: FloatArray) -> FloatArray:
    """The poses (P, 4, 3) at the start and after each of the three segments of every path
    (``start`` (P, 3), ``kappa`` (P, 3) curvatures, ``seg`` (P, 3) segment lengths)."""
    out = np.empty((len(start), 4, 3))
    out[:, 0] = start
    for i in range(3):
        out[:, i + 1] = advance(out[:, i], kappa[:, i], seg[:, i])
    return out


def discretize_paths(start: FloatArray, kappa: FloatArray, seg: FloatArray,
                     resolution_m: float) -> tuple[FloatArray, IntArray]:
    """Every path's poses at ``resolution_m``: (K, 3) poses (x, y, yaw), path after path, and the
    (K,) path index of each row.

    ``start`` (P, 3), ``kappa`` (P, 3) segment curvatures, ``seg`` (P, 3) segment lengths. Sample
    s of a path lies on the first segment i with s <= l0 + .. + li (the devkit's
    ``pose_at_length``), s clipped to the path's length, and is the pose after that segment's
    start advanced by s minus the lengths before it.
    """
    length = seg.sum(axis=1)
    n = poses_per_path(length, resolution_m)
    path = np.repeat(np.arange(len(start)), n)
    first = np.concatenate([[0], np.cumsum(n)[:-1]]) if len(n) else np.zeros(0, np.int64)
    k = np.arange(len(path)) - first[path]
    h = length / (n - 1)
    s = np.minimum(k * h[path], length[path])
    # the segment: the first with s <= cum (the devkit compares the remainder with each length)
    rem0 = s
    rem1 = rem0 - seg[path, 0]
    rem2 = rem1 - seg[path, 1]
    idx = np.where(rem0 <= seg[path, 0], 0, np.where(rem1 <= seg[path, 1], 1, 2))
    t = np.choose(idx, [rem0, rem1, rem2])
    ends = path_end_poses(start, kappa, seg)
    base = ends[path, idx]
    return advance(base, kappa[path, idx], t), path


def discretize_lane_reference(paths: list[dict], resolution_m: float) -> list[tuple[float, float, float]]:
    """Plain-Python reference of one lane's poses (a list of arcline path records), for tests."""
    if not paths:
        return []
    start = np.array([p["start_pose"] for p in paths], dtype=np.float64)
    kappa = np.array([segment_signs(p["shape"]) for p in paths], dtype=np.float64) / np.array(
        [[p["radius"]] for p in paths], dtype=np.float64)
    seg = np.array([p["segment_length"] for p in paths], dtype=np.float64)
    poses, _ = discretize_paths(start, kappa, seg, resolution_m)
    return [tuple(map(float, row)) for row in poses]
