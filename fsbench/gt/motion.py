"""Motion label of a ground-truth future: static, linear or non-linear.

The rule of FutureDet and PF-Track (``trajectory_type``): compare the last future position with a
stationary forecast (the current position) and with a constant-velocity forecast (the current
position plus the current velocity times the elapsed time); a forecast within ``max(w, l)`` of
the truth explains it. Static first, then linear, else non-linear. A NaN velocity (no estimate)
never explains a future, so such a moving object is non-linear; no future at all gives no label.
"""

from __future__ import annotations

import enum

import numpy as np

from fsbench.typing import BoolArray, FloatArray


class MotionLabel(str, enum.Enum):
    STATIC = "static"
    LINEAR = "linear"
    NON_LINEAR = "non-linear"


def motion_labels(xy: FloatArray, velocity: FloatArray, future_xy: FloatArray, future_t: FloatArray,
                  future_valid: BoolArray, size: FloatArray) -> np.ndarray:
    """Labels (N,) as object array of str or None.

    ``xy`` (N, 2) current centres, ``velocity`` (N, 2), ``future_xy`` (N, T, 2), ``future_t``
    (N, T) elapsed seconds, ``future_valid`` (N, T), ``size`` (N, 3) as (w, l, h).
    """
    n = len(xy)
    has = future_valid.any(axis=1)
    last = np.where(has, future_valid.shape[1] - 1 - np.argmax(future_valid[:, ::-1], axis=1), 0)
    rows = np.arange(n)
    target = future_xy[rows, last]
    dt = future_t[rows, last]
    thr = np.maximum(size[:, 0], size[:, 1])
    static = np.linalg.norm(target - xy, axis=1) < thr
    with np.errstate(invalid="ignore"):
        linear = np.linalg.norm(target - (xy + velocity * dt[:, None]), axis=1) < thr
    out = np.full(n, MotionLabel.NON_LINEAR.value, dtype=object)
    out[linear] = MotionLabel.LINEAR.value
    out[static] = MotionLabel.STATIC.value
    out[~has] = None
    return out
