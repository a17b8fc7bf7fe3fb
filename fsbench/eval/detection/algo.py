"""The nuScenes detection metrics as pure array functions, identical to nuscenes-devkit 1.2.0.

The devkit (``nuscenes/eval/detection/algo.py``, ``nuscenes/eval/common/utils.py``) loops over
box objects; here every step is vectorised over all boxes, and each numeric step uses the same
floating-point operations in the same order, so that the metrics agree to the last bits. The
rules (numbered as in docs/protocols.md, "nuScenes detection: the devkit's rules") are cited where
they are applied.

Shapes: P predictions, G ground-truth boxes, C candidate pairs, K = 101 recall points. The
metrics of the curves (AP, TP errors, NDS) also take a batch (B, K) of curves, one per bootstrap
resample (:mod:`fsbench.eval.bootstrap`), and give (B,): one definition for both.
"""

from __future__ import annotations

import dataclasses
from typing import Final

import numpy as np

from fsbench.eval.detection.config import N_RECALL_POINTS, TP_METRICS
from fsbench.typing import BoolArray, FloatArray, IntArray

PAIR_CHUNK: Final[int] = 1 << 22
"""Prediction x ground-truth pairs whose distances are computed at once (bounds the memory)."""


# ---------------------------------------------------------------------------- geometry
def center_distance(a_xy: FloatArray, b_xy: FloatArray) -> FloatArray:
    """xy distance (...) between box centres (..., 2), broadcast: the devkit's ``center_distance``."""
    d = a_xy - b_xy
    return np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])


