"""Pure array functions of the nuScenes tracking evaluation (nuscenes-devkit 1.2.0
``nuscenes/eval/tracking``: ``loaders.create_tracks`` / ``interpolate_tracks``,
``algo.TrackingEvaluation.compute_thresholds`` / ``accumulate``, ``metrics.py``,
``evaluate.TrackingEval.evaluate``), re-derived as vectorised maths.

Shapes: N boxes, L lanes (a lane is one class at one score threshold), K recall thresholds.
The CLEAR-MOT matching itself is :mod:`fsbench.eval.tracking.mot`.
"""

from __future__ import annotations

import warnings
from typing import Final

import numpy as np

from fsbench.typing import BoolArray, FloatArray, IntArray

FRAME_PERIOD_S: Final[float] = 0.5
"""The sample period TID and LGD multiply frame counts by (the devkit's constant, not the data's)."""
MT_RATIO: Final[float] = 0.8
"""Mostly tracked: matched in at least this share of its frames (motmetrics' ``mostly_tracked``)."""
ML_RATIO: Final[float] = 0.2
"""Mostly lost: matched in less than this share of its frames (motmetrics' ``mostly_lost``)."""


# ---------------------------------------------------------------------------- tracks
def track_mean_scores(track: IntArray, frame: IntArray, score: FloatArray) -> FloatArray:
    """Each box's track score (N,): the mean of the scores of its track's boxes, as
    ``np.mean`` of the list the devkit builds (the track's boxes in frame order) computes it.

    ``track`` (N,) track of each box (a track has at most one box per frame), ``frame`` (N,) its
    frame, ``score`` (N,). NumPy sums with pairwise summation, so the mean of n values depends
    on their order and on n: tracks are grouped by length and each group is reduced along rows
    of an (tracks, n) array, which is the same summation as one ``np.mean`` per track."""
    out = np.empty(len(track), np.float64)
    if not len(track):
        return out
    order = np.lexsort((frame, track))
    t = track[order]
    starts = np.flatnonzero(np.r_[True, t[1:] != t[:-1]])
    lengths = np.diff(np.r_[starts, len(t)])
    for n in np.unique(lengths).tolist():
        first = starts[lengths == n]
        rows = order[first[:, None] + np.arange(n)[None, :]]  # (tracks, n) in frame order
        out[rows] = np.mean(score[rows], axis=1)[:, None]
    return out


def gap_rows(track: IntArray, frame: IntArray) -> tuple[IntArray, IntArray, IntArray]:
    """The frames a track skips between two of its boxes, which the devkit's
    ``interpolate_tracks`` fills: (left (G,), right (G,), frame (G,)) the rows of the boxes before
    and after each missing frame and the frame itself, for every track (N,) with boxes at frames
    ``frame`` (N,), at most one per frame; gaps in order of (track, frame)."""
    order = np.lexsort((frame, track))
    t, f = track[order], frame[order]
    gap = (t[1:] == t[:-1]) & (f[1:] - f[:-1] > 1)
    (at,) = np.nonzero(gap)
    missing = f[at + 1] - f[at] - 1
    left = np.repeat(order[at], missing)
    right = np.repeat(order[at + 1], missing)
    step = np.arange(int(missing.sum())) - np.repeat(np.cumsum(missing) - missing, missing) + 1
    return left, right, np.repeat(f[at], missing) + step


def interpolate(left: FloatArray, right: FloatArray, right_ratio: FloatArray) -> FloatArray:
    """``(1 - r) * left + r * right`` (G, ...) with r (G,), the devkit's ``interp_list`` /
    ``interp_float``. The devkit's r is (t_right - t) / (t_right - t_left), the weight of the
    *left* box's time distance, given to the right box: a box just after the left one gets
    mostly the right one's position (:func:`right_ratio`)."""
    r = right_ratio.reshape(right_ratio.shape + (1,) * (left.ndim - 1))
    return (1.0 - r) * left + r * right


def right_ratio(t_left_us: IntArray, t_us: IntArray, t_right_us: IntArray) -> FloatArray:
    """The devkit's ``right_ratio`` (G,): float(t_right - t) / (t_right - t_left), timestamps in µs."""
    return (t_right_us - t_us).astype(np.float64) / (t_right_us - t_left_us).astype(np.float64)


# ---------------------------------------------------------------------------- thresholds
def recall_thresholds(match_scores: FloatArray, gt_count: int, min_recall: float,
                      num_thresholds: int) -> tuple[FloatArray, FloatArray]:
    """The score thresholds of the hypothetical recalls (``compute_thresholds``):
    (thresholds (K,), recall_hypo (K,)), K = ``num_thresholds``, both highest recall first.

    With s the scores of the matched (MATCH, not SWITCH) boxes at no threshold, sorted
    descending, recall r_i = i / gt_count after the i best; the recalls
    linspace(min_recall, 1, K) rounded to 12 decimals; threshold = np.interp(recall, r, s,
    right=0), NaN where the recall exceeds the highest reached. Without any matched box both are
    NaN throughout."""
    if len(match_scores) == 0:
        nan = np.full(num_thresholds, np.nan)
        return nan, nan.copy()
    scores = np.sort(np.asarray(match_scores, np.float64))[::-1]
    rec = np.arange(1, len(scores) + 1) / gt_count
    rec_interp = np.linspace(min_recall, 1, num_thresholds).round(12)
    thresholds = np.interp(rec_interp, rec, scores, right=0)
    thresholds[rec_interp > rec.max()] = np.nan
    return thresholds[::-1].copy(), rec_interp[::-1].copy()


