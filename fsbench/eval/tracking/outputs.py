"""The outputs of a tracking evaluation: metrics_summary.json and metrics_details.json in the
devkit's layout (``TrackingMetrics.serialize()`` + meta, ``TrackingMetricDataList.serialize()``),
so that its deserialisers and plots read them, and the long-form tables (docs/formats.md)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa

from fsbench.eval.tracking.config import THRESHOLD_METRICS, TRACKING_METRICS
from fsbench.eval.tracking.evaluate import TrackingResult

_SCENE_COUNTS = ("tp", "ids", "fp", "fn", "gt", "frames", "d_sum", "mt", "ml", "frag", "tid_frames", "lgd_frames",
                 "tracked_objects")


def summary(result: TrackingResult, meta: dict[str, Any]) -> dict[str, Any]:
    """metrics_summary.json: label_metrics, eval_time, cfg, every metric over the classes, meta."""
    out: dict[str, Any] = {"label_metrics": result.label_metrics, "eval_time": result.eval_time_s,
                           "cfg": result.config.devkit_cfg()}
    out |= {m: result.metric(m) for m in TRACKING_METRICS}
    out["meta"] = dict(meta)
    return out


def details(result: TrackingResult) -> dict[str, dict[str, list[float]]]:
    """metrics_details.json: per class the K values of confidence, recall_hypo and every
    per-threshold metric (highest recall first; NaN where a recall is not reached)."""
    return {c: {k: v.tolist() for k, v in md.items()} for c, md in result.metric_data.items()}


def metric_rows(result: TrackingResult) -> pa.Table:
    """tracking.parquet's rows: class (and 'all'), metric, value, and the score threshold the
    traditional metrics were taken at (NaN for AMOTA / AMOTP and 'all')."""
    rows: dict[str, list[Any]] = {"class": [], "metric": [], "value": [], "threshold": []}
    for name in result.config.class_names:
        best = result.best[name]
        at = float("nan") if best is None else float(result.metric_data[name]["confidence"][best])
        for m in TRACKING_METRICS:
            rows["class"].append(name)
            rows["metric"].append(m)
            rows["value"].append(result.label_metrics[m][name])
            rows["threshold"].append(at if m in THRESHOLD_METRICS else float("nan"))
    for m in TRACKING_METRICS:
        rows["class"].append("all")
        rows["metric"].append(m)
        rows["value"].append(result.metric(m))
        rows["threshold"].append(float("nan"))
    return pa.table({"class": pa.array(rows["class"], pa.string()), "metric": pa.array(rows["metric"], pa.string()),
                     "value": pa.array(rows["value"], pa.float64()),
                     "threshold": pa.array(rows["threshold"], pa.float64())})


def threshold_rows(result: TrackingResult) -> pa.Table:
    """tracking_thresholds.parquet: per class and recall threshold (index 0 = recall 1.0), the
    hypothetical recall, its score threshold and every per-threshold metric (long form)."""
    names = result.config.class_names
    k = result.config.num_thresholds
    n = len(names) * len(THRESHOLD_METRICS) * k
    values = np.concatenate([result.metric_data[c][m] for c in names for m in THRESHOLD_METRICS]) if n else np.zeros(0)
    recall = np.concatenate([np.tile(result.metric_data[c]["recall_hypo"], len(THRESHOLD_METRICS)) for c in names])
    conf = np.concatenate([np.tile(result.metric_data[c]["confidence"], len(THRESHOLD_METRICS)) for c in names])
    return pa.table({
        "class": pa.array(np.repeat(np.array(names, object), len(THRESHOLD_METRICS) * k), pa.string()),
        "index": pa.array(np.tile(np.arange(k), len(names) * len(THRESHOLD_METRICS)), pa.int32()),
        "recall_hypo": recall, "confidence": conf,
        "metric": pa.array(np.tile(np.repeat(np.array(THRESHOLD_METRICS, object), k), len(names)), pa.string()),
        "value": values})


def scene_rows(result: TrackingResult) -> pa.Table:
    """tracking_scenes.parquet: the CLEAR-MOT counts of every (class, distinct threshold, scene),
    what a resampling of scenes at the run's thresholds sums."""
    counts = result.counts
    n_lanes, n_sc = counts.tp.shape
    names = np.array(result.config.class_names, object)
    cols: dict[str, Any] = {
        "class": pa.array(np.repeat(names[result.lane_class], n_sc) if n_lanes else [], pa.string()),
        "threshold": np.repeat(result.lane_threshold, n_sc),
        "scene_token": pa.array(np.tile(np.array(result.scene_tokens, object), n_lanes) if n_lanes else [],
                                pa.string())}
    for key in _SCENE_COUNTS:
        cols[key] = getattr(counts, key).reshape(-1)
    return pa.table(cols)
