"""Frames that forecasts may be written in, and their conversion to the global frame.

A results file declares its frame (``meta.forecast_frame``); fsbench never guesses it:

- ``global``: absolute xy positions in the global frame (the default of fsbench's own runs);
- ``lidar``: absolute xy positions in the sample's LIDAR_TOP frame (UniAD, SparseDrive);
- ``lidar_offsets``: per-step xy displacements in the LIDAR_TOP frame's axes, the first from
  the box centre (the form UniAD's and SparseDrive's heads regress before their cumsum).
"""

from __future__ import annotations

import enum

import numpy as np

from fsbench.errors import DataError
from fsbench.typing import FloatArray, IntArray


class ForecastFrame(str, enum.Enum):
    GLOBAL = "global"
    LIDAR = "lidar"
    LIDAR_OFFSETS = "lidar_offsets"


def parse_frame(value: object, source: str) -> ForecastFrame:
    """The declared frame; DataError naming the file when it is missing or unknown."""
    known = ", ".join(f.value for f in ForecastFrame)
    if value is None:
        raise DataError(f"{source}: the boxes carry forecasts (trajs) but the meta does not declare their frame; "
                        f"add \"forecast_frame\": one of {known} to the submission's meta (a Parquet table: the "
                        "schema metadata key fsbench.forecast_frame)")
    try:
        return ForecastFrame(value)
    except ValueError:
        raise DataError(f"{source}: meta.forecast_frame {value!r} is not one of {known}") from None


def forecast_frame(run_meta: dict[str, object], source: str) -> ForecastFrame:
    """The frame the run's forecasts are written in, as its meta declares it."""
    sub = run_meta.get("submission_meta", {})
    value = run_meta.get("forecast_frame", sub.get("forecast_frame") if isinstance(sub, dict) else None)
    return parse_frame(value, source)


def to_global(trajs: FloatArray, frame: ForecastFrame, sample: IntArray, box_xyz: FloatArray,
              to_sensor: FloatArray, sensor_origin: FloatArray) -> FloatArray:
    """Forecasts (P, M, T, 2) in ``frame`` as absolute global xy positions.

    ``sample`` (P,) indexes the per-sample LIDAR_TOP frames: ``to_sensor`` (S, 3, 3) the
    global -> sensor rotation, ``sensor_origin`` (S, 3) the sensor's global position; ``box_xyz``
    (P, 3) the boxes' global centres. Absolute LIDAR_TOP positions take the box's own height in
    that frame (the xy of a level sensor do not depend on it).
    """
    if frame is ForecastFrame.GLOBAL:
        return trajs
    rot = np.transpose(to_sensor[sample], (0, 2, 1))  # (P, 3, 3) sensor -> global
    if frame is ForecastFrame.LIDAR_OFFSETS:
        cum = np.cumsum(trajs, axis=2)
        out = np.einsum("pij,pmtj->pmti", rot[:, :2, :2], cum)
        return out + box_xyz[:, None, None, :2]
    origin = sensor_origin[sample]
    z = np.einsum("pj,pj->p", to_sensor[sample][:, 2, :], box_xyz - origin)  # box height in the sensor frame
    pts = np.concatenate([trajs, np.broadcast_to(z[:, None, None, None], trajs.shape[:3] + (1,))], axis=3)
    out = np.einsum("pij,pmtj->pmti", rot, pts)
    return out[..., :2] + origin[:, None, None, :2]


def from_global(xy: FloatArray, frame: ForecastFrame, sample: IntArray, box_xyz: FloatArray,
                to_sensor: FloatArray, sensor_origin: FloatArray) -> FloatArray:
    """The exact inverse of :func:`to_global` (to write files in the other frames, and in tests)."""
    if frame is ForecastFrame.GLOBAL:
        return xy
    rot = np.transpose(to_sensor[sample], (0, 2, 1))  # sensor -> global
    inv = np.linalg.inv(rot[:, :2, :2])
    if frame is ForecastFrame.LIDAR_OFFSETS:
        loc = np.einsum("pij,pmtj->pmti", inv, xy - box_xyz[:, None, None, :2])
        return np.diff(loc, axis=2, prepend=0.0)
    origin = sensor_origin[sample]
    z = np.einsum("pj,pj->p", to_sensor[sample][:, 2, :], box_xyz - origin)
    rhs = xy - origin[:, None, None, :2] - (rot[:, :2, 2] * z[:, None])[:, None, None, :]
    return np.einsum("pij,pmtj->pmti", inv, rhs)
