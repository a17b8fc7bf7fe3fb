"""Forecast evaluation of one run under one profile: the orchestration of selection, t0 matching,
per-agent errors, aggregation per class / group, EPA, forecasting mAP, breakdowns and per-scene
statistics.

Each concept has its module: what is evaluated (:mod:`~fsbench.eval.forecast.selection`), the
pairing at t0 (:mod:`~fsbench.eval.forecast.pairing`), the per-agent errors
(:mod:`~fsbench.eval.forecast.agent_errors`), EPA and its curve (:mod:`~fsbench.eval.forecast.epa`),
forecasting mAP (:mod:`~fsbench.eval.forecast.forecast_map`); the maths is in
:mod:`fsbench.eval.forecast.algo` and :mod:`fsbench.eval.forecast.matching`. Units: a row's
``class`` is a detection class, a class group of the profile, or ``all``; ``level`` says which.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from typing import Any

import numpy as np
import pyarrow as pa

from fsbench.errors import DataError
from fsbench.eval.detection import algo as det
from fsbench.eval.filters import VISIBILITY_BINS, distance_bins, passes_gate, relabel
from fsbench.eval.forecast import gates as gm
from fsbench.eval.forecast import matching as mt
from fsbench.eval.forecast.agent_errors import pair_errors
from fsbench.eval.forecast.epa import CURVE_COLUMNS, curve_table, epa_metrics, gate_summary, pair_curve
from fsbench.eval.forecast.forecast_map import forecast_map_rows
from fsbench.eval.forecast.pairing import match_by_gate, match_keyed, sub_order
from fsbench.eval.forecast.selection import (
    ALL,
    ForecastGroundTruth,
    group_index,
    gt_future,
    gt_selection,
    pool_key,
    pred_selection,
    report_units,
)
from fsbench.eval.ground_truth import EvalGroundTruth
from fsbench.eval.profiles import Agents, Aggregation, ForecastConfig, Matching
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import Predictions
from fsbench.typing import BoolArray, FloatArray, IntArray

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------- result
@dataclasses.dataclass
class ForecastResult:
    rows: list[dict[str, Any]]  # long form: class, level, metric, value, count
    pairs: pa.Table  # one row per matched pair with its errors and bins
    scene_stats: pa.Table  # per scene and unit: sums and counts of the decomposable metrics
    summary: dict[str, float]  # headline metrics of the profile
    resampling: dict[str, pa.Table]
    """What the bootstrap of ``--compare`` re-aggregates beyond the per-scene sums: the scored
    predictions of forecasting AP (and of the TP curves, with that aggregation) in score order,
    and the ground-truth counts per class and scene."""
    curve: pa.Table
    """EPA and the matched pairs' plain means per unit at every gate of :func:`gm.gate_grid`
    (:data:`CURVE_COLUMNS`, units in report order, gates ascending): epa_curve.parquet."""
    gate: dict[str, Any]
    """The profile's gate and EPA of unit ``all`` and the best gate of the curve (:func:`gate_summary`)."""
    sample_epa: dict[str, IntArray] = dataclasses.field(default_factory=dict)
    """The EPA counts of the unit ``all`` (:data:`EPA_COUNTS`) per sample of the split (S,), in
    the ground truth's sample order: what samples.parquet (:mod:`fsbench.eval.samples`) reads."""


