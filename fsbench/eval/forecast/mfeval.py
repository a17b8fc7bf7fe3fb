"""valeoai/MFEval's evaluation (ICRA 2024, ``eval.py`` at 9c41e1f) on fsbench's ground truth
and runs.

The rules (read from MFEval's ``PredictionEval.evaluate``, ``traj_fde``,
``get_argmin_trajectory`` and ``calc_ap``; the wording and the code are fsbench's):

- **Evaluated ground truth** per class (car, truck, bus): boxes with the whole 12-step (6 s)
  future (MFEval evaluates the prediction challenge's agents, whose futures are complete; see
  the profile's choices). No range, point or bike-rack filter. Only the samples with an
  evaluated box are visited: predictions elsewhere count for nothing.
- **Pre-filter**: in each sample, the predictions of the pre-filter classes are paired with
  every ground truth of the pre-filter categories (MFEval's vehicles, police cars included)
  that has a future (Hungarian on xy distance, every cost
  beyond 2 m at 10000, pairs <= 2 m kept); a prediction paired with a box that is not evaluated
  is dropped (it is neither a true nor a false positive).
- **AP** per class: predictions (every score) in score order take the nearest untaken evaluated
  box of their class in their sample when it is < 2 m away *and* the best of their K most
  probable modes ends < 4 m from it at its last valid step; otherwise they are false positives
  and the box stays free. Precision on 101 recall points, AP = mean over recall > 0.1 of
  max(p - 0.1, 0) / 0.9 (the nuScenes ``calc_ap``); 0 without ground truth or predictions.
- **Best score**: the score of the prediction where F1 = 2 p r / (p + r + 1e-5) of the
  score-sorted cumulative counts is largest (the first); 0 without ground truth or predictions.
- **minADE, minFDE, MR** per class: the predictions scoring >= the best score, paired with the
  evaluated boxes per sample (Hungarian as above, <= 2 m); per paired box the min over the K
  modes of the mean error over the valid steps, of the error at step 12, and minFDE > 4 m.
  Plain means per class (NaN when nothing is paired: MFEval's None); ``all``: the means over
  the pairs of every class (0.0 when there are none, MFEval's ``get_mean``), mAPf the mean of
  the class APs, Total_GT the sum.
- **Precision**: MFEval stores the ground-truth futures as float32 (current positions float64);
  so does this module (``future_float32``), which moves errors by ~1e-4 m at global coordinates.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from fsbench.errors import DataError
from fsbench.eval.detection import algo as det
from fsbench.eval.forecast import algo
from fsbench.eval.forecast import matching as mt
from fsbench.eval.ground_truth import EvalGroundTruth
from fsbench.eval.profiles import ForecastConfig
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import Predictions
from fsbench.typing import BoolArray, FloatArray, IntArray

METRICS = ("map_f", "min_ade", "min_fde", "mr", "best_score", "total_gt")
"""MFEval's reported values per class (mAPf, minADE, minFDE, MR_matched, best_score,
Total_GT), as the metrics ``mfeval_<name>``."""


def top_k_modes_later_first(prob: FloatArray, k: int) -> IntArray:
    """Indices (P, k) of the k most probable modes of (P, M); on equal probabilities the higher
    mode index first (MFEval reverses numpy's ascending argsort, a stable insertion sort for a
    few modes)."""
    m = prob.shape[1]
    return m - 1 - algo.top_k_modes(prob[:, ::-1], k)


def best_f1_score(is_tp: BoolArray, score: FloatArray, npos: int, epsilon: float) -> float:
    """The score (of ``score`` (P,), in score order with ``is_tp`` (P,)) where

        F1_i = 2 p_i r_i / (p_i + r_i + epsilon),   p_i = TP_i / i,   r_i = TP_i / npos

    (cumulative counts) is largest, the first on ties; 0.0 when ``npos`` is 0 or P is 0."""
    if npos == 0 or len(is_tp) == 0:
        return 0.0
    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(~is_tp).astype(float)
    prec, rec = tp / (tp + fp), tp / float(npos)
    f1 = 2 * prec * rec / (prec + rec + epsilon)
    return float(score[int(np.argmax(f1))])


def mfeval_ap(is_tp: BoolArray, npos: int, min_recall: float, min_precision: float) -> float:
    """AP of predictions ``is_tp`` (P,) in score order: precision interpolated on 101 recall
    points (0 beyond the highest recall), AP = mean_{k > 100 min_recall} max(p_k - min_precision,
    0) / (1 - min_precision); 0.0 without ground truth or predictions."""
    if npos == 0 or len(is_tp) == 0:
        return 0.0
    md = det.accumulate(is_tp, np.zeros(len(is_tp)), npos, None)
    return float(det.average_precision(md.precision, min_recall, min_precision))


def pair_min_errors(trajs: FloatArray, gt_xy: FloatArray, valid: BoolArray) -> tuple[FloatArray, FloatArray]:
    """minADE and minFDE (n,) of forecasts (n, K, T, 2) against ground truth (n, T, 2) with
    every step of ``valid`` (n, T) set: min over modes of the mean error over the valid steps,
    and of the error at the last step."""
    err = algo.displacement_errors(trajs, gt_xy)
    return algo.ade_per_mode(err, valid).min(axis=1), err[:, :, -1].min(axis=1)


def _ends_within(trajs: FloatArray, gt_xy: FloatArray, last: IntArray, threshold_m: float
                 ) -> Callable[[IntArray, IntArray], BoolArray]:
    """The pair test of MFEval's AP matching: for candidate pairs (prediction positions into
    ``trajs`` (n, K, T, 2), ground-truth positions into ``gt_xy`` (g, T, 2)), whether the best
    mode's error at the ground truth's last valid step ``last`` (g,) is < ``threshold_m``."""
    def test(pi: IntArray, gi: IntArray) -> BoolArray:
        s = last[gi]
        err = det.center_distance(trajs[pi, :, s], gt_xy[gi, s][:, None, :])  # (C, K)
        return err.min(axis=1) < threshold_m
    return test


def mfeval_rows(pred: Predictions, trajs: FloatArray, prob: FloatArray, p_sample: IntArray, gt: EvalGroundTruth,
                future_xy: FloatArray, future_valid: BoolArray, cfg: ForecastConfig) -> list[dict[str, Any]]:
    """MFEval's values (module docstring) per class and for ``all``: ``mfeval_map_f``,
    ``mfeval_min_ade``, ``mfeval_min_fde``, ``mfeval_mr``, ``mfeval_best_score``,
    ``mfeval_total_gt``. ``trajs`` (P, M, T, 2) and ``prob`` (P, M) are the run's, T the
    profile's steps; ``future_xy`` / ``future_valid`` (N, T) the chain future of every box."""
    mf = cfg.mfeval
    assert mf is not None
    if mf.future_float32:  # MFEval's ground-truth futures are float32
        future_xy = future_xy.astype(np.float32).astype(np.float64)
    k = cfg.modes
    if trajs.shape[1] < k:
        raise DataError(f"profile mfeval keeps the {k} most probable modes (MFEval's --modes) but the run's forecasts "
                        f"have {trajs.shape[1]}; MFEval requires k >= --modes (set forecast.modes in a profile file)")
    pre_ids = [DETECTION_CLASSES.index(c) for c in mf.prefilter_classes]
    if gt.category is not None:
        g_pre = np.flatnonzero(np.isin(gt.category, list(mf.prefilter_categories)))
    else:
        g_pre = np.flatnonzero(np.isin(gt.detection_class, pre_ids))
    has = future_valid[g_pre].any(axis=1)
    g_pre = g_pre[has]
    g_eval = np.isin(gt.detection_class[g_pre], [DETECTION_CLASSES.index(c) for c in cfg.classes])
    g_eval &= future_valid[g_pre].all(axis=1)
    live = np.zeros(len(gt.sample_tokens), dtype=bool)  # MFEval's samples: those of an evaluated agent
    live[gt.sample[g_pre[g_eval]]] = True
    p_pre = np.flatnonzero(np.isin(pred.detection_class, pre_ids) & live[p_sample])
    pair = mt.hungarian(p_sample[p_pre], pred.translation[p_pre, :2], gt.sample[g_pre], gt.translation[g_pre, :2],
                        mf.match_threshold_m, inclusive=True)
    kept = p_pre[~((pair >= 0) & ~g_eval[np.maximum(pair, 0)])]
    rows: list[dict[str, Any]] = []
    pooled: dict[str, list[FloatArray]] = {"min_ade": [], "min_fde": [], "mr": []}
    aps, total = [], 0
    for c in cfg.classes:
        ci = DETECTION_CLASSES.index(c)
        gv = g_pre[g_eval & (gt.detection_class[g_pre] == ci)]
        pc = kept[pred.detection_class[kept] == ci]
        npos = len(gv)
        g_xy, g_val = future_xy[gv], future_valid[gv]
        modes = top_k_modes_later_first(prob[pc], k)
        t_k = trajs[pc[:, None], modes]  # (n, K, T, 2)
        order = det.score_order(pred.score[pc], pc)
        last = g_val.sum(axis=1) - 1

        match = mt.greedy(pred.score[pc], p_sample[pc], pred.translation[pc, :2], gt.sample[gv],
                          gt.translation[gv, :2], mf.match_threshold_m, False,
                          _ends_within(t_k, g_xy, last, mf.miss_threshold_m), order)
        is_tp = match[order] >= 0
        ap = mfeval_ap(is_tp, npos, cfg.min_recall, mf.min_precision)
        best = best_f1_score(is_tp, pred.score[pc][order], npos, mf.f1_epsilon)
        sel = np.flatnonzero(pred.score[pc] >= best)
        pm = mt.hungarian(p_sample[pc[sel]], pred.translation[pc[sel], :2], gt.sample[gv], gt.translation[gv, :2],
                          mf.match_threshold_m, inclusive=True)
        pi = sel[pm >= 0]
        gi = pm[pm >= 0]
        ade, fde = pair_min_errors(t_k[pi], g_xy[gi], g_val[gi])
        mr = (fde > mf.miss_threshold_m).astype(np.float64)
        values = {"map_f": ap, "best_score": best, "total_gt": float(npos)}
        for name, v in (("min_ade", ade), ("min_fde", fde), ("mr", mr)):
            values[name] = float(v.mean()) if len(v) else float("nan")
            pooled[name].append(v)
        rows += [{"class": c, "level": "class", "metric": f"mfeval_{m}", "value": values[m],
                  "count": len(gi) if m in pooled else npos} for m in METRICS]
        aps.append(ap)
        total += npos
    for name, parts in pooled.items():
        v = np.concatenate(parts)
        rows.append({"class": "all", "level": "all", "metric": f"mfeval_{name}",
                     "value": float(v.mean()) if len(v) else 0.0, "count": len(v)})
    rows.append({"class": "all", "level": "all", "metric": "mfeval_map_f", "value": float(np.mean(aps)), "count": total})
    rows.append({"class": "all", "level": "all", "metric": "mfeval_total_gt", "value": float(total), "count": total})
    return rows
