"""The nuScenes tracking evaluation of one run against WORK/gt (nuscenes-devkit 1.2.0
``TrackingEval``, config ``tracking_nips_2019``): which boxes, the tracks, the threshold sweep,
the metrics; the output layouts are :mod:`fsbench.eval.tracking.outputs`.

The steps, as the devkit takes them (``evaluate.py``, ``loaders.py``, ``algo.py``):

1. **Boxes.** Ground truth: the boxes of the 7 tracking classes, within the class range of the
   sample's LIDAR_TOP ego pose (< 50 / 40 m), with at least one lidar or radar point, not a
   bicycle or motorcycle in a bike rack; the object is the instance. Tracks: the run's boxes of a
   tracking class that carry a track (``track_id`` >= 0; a submission's ``tracking_id``), under
   the same range and bike-rack rules, and without ``num_pts`` 0 where the input gives it.
   Every sample of the split must be in the run (``allow_missing``: missing ones are empty).
2. **Track scores.** Each box's score becomes the mean score of its track in its scene (over the
   filtered boxes), the score every threshold compares.
3. **Interpolation.** Within a scene, a track or an object missing from frames between two of its
   boxes gets a box in each: (1 - r) x the box before + r x the box after, r = (t_after - t) /
   (t_after - t_before) (the devkit weights the after-box by the time to it, not from the
   before-box), the class of the box after; ground truth removed by the filters inside a track
   comes back this way.
4. **Recall thresholds.** Per class: the CLEAR-MOT events of every track box (no threshold) give
   the scores of the MATCH events; with recall i / GT after the i best, the thresholds of the
   recalls 0.1, 0.123, ..., 1 (40) by linear interpolation, NaN above the highest recall reached.
5. **Per threshold:** the CLEAR-MOT events of the boxes scoring >= it (:mod:`.mot`), their
   metrics (:func:`.algo.lane_metrics`); a threshold shared by several recalls is computed once.
6. **Per class:** AMOTA = mean MOTAR and AMOTP = mean MOTP over the 40 recalls (NaN: 0 and 2 m);
   the other metrics at the threshold of the highest MOTA (the highest recall among equals); a
   class without ground truth is NaN throughout. Over the classes: sums of the counts, means of
   the rest (NaN skipped).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Final

import numpy as np
import pyarrow as pa

from fsbench.errors import DataError
from fsbench.eval.detection.evaluate import pred_ego_dist, sample_index
from fsbench.eval.ground_truth import EvalGroundTruth
from fsbench.eval.filters import in_class_range, outside_bike_racks
from fsbench.eval.tracking import algo
from fsbench.eval.tracking.config import (
    AVG_METRIC_MAP,
    SUMMED_METRICS,
    THRESHOLD_METRICS,
    TRACKING_METRICS,
    TrackingConfig,
)
from fsbench.eval.tracking.mot import LaneCounts, MotBoxes, candidate_pairs, clear_mot
from fsbench.io.parquet import read_table
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import Predictions
from fsbench.runs.workspace import Workspace, workspace
from fsbench.timing import stopwatch
from fsbench.typing import FloatArray, IntArray

log = logging.getLogger(__name__)

_NO_RANGE: Final[float] = -1.0


@dataclasses.dataclass(frozen=True)
class SceneFrames:
    """Where each sample of the ground truth's split lies in time: ``scene`` (S,) index into
    ``scene_tokens``, ``frame`` (S,) its place in the scene (time order), ``timestamp_us`` (S,);
    ``instance`` (N,) the instance token index of every box of boxes.parquet (``instances``)."""

    scene_tokens: list[str]
    scene: IntArray
    frame: IntArray
    timestamp_us: IntArray
    instance: IntArray
    instances: pa.Array


def load_scene_frames(work: Path | Workspace, gt: EvalGroundTruth) -> SceneFrames:
    """The scenes, frames and instances of WORK/gt, aligned with ``gt`` (read from the same files)."""
    ws = workspace(work)
    hint = "run `fsbench build-gt` first"
    samples = read_table(ws.gt_samples, hint=hint, columns=["sample_token", "scene_token", "index_in_scene",
                                                            "timestamp"])
    if samples.column("sample_token").to_pylist() != gt.sample_tokens.to_pylist():
        raise DataError(f"{ws.gt_samples}: changed while it was read; score again")
    scenes = samples.column("scene_token").combine_chunks().dictionary_encode()
    boxes = read_table(ws.gt_boxes, hint=hint, columns=["instance_token"])
    inst = boxes.column("instance_token").combine_chunks().dictionary_encode()
    if len(inst) != len(gt.sample):
        raise DataError(f"{ws.gt_boxes}: changed while it was read; score again")
    return SceneFrames(scenes.dictionary.to_pylist(), scenes.indices.to_numpy().astype(np.int64),
                       samples.column("index_in_scene").to_numpy().astype(np.int64),
                       samples.column("timestamp").to_numpy().astype(np.int64),
                       inst.indices.to_numpy().astype(np.int64), inst.dictionary)


@dataclasses.dataclass
class TrackingResult:
    """Everything one tracking evaluation produces.

    ``label_metrics``: {metric: {class: value}} (metrics_summary.json's); ``metric_data``:
    {class: {confidence, recall_hypo, metric: (K,) per recall threshold}} (metrics_details.json's);
    ``counts``: the per-scene CLEAR-MOT counts at every distinct threshold (lanes ``lane_class``
    (L,) class index into ``config.class_names``, ``lane_threshold`` (L,)), what a scene
    resampling would sum; ``n_boxes``: (ground truth, track boxes) evaluated, interpolated ones
    included."""

    config: TrackingConfig
    label_metrics: dict[str, dict[str, float]]
    metric_data: dict[str, dict[str, FloatArray]]
    eval_time_s: float
    counts: LaneCounts
    lane_class: IntArray
    lane_threshold: FloatArray
    scene_tokens: list[str]
    n_boxes: tuple[int, int]
    best: dict[str, int | None]
    """Per class the recall threshold (index into its K) whose traditional metrics are reported."""

    def metric(self, name: str, class_name: str = "all") -> float:
        """One metric of one class, or over the classes (``all``: sums of counts, means of the rest)."""
        values = self.label_metrics[name]
        if class_name != "all":
            return float(values[class_name])
        return algo.over_classes(name, np.array([values[c] for c in self.config.class_names], np.float64),
                                 SUMMED_METRICS)

    def summary_lines(self, run: str) -> list[str]:
        """What ``fsbench score`` prints: the main metrics over the classes, then per class."""
        m = self.metric
        lines = [f"{run}: AMOTA {m('amota'):.4f}  AMOTP {m('amotp'):.4f}  MOTA {m('mota'):.4f}  MOTP {m('motp'):.4f}"
                 f"  RECALL {m('recall'):.4f}  IDS {m('ids'):.0f}  FRAG {m('frag'):.0f}  FP {m('fp'):.0f}"
                 f"  FN {m('fn'):.0f}",
                 f"  {'class':<12}{'AMOTA':>8}{'AMOTP':>8}{'MOTA':>8}{'RECALL':>8}{'IDS':>7}{'FRAG':>7}{'GT':>8}"]
        for c in self.config.class_names:
            v = {k: self.label_metrics[k][c] for k in ("amota", "amotp", "mota", "recall", "ids", "frag", "gt")}
            lines.append(f"  {c:<12}{v['amota']:>8.3f}{v['amotp']:>8.3f}{v['mota']:>8.3f}{v['recall']:>8.3f}"
                         f"{v['ids']:>7.0f}{v['frag']:>7.0f}{v['gt']:>8.0f}")
        return lines


# ---------------------------------------------------------------------------- inputs
def tracking_boxes(pred: Predictions, p_sample: IntArray, gt: EvalGroundTruth, config: TrackingConfig,
                   source: str) -> IntArray:
    """The rows of ``pred`` that are evaluated track boxes (step 1, the module docstring)."""
    if pred.track_id is None:
        raise DataError(f"{source}: the run has no track ids (a track_id column, or a tracking submission's "
                        "tracking_id); profile nuscenes-tracking scores tracks: run a tracker (e.g. --model tf) or "
                        "score a tracking submission")
    cls_ok = np.isin(pred.detection_class, [DETECTION_CLASSES.index(c) for c in config.tracking_names])
    rows = np.flatnonzero(cls_ok & (pred.track_id >= 0))
    per_sample = np.bincount(p_sample[rows], minlength=len(gt.sample_tokens))
    if len(per_sample) and per_sample.max() > config.max_boxes_per_sample:
        s = int(np.argmax(per_sample))
        raise DataError(f"{source}: sample {gt.sample_tokens[s].as_py()} has {per_sample[s]} track boxes; at most "
                        f"{config.max_boxes_per_sample} per sample are allowed (the nuScenes rule)")
    key = _group_ids(p_sample[rows], pred.track_id[rows])
    _, first, count = np.unique(key, return_index=True, return_counts=True)
    if len(count) and count.max() > 1:
        row = int(rows[first[int(np.argmax(count))]])
        raise DataError(f"{source}: track {pred.track_id[row]} has {count.max()} boxes in sample "
                        f"{gt.sample_tokens[int(p_sample[row])].as_py()}; a track has at most one box per sample")
    keep = np.zeros(len(pred), bool)
    keep[rows] = True
    keep &= in_class_range(pred.detection_class, pred_ego_dist(pred, p_sample, gt), _ranges(config))
    keep = outside_bike_racks(keep & (pred.num_pts != 0), pred.detection_class, p_sample, pred.translation, gt)
    return np.flatnonzero(keep)


def ground_truth_boxes(gt: EvalGroundTruth, config: TrackingConfig) -> IntArray:
    """The rows of the ground truth that are evaluated (step 1)."""
    cls_ok = np.isin(gt.detection_class, [DETECTION_CLASSES.index(c) for c in config.tracking_names])
    keep = cls_ok & in_class_range(gt.detection_class, gt.ego_dist, _ranges(config)) & (gt.num_pts != 0)
    return np.flatnonzero(keep & ~gt.in_bike_rack)


def _ranges(config: TrackingConfig) -> dict[str, float]:
    """Every detection class's range: the tracking ones', nothing else in range."""
    return {c: float(config.class_range_m.get(c, _NO_RANGE)) for c in DETECTION_CLASSES}


def _group_ids(a: IntArray, b: IntArray) -> IntArray:
    """Dense ids (N,) of the distinct (a, b) pairs, numbered in (a, b) order."""
    order = np.lexsort((b, a))
    new = np.r_[True, (a[order][1:] != a[order][:-1]) | (b[order][1:] != b[order][:-1])] if len(a) else np.zeros(0, bool)
    ids = np.empty(len(a), np.int64)
    ids[order] = np.cumsum(new) - 1
    return ids


def _with_gaps(key: IntArray, scene: IntArray, frame: IntArray, xy: FloatArray, cls: IntArray, score: FloatArray,
               scene_ts: IntArray) -> tuple[IntArray, IntArray, FloatArray, IntArray, FloatArray]:
    """The rows (key, frame, xy, cls, score) followed by an interpolated row for every frame a
    key skips between two of its rows (step 3); ``scene`` (N,) each row's scene, ``scene_ts``
    (scenes, frames) the frames' timestamps (µs)."""
    left, right, at = algo.gap_rows(key, frame)
    sc = scene[left]
    r = algo.right_ratio(scene_ts[sc, frame[left]], scene_ts[sc, at], scene_ts[sc, frame[right]])
    return (np.concatenate([key, key[right]]), np.concatenate([frame, at]),
            np.concatenate([xy, algo.interpolate(xy[left], xy[right], r)]), np.concatenate([cls, cls[right]]),
            np.concatenate([score, algo.interpolate(score[left], score[right], r)]))


def mot_boxes(pred: Predictions, rows: IntArray, p_sample: IntArray, gt: EvalGroundTruth, g_rows: IntArray,
              frames: SceneFrames, config: TrackingConfig) -> MotBoxes:
    """The evaluated boxes with track scores and interpolated boxes (steps 2 and 3), class
    indices into ``config.class_names``."""
    class_of = np.full(len(DETECTION_CLASSES), -1, np.int64)
    class_of[[DETECTION_CLASSES.index(c) for c in config.class_names]] = np.arange(len(config.class_names))
    n_frames = int(frames.frame.max(initial=-1)) + 1
    scene_ts = np.zeros((len(frames.scene_tokens), max(n_frames, 1)), np.int64)
    scene_ts[frames.scene, frames.frame] = frames.timestamp_us

    # tracks: one per (scene, track id); scores averaged over the filtered boxes, then the gaps filled
    ps = p_sample[rows]
    p_scene, p_frame = frames.scene[ps], frames.frame[ps]
    trk = _group_ids(p_scene, pred.track_id[rows])
    mean = algo.track_mean_scores(trk, p_frame, pred.score[rows])
    track_scene = np.zeros(int(trk.max(initial=-1)) + 1, np.int64)
    track_scene[trk] = p_scene
    tk, tf, txy, tcls, tscore = _with_gaps(trk, p_scene, p_frame, pred.translation[rows, :2],
                                           pred.detection_class[rows], mean, scene_ts)
    # objects: the instances, gaps filled; one object per (instance, class) for the matching
    gs = gt.sample[g_rows]
    g_scene, g_frame = frames.scene[gs], frames.frame[gs]
    inst = _group_ids(g_scene, frames.instance[g_rows])
    inst_scene = np.zeros(int(inst.max(initial=-1)) + 1, np.int64)
    inst_scene[inst] = g_scene
    ik, i_f, ixy, icls, _ = _with_gaps(inst, g_scene, g_frame, gt.translation[g_rows, :2],
                                       gt.detection_class[g_rows], np.zeros(len(g_rows)), scene_ts)
    # the devkit's frame lists: the sample's boxes in boxes.parquet's order, then the interpolated
    # ones in the order their instance first appears in the scene (first frame, then list place)
    first_rank = np.full(len(inst_scene), np.iinfo(np.int64).max)
    np.minimum.at(first_rank, inst, g_frame * len(gt.sample) + g_rows)
    order = np.concatenate([g_rows, len(gt.sample) * (n_frames + 1) + first_rank[ik[len(g_rows):]]])
    return MotBoxes(len(frames.scene_tokens), len(config.class_names), inst_scene[ik], i_f, class_of[icls],
                    _group_ids(ik, icls), order, ixy, track_scene[tk], tf, class_of[tcls], tk, tscore, txy)


# ---------------------------------------------------------------------------- evaluation
def evaluate_tracking(pred: Predictions, gt: EvalGroundTruth, frames: SceneFrames, config: TrackingConfig, *,
                      source: str, allow_missing: bool = False) -> TrackingResult:
    """The nuScenes tracking evaluation of ``pred`` (the module docstring)."""
    start = time.perf_counter()
    with stopwatch(log, "tracking: boxes, track scores, interpolation"):
        p_sample = sample_index(pred, gt, source, allow_missing)
        rows = tracking_boxes(pred, p_sample, gt, config, source)
        boxes = mot_boxes(pred, rows, p_sample, gt, ground_truth_boxes(gt, config), frames, config)
        pairs = candidate_pairs(boxes, config.dist_th_tp_m)
    names = config.class_names
    n_cls, k = len(names), config.num_thresholds
    with stopwatch(log, "tracking: recall thresholds"):
        first = clear_mot(boxes, np.arange(n_cls), np.full(n_cls, -np.inf), pairs, match_scores=True)
        gt_boxes = np.bincount(boxes.gt_cls, minlength=n_cls)
        objects = np.array([len(np.unique(boxes.gt_obj[boxes.gt_cls == c])) for c in range(n_cls)])
        thresholds = {}
        for c in range(n_cls):
            if gt_boxes[c]:
                thresholds[c] = algo.recall_thresholds(first.match_score[first.match_lane == c], int(gt_boxes[c]),
                                                       config.min_recall, k)
    unique = {c: np.unique(t[~np.isnan(t)]) for c, (t, _) in thresholds.items()}
    lane_cls = np.concatenate([np.full(len(u), c, np.int64) for c, u in unique.items()] + [np.zeros(0, np.int64)])
    lane_thr = np.concatenate([*unique.values(), np.zeros(0)])
    with stopwatch(log, f"tracking: CLEAR-MOT at {len(lane_cls)} thresholds"):
        counts = clear_mot(boxes, lane_cls, lane_thr, pairs)
    per_lane = algo.lane_metrics(**counts.totals())
    label: dict[str, dict[str, float]] = {m: {c: float("nan") for c in names} for m in TRACKING_METRICS}
    data: dict[str, dict[str, FloatArray]] = {}
    bests: dict[str, int | None] = {name: None for name in names}
    for c, name in enumerate(names):
        md = {m: np.full(k, np.nan) for m in ("confidence", "recall_hypo", *THRESHOLD_METRICS)}
        data[name] = md
        if c not in thresholds:
            continue  # no ground truth: NaN throughout
        md["confidence"], md["recall_hypo"] = thresholds[c]
        lanes = lane_cls == c
        for m in THRESHOLD_METRICS:
            if lanes.any():
                md[m] = algo.threshold_values(md["confidence"], unique[c], per_lane[m][lanes])
            else:  # no recall threshold reached
                md[m] = np.full(k, algo.unreached_values(m, config.metric_worst[m], int(objects[c]),
                                                         int(gt_boxes[c])))
        best = bests[name] = algo.best_threshold(md["mota"])
        if best is not None:
            for m in THRESHOLD_METRICS:
                label[m][name] = float(md[m][best])
        for m, per_threshold in AVG_METRIC_MAP.items():
            label[m][name] = algo.averaged(md[per_threshold], float(config.metric_worst[m]))
    return TrackingResult(config, label, data, time.perf_counter() - start, counts, lane_cls, lane_thr,
                          frames.scene_tokens, (len(boxes.gt_cls), len(boxes.pr_cls)), bests)