def evaluate_forecast(pred: Predictions, trajs: FloatArray, prob: FloatArray, p_sample: IntArray, p_dist: FloatArray,
                      gt: EvalGroundTruth, fgt: ForecastGroundTruth, cfg: ForecastConfig,
                      ranges: dict[str, float], off_road: Callable[[FloatArray, IntArray], FloatArray] | None = None
                      ) -> ForecastResult:
    """All forecast metrics of one run: forecasts ``trajs`` (P, M, T', 2), global, T' >= the
    profile's steps, with probabilities ``prob`` (P, M); ``p_sample`` (P,) the ground truth's
    sample of each box, ``p_dist`` (P,) its ego distance. ``off_road`` (``forecast.off_road``,
    given agents only): the per-agent OffRoadRate (n,) of forecasts (n, M, T, 2) at samples (n,).

    The EPA curve (``curve``) has every unit at every gate of :func:`gm.gate_grid`, from one pass:
    a prediction passes the gates j < n (:func:`gm.gates_passed`, with the profile's >= or >).
    Greedy matching (plain, and UniAD's conditional one, ``rejected_pair_frees_gt``) visits the
    predictions in score order (ties: the later in the submission first), and what each one does
    (take the nearest free ground truth, or none, or fail the trajectory test and leave it free)
    depends only on the predictions before it; a higher gate removes a suffix of that order
    (equal scores pass or fail together), so the pairs, hits, false positives and plain matches
    at a gate are those of the matching of every score, restricted to the predictions that pass
    it: prefix counts. The matching is run once on every score and the profile's gate reads
    its restriction (the same pairs as matching the gated predictions alone). EPA's denominator
    and its samples without ground truth do not depend on the gate; ``fp_zero_without_tp``
    reads each gate's plain matches. Hungarian matching (vip3d, foresight's EPA) is not
    prefix-stable: :func:`mt.hungarian_by_gate` solves every gate exactly.
    """
    if trajs.shape[2] < cfg.future_steps:
        raise DataError(f"the forecasts have {trajs.shape[2]} steps; the profile scores {cfg.future_steps} "
                        f"({cfg.horizon_s:g} s); use a profile with future_steps <= {trajs.shape[2]}")
    trajs = trajs[:, :, :cfg.future_steps]
    gk = gt_selection(gt, fgt, cfg, ranges)
    pk_all = pred_selection(pred, p_sample, p_dist, gt, fgt, cfg, ranges)
    if cfg.agents is Agents.GT_AGENTS:
        return _evaluate_gt_agents(pred, trajs, prob, p_sample, gt, fgt, cfg, gk, pk_all, off_road)
    gated = passes_gate(pred.score[pk_all], cfg)
    pk = pk_all[gated]
    gates = gm.gate_grid(cfg.score_gate)
    n_present = gm.gates_passed(pred.score[pk_all], gates, cfg.score_gate_inclusive)  # gates each one passes
    g_xy_all, g_valid_all = gt_future(fgt, gk, gt.detection_class[gk], cfg)
    p_key_all = pool_key(pred.detection_class[pk_all], cfg, cfg.match.pooling)
    g_key = pool_key(gt.detection_class[gk], cfg, cfg.match.pooling)
    by_gate: dict[tuple[Any, ...], Any] = {}  # Hungarian pairs per gate, shared with EPA
    order_all = det.score_order(pred.score[pk_all], pk_all)  # also forecasting AP's
    if cfg.match.method is Matching.GREEDY:  # prefix-stable: the gate's matching is the all-score one, gated
        match_all = match_keyed(pred, pk_all, p_key_all, p_sample, gt, gk, g_key, cfg.match, order=order_all)
        match = match_all[gated]
        paired = np.flatnonzero(match_all >= 0)
        curve_pairs = paired, match_all[paired], np.zeros(len(paired), dtype=np.int64), n_present[paired]
    else:
        match = match_keyed(pred, pk, p_key_all[gated], p_sample, gt, gk, g_key, cfg.match)
        curve_pairs = match_by_gate(pred, pk_all, np.arange(len(pk_all)), p_key_all, n_present, p_sample, gt, gk,
                                    np.arange(len(gk)), g_key, cfg.match, by_gate)
    tp = np.flatnonzero(match >= 0)
    p_rows, g_pos = pk[tp], match[tp]
    errs = pair_errors(trajs[p_rows], prob[p_rows], g_xy_all[g_pos], g_valid_all[g_pos], cfg)
    g_rows = gk[g_pos]
    rows: list[dict[str, Any]] = []
    g_cls = gt.detection_class[g_rows]
    units = report_units(cfg)
    metric_names = list(errs)
    # -- aggregation of the per-agent metrics
    resampling: dict[str, pa.Table] = {}
    if cfg.aggregation is Aggregation.TP_CURVE:
        order = sub_order(order_all, np.flatnonzero(gated))
        is_tp_all = match[order] >= 0
        curve = {"class": pa.array(np.array(DETECTION_CLASSES, dtype=object)[pred.detection_class[pk[order]]], pa.string()),
                 "scene": pa.array(fgt.sample_scene[p_sample[pk[order]]], pa.int32()),
                 "score": pred.score[pk[order]], "is_tp": pa.array(is_tp_all)}
        pos_all = np.searchsorted(tp, order[is_tp_all])
        for m in metric_names:
            v = np.full(len(order), np.nan)
            v[is_tp_all] = errs[m][pos_all]
            curve[m] = v
        resampling["forecast_curve_preds"] = pa.table(curve)
    for name, level, ids in units:
        in_unit_pairs = np.isin(g_cls, ids)
        npos = int(np.isin(gt.detection_class[gk], ids).sum())
        if cfg.aggregation is Aggregation.TP_CURVE:
            sel = order[np.isin(pred.detection_class[pk[order]], ids)]
            is_tp = match[sel] >= 0
            pos = np.searchsorted(tp, sel[is_tp])  # positions of these TPs among the pairs
            values = {m: errs[m][pos] for m in metric_names}
            md = det.accumulate(is_tp, pred.score[pk[sel]], npos, values)
            for m in metric_names:
                v = det.calc_tp(md, cfg.min_recall, m) if m in md.errors else 1.0
                rows.append({"class": name, "level": level, "metric": m, "value": float(v),
                             "count": int(is_tp.sum())})
        else:
            rows += _mean_rows(errs, in_unit_pairs, name, level)
        rows.append({"class": name, "level": level, "metric": "matched_recall",
                     "value": float(in_unit_pairs.sum() / npos) if npos else float("nan"), "count": npos})
    # -- EPA (at the profile's gate and over the gate grid)
    epa_rows, epa_scene, epa_curve, epa_flags = epa_metrics(pred, trajs, prob, p_sample, pk_all, gated, n_present,
                                                            len(gates), gt, gk, g_xy_all, g_valid_all, fgt, cfg, units,
                                                            by_gate, order_all)
    rows += epa_rows
    n_samples = len(gt.sample_tokens)
    sample_epa = {k: np.bincount((gt.sample[gk] if k == "epa_gt" else p_sample[pk_all])[flag], minlength=n_samples)
                  for k, flag in epa_flags.items()}
    gate_pairs = pair_curve(curve_pairs, np.flatnonzero(gated)[tp], g_pos, errs, trajs, prob, pk_all, gt, gk,
                            g_xy_all, g_valid_all, cfg, units, len(gates))
    curve = curve_table(gates, units, epa_curve, gate_pairs, cfg.epa)
    # -- forecasting mAP
    fmap_rows, fmap_preds, has_future = forecast_map_rows(pred, trajs, prob, p_sample, pk_all, gt, gk, g_xy_all,
                                                          g_valid_all, fgt, cfg, order_all)
    rows += fmap_rows
    if cfg.av2 is not None:  # Argoverse 2's rules (the av2 profile)
        from fsbench.eval.forecast.av2 import av2_rows

        rows += av2_rows(pred, trajs, prob, p_sample, pk_all, gt, gk, g_xy_all, g_valid_all, cfg)
    if cfg.mfeval is not None:  # MFEval's rules (the mfeval profile)
        from fsbench.eval.forecast.mfeval import mfeval_rows

        steps = cfg.future_steps
        rows += mfeval_rows(pred, trajs, prob, p_sample, gt, fgt.future_xy[:, :steps], fgt.future_valid[:, :steps], cfg)
    resampling["forecast_ap_preds"] = fmap_preds
    resampling["forecast_gt_counts"] = _gt_counts(gt, fgt, gk, has_future)
    pairs = _pairs_table(pred, p_rows, g_rows, p_sample, gt, fgt, errs, cfg)
    stats = _scene_stats(pairs, epa_scene, fgt, metric_names)
    summary = {f"{r['metric']}/{r['class']}": r["value"] for r in rows}
    return ForecastResult(rows, pairs, stats, summary, resampling, curve,
                          gate_summary(curve, cfg.score_gate, summary[f"epa/{ALL}"]), sample_epa)


