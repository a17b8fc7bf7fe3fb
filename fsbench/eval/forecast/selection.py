"""What the forecast evaluation scores: the forecasting ground truth of WORK/gt
(:class:`ForecastGroundTruth`), the ground truth and the predictions a profile evaluates, the pools
they are matched in, the future each ground-truth agent is scored against, and the reported units."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Final

import numpy as np
import pyarrow as pa

from fsbench.errors import ConfigError, DataError
from fsbench.eval.filters import class_ranges, in_class_range, outside_bike_racks
from fsbench.eval.ground_truth import EvalGroundTruth
from fsbench.eval.profiles import ForecastConfig, FutureSteps, Pooling, RangeFilter
from fsbench.gt.build import sensor_frames
from fsbench.io.parquet import read_table
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import Predictions
from fsbench.runs.workspace import Workspace, workspace
from fsbench.typing import BoolArray, FloatArray, IntArray

ALL: Final[str] = "all"


@dataclasses.dataclass(frozen=True)
class ForecastGroundTruth:
    """The future of every box of WORK/gt, and the per-sample LIDAR_TOP frames."""

    future_xy: FloatArray  # (N, F, 2) global, NaN past the chain
    future_valid: BoolArray  # (N, F)
    future_num_pts: IntArray  # (N, F) lidar + radar points at each step, -1 past the chain
    future_offset: IntArray  # (N, F) how many samples ahead in the scene, -1 past the chain
    future_local_xy: FloatArray  # (N, F, 2) in the LIDAR_TOP frame of that step's sample
    local_xy: FloatArray  # (N, 2) the box centre in its own sample's LIDAR_TOP frame
    scene: IntArray  # (N,) index into scene_tokens
    sample_scene: IntArray  # (S,)
    scene_tokens: list[str]
    to_sensor: FloatArray  # (S, 3, 3) global -> LIDAR_TOP rotation
    sensor_origin: FloatArray  # (S, 3)


def _fixed(table: pa.Table, name: str, shape: tuple[int, ...]) -> np.ndarray:
    values = table.column(name).combine_chunks().flatten()
    return values.to_numpy(zero_copy_only=False).reshape((table.num_rows,) + shape)


def load_forecast_ground_truth(work: Path | Workspace, gt: EvalGroundTruth) -> ForecastGroundTruth:
    """The future columns of WORK/gt/boxes.parquet (rows as in ``gt``) and the samples' frames."""
    ws = workspace(work)
    hint = "run `fsbench build-gt` first"
    samples = read_table(ws.gt_samples, hint=hint)
    cols = ["future_xy", "future_valid", "future_num_pts", "future_sample_offset", "future_local_xy"]
    boxes = read_table(ws.gt_boxes, hint=hint, columns=cols)
    if samples.column("sample_token").to_pylist() != gt.sample_tokens.to_pylist():
        raise DataError(f"{ws.gt_samples} changed while scoring; rerun")
    n_steps = boxes.schema.field("future_valid").type.list_size
    s = samples.to_pandas()
    to_sensor, origin = sensor_frames(
        s[[f"ego_translation_{c}" for c in "xyz"]].to_numpy(), s[[f"ego_rotation_{c}" for c in "wxyz"]].to_numpy(),
        s[[f"sensor_translation_{c}" for c in "xyz"]].to_numpy(), s[[f"sensor_rotation_{c}" for c in "wxyz"]].to_numpy())
    scene_tokens, sample_scene = np.unique(s["scene_token"].to_numpy(dtype=object), return_inverse=True)
    rel = gt.translation - origin[gt.sample]
    local = np.einsum("nij,nj->ni", to_sensor[gt.sample], rel)[:, :2]
    return ForecastGroundTruth(
        future_xy=_fixed(boxes, "future_xy", (n_steps, 2)).astype(np.float64, copy=False),
        future_valid=_fixed(boxes, "future_valid", (n_steps,)).astype(bool, copy=False),
        future_num_pts=_fixed(boxes, "future_num_pts", (n_steps,)).astype(np.int64),
        future_offset=_fixed(boxes, "future_sample_offset", (n_steps,)).astype(np.int64),
        future_local_xy=_fixed(boxes, "future_local_xy", (n_steps, 2)).astype(np.float64, copy=False),
        local_xy=local, scene=sample_scene[gt.sample].astype(np.int64), sample_scene=sample_scene.astype(np.int64),
        scene_tokens=[str(t) for t in scene_tokens], to_sensor=to_sensor, sensor_origin=origin)


def _class_ids(cfg: ForecastConfig) -> IntArray:
    return np.array([DETECTION_CLASSES.index(c) for c in cfg.classes], dtype=np.int64)


def group_index(cfg: ForecastConfig) -> IntArray:
    """Group index (C_all,) of each detection class, -1 outside every group."""
    out = np.full(len(DETECTION_CLASSES), -1, dtype=np.int64)
    for g, members in enumerate(cfg.groups.values()):
        for c in members:
            out[DETECTION_CLASSES.index(c)] = g
    return out


def _in_range(cls: IntArray, ego_dist: FloatArray, local_xy: FloatArray, cfg: ForecastConfig,
              ranges: dict[str, float]) -> BoolArray:
    if cfg.range_filter is RangeFilter.NONE:
        return np.ones(len(cls), dtype=bool)
    if cfg.range_filter is RangeFilter.RADIUS:
        return ego_dist < cfg.radius_m
    if cfg.range_filter is RangeFilter.SQUARE:
        return (np.abs(local_xy[:, 0]) < cfg.square_half_m) & (np.abs(local_xy[:, 1]) < cfg.square_half_m)
    if cfg.range_filter is RangeFilter.CLASS:
        return in_class_range(cls, ego_dist, ranges)
    gidx = group_index(cfg)
    names = list(cfg.groups)
    r = np.array([ranges[names[g]] if g >= 0 else np.inf for g in gidx])
    return ego_dist < r[cls]


