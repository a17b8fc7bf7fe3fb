"""Pure, vectorised functions over annotation chains (the ``prev``/``next`` links of nuScenes).

Annotations are rows 0..N-1; a link array holds the row of the linked annotation or -1. Sample
timestamps are integer microseconds.
"""

from __future__ import annotations

import numpy as np

from fsbench.typing import BoolArray, FloatArray, IntArray


def follow(link: IntArray, steps: int) -> IntArray:
    """Rows reached by following ``link`` (N,) 1..``steps`` times: (N, steps), -1 past a chain end
    (of the dtype of ``link``, a signed integer type; int64 for any other)."""
    link = np.asarray(link)
    if not np.issubdtype(link.dtype, np.signedinteger):
        link = link.astype(np.int64)
    ext = np.append(link, link.dtype.type(-1))  # row -1 is a chain end linking to -1
    out = np.empty((len(link), steps), dtype=ext.dtype)
    cur = ext[:-1]
    for k in range(steps):
        out[:, k] = cur
        cur = ext[cur]
    return out


def predict_helper_mask(timestamp_us: IntArray, rows: IntArray, seconds: float, buffer_s: float,
                        rate_hz: int = 2) -> BoolArray:
    """Which chain steps the devkit's ``PredictHelper`` returns (its ``_iterate`` rule).

    ``rows`` (N, S) from :func:`follow`; ``timestamp_us`` (N,) the sample timestamp of every row.
    A step counts while every step up to it exists and its elapsed time
    ``|t_step - t_0| / 1e6`` is below ``seconds + buffer_s``; at most ``int(rate_hz * seconds)``
    steps. Returns (N, S) bool. (The devkit also stops at the first step that is too late, so the
    mask is a prefix of each row.)
    """
    n, s = rows.shape
    out = np.zeros((n, s), dtype=bool)
    if seconds == 0:
        return out
    ts = np.asarray(timestamp_us)
    alive = np.ones(n, dtype=bool)
    for k in range(min(s, int(rate_hz * seconds))):  # one column at a time: small temporaries
        step = rows[:, k]
        alive &= step >= 0
        alive &= np.abs(ts[step] - ts) / 1e6 < seconds + buffer_s  # row -1 reads ts[-1]: off anyway
        out[:, k] = alive
    return out


def elapsed_s(timestamp_us: IntArray, rows: IntArray, mask: BoolArray,
              own: IntArray | slice | None = None) -> FloatArray:
    """Signed seconds from each row's own sample to the sample of each step (N, S); NaN off-mask.

    ``rows`` (N, S) index ``timestamp_us``; row i of ``rows`` belongs to annotation ``own[i]``
    (default: i, when ``rows`` covers every annotation); a slice for a run of annotations.
    """
    t0 = timestamp_us if own is None else timestamp_us[own]
    dt = (timestamp_us[rows] - t0[:, None]) / 1e6  # a row -1 reads the last timestamp: masked
    return np.where(mask, dt, np.nan)


def box_velocity(translation: FloatArray, timestamp_us: IntArray, prev: IntArray, next_: IntArray,
                 max_gap_s: float = 1.5) -> FloatArray:
    """The devkit's ``NuScenes.box_velocity`` for every row, bit for bit: (N, 3).

    Centred difference between the previous and next annotation (the row itself standing in at a
    missing end) over ``1e-6 * t_last - 1e-6 * t_first``; NaN with neither neighbour, or when that
    time exceeds ``max_gap_s`` (one-sided) or ``2 * max_gap_s`` (centred).
    """
    rows = np.arange(len(prev))
    first = np.where(prev >= 0, prev, rows)
    last = np.where(next_ >= 0, next_, rows)
    pos_diff = translation[last] - translation[first]
    time_diff = 1e-6 * timestamp_us[last].astype(np.float64) - 1e-6 * timestamp_us[first].astype(np.float64)
    limit = np.where((prev >= 0) & (next_ >= 0), 2 * max_gap_s, max_gap_s)
    bad = ((prev < 0) & (next_ < 0)) | (time_diff > limit)
    with np.errstate(divide="ignore", invalid="ignore"):
        vel = pos_diff / time_diff[:, None]
    vel[bad] = np.nan
    return vel
