"""``fsbench build-gt``: per-annotation forecasting ground truth from nuScenes track identities.

Orchestration only: read the tables (:mod:`fsbench.nuscenes.tables`), apply the pure array
functions of :mod:`fsbench.gt.chains` and :mod:`fsbench.gt.motion`, and assemble the Parquet
tables documented in docs/formats.md.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any, Final

import numpy as np
import orjson
import pandas as pd
import pyarrow as pa

import fsbench
from fsbench.errors import DataError
from fsbench.geometry import points_in_boxes, quaternion_to_matrix, quaternion_to_yaw
from fsbench.gt import chains
from fsbench.gt.config import PREDICT_HELPER_RATE_HZ, GtConfig
from fsbench.gt.motion import motion_labels
from fsbench.io.atomic import atomic_directory, atomic_write_bytes
from fsbench.io.parquet import write_table
from fsbench.nuscenes.categories import BICYCLE_RACK_CATEGORY
from fsbench.nuscenes.jsonio import TableReader
from fsbench.nuscenes.splits import select_split
from fsbench.nuscenes.tables import NuScenesTables

log = logging.getLogger(__name__)

DEFAULT_CONFIG: Final[GtConfig] = GtConfig()
ALL_SCENES: Final[str] = "all"
"""Pseudo-split name: every scene of the version folder."""

FRAMES: Final[dict[str, str]] = {
    "translation_*, future_xy, past_xy": "global",
    "velocity_*": "global (m/s)",
    "future_local_xy": "LIDAR_TOP sensor frame of the sample of that future step",
    "ego_translation_*, ego_rotation_*": "global (the LIDAR_TOP key frame's ego pose)",
    "sensor_translation_*, sensor_rotation_*": "ego frame (the LIDAR_TOP calibrated sensor)",
}


@dataclasses.dataclass
class GroundTruth:
    """What build-gt produces: the samples table, the boxes table and the meta data."""

    samples: pa.Table
    boxes: pa.Table
    meta: dict[str, Any]


def fixed_list(values: np.ndarray, dtype: pa.DataType) -> pa.FixedSizeListArray:
    """A fixed-size-list column from an (N, ...) array: each row flattened in C order."""
    n = values.shape[0]
    width = int(np.prod(values.shape[1:]))
    flat = pa.array(np.ascontiguousarray(values).reshape(n * width), type=dtype)
    return pa.FixedSizeListArray.from_arrays(flat, width)


def scene_selection(tables: NuScenesTables, split: str) -> pd.DataFrame:
    scenes = tables.scenes()
    if split == ALL_SCENES:
        if scenes.empty:
            raise DataError(f"{tables.path('scene')}: the version has no scenes")
        return scenes
    return select_split(scenes, tables.version, tables.table_root, split)


def build_ground_truth(tables: NuScenesTables, split: str, config: GtConfig = DEFAULT_CONFIG) -> GroundTruth:
    """Forecasting ground truth of every annotation of the scenes of ``split``."""
    # parsed by pyarrow on the other core while the key frames of sample_data are scanned
    tables.prefetch("sample_annotation")
    scenes = scene_selection(tables, split)
    samples = tables.samples()
    keyframes = tables.keyframes(config.sensor_channel)
    ann = tables.annotations()
    n_all = len(ann)
    in_split = ann["scene_token"].isin(scenes["token"]).to_numpy()
    if not in_split.any():
        raise DataError(f"split '{split}' selects {len(scenes)} scenes of {tables.table_root} but none "
                        "of their samples has an annotation")
    ts = ann["timestamp"].to_numpy(dtype=np.int64)
    xyz = ann[["translation_x", "translation_y", "translation_z"]].to_numpy()
    nxt = tables.lookup("sample_annotation", "next", "sample_annotation", optional=True)
    prv = tables.lookup("sample_annotation", "prev", "sample_annotation", optional=True)
    n_pts = (ann["num_lidar_pts"].to_numpy() + ann["num_radar_pts"].to_numpy()).astype(np.int64)

    # chains over every annotation (a chain never leaves its scene), then keep the split
    fut_rows = chains.follow(nxt, config.future_steps)
    fut_mask = chains.predict_helper_mask(ts, fut_rows, config.future_horizon_s, config.buffer_s,
                                          PREDICT_HELPER_RATE_HZ)
    past_rows = chains.follow(prv, config.past_steps)
    past_mask = chains.predict_helper_mask(ts, past_rows, config.past_horizon_s, config.buffer_s,
                                           PREDICT_HELPER_RATE_HZ)
    velocity = chains.box_velocity(xyz, ts, prv, nxt, config.velocity_max_gap_s)

    # per-sample key-frame pose, and the sample's place in its scene
    smp_pos = tables.lookup("sample_annotation", "sample_token", "sample")
    kf = keyframes  # one row per sample, in the order of the sample table
    ego_t = kf[["ego_translation_x", "ego_translation_y", "ego_translation_z"]].to_numpy()
    ego_q = kf[["ego_rotation_w", "ego_rotation_x", "ego_rotation_y", "ego_rotation_z"]].to_numpy()
    sen_t = kf[["sensor_translation_x", "sensor_translation_y", "sensor_translation_z"]].to_numpy()
    sen_q = kf[["sensor_rotation_w", "sensor_rotation_x", "sensor_rotation_y", "sensor_rotation_z"]].to_numpy()
    index_in_scene = samples["index_in_scene"].to_numpy()

    rows = np.flatnonzero(in_split)
    fr, fm = fut_rows[rows], fut_mask[rows]
    fr0 = np.maximum(fr, 0)
    future_xy = np.where(fm[..., None], xyz[fr0, :2], np.nan)
    future_t = chains.elapsed_s(ts, fut_rows, fut_mask)[rows]
    future_pts = np.where(fm, n_pts[fr0], -1)
    future_offset = np.where(fm, index_in_scene[smp_pos[fr0]] - index_in_scene[smp_pos[rows]][:, None], -1)
    # each valid future position in the LIDAR_TOP frame of its own sample
    to_sensor, sensor_origin = sensor_frames(ego_t, ego_q, sen_t, sen_q)
    future_local = np.full(future_xy.shape, np.nan)
    step = smp_pos[fr[fm]]
    rel = xyz[fr[fm]] - sensor_origin[step]
    future_local[fm] = np.einsum("nij,nj->ni", to_sensor[step, :2], rel)
    pr, pm = past_rows[rows], past_mask[rows]
    past_xy = np.where(pm[..., None], xyz[np.maximum(pr, 0), :2], np.nan)
    past_t = chains.elapsed_s(ts, past_rows, past_mask)[rows]

    sel = ann.iloc[rows]
    size = sel[["size_w", "size_l", "size_h"]].to_numpy()
    rot = sel[["rotation_w", "rotation_x", "rotation_y", "rotation_z"]].to_numpy()
    ego_dx = xyz[rows, 0] - ego_t[smp_pos[rows], 0]
    ego_dy = xyz[rows, 1] - ego_t[smp_pos[rows], 1]
    ego_dist = np.sqrt(ego_dx * ego_dx + ego_dy * ego_dy)
    in_rack = bike_rack_flags(ann, rows)
    labels = motion_labels(xyz[rows, :2], velocity[rows, :2], future_xy, future_t, fm, size)
    n_future = fm.sum(axis=1)

    columns: dict[str, Any] = {
        "annotation_token": _strings(sel["token"]),
        "sample_token": _strings(sel["sample_token"]),
        "instance_token": _strings(sel["instance_token"]),
        "scene_token": _strings(sel["scene_token"]),
        "timestamp": pa.array(ts[rows], pa.int64()),
        "category_name": _strings(sel["category_name"]),
        "detection_class": pa.array(sel["detection_class"].astype(object).where(sel["detection_class"].notna(), None), pa.string()),
        "attribute_name": _strings(sel["attribute_name"]),
        "num_attributes": pa.array(sel["num_attributes"].to_numpy(), pa.int32()),
        "visibility_token": _strings(sel["visibility_token"]),
        "num_lidar_pts": pa.array(sel["num_lidar_pts"].to_numpy(), pa.int32()),
        "num_radar_pts": pa.array(sel["num_radar_pts"].to_numpy(), pa.int32()),
        "translation_x": xyz[rows, 0], "translation_y": xyz[rows, 1], "translation_z": xyz[rows, 2],
        "size_w": size[:, 0], "size_l": size[:, 1], "size_h": size[:, 2],
        "rotation_w": rot[:, 0], "rotation_x": rot[:, 1], "rotation_y": rot[:, 2], "rotation_z": rot[:, 3],
        "yaw": quaternion_to_yaw(rot),
        "velocity_x": velocity[rows, 0], "velocity_y": velocity[rows, 1],
        "ego_dist": ego_dist,
        "in_bike_rack": pa.array(in_rack, pa.bool_()),
        "motion_label": pa.array(labels, pa.string()),
        "num_future": pa.array(n_future, pa.int16()),
        "future_xy": fixed_list(future_xy, pa.float64()),
        "future_valid": fixed_list(fm, pa.bool_()),
        "future_time_s": fixed_list(future_t, pa.float64()),
        "future_num_pts": fixed_list(future_pts.astype(np.int32), pa.int32()),
        "future_sample_offset": fixed_list(future_offset.astype(np.int16), pa.int16()),
        "future_local_xy": fixed_list(future_local, pa.float64()),
        "num_past": pa.array(pm.sum(axis=1), pa.int16()),
        "past_xy": fixed_list(past_xy, pa.float64()),
        "past_valid": fixed_list(pm, pa.bool_()),
        "past_time_s": fixed_list(past_t, pa.float64()),
    }
    boxes = pa.table(columns)
    keep_samples = samples["scene_token"].isin(scenes["token"]).to_numpy()
    sm = samples[keep_samples]
    sm_kf = kf[keep_samples]
    sample_cols: dict[str, Any] = {
        "sample_token": _strings(sm["token"]),
        "scene_token": _strings(sm["scene_token"]),
        "scene_name": _strings(sm["scene_name"]),
        "index_in_scene": pa.array(sm["index_in_scene"].to_numpy(), pa.int32()),
        "timestamp": pa.array(sm["timestamp"].to_numpy(), pa.int64()),
        "prev": _strings(sm["prev"]),
        "next": _strings(sm["next"]),
        "sample_data_token": _strings(sm_kf["sample_data_token"]),
    }
    for col in keyframes.columns:
        if col.startswith(("ego_", "sensor_")):
            sample_cols[col] = sm_kf[col].to_numpy()
    samples_table = pa.table(sample_cols)
    meta = {
        "fsbench_version": fsbench.__version__,
        "config": config.to_json(),
        "dataroot": str(tables.dataroot),
        "version": tables.version,
        "split": split,
        "scenes": int(len(scenes)),
        "counts": {"samples": samples_table.num_rows, "boxes": boxes.num_rows,
                   "annotations_read": n_all,
                   "with_full_future": int((n_future == config.future_steps).sum())},
        "table_checksums_sha256": tables.checksums,
        "frames": FRAMES,
        "rules": {
            "future/past": "nuscenes-devkit 1.2.0 PredictHelper._iterate: at most 2*seconds linked "
                           "annotations with |t - t0| / 1e6 < seconds + 0.15",
            "velocity": "NuScenes.box_velocity, max_time_diff 1.5 s (3.0 s centred)",
            "ego_dist": "2-D distance to the LIDAR_TOP key frame's ego pose (DetectionBox.ego_dist)",
            "in_bike_rack": "bicycle/motorcycle whose centre lies in a static_object.bicycle_rack box "
                            "of the same sample (devkit filter_eval_boxes)",
            "motion_label": "static / linear / non-linear: last valid future position against a "
                            "stationary and a constant-velocity forecast, threshold max(w, l) "
                            "(FutureDet, PF-Track)",
        },
    }
    return GroundTruth(samples=samples_table, boxes=boxes, meta=meta)


def _strings(series: pd.Series) -> pa.Array:
    """A string column as an Arrow array (zero-copy for Arrow-backed pandas strings)."""
    return pa.array(series, type=pa.string(), from_pandas=True)


def sensor_frames(ego_t: np.ndarray, ego_q: np.ndarray, sen_t: np.ndarray,
                  sen_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global -> sensor rotation (S, 3, 3) and the sensor's global position (S, 3) per sample,
    from the ego poses and the calibrated sensors (sensor -> ego -> global)."""
    r_ego = quaternion_to_matrix(ego_q)
    r_sen = quaternion_to_matrix(sen_q)
    r_total = np.einsum("sij,sjk->sik", r_ego, r_sen)  # sensor -> global
    origin = ego_t + np.einsum("sij,sj->si", r_ego, sen_t)
    return np.transpose(r_total, (0, 2, 1)), origin