def gt_selection(gt: EvalGroundTruth, fgt: ForecastGroundTruth, cfg: ForecastConfig, ranges: dict[str, float]) -> IntArray:
    """Rows of the ground truth the profile evaluates."""
    cls = gt.detection_class
    ok = np.isin(cls, _class_ids(cfg)) & (gt.num_pts >= cfg.gt_min_points)
    ok &= _in_range(np.maximum(cls, 0), gt.ego_dist, fgt.local_xy, cfg, ranges)
    if cfg.bike_rack_filter:
        ok &= ~gt.in_bike_rack
    return np.flatnonzero(ok)


def pred_selection(pred: Predictions, p_sample: IntArray, p_dist: FloatArray, gt: EvalGroundTruth,
                   fgt: ForecastGroundTruth, cfg: ForecastConfig, ranges: dict[str, float]) -> IntArray:
    """Rows of the predictions the profile evaluates before its score gate (its classes, range,
    bike racks); :func:`passes_gate` then keeps those the forecast metrics and EPA see
    (forecasting AP takes every score)."""
    pc = cfg.prediction_classes if cfg.prediction_classes is not None else cfg.classes
    ok = np.isin(pred.detection_class, [DETECTION_CLASSES.index(c) for c in pc]) & (pred.num_pts != 0)
    if cfg.range_filter_predictions:
        if cfg.range_filter is RangeFilter.SQUARE:
            rel = pred.translation - fgt.sensor_origin[p_sample]
            local = np.einsum("nij,nj->ni", fgt.to_sensor[p_sample], rel)[:, :2]
        else:
            local = np.zeros((len(pred), 2))
        ok &= _in_range(pred.detection_class, p_dist, local, cfg, ranges)
    if cfg.pred_writer_range:
        ok &= p_dist <= class_ranges(ranges)[pred.detection_class]
    if cfg.bike_rack_filter:
        ok = outside_bike_racks(ok, pred.detection_class, p_sample, pred.translation, gt)
    return np.flatnonzero(ok)


def pool_key(cls: IntArray, cfg: ForecastConfig, pooling: Pooling) -> IntArray:
    """The key within a sample that pairs may share: the class, its group, or nothing."""
    if pooling is Pooling.CLASS:
        return cls.astype(np.int64)
    if pooling is Pooling.GROUP:
        return group_index(cfg)[cls]
    return np.zeros(len(cls), dtype=np.int64)


def gt_future(fgt: ForecastGroundTruth, rows: IntArray, gt_cls: IntArray, cfg: ForecastConfig) -> tuple[FloatArray, BoolArray]:
    """Positions (n, T, 2) and validity (n, T) of the future of the ground-truth ``rows``."""
    n_steps = cfg.future_steps
    if n_steps > fgt.future_valid.shape[1]:
        raise ConfigError(f"the profile needs {n_steps} future steps but the ground truth has "
                          f"{fgt.future_valid.shape[1]}; rebuild it with `fsbench build-gt` (--future-steps)")
    if cfg.future is FutureSteps.CHAIN:
        return fgt.future_xy[rows, :n_steps], fgt.future_valid[rows, :n_steps]
    if cfg.future is FutureSteps.CONSECUTIVE:
        # step i valid while every chain step up to i is the next sample: cut at the first gap
        step_ok = fgt.future_valid[rows, :n_steps] & (fgt.future_offset[rows, :n_steps] == np.arange(1, n_steps + 1))
        valid = np.cumprod(step_ok, axis=1).astype(bool)
        xy = np.where(valid[..., None], fgt.future_xy[rows, :n_steps], np.nan)
        return xy, valid
    # ViP3D slots: slot i holds the object's position i + 1 samples ahead
    off, val = fgt.future_offset[rows], fgt.future_valid[rows]
    local = fgt.future_local_xy[rows]
    inside = (np.abs(local[..., 0]) < cfg.square_half_m) & (np.abs(local[..., 1]) < cfg.square_half_m)
    movable = np.isin(gt_cls, _class_ids(cfg))[:, None]
    ok = val & (off >= 1) & (off <= n_steps) & (fgt.future_num_pts[rows] > 0) & inside & movable
    xy = np.full((len(rows), n_steps, 2), np.nan)
    valid = np.zeros((len(rows), n_steps), dtype=bool)
    r, j = np.nonzero(ok)
    xy[r, off[r, j] - 1] = fgt.future_xy[rows[r], j]
    valid[r, off[r, j] - 1] = True
    return xy, valid


def report_units(cfg: ForecastConfig) -> list[tuple[str, str, list[int]]]:
    """(name, level, detection class ids) of every reported unit."""
    out: list[tuple[str, str, list[int]]] = []
    if cfg.match.pooling is Pooling.CLASS:
        out += [(c, "class", [DETECTION_CLASSES.index(c)]) for c in cfg.classes]
    out += [(g, "group", [DETECTION_CLASSES.index(c) for c in m]) for g, m in cfg.groups.items()]
    out.append((ALL, "all", [DETECTION_CLASSES.index(c) for c in cfg.classes]))
    return out
