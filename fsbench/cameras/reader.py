"""Read the key-frame cameras of a nuScenes dataroot (real or synthetic) as arrays.

For every sample: the six key-frame images (paths, timestamps, sizes), each camera's
intrinsics, its calibration (camera -> ego), the ego pose at the image's own timestamp, and the
``lidar2img`` matrices from the key frame's LIDAR_TOP frame to each camera's pixels, composed as
mmdet3d's nuScenes converter and StreamPETR do (:func:`fsbench.cameras.geometry.lidar_to_image`).

Strict: a sample without exactly one key frame of a channel, a channel that is not a camera, a
key frame whose ``fileformat`` is not ``jpg`` or whose size is not positive, an intrinsic matrix
that is not 3 x 3 with last row (0, 0, 1) and positive focal lengths, or (with ``check_files``) an
image file that does not exist is a :class:`~fsbench.errors.DataError` naming the file, the
record and the field. ``sample_data`` is decoded once for every channel.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np

from fsbench.cameras.geometry import lidar_to_image, pose_matrix
from fsbench.errors import DataError
from fsbench.nuscenes.jsonio import Selection
from fsbench.nuscenes.tables import NuScenesTables, positions, unique_tokens
from fsbench.typing import FloatArray

CAMERA_CHANNELS: Final[tuple[str, ...]] = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK",
                                           "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
"""The six cameras in the order of mmdet3d's nuScenes converter and StreamPETR."""
LIDAR_CHANNEL: Final[str] = "LIDAR_TOP"
_FIELDS: Final[tuple[str, ...]] = ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp",
                                   "is_key_frame", "fileformat", "width", "height", "filename")


@dataclasses.dataclass(frozen=True)
class CameraFrames:
    """The key-frame cameras of S samples, C channels. Poses are float64 4 x 4 matrices that map
    points of the first frame named into the second (:mod:`fsbench.cameras.geometry`)."""

    dataroot: Path
    channels: tuple[str, ...]
    sample_token: np.ndarray  # (S,) str
    sample_data_token: np.ndarray  # (S, C) str
    filename: np.ndarray  # (S, C) str, relative to ``dataroot``
    timestamp: np.ndarray  # (S, C) int64 µs (the image's own)
    width: np.ndarray  # (S, C) int64 pixels
    height: np.ndarray  # (S, C) int64 pixels
    intrinsic: FloatArray  # (S, C, 3, 3)
    sensor2ego: FloatArray  # (S, C, 4, 4) camera -> ego
    ego2global: FloatArray  # (S, C, 4, 4) the ego at the image's timestamp
    lidar2ego: FloatArray  # (S, 4, 4) the key frame's LIDAR_TOP -> ego
    lidar_ego2global: FloatArray  # (S, 4, 4) the ego at the LIDAR_TOP key frame
    lidar2img: FloatArray  # (S, C, 4, 4) LIDAR_TOP -> homogeneous pixels (u d, v d, d, 1)

    def image_paths(self) -> np.ndarray:
        """Absolute image paths (S, C) (``dataroot / filename``)."""
        return np.vectorize(lambda f: str(self.dataroot / f), otypes=[object])(self.filename)

    @property
    def lidar2camera(self) -> FloatArray:
        """(S, C, 4, 4) LIDAR_TOP -> camera (``lidar2img`` without the intrinsics)."""
        eye = np.broadcast_to(np.eye(3), self.intrinsic.shape)
        return lidar_to_image(self.lidar2ego[:, None], self.lidar_ego2global[:, None], self.ego2global,
                              self.sensor2ego, eye)


