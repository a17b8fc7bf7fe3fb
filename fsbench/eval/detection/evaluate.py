"""nuScenes detection evaluation of one run against WORK/gt: filters, matching, metrics, and the
output tables (devkit-layout JSON, long-form Parquet, matches, breakdowns).

The maths lives in :mod:`fsbench.eval.detection.algo`; this module loads, selects and assembles.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

import numpy as np
import pyarrow as pa

from fsbench.errors import DataError
from fsbench.eval.detection import algo
from fsbench.eval.detection.config import (
    FORCED_NAN,
    PERIOD_PI_CLASSES,
    TP_METRIC_NAMES,
    TP_METRICS,
    DetectionConfig,
)
from fsbench.eval.filters import (
    DISTANCE_BINS_M,
    VISIBILITY_BINS,
    distance_bin_label,
    in_class_range,
    outside_bike_racks,
    relabel,
)
from fsbench.eval.ground_truth import EvalGroundTruth
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import NO_ATTRIBUTE, Predictions
from fsbench.timing import stopwatch

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------- filters
def gt_keep(gt: EvalGroundTruth, config: DetectionConfig) -> np.ndarray:
    """Ground truth that is evaluated (rules 1, 4, 5, 6): a detection class, within its range,
    with points, not a cycle in a bike rack."""
    cls = gt.detection_class
    multi = np.flatnonzero((cls >= 0) & (gt.num_attributes > 1))
    if len(multi):
        raise DataError(f"{gt.checksum_source / 'boxes.parquet'}: annotation {gt.token[int(multi[0])].as_py()} has "
                        f"{gt.num_attributes[multi[0]]} attributes; the nuScenes evaluation allows at most one "
                        "per ground-truth box")
    return (cls >= 0) & in_class_range(cls, gt.ego_dist, config.class_range_m) & (gt.num_pts != 0) & ~gt.in_bike_rack


def pred_ego_dist(pred: Predictions, pred_sample: np.ndarray, gt: EvalGroundTruth) -> np.ndarray:
    """2-D distance of each box to its sample's LIDAR_TOP ego pose (rule 4)."""
    return algo.center_distance(pred.translation[:, :2], gt.ego_xy[pred_sample])


def pred_keep(pred: Predictions, pred_sample: np.ndarray, ego_dist: np.ndarray, gt: EvalGroundTruth,
              config: DetectionConfig) -> np.ndarray:
    """Predictions that are evaluated (rules 4, 6, and 3 when the submission gives num_pts)."""
    keep = in_class_range(pred.detection_class, ego_dist, config.class_range_m) & (pred.num_pts != 0)
    return outside_bike_racks(keep, pred.detection_class, pred_sample, pred.translation, gt)


def sample_index(pred: Predictions, gt: EvalGroundTruth, source: str, allow_missing: bool) -> np.ndarray:
    """Index of each prediction's sample in the ground truth's samples; DataError when the
    submission's samples are not exactly the split's (missing ones allowed with
    ``allow_missing``)."""
    keys = pa.array(pred.sample_tokens, pa.string())
    pos = pa.compute.index_in(keys, value_set=gt.sample_tokens)
    if pos.null_count:
        bad = [t for t, p in zip(pred.sample_tokens, pos.to_pylist()) if p is None]
        raise DataError(f"{source}: {len(bad)} sample tokens are not samples of the ground truth's split "
                        f"(first: {bad[0]}); score against the split the submission was made for "
                        "(`fsbench build-gt --split ...`)")
    present = np.zeros(len(gt.sample_tokens), dtype=bool)
    present[pos.to_numpy(zero_copy_only=False)] = True
    if not allow_missing and not present.all():
        missing = np.flatnonzero(~present)
        raise DataError(f"{source}: {len(missing)} samples of the split have no entry in the submission (first: "
                        f"{gt.sample_tokens[int(missing[0])].as_py()}); the nuScenes evaluation requires every "
                        "sample, with an empty list where there is no box (or pass --missing-samples-empty)")
    return pos.to_numpy(zero_copy_only=False).astype(np.int64)[pred.sample]