def _mean_rows(errs: dict[str, FloatArray], in_unit: BoolArray, name: str, level: str) -> list[dict[str, Any]]:
    """The plain mean and count of every per-agent metric (n,) over the pairs ``in_unit`` (n,)
    where it is defined (NaN: no value, e.g. no future under ``no_future: ignore``)."""
    rows = []
    for m, v in errs.items():
        x = v[in_unit]
        ok = ~np.isnan(x)
        rows.append({"class": name, "level": level, "metric": m,
                     "value": float(x[ok].mean()) if ok.any() else float("nan"), "count": int(ok.sum())})
    return rows


def _evaluate_gt_agents(pred: Predictions, trajs: FloatArray, prob: FloatArray, p_sample: IntArray,
                        gt: EvalGroundTruth, fgt: ForecastGroundTruth, cfg: ForecastConfig, gk: IntArray,
                        pk: IntArray, off_road: Callable[[FloatArray, IntArray], FloatArray] | None = None
                        ) -> ForecastResult:
    """``agents: gt_agents`` (the nuScenes prediction challenge, devkit ``compute_metrics``): each
    evaluated prediction pk is the forecast of the evaluated ground truth at its centre
    (:func:`mt.at_centre`: same sample, nearest within ``match.threshold_m``), every prediction
    one agent (a repeated one counts again, as in the devkit); the per-agent metrics of
    :func:`pair_errors` and their plain means per unit over the predictions (the devkit's RowMean);
    with ``off_road`` also ``off_road_rate`` (the devkit's OffRoadRate, over every mode).
    No detection scores, so no EPA, EPA curve or forecasting AP; a prediction that is not on a
    ground-truth box is an error."""
    g_pos = mt.at_centre(p_sample[pk], pred.translation[pk, :2], gt.sample[gk], gt.translation[gk, :2],
                         cfg.match.threshold_m)
    if (g_pos < 0).any():
        r = int(pk[np.argmax(g_pos < 0)])
        raise DataError(f"box {r} (sample {pred.sample_tokens[pred.sample[r]]}) lies on no evaluated ground-truth box "
                        f"(none within {cfg.match.threshold_m:g} m of its centre); agents 'gt_agents' scores forecasts "
                        "of given ground-truth agents (a nuScenes prediction file: --format nuscenes-prediction)")
    g_rows = gk[g_pos]
    g_xy, g_valid = gt_future(fgt, g_rows, gt.detection_class[g_rows], cfg)
    short = int((~g_valid.all(axis=1)).sum())
    if short:
        log.warning("%d of %d agents have a future shorter than %g s (%d steps): the devkit's metrics need every step "
                    "(it fails on them); scored under the profile's rules for missing steps", short, len(pk),
                    cfg.horizon_s, cfg.future_steps)
    errs = pair_errors(trajs[pk], prob[pk], g_xy, g_valid, cfg)
    if off_road is not None:
        errs["off_road_rate"] = off_road(trajs[pk], p_sample[pk])
    units = report_units(cfg)
    g_cls = gt.detection_class[g_rows]
    rows = [r for name, level, ids in units for r in _mean_rows(errs, np.isin(g_cls, ids), name, level)]
    pairs = _pairs_table(pred, pk, g_rows, p_sample, gt, fgt, errs, cfg)
    stats = _scene_stats(pairs, {name: {} for name, _, _ in units}, fgt, list(errs))
    curve = pa.table({c: pa.array([], pa.string() if c in ("unit", "level") else
                                   pa.int64() if c in ("hits", "false_positives", "plain_matches", "gt", "matched")
                                   else pa.float64()) for c in CURVE_COLUMNS})
    summary = {f"{r['metric']}/{r['class']}": r["value"] for r in rows}
    return ForecastResult(rows, pairs, stats, summary, {}, curve, {})