def read_cameras(dataroot: Path, version: str, *, channels: Sequence[str] = CAMERA_CHANNELS,
                 sample_tokens: Sequence[str] | None = None, check_files: bool = True,
                 tables: NuScenesTables | None = None) -> CameraFrames:
    """The key-frame cameras ``channels`` of the samples ``sample_tokens`` (default: every
    sample, in ``sample.json`` order) of ``dataroot/version`` (module docstring)."""
    tables = tables if tables is not None else NuScenesTables(dataroot, version)
    channels = tuple(channels)
    if len(set(channels)) != len(channels) or not channels:
        raise DataError(f"camera channels must be distinct and at least one, got {channels}")
    wanted = channels + (LIDAR_CHANNEL,)
    sensor = tables.table("sensor")
    for ch in wanted:
        rows = np.flatnonzero(sensor["channel"].to_numpy() == ch)
        if len(rows) == 0:
            raise DataError(f"{tables.path('sensor')}: no sensor record has channel {ch!r}")
        modality = sensor["modality"].iloc[rows[0]]
        if ch != LIDAR_CHANNEL and modality != "camera":
            raise DataError(f"{tables.path('sensor')}: channel {ch!r} has modality {modality!r}, not 'camera'")
    cs = tables.table("calibrated_sensor")
    cs_channel = sensor["channel"].to_numpy()[tables.lookup("calibrated_sensor", "sensor_token", "sensor")]
    keep = np.isin(cs_channel, wanted)
    sd = tables.subset("sample_data", Selection(fields=_FIELDS, flag="is_key_frame", value_in=(
        "calibrated_sensor_token", frozenset(cs["token"].to_numpy()[keep].tolist()))))
    cs_pos = tables.resolve("sample_data", sd, "calibrated_sensor_token", "calibrated_sensor")
    smp_pos = tables.resolve("sample_data", sd, "sample_token", "sample")
    chan = np.array([wanted.index(c) if c in wanted else -1 for c in cs_channel.tolist()], np.int64)[cs_pos]
    sample = tables.table("sample")
    grid = _key_frame_grid(tables, sd, smp_pos, chan, len(sample), wanted)
    if sample_tokens is not None:
        pos = positions(unique_tokens(tables.path("sample"), sample["token"]), np.asarray(sample_tokens, dtype=object))
        if (pos < 0).any():
            bad = np.asarray(sample_tokens, dtype=object)[np.flatnonzero(pos < 0)[0]]
            raise DataError(f"{tables.path('sample')}: no sample has token {bad!r}")
        grid = grid[pos]
        tokens = np.asarray(sample_tokens, dtype=object)
    else:
        tokens = sample["token"].to_numpy()
    cams, lidar = grid[:, :-1], grid[:, -1]
    rows = cams.ravel()
    _check_key_frames(tables, sd, rows, cs_channel[cs_pos])
    ego = tables.subset("ego_pose", Selection(token_in=frozenset(sd["ego_pose_token"].tolist())))
    ego_pos = tables.resolve("sample_data", sd, "ego_pose_token", "ego_pose", target_frame=ego)
    ego_pose = pose_matrix(_vectors(ego, "translation", ego_pos), _vectors(ego, "rotation", ego_pos))
    calib = pose_matrix(_vectors(cs, "translation", cs_pos), _vectors(cs, "rotation", cs_pos))
    intrinsic = _intrinsics(tables, cs, cs_pos[rows])
    n, c = cams.shape
    sensor2ego, ego2global = calib[cams], ego_pose[cams]
    lidar2ego, lidar_ego2global = calib[lidar], ego_pose[lidar]
    intrinsic = intrinsic.reshape(n, c, 3, 3)
    filename = np.asarray(sd["filename"], dtype=object)[cams]
    frames = CameraFrames(
        dataroot=Path(dataroot), channels=channels, sample_token=tokens,
        sample_data_token=sd["token"].to_numpy()[cams], filename=filename,
        timestamp=sd["timestamp"].to_numpy()[cams], width=sd["width"].to_numpy()[cams],
        height=sd["height"].to_numpy()[cams], intrinsic=intrinsic, sensor2ego=sensor2ego, ego2global=ego2global,
        lidar2ego=lidar2ego, lidar_ego2global=lidar_ego2global,
        lidar2img=lidar_to_image(lidar2ego[:, None], lidar_ego2global[:, None], ego2global, sensor2ego, intrinsic))
    if check_files:
        _check_files(tables, frames)
    return frames