def bike_rack_flags(ann: pd.DataFrame, rows: np.ndarray) -> np.ndarray:
    """For each annotation in ``rows``: a bicycle or motorcycle whose centre lies inside a bicycle
    rack annotated in the same sample (False for every other class)."""
    out = np.zeros(len(rows), dtype=bool)
    sub = ann.iloc[rows]
    cycles = np.flatnonzero(sub["detection_class"].isin(["bicycle", "motorcycle"]).to_numpy())
    racks = ann[ann["category_name"] == BICYCLE_RACK_CATEGORY]
    if len(cycles) == 0 or racks.empty:
        return out
    pairs = pd.DataFrame({"cycle": cycles, "sample_token": sub["sample_token"].to_numpy()[cycles]}).merge(
        pd.DataFrame({"rack": np.arange(len(racks)), "sample_token": racks["sample_token"].to_numpy()}),
        on="sample_token")
    if pairs.empty:
        return out
    c = pairs["cycle"].to_numpy()
    r = pairs["rack"].to_numpy()
    cols = ["translation_x", "translation_y", "translation_z"]
    inside = points_in_boxes(sub[cols].to_numpy()[c], racks[cols].to_numpy()[r],
                             racks[["size_w", "size_l", "size_h"]].to_numpy()[r],
                             racks[["rotation_w", "rotation_x", "rotation_y", "rotation_z"]].to_numpy()[r])
    out[np.unique(c[inside])] = True
    return out