def _gt_counts(gt: EvalGroundTruth, fgt: ForecastGroundTruth, gk: IntArray, has_future: BoolArray) -> pa.Table:
    """Evaluated ground truth per class and scene (``gt``), and those with a future step."""
    n_scenes, n_cls = len(fgt.scene_tokens), len(DETECTION_CLASSES)
    key = gt.detection_class[gk] * n_scenes + fgt.scene[gk]
    total = np.bincount(key, minlength=n_cls * n_scenes)
    with_future = np.bincount(key[has_future], minlength=n_cls * n_scenes)
    cls, scene = np.divmod(np.arange(n_cls * n_scenes), n_scenes)
    return pa.table({"class": pa.array(np.array(DETECTION_CLASSES, dtype=object)[cls], pa.string()),
                     "scene": pa.array(scene, pa.int32()), "gt": total, "gt_with_future": with_future})


def forecast_pr_curves(result: ForecastResult, cfg: ForecastConfig
                       ) -> tuple[dict[tuple[str, float], tuple[FloatArray, FloatArray]], dict[str, float]]:
    """The interpolated (recall, precision) curves (101,) of forecasting AP per (class, threshold),
    from the scored predictions the result keeps for the bootstrap, and the AP per class."""
    preds, counts = result.resampling["forecast_ap_preds"], result.resampling["forecast_gt_counts"]
    cls = preds.column("class").to_numpy(zero_copy_only=False).astype(object)
    n_th = len(cfg.forecast_map_thresholds_m)
    flags = preds.column("is_tp").combine_chunks().flatten().to_numpy(zero_copy_only=False).reshape(-1, n_th)
    c_cls = counts.column("class").to_numpy(zero_copy_only=False).astype(object)
    with_future = counts.column("gt_with_future").to_numpy()
    curves: dict[tuple[str, float], tuple[FloatArray, FloatArray]] = {}
    for c in cfg.classes:
        sel, npos = cls == c, float(with_future[c_cls == c].sum())
        for t, th in enumerate(cfg.forecast_map_thresholds_m):
            md = det.accumulate(flags[sel, t].astype(bool), np.zeros(int(sel.sum())), npos, None)
            curves[(c, th)] = (md.recall, md.precision)
    ap = {r["class"]: r["value"] for r in result.rows if r["metric"] == "forecast_ap"}
    return curves, ap