def threshold_values(thresholds: FloatArray, unique: FloatArray, values: FloatArray) -> FloatArray:
    """Per-threshold values (..., K) from the values (..., U) of the distinct thresholds
    ``unique`` (U,) (ascending, each computed once): the value of each threshold's equal, NaN at
    a NaN threshold (the devkit's ``rep_counts`` repetition and NaN padding)."""
    valid = ~np.isnan(thresholds)
    pos = np.searchsorted(unique, np.where(valid, thresholds, 0.0))
    out = np.full(values.shape[:-1] + thresholds.shape, np.nan)
    out[..., valid] = values[..., pos[valid]]
    return out


def unreached_values(metric: str, worst: float, n_objects: int, n_boxes: int) -> float:
    """A per-threshold metric's value when no recall threshold is reached (``metric_worst``; -1:
    ML every object, GT and FN every box, FP, IDS and FRAG NaN)."""
    if worst != -1:
        return float(worst)
    if metric == "ml":
        return float(n_objects)
    if metric in ("gt", "fn"):
        return float(n_boxes)
    if metric in ("fp", "ids", "frag"):
        return float("nan")
    raise ValueError(f"metric_worst of {metric} is -1, which the devkit defines only for ml, gt, fn, fp, ids, frag")


# ---------------------------------------------------------------------------- metrics
def lane_metrics(tp: IntArray, fn: IntArray, fp: IntArray, ids: IntArray, gt: IntArray, d_sum: FloatArray,
                 frames: IntArray, mt: IntArray, ml: IntArray, frag: IntArray, tid_frames: IntArray,
                 lgd_frames: IntArray, tracked_objects: IntArray) -> dict[str, FloatArray]:
    """The per-threshold metrics (L,) from the CLEAR-MOT counts of each lane (motmetrics 1.4.0 and
    the devkit's ``metrics.py``), each NaN where its denominator is 0:

    - recall = (TP + IDS) / GT (motmetrics counts a switch as a detection);
    - MOTAR = max(0, 1 - (FN + IDS + FP - (1 - r) GT) / (r GT)), r = TP / GT (matches only);
    - MOTA = max(0, 1 - (FN + IDS + FP) / GT); MOTP = sum of matched distances / (TP + IDS);
    - FAF = FP / frames x 100 (frames with a box of the class);
    - MT, ML, FRAG as counted; TID = 0.5 s x sum(first matched frame - first frame) / tracked
      objects, LGD = 0.5 s x sum(longest unmatched run) / tracked objects.

    ``tp`` are MATCH events, ``ids`` SWITCH events; ``tid_frames`` / ``lgd_frames`` are frame
    sums over the ``tracked_objects`` (objects matched at least once)."""
    f = np.float64
    with np.errstate(divide="ignore", invalid="ignore"):
        rec_m = tp / gt
        nominator = (fn + ids + fp) - (1 - rec_m) * gt
        denominator = rec_m * gt
        motar = np.where(denominator == 0, np.nan, np.maximum(0, 1 - 1.0 * nominator / denominator))
        det = tp + ids
        out = {
            "recall": det / gt,
            "motar": motar,
            "gt": gt.astype(f),
            "mota": np.maximum(0, 1.0 - (fn + ids + fp) / gt),
            "motp": np.where(det == 0, np.nan, d_sum / det),
            "mt": mt.astype(f),
            "ml": ml.astype(f),
            "faf": fp / frames * 100,
            "tp": tp.astype(f),
            "fp": fp.astype(f),
            "fn": fn.astype(f),
            "ids": ids.astype(f),
            "frag": frag.astype(f),
            "tid": np.where(tracked_objects == 0, np.nan, tid_frames * FRAME_PERIOD_S / tracked_objects),
            "lgd": np.where(tracked_objects == 0, np.nan, lgd_frames * FRAME_PERIOD_S / tracked_objects),
        }
    return out


def best_threshold(mota: FloatArray) -> int | None:
    """The threshold whose traditional metrics are reported: the first (highest recall) of the
    highest MOTA (``np.nanargmax``); None when every MOTA is NaN (a class without ground truth)."""
    if np.all(np.isnan(mota)):
        return None
    return int(np.nanargmax(mota))


def averaged(values: FloatArray, worst: float) -> float:
    """AMOTA / AMOTP of one class: the mean over the K thresholds of MOTAR / MOTP, each NaN (a
    recall not reached, or a threshold without matches) counted as ``worst``; NaN when all are."""
    if np.all(np.isnan(values)):
        return float("nan")
    return float(np.mean(np.where(np.isnan(values), worst, values)))


def over_classes(metric: str, values: FloatArray, summed: frozenset[str]) -> float:
    """A metric over the classes (``TrackingMetrics.compute_metric(name, 'all')``): the
    NaN-skipping sum for the count metrics in ``summed``, else the NaN-skipping mean (NaN when
    every class is NaN)."""
    if not len(values):
        return float("nan")
    if metric in summed:
        return float(np.nansum(values))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the mean of no value is NaN, as intended
        return float(np.nanmean(values))


def ratio_flags(tracked: IntArray, present: IntArray) -> tuple[BoolArray, BoolArray]:
    """(mostly tracked, mostly lost) (O,) of objects matched in ``tracked`` of their ``present``
    frames: ratio >= 0.8, ratio < 0.2."""
    ratio = tracked / present
    return ratio >= MT_RATIO, ratio < ML_RATIO