def _key_frame_grid(tables: NuScenesTables, sd: Any, smp_pos: np.ndarray, chan: np.ndarray, n_samples: int,
                    wanted: tuple[str, ...]) -> np.ndarray:
    """Row of ``sd`` (S, K) of each sample's key frame of each wanted channel; DataError for a
    missing or a second key frame."""
    grid = np.full((n_samples, len(wanted)), -1, np.int64)
    flat = smp_pos * len(wanted) + chan
    counts = np.bincount(flat, minlength=grid.size)
    sample = tables.table("sample")
    for problem, where in (("no", counts == 0), ("more than one", counts > 1)):
        if where.any():
            i = int(np.flatnonzero(where)[0])
            s, k = divmod(i, len(wanted))
            raise DataError(f"{tables.path('sample')}: record {s} (token {sample['token'].iloc[s]}) has {problem} "
                            f"key-frame {wanted[k]} record in {tables.path('sample_data').name}")
    grid.ravel()[flat] = np.arange(len(flat))
    return grid


def _check_key_frames(tables: NuScenesTables, sd: Any, rows: np.ndarray, channel: np.ndarray) -> None:
    """fileformat 'jpg', a string filename and a positive size for every camera key frame."""
    fileformat = np.asarray(sd["fileformat"], dtype=object)[rows]
    filename = np.asarray(sd["filename"], dtype=object)[rows]
    width, height = sd["width"].to_numpy()[rows], sd["height"].to_numpy()[rows]
    checks = (
        ("fileformat", fileformat, fileformat != "jpg", "must be 'jpg' for a camera image"),
        ("filename", filename, ~np.array([isinstance(f, str) and f != "" for f in filename], bool),
         "must be a non-empty path"),
        ("width", width, width <= 0, "must be a positive number of pixels"),
        ("height", height, height <= 0, "must be a positive number of pixels"),
    )
    for field, values, bad, rule in checks:
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            found = values[j].item() if isinstance(values[j], np.generic) else values[j]
            raise DataError(f"{tables.path('sample_data')}: record with token {sd['token'].iloc[rows[j]]} "
                            f"({channel[rows[j]]} key frame) field '{field}' {rule}, found {found!r}")


def _vectors(frame: Any, field: str, pos: np.ndarray) -> FloatArray:
    comps = ("x", "y", "z") if field == "translation" else ("w", "x", "y", "z")
    return np.stack([frame[f"{field}_{c}"].to_numpy()[pos] for c in comps], axis=-1)


def _intrinsics(tables: NuScenesTables, cs: Any, pos: np.ndarray) -> FloatArray:
    """Intrinsic matrices (M, 3, 3) of calibrated_sensor rows ``pos`` (M,), each distinct row
    checked once."""
    unique, inverse = np.unique(pos, return_inverse=True)
    values = cs["camera_intrinsic"]
    out = np.empty((len(unique), 3, 3))
    for k, i in enumerate(unique.tolist()):
        out[k] = _intrinsic(tables, cs["token"].iloc[i], values.iloc[i])
    return out[inverse]


def _intrinsic(tables: NuScenesTables, token: str, value: Any) -> FloatArray:
    def number(v: Any) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    ok = (isinstance(value, list) and len(value) == 3
          and all(isinstance(row, list) and len(row) == 3 and all(number(v) for v in row) for row in value))
    if ok:
        k = np.array(value, dtype=np.float64)
        ok = bool((k[2] == [0.0, 0.0, 1.0]).all() and k[0, 0] > 0 and k[1, 1] > 0)
    if not ok:
        shown = repr(value)
        shown = shown if len(shown) <= 120 else shown[:117] + "..."
        raise DataError(f"{tables.path('calibrated_sensor')}: record with token {token} field 'camera_intrinsic' "
                        f"must be a 3 x 3 matrix of finite numbers with positive focal lengths and last row "
                        f"[0, 0, 1], found {shown}")
    return k


def _check_files(tables: NuScenesTables, frames: CameraFrames) -> None:
    for (s, c), name in np.ndenumerate(frames.filename):
        path = frames.dataroot / name
        if not path.is_file():
            raise DataError(f"{path}: the image of sample_data {frames.sample_data_token[s, c]} ({frames.channels[c]}, "
                            f"sample {frames.sample_token[s]}) is missing ({tables.path('sample_data').name} names it)")


__all__ = ["CAMERA_CHANNELS", "CameraFrames", "read_cameras"]