def quaternion_yaw(q: FloatArray) -> FloatArray:
    """Yaw (N,) of quaternions (N, 4) (w, x, y, z) as ``pyquaternion``'s rotation matrix gives
    it: atan2(R[1, 0], R[0, 0]); the form is homogeneous, so unnormalised quaternions give the
    yaw of their normalised rotation, as in the devkit."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (x * y + w * z), w * w + x * x - y * y - z * z)


def angle_diff(x: FloatArray, y: FloatArray, period: FloatArray) -> FloatArray:
    """Smallest signed angle from y to x (the devkit's ``angle_diff``), element-wise."""
    diff = (x - y + period / 2) % period - period / 2
    return np.where(diff > np.pi, diff - 2 * np.pi, diff)


def scale_iou(gt_size: FloatArray, pred_size: FloatArray) -> FloatArray:
    """IoU (N,) of boxes (N, 3) aligned on centre and yaw: the devkit's ``scale_iou``."""
    inter = np.minimum(gt_size, pred_size)
    intersection = inter[:, 0] * inter[:, 1] * inter[:, 2]
    va = gt_size[:, 0] * gt_size[:, 1] * gt_size[:, 2]
    vr = pred_size[:, 0] * pred_size[:, 1] * pred_size[:, 2]
    return intersection / (va + vr - intersection)


# ---------------------------------------------------------------------------- ordering and matching
def score_order(score: FloatArray, order: IntArray) -> IntArray:
    """Indices (P,) of predictions from the highest score down; on equal scores the one later
    in the submission first (rule 7: the devkit sorts (score, index) pairs and reverses)."""
    return np.lexsort((order, score))[::-1]


@dataclasses.dataclass(frozen=True)
class Candidates:
    """Prediction / ground-truth pairs of the same sample and class closer than a distance.

    Only such pairs can match: a prediction takes the nearest untaken ground truth only when it
    lies within the threshold, so dropping farther ones changes no decision.
    """

    pred: IntArray  # (C,)
    gt: IntArray  # (C,)
    dist: FloatArray  # (C,)


def candidate_pairs(pred_group: IntArray, pred_xy: FloatArray, gt_group: IntArray, gt_xy: FloatArray,
                    max_dist: float) -> Candidates:
    """Every (prediction, ground truth) pair with equal group (sample x class) and xy distance
    below ``max_dist``, computed in chunks of at most :data:`PAIR_CHUNK` pairs."""
    order = np.argsort(gt_group, kind="stable")
    sorted_groups = gt_group[order]
    lo = np.searchsorted(sorted_groups, pred_group, side="left")
    hi = np.searchsorted(sorted_groups, pred_group, side="right")
    counts = hi - lo
    ends = np.cumsum(counts)
    out_p, out_g, out_d = [], [], []
    start = 0
    while start < len(pred_group):
        base = ends[start - 1] if start else 0
        stop = int(np.searchsorted(ends, base + PAIR_CHUNK, side="right"))
        stop = max(stop, start + 1)
        n = counts[start:stop]
        total = int(n.sum())
        if total:
            p = np.repeat(np.arange(start, stop), n)
            first = np.repeat(np.cumsum(n) - n, n)
            g = order[np.repeat(lo[start:stop], n) + np.arange(total) - first]
            d = center_distance(pred_xy[p], gt_xy[g])
            keep = d < max_dist
            out_p.append(p[keep])
            out_g.append(g[keep])
            out_d.append(d[keep])
        start = stop
    if not out_p:
        return Candidates(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    return Candidates(np.concatenate(out_p), np.concatenate(out_g), np.concatenate(out_d))


def candidate_pairs_in_strips(pred_group: IntArray, pred_xy: FloatArray, gt_group: IntArray, gt_xy: FloatArray,
                              max_dist: float) -> Candidates:
    """The pairs of :func:`candidate_pairs` (equal group, xy distance below ``max_dist``),
    with fewer distances computed: ground truth and predictions also fall in x strips a little
    wider than ``max_dist``, and only pairs of the same or adjacent strips can be that close.
    Keys (group, strip) sort so that a prediction's three strips are one range of the sorted
    ground truth. The matching does not depend on the order of the pairs."""
    if len(pred_group) == 0 or len(gt_group) == 0 or not np.isfinite(max_dist) or max_dist <= 0:
        return candidate_pairs(pred_group, pred_xy, gt_group, gt_xy, max_dist)
    width = max_dist * (1 + 1e-6)  # > max_dist by far more than the rounding of x / width
    lo_x = min(float(np.min(gt_xy[:, 0])), float(np.min(pred_xy[:, 0])))
    hi_x = max(float(np.max(gt_xy[:, 0])), float(np.max(pred_xy[:, 0])))
    n_strips = int((hi_x - lo_x) / width) + 3
    if not np.isfinite(lo_x) or not np.isfinite(hi_x) or n_strips > (1 << 20):
        return candidate_pairs(pred_group, pred_xy, gt_group, gt_xy, max_dist)
    g_key = gt_group * n_strips + (np.floor((gt_xy[:, 0] - lo_x) / width).astype(np.int64) + 1)
    p_key = pred_group * n_strips + (np.floor((pred_xy[:, 0] - lo_x) / width).astype(np.int64) + 1)
    order = np.argsort(g_key, kind="stable")
    sorted_keys = g_key[order]
    lo = np.searchsorted(sorted_keys, p_key - 1, side="left")
    hi = np.searchsorted(sorted_keys, p_key + 1, side="right")
    counts = hi - lo
    (has,) = np.nonzero(counts)
    n = counts[has]
    total = int(n.sum())
    if total == 0:
        return Candidates(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    p = np.repeat(has, n)
    first = np.repeat(np.cumsum(n) - n - lo[has], n)
    g = order[np.arange(total) - first]
    d = center_distance(pred_xy[p], gt_xy[g])
    keep = (d < max_dist) & (gt_group[g] == pred_group[p])
    return Candidates(p[keep], g[keep], d[keep])


def greedy_match(rank: IntArray, pred_group: IntArray, candidates: Candidates, thresholds: FloatArray,
                 n_gt: int, accept: BoolArray | None = None) -> IntArray:
    """The devkit's greedy matching for every threshold at once (rule 7): (T, P) index of the
    ground truth each prediction takes, -1 for a false positive.

    Within a group (sample x class) predictions go in ``rank`` order (:func:`score_order`
    positions); each takes the nearest ground truth not yet taken, on equal distances the
    earlier one (lower index), if that distance is below the threshold (strict). Groups do not
    interact, so round r handles the r-th prediction with candidates of every group and
    threshold at once; only the rounds and each prediction's few candidates are loops.

    ``accept`` (C,), optional, makes the match conditional (UniAD's EPA): a prediction whose
    nearest free ground truth is a pair with ``accept`` False stays unmatched and leaves that
    ground truth free for later predictions.
    """
    n_pred, n_th = len(rank), len(thresholds)
    match = np.full((n_th, n_pred), -1, dtype=np.int64)
    if len(candidates.pred) == 0 or n_pred == 0:
        return match
    ct, ci = np.nonzero(candidates.dist[None, :] < thresholds[:, None])  # (threshold, candidate), by threshold
    cp, cg, cd = candidates.pred[ci], candidates.gt[ci], candidates.dist[ci]
    # candidates by threshold, group, rank, distance, ground-truth index
    srt = np.lexsort((cg, cd, rank[cp], pred_group[cp], ct))
    ct, cp, cg = ct[srt], cp[srt], cg[srt]
    acc = None if accept is None else accept[ci][srt]
    # one run of candidates per (threshold, prediction)
    new_run = np.ones(len(cp), dtype=bool)
    new_run[1:] = (cp[1:] != cp[:-1]) | (ct[1:] != ct[:-1])
    run_start = np.flatnonzero(new_run)
    run_count = np.diff(np.append(run_start, len(cp)))
    run_pred, run_th = cp[run_start], ct[run_start]
    run_group = pred_group[run_pred]
    new_group = np.ones(len(run_start), dtype=bool)
    new_group[1:] = (run_group[1:] != run_group[:-1]) | (run_th[1:] != run_th[:-1])
    group_first = np.maximum.accumulate(np.where(new_group, np.arange(len(run_start)), 0))
    run_round = np.arange(len(run_start)) - group_first
    by_round = np.argsort(run_round, kind="stable")
    bounds = np.searchsorted(run_round[by_round], np.arange(run_round.max() + 2))
    taken = np.zeros(n_th * n_gt, dtype=bool)
    for r in range(len(bounds) - 1):
        runs = by_round[bounds[r]:bounds[r + 1]]
        start, count = run_start[runs], run_count[runs]
        open_ = np.ones(len(runs), dtype=bool)
        for j in range(int(count.max())):
            active = np.flatnonzero(open_ & (count > j))
            if len(active) == 0:
                break
            idx = start[active] + j
            slot = ct[idx] * n_gt + cg[idx]
            free = ~taken[slot]
            closed = active[free]
            if acc is not None:
                free &= acc[idx]
            won = active[free]
            taken[slot[free]] = True
            match[run_th[runs[won]], run_pred[runs[won]]] = cg[idx[free]]
            open_[closed] = False
    return match


# ---------------------------------------------------------------------------- accumulation
@dataclasses.dataclass(frozen=True)
class MetricData:
    """The devkit's ``DetectionMetricData``: curves (K,) over recall."""

    recall: FloatArray
    precision: FloatArray
    confidence: FloatArray
    errors: dict[str, FloatArray]  # TP metric name -> (K,)

    @classmethod
    def no_predictions(cls) -> MetricData:
        k = N_RECALL_POINTS
        return cls(np.linspace(0, 1, k), np.zeros(k), np.zeros(k), {m: np.ones(k) for m in TP_METRICS})

    def serialize(self) -> dict[str, list[float]]:
        """The devkit's ``DetectionMetricData.serialize()`` layout."""
        out = {"recall": self.recall.tolist(), "precision": self.precision.tolist(),
               "confidence": self.confidence.tolist()}
        for name in ("trans_err", "vel_err", "scale_err", "orient_err", "attr_err"):
            out[name] = self.errors[name].tolist()
        return out


def cummean(x: FloatArray) -> FloatArray:
    """NaN-skipping cumulative mean (0 before the first real value; all ones when every value
    is NaN): the devkit's ``cummean``."""
    if np.isnan(x).sum() == len(x):
        return np.ones(len(x))
    sum_vals = np.nancumsum(x.astype(float))
    count_vals = np.cumsum(~np.isnan(x))
    return np.divide(sum_vals, count_vals, out=np.zeros_like(sum_vals), where=count_vals != 0)


def accumulate(is_tp: BoolArray, score: FloatArray, npos: int, tp_errors: dict[str, FloatArray] | None) -> MetricData:
    """Precision, recall, confidence and TP-error curves of one class at one threshold (rules 8,
    10): the devkit's ``accumulate`` after its matching loop.

    ``is_tp`` and ``score`` (P,) in :func:`score_order`; ``tp_errors`` maps each TP metric (the
    five of :data:`TP_METRICS`, or any other per-TP value such as a forecast error) to its
    values (n_tp,) at the TPs in the same order (None when the curves are not needed).
    """
    if npos == 0 or not is_tp.any():
        return MetricData.no_predictions()
    tp = np.cumsum(is_tp.astype(np.int64)).astype(float)
    fp = np.cumsum((~is_tp).astype(np.int64)).astype(float)
    prec = tp / (fp + tp)
    rec = tp / float(npos)
    rec_interp = np.linspace(0, 1, N_RECALL_POINTS)
    prec = np.interp(rec_interp, rec, prec, right=0)
    conf = np.interp(rec_interp, rec, score, right=0)
    errors: dict[str, FloatArray] = {}
    if tp_errors is not None:
        tp_conf = score[is_tp]
        for name, values in tp_errors.items():
            tmp = cummean(values)
            errors[name] = np.interp(conf[::-1], tp_conf[::-1], tmp[::-1])[::-1]
    return MetricData(rec_interp, prec, conf, errors)


def max_recall_index(confidence: FloatArray) -> IntArray:
    """Index (...,) of the last recall point with a nonzero confidence in curves (..., K), 0
    where none is."""
    nz = confidence != 0
    k = confidence.shape[-1]
    return np.where(nz.any(axis=-1), k - 1 - np.argmax(nz[..., ::-1], axis=-1), 0)


def average_precision(precision: FloatArray, min_recall: float, min_precision: float) -> FloatArray:
    """AP (...,) of precision curves (..., K) on the recall grid r_k = k / 100 (rule 9):

        AP = mean_{k > 100 min_recall} max(p_k - min_precision, 0) / (1 - min_precision)
    """
    prec = precision[..., round(100 * min_recall) + 1:] - min_precision
    prec = np.where(prec < 0, 0.0, prec)
    return np.mean(prec, axis=-1) / (1.0 - min_precision)


def mean_tp_error(confidence: FloatArray, error: FloatArray, min_recall: float) -> FloatArray:
    """Mean TP error (...,) of error curves (..., K) between min_recall and the highest recall
    reached, the last point of nonzero ``confidence`` (rule 10):

        err = mean_{100 min_recall < k <= k_max} e_k,   1.0 where k_max <= 100 min_recall

    Curves that share k_max are averaged together (at most K slices), each as the one-curve mean."""
    first = round(100 * min_recall) + 1
    conf, err = np.atleast_2d(confidence), np.atleast_2d(error)
    last = max_recall_index(conf)
    out = np.ones(len(err))
    for stop in np.unique(last[last >= first]):
        rows = last == stop
        out[rows] = np.mean(err[rows, first:stop + 1], axis=1)
    return out.reshape(np.shape(confidence)[:-1])


def calc_ap(md: MetricData, min_recall: float, min_precision: float) -> float:
    """Average precision above ``min_recall``, precision floored at ``min_precision`` (rule 9,
    :func:`average_precision`)."""
    return float(average_precision(md.precision, min_recall, min_precision))


def calc_tp(md: MetricData, min_recall: float, metric_name: str) -> float:
    """Mean TP error between ``min_recall`` and the highest recall reached (rule 10,
    :func:`mean_tp_error`); 1.0 when that recall is below ``min_recall``."""
    return float(mean_tp_error(md.confidence, md.errors[metric_name], min_recall))


def nd_score(mean_ap: float | FloatArray, tp_errors: dict[str, float] | dict[str, FloatArray],
             mean_ap_weight: int) -> float | FloatArray:
    """NDS from mAP and the five mean TP errors (rule 12), as the devkit sums it:

        NDS = (w mAP + sum_m max(0, 1 - err_m)) / (w + 5)

    floats, or (B,) arrays (one per resample) that give (B,); a NaN error scores 0, as the
    devkit's ``max(0, 1 - nan)``."""
    score = 1.0 - np.stack([np.asarray(tp_errors[m], dtype=np.float64) for m in TP_METRICS], axis=-1)
    score = np.where(score > 0.0, score, 0.0)
    total = mean_ap_weight * mean_ap + np.sum(score, axis=-1)
    nds = total / float(mean_ap_weight + len(TP_METRICS))
    return float(nds) if np.ndim(nds) == 0 else nds