def _pairs_table(pred: Predictions, p_rows: IntArray, g_rows: IntArray, p_sample: IntArray, gt: EvalGroundTruth,
                 fgt: ForecastGroundTruth, errs: dict[str, FloatArray], cfg: ForecastConfig) -> pa.Table:
    """One row per matched pair (prediction row, ground-truth row, scene, bins, errors)."""
    gidx = group_index(cfg)
    groups = np.array(list(cfg.groups) + [""], dtype=object)
    cols: dict[str, Any] = {
        "pred_index": pa.array(p_rows, pa.int64()),
        "gt_row": pa.array(g_rows, pa.int64()),
        "annotation_token": gt.token.take(pa.array(g_rows, pa.int64())),
        "scene": pa.array(fgt.scene[g_rows], pa.int32()),
        "class": pa.array(np.array(DETECTION_CLASSES, dtype=object)[gt.detection_class[g_rows]], pa.string()),
        "group": pa.array(groups[gidx[gt.detection_class[g_rows]]], pa.string()),
        "score": pred.score[p_rows],
        "ego_dist": gt.ego_dist[g_rows],
        "distance_bin": pa.array(distance_bins(gt.ego_dist[g_rows]), pa.string()),
        "motion_label": pa.array(relabel(gt.motion_label[g_rows], {}, keep=True), pa.string()),
        "visibility_bin": pa.array(relabel(gt.visibility[g_rows], VISIBILITY_BINS), pa.string()),
    }
    for m, v in errs.items():
        cols[m] = v
    return pa.table(cols)


def _scene_stats(pairs: pa.Table, epa: dict[str, dict[str, IntArray]], fgt: ForecastGroundTruth,
                 metrics: list[str]) -> pa.Table:
    """Per scene and unit: for each per-agent metric the sum and count of its values, and the
    EPA counts; what the paired bootstrap of ``--compare`` resamples."""
    n_scenes = len(fgt.scene_tokens)
    scene = pairs.column("scene").to_numpy().astype(np.int64)
    cols: dict[str, list[np.ndarray]] = {}
    cls = pairs.column("class").to_numpy(zero_copy_only=False).astype(object)
    grp = pairs.column("group").to_numpy(zero_copy_only=False).astype(object)
    for unit, counts in epa.items():
        sel = (cls == unit) | (grp == unit) | (unit == ALL)
        for m in metrics:
            x = pairs.column(m).to_numpy()[sel]
            ok = ~np.isnan(x)
            cols.setdefault(f"{m}_sum", []).append(np.bincount(scene[sel][ok], weights=x[ok], minlength=n_scenes))
            cols.setdefault(f"{m}_count", []).append(np.bincount(scene[sel][ok], minlength=n_scenes))
        for k, v in counts.items():
            cols.setdefault(k, []).append(v)
    table = {"unit": pa.array([unit for unit in epa for _ in range(n_scenes)], pa.string()),
             "scene": pa.array(np.tile(np.arange(n_scenes), len(epa)), pa.int32()),
             "scene_token": pa.array(fgt.scene_tokens * len(epa), pa.string())}
    return pa.table(table | {k: np.concatenate(parts) for k, parts in cols.items()})
