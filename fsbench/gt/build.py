"""``fsbench build-gt``: per-annotation forecasting ground truth from nuScenes track identities.

Orchestration only: read the tables (:mod:`fsbench.nuscenes.tables`), apply the pure array
functions of :mod:`fsbench.gt.chains` and :mod:`fsbench.gt.motion`, and assemble the Parquet
tables documented in docs/formats.md.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Final

import numpy as np
import orjson
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from fsbench.version import __version__
from fsbench.errors import DataError
from fsbench.geometry import (
    points_in_group_boxes,
    quaternion_to_matrix,
    quaternion_to_yaw,
)
from fsbench.gt import chains
from fsbench.gt.config import PREDICT_HELPER_RATE_HZ, GtConfig
from fsbench.gt.motion import motion_label_array, motion_label_codes
from fsbench.io.atomic import atomic_directory, atomic_write_bytes
from fsbench.io.parquet import write_batches, write_table
from fsbench.map.build import import_maps, maps_meta
from fsbench.map.graph import LaneGraph, write_lane_graph
from fsbench.nuscenes.categories import BICYCLE_RACK_CATEGORY
from fsbench.nuscenes.splits import select_split
from fsbench.nuscenes.tables import NuScenesTables
from fsbench.runs.workspace import Workspace, workspace
from fsbench.threads import Task
from fsbench.timing import Phases
from fsbench.typing import BoolArray, FloatArray, IntArray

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


BATCH_ROWS: Final[int] = 1 << 18
"""Boxes per record batch, and per row group of boxes.parquet."""


@dataclasses.dataclass
class BoxColumns:
    """Everything the boxes table is made of, as arrays over all annotations read, and
    :meth:`batch`, which assembles the rows of a selection of them.

    Chains, masks and velocities need every annotation (a chain may leave the split's rows only
    by ending); the per-box columns are assembled batch by batch, so that writing one batch can
    overlap with computing the next.
    """

    rows: IntArray  # (B,) the annotations of the split, rows of the tables below
    strings: dict[str, pa.Array]  # (N,) string columns, Arrow arrays
    ints: dict[str, np.ndarray]  # (N,) integer columns
    ts: IntArray  # (N + 1,) sample timestamp, microseconds (the last: a stand-in for row -1)
    xyz: FloatArray  # (N, 3) global centre
    xy: FloatArray  # (N + 1, 2) contiguous copy of the global x, y; the last row NaN (row -1)
    size: FloatArray  # (N, 3) w, l, h
    rot: FloatArray  # (N, 4) w, x, y, z
    n_pts: IntArray  # (N + 1,) int32 lidar + radar points; the last -1 (row -1)
    fut_rows: IntArray  # (N, F) rows of the future chain within the PredictHelper mask, -1 elsewhere
    fut_mask: BoolArray  # (N, F) the PredictHelper rule
    past_rows: IntArray  # (N, P) likewise
    past_mask: BoolArray  # (N, P)
    velocity: FloatArray  # (N, 3) NuScenes.box_velocity
    pos_in_scene: IntArray  # (N + 1,) int32 index of the annotation's sample in its scene
    own_local: FloatArray  # (N + 1, 2) centre in the LIDAR_TOP frame of the annotation's own
    #                        sample; the last row NaN (row -1)
    ego_dist: FloatArray  # (N,) 2-D distance to the key frame's ego pose
    in_rack: BoolArray  # (B,) bike-rack flag of each row of ``rows``

    @classmethod
    def compute(cls, tables: NuScenesTables, ann: pd.DataFrame, keyframes: pd.DataFrame,
                samples: pd.DataFrame, rows: IntArray, config: GtConfig) -> BoxColumns:
        ts = ann["timestamp"].to_numpy(dtype=np.int64)
        xyz = ann[["translation_x", "translation_y", "translation_z"]].to_numpy()
        # one hash table for both links (the annotation tokens, then next and prev)
        nxt, prv = tables.lookups("sample_annotation", ("next", "prev"), "sample_annotation", optional=True)
        # chains over every annotation (a chain never leaves its scene), -1 outside the mask; the
        # future ones in a worker thread while this one does the rest (numpy releases the GIL)
        with Task("chains", _masked_chain, nxt, ts, config.future_steps, config.future_horizon_s, config) as future:
            past_rows, past_mask = _masked_chain(prv, ts, config.past_steps, config.past_horizon_s, config)
            columns = cls._rest(tables, ann, keyframes, samples, rows, config, ts, xyz, nxt, prv)
            fut_rows, fut_mask = future.result()
        return cls(**columns, fut_rows=fut_rows, fut_mask=fut_mask, past_rows=past_rows, past_mask=past_mask)

    @staticmethod
    def _rest(tables: NuScenesTables, ann: pd.DataFrame, keyframes: pd.DataFrame, samples: pd.DataFrame,
              rows: IntArray, config: GtConfig, ts: IntArray, xyz: FloatArray, nxt: IntArray,
              prv: IntArray) -> dict[str, Any]:
        """Every field but the chains."""
        # per-sample key-frame pose (keyframes has one row per sample, in the sample table's order)
        smp_pos = tables.lookup("sample_annotation", "sample_token", "sample")
        ego_t = keyframes[["ego_translation_x", "ego_translation_y", "ego_translation_z"]].to_numpy()
        ego_q = keyframes[["ego_rotation_w", "ego_rotation_x", "ego_rotation_y", "ego_rotation_z"]].to_numpy()
        sen_t = keyframes[["sensor_translation_x", "sensor_translation_y", "sensor_translation_z"]].to_numpy()
        sen_q = keyframes[["sensor_rotation_w", "sensor_rotation_x", "sensor_rotation_y",
                           "sensor_rotation_z"]].to_numpy()
        to_sensor, sensor_origin = sensor_frames(ego_t, ego_q, sen_t, sen_q)
        ego_dx = xyz[:, 0] - ego_t[smp_pos, 0]
        ego_dy = xyz[:, 1] - ego_t[smp_pos, 1]
        strings = {name: _strings(ann[col]) for name, col in (
            ("annotation_token", "token"), ("sample_token", "sample_token"), ("instance_token", "instance_token"),
            ("scene_token", "scene_token"), ("category_name", "category_name"),
            ("detection_class", "detection_class"), ("attribute_name", "attribute_name"),
            ("visibility_token", "visibility_token"))}
        own_local = np.einsum("nij,nj->ni", to_sensor[smp_pos, :2], xyz - sensor_origin[smp_pos])
        n_pts = (ann["num_lidar_pts"].to_numpy() + ann["num_radar_pts"].to_numpy()).astype(np.int64)
        size = ann[["size_w", "size_l", "size_h"]].to_numpy()
        rot = ann[["rotation_w", "rotation_x", "rotation_y", "rotation_z"]].to_numpy()
        nan_row = np.full((1, 2), np.nan)
        return dict(
            rows=rows, strings=strings,
            ints={c: ann[c].to_numpy() for c in ("num_attributes", "num_lidar_pts", "num_radar_pts")},
            ts=np.append(ts, ts[:1]), xyz=xyz, xy=np.concatenate([xyz[:, :2], nan_row]), size=size, rot=rot,
            n_pts=np.append(n_pts, -1).astype(np.int32),  # the column's type
            velocity=chains.box_velocity(xyz, ts, prv, nxt, config.velocity_max_gap_s),
            pos_in_scene=np.append(samples["index_in_scene"].to_numpy()[smp_pos], 0).astype(np.int32),
            own_local=np.concatenate([own_local, nan_row]),
            ego_dist=np.sqrt(ego_dx * ego_dx + ego_dy * ego_dy),
            in_rack=bike_rack_flags(strings["detection_class"], strings["category_name"], rows, smp_pos,
                                    xyz, size, rot),
        )

    def batch(self, lo: int, hi: int) -> pa.RecordBatch:
        """The boxes of ``rows[lo:hi]`` (columns documented in docs/formats.md)."""
        rows = self.rows[lo:hi]
        # a run of consecutive annotations (every box of --split all) is sliced, not gathered
        run = len(rows) > 0 and int(rows[-1]) - int(rows[0]) == len(rows) - 1
        sel: slice | IntArray = slice(int(rows[0]), int(rows[-1]) + 1) if run else rows
        fr, fm = self.fut_rows[sel], self.fut_mask[sel]  # fr -1 off the mask: the NaN / -1 rows
        future_xy = self.xy[fr]
        future_t = chains.elapsed_s(self.ts, fr, fm, own=sel)
        future_local = self.own_local[fr]  # each future position in the LIDAR_TOP frame of its own sample
        future_offset = np.where(fm, self.pos_in_scene[fr] - self.pos_in_scene[sel][:, None], -1)
        pr, pm = self.past_rows[sel], self.past_mask[sel]
        past_xy = self.xy[pr]
        xyz, size, rot, vel = self.xyz[sel], self.size[sel], self.rot[sel], self.velocity[sel]
        labels = motion_label_codes(xyz[:, :2], vel[:, :2], future_xy, future_t, fm, size)
        if run:
            s = {name: arr.slice(sel.start, len(rows)) for name, arr in self.strings.items()}
        else:
            take = pa.array(rows)
            s = {name: arr.take(take) for name, arr in self.strings.items()}
        columns: dict[str, Any] = {
            "annotation_token": s["annotation_token"],
            "sample_token": s["sample_token"],
            "instance_token": s["instance_token"],
            "scene_token": s["scene_token"],
            "timestamp": pa.array(self.ts[sel], pa.int64()),
            "category_name": s["category_name"],
            "detection_class": s["detection_class"],
            "attribute_name": s["attribute_name"],
            "num_attributes": pa.array(self.ints["num_attributes"][sel], pa.int32()),
            "visibility_token": s["visibility_token"],
            "num_lidar_pts": pa.array(self.ints["num_lidar_pts"][sel], pa.int32()),
            "num_radar_pts": pa.array(self.ints["num_radar_pts"][sel], pa.int32()),
            "translation_x": xyz[:, 0], "translation_y": xyz[:, 1], "translation_z": xyz[:, 2],
            "size_w": size[:, 0], "size_l": size[:, 1], "size_h": size[:, 2],
            "rotation_w": rot[:, 0], "rotation_x": rot[:, 1], "rotation_y": rot[:, 2], "rotation_z": rot[:, 3],
            "yaw": quaternion_to_yaw(rot),
            "velocity_x": vel[:, 0], "velocity_y": vel[:, 1],
            "ego_dist": self.ego_dist[sel],
            "in_bike_rack": pa.array(self.in_rack[lo:hi], pa.bool_()),
            "motion_label": motion_label_array(labels),
            "num_future": pa.array(fm.sum(axis=1), pa.int16()),
            "future_xy": fixed_list(future_xy, pa.float64()),
            "future_valid": fixed_list(fm, pa.bool_()),
            "future_time_s": fixed_list(future_t, pa.float64()),
            "future_num_pts": fixed_list(self.n_pts[fr], pa.int32()),
            "future_sample_offset": fixed_list(future_offset.astype(np.int16), pa.int16()),
            "future_local_xy": fixed_list(future_local, pa.float64()),
            "num_past": pa.array(pm.sum(axis=1), pa.int16()),
            "past_xy": fixed_list(past_xy, pa.float64()),
            "past_valid": fixed_list(pm, pa.bool_()),
            "past_time_s": fixed_list(chains.elapsed_s(self.ts, pr, pm, own=sel), pa.float64()),
        }
        return pa.RecordBatch.from_pydict(columns)

    def batches(self, rows_per_batch: int = BATCH_ROWS) -> Iterator[pa.RecordBatch]:
        """The boxes table in batches of ``rows_per_batch`` rows (at least one batch)."""
        n = len(self.rows)
        for lo in range(0, max(n, 1), rows_per_batch):
            yield self.batch(lo, min(lo + rows_per_batch, n))


@dataclasses.dataclass
class GroundTruth:
    """What build-gt produces: the samples table, the meta data and the boxes (assembled batch
    by batch from :class:`BoxColumns`; :attr:`boxes` is the whole table in memory).

    The table checksums are hashed in the background while the boxes are assembled and written;
    :attr:`meta` waits for them (so ask for it while the tables' reader is open).
    """

    samples: pa.Table
    partial_meta: dict[str, Any]  # the meta data but the table checksums
    columns: BoxColumns
    checksums: Callable[[], dict[str, str]]
    maps: dict[str, LaneGraph] = dataclasses.field(default_factory=dict)  # lane graph by location

    @functools.cached_property
    def meta(self) -> dict[str, Any]:
        return {**self.partial_meta, "table_checksums_sha256": self.checksums()}

    @functools.cached_property
    def boxes(self) -> pa.Table:
        return pa.Table.from_batches(list(self.columns.batches()))


def _masked_chain(link: IntArray, ts: IntArray, steps: int, seconds: float,
                  config: GtConfig) -> tuple[IntArray, BoolArray]:
    """Rows of the chain (-1 outside the PredictHelper mask) and the mask; int32 rows where they
    fit (half the memory traffic of the gathers)."""
    chain = chains.follow(link.astype(np.int32) if len(link) < 2**31 - 1 else link, steps)
    mask = chains.predict_helper_mask(ts, chain, seconds, config.buffer_s, PREDICT_HELPER_RATE_HZ)
    chain[~mask] = -1
    return chain, mask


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


BUILD_PHASES: Final[int] = 5
"""The phases of :func:`build_ground_truth` (the progress bar's length; writing is one more)."""


def build_ground_truth(tables: NuScenesTables, split: str, config: GtConfig = DEFAULT_CONFIG,
                       phases: Phases | None = None, *, maps: bool = True) -> GroundTruth:
    """Forecasting ground truth of every annotation of the scenes of ``split`` (its five phases
    shown on ``phases`` when given), with the lane graph of every location of its scenes when
    ``maps`` and the dataroot has map expansion files (:func:`fsbench.map.build.import_maps`)."""
    phases = phases or Phases(log, "build-gt", BUILD_PHASES, enabled=False)
    with phases.phase("scenes and samples"):
        scenes = scene_selection(tables, split)
        samples = tables.samples()
    with phases.phase("key frames and ego poses"):
        keyframes = tables.keyframes(config.sensor_channel)
    with phases.phase("annotations"):
        ann = tables.annotations()
    in_split = ann["scene_token"].isin(scenes["token"]).to_numpy()
    if not in_split.any():
        raise DataError(f"split '{split}' selects {len(scenes)} scenes of {tables.table_root} but none "
                        "of their samples has an annotation")
    with phases.phase("chains, masks, velocities and frames"):
        columns = BoxColumns.compute(tables, ann, keyframes, samples, np.flatnonzero(in_split), config)
    with phases.phase("HD maps"):
        graphs = import_maps(tables.dataroot, scenes) if maps else {}
    n_future = columns.fut_mask[columns.rows].sum(axis=1)
    keep_samples = samples["scene_token"].isin(scenes["token"]).to_numpy()
    sm = samples[keep_samples]
    sm_kf = keyframes[keep_samples]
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
        "fsbench_version": __version__,
        "config": config.to_json(),
        "dataroot": str(tables.dataroot),
        "version": tables.version,
        "split": split,
        "scenes": int(len(scenes)),
        "counts": {"samples": samples_table.num_rows, "boxes": len(columns.rows),
                   "annotations_read": len(ann),
                   "with_full_future": int((n_future == config.future_steps).sum())},
        "frames": FRAMES,
        "map": maps_meta(graphs, scenes) if graphs else None,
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
    return GroundTruth(samples=samples_table, partial_meta=meta, columns=columns,
                       checksums=lambda: tables.checksums, maps=graphs)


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


def bike_rack_flags(detection_class: pa.Array, category: pa.Array, rows: IntArray, sample_pos: IntArray,
                    xyz: FloatArray, size: FloatArray, rot: FloatArray) -> BoolArray:
    """For each annotation in ``rows``: a bicycle or motorcycle whose centre lies inside a bicycle
    rack annotated in the same sample (False for every other class).

    The other arguments have one entry per annotation: its detection class and category name,
    ``sample_pos`` an integer id of its sample (its row in the sample table), and its box.
    """
    is_cycle = pc.is_in(detection_class, value_set=pa.array(["bicycle", "motorcycle"])).to_numpy(zero_copy_only=False)
    cycles = np.flatnonzero(is_cycle[rows])
    racks = np.flatnonzero(pc.equal(category, BICYCLE_RACK_CATEGORY).fill_null(False).to_numpy(zero_copy_only=False))
    out = np.zeros(len(rows), dtype=bool)
    cycle_rows = rows[cycles]  # (no cycle or no rack: points_in_group_boxes returns all False at once)
    out[cycles] = points_in_group_boxes(sample_pos[cycle_rows], xyz[cycle_rows], sample_pos[racks], xyz[racks],
                                        size[racks], rot[racks])
    return out


LOW_CARDINALITY: Final[list[str]] = ["scene_token", "category_name", "detection_class", "attribute_name",
                                     "visibility_token", "motion_label"]


def write_ground_truth(gt: GroundTruth, work: Path | Workspace) -> Path:
    """Write ``WORK/gt/{samples,boxes}.parquet``, ``map/<location>/`` and ``meta.json`` as one
    atomic directory swap."""
    ws = workspace(work)
    with atomic_directory(ws.gt, overwrite=True) as tmp:
        write_table(gt.samples, tmp / ws.gt_samples.name)
        write_batches(gt.columns.batches(), tmp / ws.gt_boxes.name, dictionary=LOW_CARDINALITY)
        for location, graph in gt.maps.items():
            write_lane_graph(graph, tmp / ws.gt_map(location).relative_to(ws.gt))
        atomic_write_bytes(tmp / "meta.json", orjson.dumps(gt.meta, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS))
    return ws.gt


def build_gt(dataroot: Path, version: str, split: str, work: Path | Workspace, config: GtConfig = DEFAULT_CONFIG, *,
             progress: bool = True, maps: bool = True) -> GroundTruth:
    """Read ``dataroot/version``, build the ground truth of ``split`` and write it under ``work``
    (a progress bar over the phases with ``progress``)."""
    with Phases(log, "build-gt", BUILD_PHASES + 1, enabled=progress) as phases:
        gt = build_ground_truth(NuScenesTables(dataroot, version), split, config, phases, maps=maps)
        with phases.phase("writing"):
            write_ground_truth(gt, work)
    log.info("build-gt: %d boxes of %d samples in %s", len(gt.columns.rows), gt.samples.num_rows, work)
    return gt
