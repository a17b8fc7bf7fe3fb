"""Forecasting AP and mAP per class and threshold (the Argoverse 2 / FutureDet metric)."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pyarrow as pa

from fsbench.eval.detection import algo as det
from fsbench.eval.forecast import algo
from fsbench.eval.forecast.agent_errors import endpoint_error
from fsbench.eval.forecast.selection import ALL, ForecastGroundTruth
from fsbench.eval.ground_truth import EvalGroundTruth
from fsbench.eval.profiles import Endpoint, ForecastConfig
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import Predictions
from fsbench.typing import BoolArray, FloatArray, IntArray


def forecast_map_rows(pred: Predictions, trajs: FloatArray, prob: FloatArray, p_sample: IntArray, pk: IntArray,
                      gt: EvalGroundTruth, gk: IntArray, g_xy: FloatArray, g_valid: BoolArray, fgt: ForecastGroundTruth,
                      cfg: ForecastConfig, order: IntArray) -> tuple[list[dict[str, Any]], pa.Table, BoolArray]:
    """Forecasting AP per class and threshold (the Argoverse 2 / FutureDet metric): ground truth
    without any valid future step is left out (AV2 drops it); predictions (all scores) are
    matched at t0 greedily per class (devkit order, strict threshold) and a matched prediction
    is a true positive when the best of its K modes ends within the same threshold of the
    ground truth's last valid position (a pair that fails still takes its ground truth); AP:
    :func:`algo.forecast_ap`, mAP: :func:`algo.forecast_map`. ``order``: the score order of ``pk``."""
    has_future_all = g_valid.any(axis=1)
    gk, g_xy, g_valid = gk[has_future_all], g_xy[has_future_all], g_valid[has_future_all]
    n_keys = len(DETECTION_CLASSES)
    ths = np.array(cfg.forecast_map_thresholds_m, dtype=np.float64)
    # one greedy matching for every class and threshold (the pool is sample x class)
    p_pool = p_sample[pk] * n_keys + pred.detection_class[pk]
    g_pool = gt.sample[gk] * n_keys + gt.detection_class[gk]
    rank = np.empty(len(pk), dtype=np.int64)
    rank[order] = np.arange(len(pk))
    cands = det.candidate_pairs_in_strips(p_pool, pred.translation[pk, :2], g_pool, gt.translation[gk, :2], float(ths.max()))
    match = det.greedy_match(rank, p_pool, cands, ths, len(gk))  # (T, len(pk))
    rows: list[dict[str, Any]] = []
    p_cls_sorted = pred.detection_class[pk[order]]
    g_cls = gt.detection_class[gk]
    npos = {c: int(np.count_nonzero(g_cls == DETECTION_CLASSES.index(c))) for c in cfg.classes}
    class_aps: dict[str, list[float]] = {c: [] for c in cfg.classes}
    ok_sorted = []  # per threshold (P,): a true positive, in score order
    for t, th in enumerate(ths):
        m = np.flatnonzero(match[t] >= 0)
        gi = match[t, m]
        fde = np.full(len(pk), np.inf)
        fde[m] = endpoint_error(trajs, pk[m], prob, g_xy[gi], g_valid[gi], Endpoint.LAST_VALID, cfg.modes)
        ok_sorted.append((fde < th)[order])
        for c in cfg.classes:
            ap = algo.forecast_ap(ok_sorted[t][p_cls_sorted == DETECTION_CLASSES.index(c)], npos[c])
            class_aps[c].append(ap)
            rows.append({"class": c, "level": "class", "metric": f"forecast_ap@{th:g}m", "value": ap, "count": npos[c]})
    aps = [float(np.mean(class_aps[c])) for c in cfg.classes]  # NaN without ground truth
    rows += [{"class": c, "level": "class", "metric": "forecast_ap", "value": ap, "count": npos[c]}
             for c, ap in zip(cfg.classes, aps)]
    rows.append({"class": ALL, "level": "all", "metric": "forecast_map",
                 "value": float(algo.forecast_map(np.array(aps))), "count": len(gk)})
    tp_flags = np.stack(ok_sorted, axis=1)
    preds = pa.table({"class": pa.array(np.array(DETECTION_CLASSES, dtype=object)[p_cls_sorted], pa.string()),
                      "scene": pa.array(fgt.sample_scene[p_sample[pk[order]]], pa.int32()),
                      "score": pred.score[pk[order]],
                      "is_tp": pa.FixedSizeListArray.from_arrays(pa.array(tp_flags.reshape(-1)), len(ths))},
                     metadata={"fsbench.thresholds_m": json.dumps(list(map(float, ths)))})
    return rows, preds, has_future_all
