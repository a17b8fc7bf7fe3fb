"""Motion label of a ground-truth future: static, linear or non-linear.

The rule of FutureDet and PF-Track (``trajectory_type``): compare the last future position with a
stationary forecast (the current position) and with a constant-velocity forecast (the current
position plus the current velocity times the elapsed time); a forecast within ``max(w, l)`` of
the truth explains it. Static first, then linear, else non-linear. A NaN velocity (no estimate)
never explains a future, so such a moving object is non-linear; no future at all gives no label.
"""

from __future__ import annotations

from typing import Final

import numpy as np
import pyarrow as pa

from fsbench.typing import BoolArray, FloatArray

LABEL_ORDER: Final[tuple[str, ...]] = ("static", "linear", "non-linear")
"""The labels in the order of the codes of :func:`motion_label_codes`."""


def motion_label_codes(xy: FloatArray, velocity: FloatArray, future_xy: FloatArray, future_t: FloatArray,
                       future_valid: BoolArray, size: FloatArray) -> np.ndarray:
    """Labels (N,) as int8 codes into :data:`LABEL_ORDER` (0 static, 1 linear, 2 non-linear),
    -1 where there is no future.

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
    codes = np.where(static, np.int8(0), np.where(linear, np.int8(1), np.int8(2))).astype(np.int8)
    codes[~has] = -1
    return codes


def motion_label_array(codes: np.ndarray) -> pa.StringArray:
    """The labels of :func:`motion_label_codes` as an Arrow string array (null: no future),
    built without a Python object per box."""
    return pa.array(LABEL_ORDER, pa.string()).take(pa.array(codes, pa.int8(), mask=codes < 0))