# ---------------------------------------------------------------------------- evaluation
@dataclasses.dataclass
class DetectionResult:
    """Everything one detection evaluation produces."""

    config: DetectionConfig
    label_aps: dict[str, dict[float, float]]
    label_tp_errors: dict[str, dict[str, float]]
    metric_data: dict[tuple[str, float], algo.MetricData]
    npos: dict[str, int]
    n_tp: dict[str, int]
    matches: pa.Table
    gt_matched: np.ndarray  # (T, N) whether each annotation row was matched at each threshold
    gt_evaluated: np.ndarray  # (N,)
    eval_time_s: float
    context: tuple[Predictions, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    """(predictions, evaluated prediction rows, sample of every prediction, ego distance of every
    prediction, evaluated GT rows): what the breakdowns re-score."""
    candidates: algo.Candidates
    """The candidate pairs of the matching (positions in the evaluated prediction and GT rows):
    those of any subset of both rows are the pairs with both ends in it."""
    score_order: np.ndarray
    """Positions in the evaluated prediction rows, best first (:func:`algo.score_order`)."""

    @property
    def mean_dist_aps(self) -> dict[str, float]:
        return {c: np.mean(list(d.values())) for c, d in self.label_aps.items()}

    @property
    def mean_ap(self) -> float:
        return float(np.mean(list(self.mean_dist_aps.values())))

    @property
    def tp_errors(self) -> dict[str, float]:
        return {m: float(np.nanmean([self.label_tp_errors[c][m] for c in self.config.class_names]))
                for m in TP_METRICS}

    @property
    def tp_scores(self) -> dict[str, float]:
        return {m: max(0.0, 1.0 - e) for m, e in self.tp_errors.items()}

    @property
    def nd_score(self) -> float:
        return algo.nd_score(self.mean_ap, self.tp_errors, self.config.mean_ap_weight)

    def summary(self, meta: dict[str, Any]) -> dict[str, Any]:
        """metrics_summary.json in the devkit's layout (``DetectionMetrics.serialize()`` + meta)."""
        return {"label_aps": {c: {float(t): v for t, v in d.items()} for c, d in self.label_aps.items()},
                "mean_dist_aps": {c: float(v) for c, v in self.mean_dist_aps.items()},
                "mean_ap": self.mean_ap, "label_tp_errors": self.label_tp_errors, "tp_errors": self.tp_errors,
                "tp_scores": self.tp_scores, "nd_score": self.nd_score, "eval_time": self.eval_time_s,
                "cfg": self.config.devkit_cfg(), "meta": meta}

    def details(self) -> dict[str, Any]:
        """metrics_details.json in the devkit's layout (``DetectionMetricDataList.serialize()``)."""
        return {f"{c}:{t}": md.serialize() for (c, t), md in self.metric_data.items()}


def tp_error_values(pred: Predictions, p: np.ndarray, gt: EvalGroundTruth, g: np.ndarray,
                    class_name: str) -> dict[str, np.ndarray]:
    """The five errors (n,) of matched pairs (predictions ``p``, ground truth ``g``) (rule 10)."""
    trans = algo.center_distance(pred.translation[p, :2], gt.translation[g, :2])
    vel = algo.center_distance(pred.velocity[p], gt.velocity[g])
    scale = 1 - algo.scale_iou(gt.size[g], pred.size[p])
    period = np.pi if class_name in PERIOD_PI_CLASSES else 2 * np.pi
    orient = np.abs(algo.angle_diff(algo.quaternion_yaw(gt.rotation[g]), algo.quaternion_yaw(pred.rotation[p]),
                                    period))
    gt_attr = gt.attribute[g]
    attr = np.where(gt_attr == NO_ATTRIBUTE, np.nan, 1 - (gt_attr == pred.attribute[p]).astype(float))
    return {"trans_err": trans, "vel_err": vel, "scale_err": scale, "orient_err": orient, "attr_err": attr}


@dataclasses.dataclass
class _Scored:
    label_aps: dict[str, dict[float, float]]
    mds: dict[tuple[str, float], algo.MetricData]
    npos: dict[str, int]
    n_tp: dict[str, int]
    rank: np.ndarray
    match: np.ndarray  # (T, len(pk)) rows of gk
    errors_tp: dict[str, np.ndarray]
    candidates: algo.Candidates
    order: np.ndarray


def _score(pred: Predictions, pk: np.ndarray, p_sample: np.ndarray, gt: EvalGroundTruth, gk: np.ndarray,
           config: DetectionConfig, *, with_errors: bool = True, cands: algo.Candidates | None = None,
           order: np.ndarray | None = None) -> _Scored:
    """Matching and per-class curves of the predictions ``pk`` against the ground truth ``gk``
    (``cands``: their candidate pairs, ``order``: their :func:`algo.score_order`, when known)."""
    n_cls = len(DETECTION_CLASSES)
    p_cls, g_cls = pred.detection_class[pk], gt.detection_class[gk]
    p_group = p_sample[pk] * n_cls + p_cls
    g_group = gt.sample[gk] * n_cls + g_cls
    ths = np.array(config.dist_ths_m, dtype=np.float64)
    p_score = pred.score[pk]
    if order is None:
        order = algo.score_order(p_score, pk)  # positions in pk, best first
    rank = np.empty(len(pk), dtype=np.int64)
    rank[order] = np.arange(len(pk))
    if cands is None:
        cands = algo.candidate_pairs_in_strips(p_group, pred.translation[pk, :2], g_group, gt.translation[gk, :2],
                                               ths.max())
    match = algo.greedy_match(rank, p_group, cands, ths, len(gk))
    label_aps: dict[str, dict[float, float]] = {}
    mds: dict[tuple[str, float], algo.MetricData] = {}
    npos: dict[str, int] = {}
    n_tp: dict[str, int] = {}
    errors_tp = {m: np.full(len(pk), np.nan) for m in TP_METRICS}
    t_tp = list(config.dist_ths_m).index(config.dist_th_tp_m)
    cls_in_order = p_cls[order]
    by_class = order[np.argsort(cls_in_order, kind="stable")]  # by class, in score order within one
    bounds = np.searchsorted(np.sort(cls_in_order), np.arange(len(config.class_names) + 1))
    g_counts = np.bincount(g_cls[g_cls >= 0], minlength=len(config.class_names))
    for c, name in enumerate(config.class_names):
        sel = by_class[bounds[c]:bounds[c + 1]]  # = order[p_cls[order] == c]
        sel_score = p_score[sel]
        npos[name] = int(g_counts[c])
        label_aps[name] = {}
        for t, th in enumerate(config.dist_ths_m):
            matched = match[t, sel]
            is_tp = matched >= 0
            errs = None
            if with_errors and is_tp.any():
                errs = tp_error_values(pred, pk[sel[is_tp]], gt, gk[matched[is_tp]], name)
            if t == t_tp:
                n_tp[name] = int(is_tp.sum())
                if errs is not None:
                    for m in TP_METRICS:
                        errors_tp[m][sel[is_tp]] = errs[m]
            md = algo.accumulate(is_tp, sel_score, npos[name], errs)
            mds[(name, th)] = md
            label_aps[name][th] = algo.calc_ap(md, config.min_recall, config.min_precision)
    return _Scored(label_aps, mds, npos, n_tp, rank, match, errors_tp, cands, order)


def evaluate(pred: Predictions, gt: EvalGroundTruth, config: DetectionConfig, *, source: str,
             allow_missing: bool = False) -> DetectionResult:
    """The nuScenes detection evaluation of ``pred`` (rules 1-12 of docs/protocols.md)."""
    start = time.perf_counter()
    with stopwatch(log, "detection filters"):
        p_sample = sample_index(pred, gt, source, allow_missing)
        p_dist = pred_ego_dist(pred, p_sample, gt)
        pk = np.flatnonzero(pred_keep(pred, p_sample, p_dist, gt, config))
        gk = np.flatnonzero(gt_keep(gt, config))
    with stopwatch(log, "detection matching and metrics"):
        sc = _score(pred, pk, p_sample, gt, gk, config)
    label_tp: dict[str, dict[str, float]] = {}
    for name in config.class_names:
        md = sc.mds[(name, config.dist_th_tp_m)]
        label_tp[name] = {m: float("nan") if m in FORCED_NAN.get(name, ()) else algo.calc_tp(md, config.min_recall, m)
                          for m in TP_METRICS}
    gt_matched = np.zeros((len(config.dist_ths_m), len(gt.sample)), dtype=bool)
    for t in range(len(config.dist_ths_m)):
        gt_matched[t, gk[sc.match[t][sc.match[t] >= 0]]] = True
    gt_evaluated = np.zeros(len(gt.sample), dtype=bool)
    gt_evaluated[gk] = True
    eval_time = time.perf_counter() - start
    matches = matches_table(pred, pk, p_sample, p_dist, sc.rank, sc.match, gk, gt, sc.errors_tp, config)
    return DetectionResult(config, sc.label_aps, label_tp, sc.mds, sc.npos, sc.n_tp, matches, gt_matched,
                           gt_evaluated, eval_time, (pred, pk, p_sample, p_dist, gk), sc.candidates, sc.order)


def distance_breakdown(result: DetectionResult, gt: EvalGroundTruth) -> list[dict[str, Any]]:
    """AP per class (mean over thresholds) and recall per class and threshold with ground truth
    and predictions restricted to each ego-distance bin (:data:`fsbench.eval.filters.DISTANCE_BINS_M`)."""
    pred, pk, p_sample, p_dist, gk = result.context
    config = result.config
    rows: list[dict[str, Any]] = []
    cands, order = result.candidates, result.score_order
    for lo, hi in DISTANCE_BINS_M:
        p_in = (p_dist[pk] >= lo) & (p_dist[pk] < hi)
        g_in = (gt.ego_dist[gk] >= lo) & (gt.ego_dist[gk] < hi)
        pb, gb = pk[p_in], gk[g_in]
        p_pos, g_pos = np.cumsum(p_in) - 1, np.cumsum(g_in) - 1
        both = p_in[cands.pred] & g_in[cands.gt]  # the bin's pairs: those with both ends in it, renumbered
        sub = algo.Candidates(p_pos[cands.pred[both]], g_pos[cands.gt[both]], cands.dist[both])
        sub_order = p_pos[order[p_in[order]]]  # a subset keeps the order of (score, index)
        sc = _score(pred, pb, p_sample, gt, gb, config, with_errors=False, cands=sub, order=sub_order)
        label = distance_bin_label(lo, hi)
        pb_cls = pred.detection_class[pb]
        hits = np.stack([np.bincount(pb_cls[sc.match[t] >= 0], minlength=len(DETECTION_CLASSES))
                         for t in range(len(config.dist_ths_m))])
        for name in config.class_names:
            rows.append({"breakdown": "distance", "bin": label, "class": name, "threshold_m": None,
                         "metric": "ap", "value": float(np.mean(list(sc.label_aps[name].values()))),
                         "count": sc.npos[name]})
            c = DETECTION_CLASSES.index(name)
            for t, th in enumerate(config.dist_ths_m):
                hit = int(hits[t, c])
                rows.append({"breakdown": "distance", "bin": label, "class": name, "threshold_m": th,
                             "metric": "recall", "value": hit / sc.npos[name] if sc.npos[name] else float("nan"),
                             "count": sc.npos[name]})
    return rows


def recall_breakdowns(result: DetectionResult, gt: EvalGroundTruth) -> list[dict[str, Any]]:
    """Recall of the evaluated ground truth per visibility bin and motion label, per class and
    threshold, and averaged over the thresholds (the ForeSight supplementary table)."""
    rows: list[dict[str, Any]] = []
    config = result.config
    ev = result.gt_evaluated
    keys = {"visibility": relabel(gt.visibility, VISIBILITY_BINS), "motion": relabel(gt.motion_label, {}, keep=True)}
    n_th, n_cls = len(config.dist_ths_m), len(DETECTION_CLASSES)
    cls = gt.detection_class
    for breakdown, labels in keys.items():
        names, code = np.unique(labels[ev], return_inverse=True)  # the sorted labels of the evaluated boxes
        # one count per (label, class) and per (threshold, label, class): group sizes and hits
        group = code * n_cls + cls[ev]
        counts = np.bincount(group, minlength=len(names) * n_cls)
        hits = np.stack([np.bincount(group[result.gt_matched[t, ev]], minlength=len(names) * n_cls)
                         for t in range(n_th)])
        for j, label in enumerate(names):
            for c, name in enumerate(DETECTION_CLASSES):
                n = int(counts[j * n_cls + c])
                # k / n: what the mean of n booleans with k True gives
                recalls = [float(hits[t, j * n_cls + c] / n) if n else float("nan") for t in range(n_th)]
                for th, r in zip(config.dist_ths_m, recalls):
                    rows.append({"breakdown": breakdown, "bin": label, "class": name, "threshold_m": th,
                                 "metric": "recall", "value": r, "count": n})
                rows.append({"breakdown": breakdown, "bin": label, "class": name, "threshold_m": None,
                             "metric": "average_recall", "value": float(np.mean(recalls)) if n else float("nan"),
                             "count": n})
    return rows


def detection_rows(result: DetectionResult) -> list[dict[str, Any]]:
    """The metrics as long-form rows (class, threshold, metric, value, count), with summary rows
    (class 'all')."""
    rows: list[dict[str, Any]] = []
    for name in result.config.class_names:
        for th, ap in result.label_aps[name].items():
            rows.append({"class": name, "threshold_m": th, "metric": "ap", "value": ap, "count": result.npos[name]})
        rows.append({"class": name, "threshold_m": None, "metric": "mean_ap", "value": float(result.mean_dist_aps[name]),
                     "count": result.npos[name]})
        for m in TP_METRICS:
            rows.append({"class": name, "threshold_m": result.config.dist_th_tp_m, "metric": m,
                         "value": result.label_tp_errors[name][m], "count": result.n_tp[name]})
    total = sum(result.npos.values())
    rows.append({"class": "all", "threshold_m": None, "metric": "mAP", "value": result.mean_ap, "count": total})
    for m, v in result.tp_errors.items():
        rows.append({"class": "all", "threshold_m": result.config.dist_th_tp_m, "metric": TP_METRIC_NAMES[m],
                     "value": v, "count": sum(result.n_tp.values())})
    rows.append({"class": "all", "threshold_m": None, "metric": "NDS", "value": result.nd_score, "count": total})
    return rows


def matches_table(pred: Predictions, pk: np.ndarray, p_sample: np.ndarray, p_dist: np.ndarray, rank: np.ndarray,
                  match: np.ndarray, gk: np.ndarray, gt: EvalGroundTruth, errors: dict[str, np.ndarray],
                  config: DetectionConfig) -> pa.Table:
    """One row per evaluated prediction, in submission order (docs/formats.md, matches.parquet)."""
    t_tp = list(config.dist_ths_m).index(config.dist_th_tp_m)
    gt_row = np.where(match >= 0, gk[np.maximum(match, 0)], -1)  # (T, P) rows of boxes.parquet
    n = len(pk)
    columns: dict[str, Any] = {
        "pred_index": pa.array(pk, pa.int64()),
        "sample_token": gt.sample_tokens.take(pa.array(p_sample[pk])),
        "detection_class": pa.array(DETECTION_CLASSES, pa.string()).take(pa.array(pred.detection_class[pk])),
        "score": pred.score[pk],
        "rank": pa.array(rank, pa.int64()),
        "ego_dist": p_dist[pk],
        "is_tp": pa.FixedSizeListArray.from_arrays(pa.array((match >= 0).T.reshape(-1)), len(config.dist_ths_m)),
        "gt_row": pa.FixedSizeListArray.from_arrays(pa.array(gt_row.T.reshape(-1).astype(np.int64)),
                                                    len(config.dist_ths_m)),
        "matched_annotation_token": gt.token.take(pa.array(gt_row[t_tp], mask=gt_row[t_tp] < 0)) if n
        else pa.array([], pa.string()),
    }
    for m in TP_METRICS:
        columns[m] = errors[m]
    return pa.table(columns)