GT_DIR: Final[str] = "gt"
LOW_CARDINALITY: Final[list[str]] = ["scene_token", "category_name", "detection_class", "attribute_name",
                                     "visibility_token", "motion_label"]


def write_ground_truth(gt: GroundTruth, work: Path) -> Path:
    """Write ``WORK/gt/{samples,boxes}.parquet`` and ``meta.json`` as one atomic directory swap."""
    target = Path(work) / GT_DIR
    with atomic_directory(target, overwrite=True) as tmp:
        write_table(gt.samples, tmp / "samples.parquet")
        write_table(gt.boxes, tmp / "boxes.parquet", dictionary=LOW_CARDINALITY)
        atomic_write_bytes(tmp / "meta.json", orjson.dumps(gt.meta, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS))
    return target


def build_gt(dataroot: Path, version: str, split: str, work: Path, config: GtConfig = DEFAULT_CONFIG) -> GroundTruth:
    """Read ``dataroot/version``, build the ground truth of ``split`` and write it under ``work``."""
    with TableReader() as reader:
        tables = NuScenesTables(dataroot, version, reader=reader)
        gt = build_ground_truth(tables, split, config)
    write_ground_truth(gt, work)
    log.info("build-gt: %d boxes of %d samples in %s", gt.boxes.num_rows, gt.samples.num_rows, work)
    return gt
