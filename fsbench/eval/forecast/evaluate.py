"""Forecast evaluation of one run under one profile: filters, t0 matching, per-agent errors,
aggregation per class / group, EPA, forecasting mAP, breakdowns and per-scene statistics.

The maths is in :mod:`fsbench.eval.forecast.algo` and :mod:`fsbench.eval.forecast.matching`;
this module selects and assembles. Units: a row's ``class`` is a detection class, a class
group of the profile, or ``all``; ``level`` says which.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

import numpy as np
import pyarrow as pa

from fsbench.errors import ConfigError, DataError
from fsbench.eval.detection import algo as det
from fsbench.eval.filters import (
    VISIBILITY_BINS,
    class_ranges,
    distance_bins,
    in_class_range,
    outside_bike_racks,
    passes_gate,
    relabel,
)
from fsbench.eval.forecast import algo
from fsbench.eval.forecast import gates as gm
from fsbench.eval.forecast import matching as mt
from fsbench.eval.ground_truth import EvalGroundTruth
from fsbench.eval.profiles import (
    Agents,
    Aggregation,
    Endpoint,
    EpaConfig,
    EpaDenominator,
    ForecastConfig,
    FutureSteps,
    Matching,
    MissRule,
    NoFuture,
    Pooling,
    RangeFilter,
)
from fsbench.gt.build import sensor_frames
from fsbench.io.parquet import read_table
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import Predictions
from fsbench.runs.workspace import Workspace, workspace
from fsbench.typing import BoolArray, FloatArray, IntArray

log = logging.getLogger(__name__)

ALL: Final[str] = "all"
PAIR_METRICS: Final[tuple[str, ...]] = ("min_ade", "min_fde", "miss_rate", "min_ade_k1", "min_fde_k1",
                                        "miss_rate_k1", "brier_min_fde")
"""Per matched agent; ``_k1``: the most probable mode only. The K of the others is the profile's
(``_kK`` columns for the profile's ``extra_modes`` come beside them)."""


@dataclasses.dataclass(frozen=True)
class ForecastGroundTruth:
    """The future of every box of WORK/gt, and the per-sample LIDAR_TOP frames."""

    future_xy: FloatArray  # (N, F, 2) global, NaN past the chain
    future_valid: BoolArray  # (N, F)
    future_num_pts: IntArray  # (N, F) lidar + radar points at each step, -1 past the chain
    future_offset: IntArray  # (N, F) how many samples ahead in the scene, -1 past the chain
    future_local_xy: FloatArray  # (N, F, 2) in the LIDAR_TOP frame of that step's sample
    local_xy: FloatArray  # (N, 2) the box centre in its own sample's LIDAR_TOP frame
    scene: IntArray  # (N,) index into scene_tokens
    sample_scene: IntArray  # (S,)
    scene_tokens: list[str]
    to_sensor: FloatArray  # (S, 3, 3) global -> LIDAR_TOP rotation
    sensor_origin: FloatArray  # (S, 3)


def _fixed(table: pa.Table, name: str, shape: tuple[int, ...]) -> np.ndarray:
    values = table.column(name).combine_chunks().flatten()
    return values.to_numpy(zero_copy_only=False).reshape((table.num_rows,) + shape)


def load_forecast_ground_truth(work: Path | Workspace, gt: EvalGroundTruth) -> ForecastGroundTruth:
    """The future columns of WORK/gt/boxes.parquet (rows as in ``gt``) and the samples' frames."""
    ws = workspace(work)
    hint = "run `fsbench build-gt` first"
    samples = read_table(ws.gt_samples, hint=hint)
    cols = ["future_xy", "future_valid", "future_num_pts", "future_sample_offset", "future_local_xy"]
    boxes = read_table(ws.gt_boxes, hint=hint, columns=cols)
    if samples.column("sample_token").to_pylist() != gt.sample_tokens.to_pylist():
        raise DataError(f"{ws.gt_samples} changed while scoring; rerun")
    n_steps = boxes.schema.field("future_valid").type.list_size
    s = samples.to_pandas()
    to_sensor, origin = sensor_frames(
        s[[f"ego_translation_{c}" for c in "xyz"]].to_numpy(), s[[f"ego_rotation_{c}" for c in "wxyz"]].to_numpy(),
        s[[f"sensor_translation_{c}" for c in "xyz"]].to_numpy(), s[[f"sensor_rotation_{c}" for c in "wxyz"]].to_numpy())
    scene_tokens, sample_scene = np.unique(s["scene_token"].to_numpy(dtype=object), return_inverse=True)
    rel = gt.translation - origin[gt.sample]
    local = np.einsum("nij,nj->ni", to_sensor[gt.sample], rel)[:, :2]
    return ForecastGroundTruth(
        future_xy=_fixed(boxes, "future_xy", (n_steps, 2)).astype(np.float64, copy=False),
        future_valid=_fixed(boxes, "future_valid", (n_steps,)).astype(bool, copy=False),
        future_num_pts=_fixed(boxes, "future_num_pts", (n_steps,)).astype(np.int64),
        future_offset=_fixed(boxes, "future_sample_offset", (n_steps,)).astype(np.int64),
        future_local_xy=_fixed(boxes, "future_local_xy", (n_steps, 2)).astype(np.float64, copy=False),
        local_xy=local, scene=sample_scene[gt.sample].astype(np.int64), sample_scene=sample_scene.astype(np.int64),
        scene_tokens=[str(t) for t in scene_tokens], to_sensor=to_sensor, sensor_origin=origin)


# ---------------------------------------------------------------------------- selection
def _class_ids(cfg: ForecastConfig) -> IntArray:
    return np.array([DETECTION_CLASSES.index(c) for c in cfg.classes], dtype=np.int64)


def _group_index(cfg: ForecastConfig) -> IntArray:
    """Group index (C_all,) of each detection class, -1 outside every group."""
    out = np.full(len(DETECTION_CLASSES), -1, dtype=np.int64)
    for g, members in enumerate(cfg.groups.values()):
        for c in members:
            out[DETECTION_CLASSES.index(c)] = g
    return out


def _in_range(cls: IntArray, ego_dist: FloatArray, local_xy: FloatArray, cfg: ForecastConfig,
              ranges: dict[str, float]) -> BoolArray:
    if cfg.range_filter is RangeFilter.NONE:
        return np.ones(len(cls), dtype=bool)
    if cfg.range_filter is RangeFilter.RADIUS:
        return ego_dist < cfg.radius_m
    if cfg.range_filter is RangeFilter.SQUARE:
        return (np.abs(local_xy[:, 0]) < cfg.square_half_m) & (np.abs(local_xy[:, 1]) < cfg.square_half_m)
    if cfg.range_filter is RangeFilter.CLASS:
        return in_class_range(cls, ego_dist, ranges)
    gidx = _group_index(cfg)
    names = list(cfg.groups)
    r = np.array([ranges[names[g]] if g >= 0 else np.inf for g in gidx])
    return ego_dist < r[cls]


def gt_selection(gt: EvalGroundTruth, fgt: ForecastGroundTruth, cfg: ForecastConfig, ranges: dict[str, float]) -> IntArray:
    """Rows of the ground truth the profile evaluates."""
    cls = gt.detection_class
    ok = np.isin(cls, _class_ids(cfg)) & (gt.num_pts >= cfg.gt_min_points)
    ok &= _in_range(np.maximum(cls, 0), gt.ego_dist, fgt.local_xy, cfg, ranges)
    if cfg.bike_rack_filter:
        ok &= ~gt.in_bike_rack
    return np.flatnonzero(ok)


def pred_selection(pred: Predictions, p_sample: IntArray, p_dist: FloatArray, gt: EvalGroundTruth,
                   fgt: ForecastGroundTruth, cfg: ForecastConfig, ranges: dict[str, float]) -> IntArray:
    """Rows of the predictions the profile evaluates before its score gate (its classes, range,
    bike racks); :func:`passes_gate` then keeps those the forecast metrics and EPA see
    (forecasting AP takes every score)."""
    pc = cfg.prediction_classes if cfg.prediction_classes is not None else cfg.classes
    ok = np.isin(pred.detection_class, [DETECTION_CLASSES.index(c) for c in pc]) & (pred.num_pts != 0)
    if cfg.range_filter_predictions:
        if cfg.range_filter is RangeFilter.SQUARE:
            rel = pred.translation - fgt.sensor_origin[p_sample]
            local = np.einsum("nij,nj->ni", fgt.to_sensor[p_sample], rel)[:, :2]
        else:
            local = np.zeros((len(pred), 2))
        ok &= _in_range(pred.detection_class, p_dist, local, cfg, ranges)
    if cfg.pred_writer_range:
        ok &= p_dist <= class_ranges(ranges)[pred.detection_class]
    if cfg.bike_rack_filter:
        ok = outside_bike_racks(ok, pred.detection_class, p_sample, pred.translation, gt)
    return np.flatnonzero(ok)


def pool_key(cls: IntArray, cfg: ForecastConfig, pooling: Pooling) -> IntArray:
    """The key within a sample that pairs may share: the class, its group, or nothing."""
    if pooling is Pooling.CLASS:
        return cls.astype(np.int64)
    if pooling is Pooling.GROUP:
        return _group_index(cfg)[cls]
    return np.zeros(len(cls), dtype=np.int64)


def gt_future(fgt: ForecastGroundTruth, rows: IntArray, gt_cls: IntArray, cfg: ForecastConfig) -> tuple[FloatArray, BoolArray]:
    """Positions (n, T, 2) and validity (n, T) of the future of the ground-truth ``rows``."""
    n_steps = cfg.future_steps
    if n_steps > fgt.future_valid.shape[1]:
        raise ConfigError(f"the profile needs {n_steps} future steps but the ground truth has "
                          f"{fgt.future_valid.shape[1]}; rebuild it with `fsbench build-gt` (--future-steps)")
    if cfg.future is FutureSteps.CHAIN:
        return fgt.future_xy[rows, :n_steps], fgt.future_valid[rows, :n_steps]
    if cfg.future is FutureSteps.CONSECUTIVE:
        # step i valid while every chain step up to i is the next sample: cut at the first gap
        step_ok = fgt.future_valid[rows, :n_steps] & (fgt.future_offset[rows, :n_steps] == np.arange(1, n_steps + 1))
        valid = np.cumprod(step_ok, axis=1).astype(bool)
        xy = np.where(valid[..., None], fgt.future_xy[rows, :n_steps], np.nan)
        return xy, valid
    # ViP3D slots: slot i holds the object's position i + 1 samples ahead
    off, val = fgt.future_offset[rows], fgt.future_valid[rows]
    local = fgt.future_local_xy[rows]
    inside = (np.abs(local[..., 0]) < cfg.square_half_m) & (np.abs(local[..., 1]) < cfg.square_half_m)
    movable = np.isin(gt_cls, _class_ids(cfg))[:, None]
    ok = val & (off >= 1) & (off <= n_steps) & (fgt.future_num_pts[rows] > 0) & inside & movable
    xy = np.full((len(rows), n_steps, 2), np.nan)
    valid = np.zeros((len(rows), n_steps), dtype=bool)
    r, j = np.nonzero(ok)
    xy[r, off[r, j] - 1] = fgt.future_xy[rows[r], j]
    valid[r, off[r, j] - 1] = True
    return xy, valid


# ---------------------------------------------------------------------------- per-agent errors
def endpoint_steps(valid: BoolArray, rule: Endpoint) -> IntArray:
    if rule is Endpoint.LAST_VALID:
        return algo.last_valid_step(valid)
    return algo.final_step(valid, valid.shape[1] - 1)


def pair_errors(trajs: FloatArray, prob: FloatArray, gt_xy: FloatArray, valid: BoolArray,
                cfg: ForecastConfig, *, basic: bool = False) -> dict[str, FloatArray]:
    """The per-agent metrics (n,) of matched pairs: forecasts (n, M, T, 2) with probabilities
    (n, M) against the ground truth (n, T, 2) / (n, T); plus ADE/FDE per horizon and the
    ``_kK`` metrics of ``cfg.extra_modes``. ``basic``: min_ade, min_fde and miss_rate only (the
    EPA curve's)."""
    out: dict[str, FloatArray] = {}
    step = endpoint_steps(valid, cfg.endpoint)
    has = valid.any(axis=1)
    extra = (("_k1", 1),) + tuple((f"_k{k}", k) for k in cfg.extra_modes)
    for suffix, k in (("", cfg.modes),) + (extra if not basic else ()):
        if k >= trajs.shape[1]:  # every mode: no gather (the minima do not depend on the order)
            kept_t, kept_p = trajs, prob
        else:
            modes = algo.top_k_modes(prob, k)
            kept_t, kept_p = algo.take_modes(trajs, modes), algo.take_modes(prob, modes)
        err = algo.displacement_errors(kept_t, gt_xy)
        fde_modes = algo.at_step(err, step)
        ade = algo.nan_min_over_modes(algo.ade_per_mode(err, valid))
        fde = algo.nan_min_over_modes(fde_modes)
        if cfg.miss_rule is MissRule.MAX_ANY_STEP:
            miss = algo.exceeds(algo.nan_min_over_modes(algo.max_per_mode(err, valid)), cfg.miss_threshold_m,
                                cfg.miss_inclusive)
        else:
            miss = algo.exceeds(fde, cfg.miss_threshold_m, cfg.miss_inclusive)
        if cfg.no_future is NoFuture.ZERO:
            ade, fde, miss = (np.where(has, v, 0.0) for v in (ade, fde, miss))
        out[f"min_ade{suffix}"], out[f"min_fde{suffix}"], out[f"miss_rate{suffix}"] = ade, fde, miss
        if suffix == "" and not basic:
            out["brier_min_fde"] = algo.brier_min_fde(fde_modes, kept_p)
            for h in cfg.horizons_s:
                s = int(round(h / cfg.step_s)) - 1
                a, f = algo.horizon_errors(err, valid, s)
                out[f"ade@{h:g}s"], out[f"fde@{h:g}s"] = a, f
    return out


def endpoint_error(trajs: FloatArray, rows: IntArray, prob: FloatArray, gt_xy: FloatArray, valid: BoolArray,
                   rule: Endpoint, k: int) -> FloatArray:
    """min over the k most probable modes of the error at the endpoint (n,), inf without one.

    ``trajs`` (P, M, T, 2) and ``prob`` (P, M) are the whole run's; ``rows`` (n,) the
    predictions paired with the ground truth ``gt_xy`` (n, T, 2) / ``valid`` (n, T). Only the
    endpoint step is gathered (n x M x 2 values), not whole forecasts.
    """
    n = len(rows)
    step = endpoint_steps(valid, rule)
    s = np.maximum(step, 0)
    err = det.center_distance(trajs[rows, :, s, :], gt_xy[np.arange(n), s][:, None, :])  # (n, M)
    if k < trajs.shape[1]:
        keep = np.zeros(err.shape, dtype=bool)
        np.put_along_axis(keep, algo.top_k_modes(prob[rows], k), True, axis=1)
        err = np.where(keep, err, np.inf)
    fde = np.where(np.isnan(err), np.inf, err).min(axis=1) if n else np.zeros(0)
    return np.where(step >= 0, fde, np.inf)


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


def report_units(cfg: ForecastConfig) -> list[tuple[str, str, list[int]]]:
    """(name, level, detection class ids) of every reported unit."""
    out: list[tuple[str, str, list[int]]] = []
    if cfg.match.pooling is Pooling.CLASS:
        out += [(c, "class", [DETECTION_CLASSES.index(c)]) for c in cfg.classes]
    out += [(g, "group", [DETECTION_CLASSES.index(c) for c in m]) for g, m in cfg.groups.items()]
    out.append((ALL, "all", [DETECTION_CLASSES.index(c) for c in cfg.classes]))
    return out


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
        match_all = _match_keyed(pred, pk_all, p_key_all, p_sample, gt, gk, g_key, cfg.match, order=order_all)
        match = match_all[gated]
        paired = np.flatnonzero(match_all >= 0)
        curve_pairs = paired, match_all[paired], np.zeros(len(paired), dtype=np.int64), n_present[paired]
    else:
        match = _match_keyed(pred, pk, p_key_all[gated], p_sample, gt, gk, g_key, cfg.match)
        curve_pairs = _match_by_gate(pred, pk_all, np.arange(len(pk_all)), p_key_all, n_present, p_sample, gt, gk,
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
        order = _sub_order(order_all, np.flatnonzero(gated))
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
    epa_rows, epa_scene, epa_curve, epa_flags = _epa(pred, trajs, prob, p_sample, pk_all, gated, n_present, len(gates),
                                                     gt, gk, g_xy_all, g_valid_all, fgt, cfg, units, by_gate, order_all)
    rows += epa_rows
    n_samples = len(gt.sample_tokens)
    sample_epa = {k: np.bincount((gt.sample[gk] if k == "epa_gt" else p_sample[pk_all])[flag], minlength=n_samples)
                  for k, flag in epa_flags.items()}
    pair_curve = _pair_curve(curve_pairs, np.flatnonzero(gated)[tp], g_pos, errs, trajs, prob, pk_all, gt, gk,
                             g_xy_all, g_valid_all, cfg, units, len(gates))
    curve = _curve_table(gates, units, epa_curve, pair_curve, cfg.epa)
    # -- forecasting mAP
    fmap_rows, fmap_preds, has_future = _forecast_map(pred, trajs, prob, p_sample, pk_all, gt, gk, g_xy_all,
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


def _pool_keys(pk: IntArray, p_key: IntArray, p_sample: IntArray, gt: EvalGroundTruth, gk: IntArray,
               g_key: IntArray) -> tuple[IntArray, IntArray]:
    """The pools (sample x key) of the predictions ``pk`` and the ground truth ``gk``."""
    n_keys = len(DETECTION_CLASSES) + 1
    return p_sample[pk] * n_keys + p_key, gt.sample[gk] * n_keys + g_key


def _match_keyed(pred: Predictions, pk: IntArray, p_key: IntArray, p_sample: IntArray, gt: EvalGroundTruth,
                 gk: IntArray, g_key: IntArray, match_cfg: Any, accept: Any = None,
                 order: IntArray | None = None) -> IntArray:
    """Pairs (len(pk),) rows of ``gk`` (-1: unmatched) within the same sample and key; ``order``:
    the score order of ``pk`` (greedy) when already known."""
    pkey, gkey = _pool_keys(pk, p_key, p_sample, gt, gk, g_key)
    pxy, gxy = pred.translation[pk, :2], gt.translation[gk, :2]
    if match_cfg.method is Matching.HUNGARIAN:
        return mt.hungarian(pkey, pxy, gkey, gxy, match_cfg.threshold_m, match_cfg.inclusive)
    return mt.greedy(pred.score[pk], pkey, pxy, gkey, gxy, match_cfg.threshold_m, match_cfg.inclusive, accept, order)


def _sub_order(order: IntArray, sub: IntArray) -> IntArray:
    """The score order (:func:`det.score_order`) of the predictions at the ascending positions
    ``sub``, as positions into ``sub``, from the order ``order`` of them all (the same ties)."""
    pos = np.full(len(order), -1, dtype=np.int64)
    pos[sub] = np.arange(len(sub))
    o = pos[order]
    return o[o >= 0]


def _near_pairs(pred: Predictions, pk: IntArray, n_present: IntArray, p_sample: IntArray, gt: EvalGroundTruth,
                gk: IntArray, match_cfg: Any, cache: dict[tuple[Any, ...], Any]) -> det.Candidates:
    """The near pairs (:func:`mt.near_pairs`) of the predictions ``pk`` that pass a gate
    (``n_present`` > 0) with the ground truth ``gk`` within each sample (positions into ``pk`` and
    ``gk``), once per matching rule (kept in ``cache``)."""
    key = ("near", match_cfg.threshold_m, match_cfg.inclusive)
    if key not in cache:
        near = mt.near_pairs(p_sample[pk], pred.translation[pk, :2], gt.sample[gk], gt.translation[gk, :2],
                             match_cfg.threshold_m, match_cfg.inclusive)
        live = n_present[near.pred] > 0
        cache[key] = det.Candidates(near.pred[live], near.gt[live], near.dist[live])
    return cache[key]  # type: ignore[no-any-return]


def _match_by_gate(pred: Predictions, pk: IntArray, ps: IntArray, p_key: IntArray, n_present: IntArray,
                   p_sample: IntArray, gt: EvalGroundTruth, gk: IntArray, gs: IntArray, g_key: IntArray, match_cfg: Any,
                   cache: dict[tuple[Any, ...], Any]) -> tuple[IntArray, ...]:
    """Hungarian pairs at every gate (:func:`mt.hungarian_by_gate`) of the predictions pk[ps]
    (keys ``p_key`` (len(ps),); gate counts ``n_present`` (len(pk),)) and the ground truth gk[gs]
    (keys ``g_key``): positions into ``ps`` and ``gs`` with the gate range lo <= j < hi of each.

    Every pooling is a refinement of the samples: ``cache`` keeps, per matching rule, the near
    pairs of pk x gk within each sample and the pairs by gate of that class-agnostic pooling;
    a finer pooling re-solves only the components that it splits (:func:`mt.refine_by_gate`)."""
    key = ("samples", match_cfg.threshold_m, match_cfg.inclusive)
    pxy, gxy = pred.translation[pk, :2], gt.translation[gk, :2]
    if key not in cache:
        near = _near_pairs(pred, pk, n_present, p_sample, gt, gk, match_cfg, cache)
        labels = mt.near_components(len(pk), len(gk), near.pred, near.gt)
        coarse = mt.hungarian_by_gate(p_sample[pk], pxy, gt.sample[gk], gxy, n_present, match_cfg.threshold_m,
                                      match_cfg.inclusive, near=near, components=labels)
        split = mt.splits_by_component(p_sample[pk], gt.sample[gk], near.pred, near.gt, match_cfg.threshold_m)
        cache[key] = coarse, labels[0], split
    near = _near_pairs(pred, pk, n_present, p_sample, gt, gk, match_cfg, cache)
    coarse, label, split = cache[key]
    pkey, gkey = _pool_keys(pk[ps], p_key, p_sample, gt, gk[gs], g_key)
    p_in, g_in = np.zeros(len(pk), dtype=bool), np.zeros(len(gk), dtype=bool)
    p_in[ps], g_in[gs] = True, True
    p_pool, g_pool = np.full(len(pk), -2, dtype=np.int64), np.full(len(gk), -3, dtype=np.int64)
    p_pool[ps], g_pool[gs] = pkey, gkey
    pi, gi, lo, hi = mt.refine_by_gate(coarse, near, label, split, p_pool, pxy, g_pool, gxy, n_present,
                                       match_cfg.threshold_m, match_cfg.inclusive, p_in, g_in)
    pos_p, pos_g = np.full(len(pk), -1, dtype=np.int64), np.full(len(gk), -1, dtype=np.int64)
    pos_p[ps], pos_g[gs] = np.arange(len(ps)), np.arange(len(gs))
    return pos_p[pi], pos_g[gi], lo, hi


def _epa(pred: Predictions, trajs: FloatArray, prob: FloatArray, p_sample: IntArray, pk: IntArray, gated: BoolArray,
         n_present: IntArray, n_gates: int, gt: EvalGroundTruth, gk: IntArray, g_xy: FloatArray, g_valid: BoolArray,
         fgt: ForecastGroundTruth, cfg: ForecastConfig, units: list[tuple[str, str, list[int]]],
         by_gate: dict[tuple[Any, ...], Any], order: IntArray
         ) -> tuple[list[dict[str, Any]], dict[str, dict[str, IntArray]], dict[tuple[str, str], dict[str, Any]],
                    dict[str, BoolArray]]:
    """EPA per unit (rows) and the per-scene counts (hits, false positives, ground truth, plain
    matches) of the predictions ``pk`` (every score) that pass the profile's gate (``gated``)
    against the evaluated ground truth ``gk`` and its future ``g_xy`` / ``g_valid``; and per unit
    the counts at every gate j of the grid (prediction p passes gate j when j < ``n_present[p]``);
    ``order``: the score order of ``pk``. Last, the flags the counts of the unit ``all`` sum
    (:data:`EPA_COUNTS`: hit, false positive, plain match per prediction of ``pk`` at the
    profile's gate, in the denominator per ground truth of ``gk``): what samples.parquet reads.

    The EPA matching pools by ``epa.match.pooling``: per class, per group, or class-agnostic.
    A unit coarser than the pool (a group of per-class matchings, ``all``) sums its members'
    counts; a unit finer than the pool is matched on its own (class-agnostic within a group).

    Over the gates: greedy matching (plain, and UniAD's conditional one) is run once on every
    score and read as prefixes (:func:`evaluate_forecast`'s note), Hungarian is solved at each
    gate (:func:`mt.hungarian_by_gate`); the ground truth of the denominator and the samples
    without ground truth do not depend on the gate.
    """
    e = cfg.epa
    g_cls, p_cls = gt.detection_class[gk], pred.detection_class[pk]
    n_scenes, n_cls = len(fgt.scene_tokens), len(DETECTION_CLASSES)
    has_endpoint = g_valid[:, -1] if e.denominator is EpaDenominator.GT_WITH_ENDPOINT else np.ones(len(gk), bool)
    p_scene = fgt.sample_scene[p_sample[pk]]

    def hits_of(pi: IntArray, gi: IntArray) -> BoolArray:
        """The trajectory test of the pairs of predictions pk[pi] and ground truth gk[gi]."""
        fde = endpoint_error(trajs, pk[pi], prob, g_xy[gi], g_valid[gi], e.endpoint, cfg.modes)
        return _within(fde, e.endpoint_threshold_m, e.endpoint_inclusive)

    near_hits: list[np.ndarray] = []

    def near_hits_of(pi: IntArray, gi: IntArray) -> BoolArray:
        """:func:`hits_of` of near pairs (Hungarian), computed once for every near pair."""
        if not near_hits:
            near = _near_pairs(pred, pk, n_present, p_sample, gt, gk, e.match, by_gate)
            keys = near.pred * len(gk) + near.gt
            o = np.argsort(keys, kind="stable")
            near_hits.extend([keys[o], hits_of(near.pred[o], near.gt[o])])
        return near_hits[1][np.searchsorted(near_hits[0], pi * len(gk) + gi)]  # type: ignore[no-any-return]

    def run(p_key: IntArray, g_key: IntArray) -> tuple[BoolArray, BoolArray, BoolArray, FloatArray]:
        """Per prediction at the profile's gate: hit, false positive, plain match; and their counts
        per gate and class (G, C, 3); under the pool keys (-1: left out)."""
        ps, gs = np.flatnonzero(p_key >= 0), np.flatnonzero(g_key >= 0)
        may_fp = np.ones(len(ps), dtype=bool)
        if e.skip_samples_without_gt:
            n_keys = len(DETECTION_CLASSES) + 1
            has_gt = np.zeros(len(fgt.sample_scene) * n_keys, dtype=bool)
            has_gt[gt.sample[gk[gs]] * n_keys + g_key[gs]] = True
            may_fp = has_gt[p_sample[pk[ps]] * n_keys + p_key[ps]]
        hit, fp, tp = (np.zeros(len(pk), dtype=bool) for _ in range(3))
        if e.match.method is Matching.GREEDY:  # every score once; a gate keeps a prefix of the decisions
            order_s = _sub_order(order, ps)
            plain_s = _match_keyed(pred, pk[ps], p_key[ps], p_sample, gt, gk[gs], g_key[gs], e.match, order=order_s)
            if e.rejected_pair_frees_gt:
                def accept(pi: IntArray, gi: IntArray) -> BoolArray:
                    return hits_of(ps[pi], gs[gi])
                hit_s = _match_keyed(pred, pk[ps], p_key[ps], p_sample, gt, gk[gs], g_key[gs], e.match, accept,
                                     order_s) >= 0
            else:
                hit_s = np.zeros(len(ps), dtype=bool)
                m = np.flatnonzero(plain_s >= 0)
                hit_s[m] = hits_of(ps[m], gs[plain_s[m]])
            hit[ps], fp[ps], tp[ps] = hit_s, (plain_s < 0) & may_fp, plain_s >= 0
            curve = gm.prefix_sums(n_present[ps], p_cls[ps], np.stack([hit[ps], fp[ps], tp[ps]], axis=1), n_gates,
                                   n_cls)
            hit, fp, tp = hit & gated, fp & gated, tp & gated
        else:  # Hungarian: the gated predictions' own assignment, and one per gate
            pg = ps[gated[ps]]
            plain_g = _match_keyed(pred, pk[pg], p_key[pg], p_sample, gt, gk[gs], g_key[gs], e.match)
            m = np.flatnonzero(plain_g >= 0)
            hit[pg[m]] = near_hits_of(pg[m], gs[plain_g[m]])
            fp[pg], tp[pg] = (plain_g < 0) & may_fp[gated[ps]], plain_g >= 0
            pi, gi, lo, hi = _match_by_gate(pred, pk, ps, p_key[ps], n_present, p_sample, gt, gk, gs, g_key[gs],
                                            e.match, by_gate)
            pairs = gm.interval_sums(lo, hi, p_cls[ps[pi]], np.stack([near_hits_of(ps[pi], gs[gi]), np.ones(len(pi))],
                                                                     axis=1), n_gates, n_cls)
            present = gm.prefix_sums(n_present[ps], p_cls[ps], may_fp.astype(np.float64), n_gates, n_cls)
            # false positives: the predictions present that may be one, less the paired ones
            curve = np.stack([pairs[..., 0], present - pairs[..., 1], pairs[..., 1]], axis=-1)
        return hit, fp, tp, curve

    level_pooling = {"class": Pooling.CLASS, "group": Pooling.GROUP, "all": Pooling.AGNOSTIC}
    finest_first = list(Pooling)  # class, group, agnostic
    runs: dict[Pooling, tuple[BoolArray, BoolArray, BoolArray, FloatArray]] = {}

    def flags_for(level: str, ids: list[int]) -> tuple[dict[str, BoolArray], FloatArray]:
        # a unit at least as coarse as the pool sums the pool's counts; a finer one is matched alone
        source = min(level_pooling[level], e.match.pooling, key=finest_first.index)
        if source not in runs:
            runs[source] = run(pool_key(p_cls, cfg, source), pool_key(g_cls, cfg, source))
        hit, fp, tp, curve = runs[source]
        member = np.zeros(n_cls, dtype=bool)
        member[ids] = True
        in_p, in_g = member[p_cls], member[g_cls]
        flags = {"epa_hits": hit & in_p, "epa_fp": fp & in_p, "epa_gt": has_endpoint & in_g, "epa_tp": tp & in_p}
        return flags, curve[:, ids].sum(axis=1)

    rows: list[dict[str, Any]] = []
    counts: dict[str, dict[str, IntArray]] = {}
    curves: dict[tuple[str, str], dict[str, Any]] = {}
    all_flags: dict[str, BoolArray] = {}
    g_scene = fgt.scene[gk]
    for name, level, ids in units:
        flags, by_gate_counts = flags_for(level, ids)
        c = {k: np.bincount((g_scene if k == "epa_gt" else p_scene)[f], minlength=n_scenes) for k, f in flags.items()}
        counts[name] = c
        all_flags = flags if name == ALL else all_flags
        rows.append({"class": name, "level": level, "metric": "epa", "value": float(epa_of(c, e)),
                     "count": int(c["epa_gt"].sum())})
        h, f, t = (np.rint(by_gate_counts[:, i]).astype(np.int64) for i in range(3))
        curves[name, level] = {"hits": h, "false_positives": f, "plain_matches": t, "gt": int(c["epa_gt"].sum())}
    return rows, counts, curves, all_flags


CURVE_COLUMNS: Final[tuple[str, ...]] = ("gate", "unit", "level", "epa", "hits", "false_positives", "plain_matches",
                                         "gt", "min_ade", "min_fde", "miss_rate", "matched")
"""Columns of the EPA curve (epa_curve.parquet): one row per unit and gate (``level`` as in
forecast.parquet: a class and a group may share a name)."""
CURVE_METRICS: Final[tuple[str, ...]] = ("min_ade", "min_fde", "miss_rate")
"""The per-agent metrics of the curve: plain means over the pairs matched at each gate."""


def _pair_curve(curve_pairs: tuple[IntArray, ...], prof_p: IntArray, prof_g: IntArray, errs: dict[str, FloatArray],
                trajs: FloatArray, prob: FloatArray, pk: IntArray, gt: EvalGroundTruth, gk: IntArray,
                g_xy: FloatArray, g_valid: BoolArray, cfg: ForecastConfig, units: list[tuple[str, str, list[int]]],
                n_gates: int) -> dict[tuple[str, str], dict[str, np.ndarray]]:
    """Per unit (the ground truth's class, as the profile's plain means) and gate: the matched
    pairs and the plain means of :data:`CURVE_METRICS`, NaN without a value. ``curve_pairs``:
    positions into ``pk`` and ``gk`` with the gate range lo <= j < hi each pair holds on; pairs
    of the profile's gate (``prof_p`` ascending, ``prof_g``) reuse their ``errs``, the others
    get :func:`pair_errors` (basic)."""
    pi, gi, lo, hi = curve_pairs
    n_g, n_cls = max(len(gk), 1), len(DETECTION_CLASSES)
    pair, inv = np.unique(pi * n_g + gi, return_inverse=True)
    inv = inv.reshape(-1)
    known = prof_p * n_g + prof_g  # ascending: one pair per prediction
    at = np.minimum(np.searchsorted(known, pair), max(len(known) - 1, 0))
    reuse = known[at] == pair if len(known) else np.zeros(len(pair), dtype=bool)
    fresh = np.flatnonzero(~reuse)
    fp_, fg = pair[fresh] // n_g, pair[fresh] % n_g
    new = pair_errors(trajs[pk[fp_]], prob[pk[fp_]], g_xy[fg], g_valid[fg], cfg, basic=True)
    weights = []
    for m in CURVE_METRICS:
        v = np.empty(len(pair))
        v[reuse], v[fresh] = errs[m][at[reuse]], new[m]
        x = v[inv]
        ok = ~np.isnan(x)
        weights += [np.where(ok, x, 0.0), ok]
    weights.append(np.ones(len(pi)))
    sums = gm.interval_sums(lo, hi, gt.detection_class[gk[gi]], np.stack(weights, axis=1), n_gates, n_cls)
    out: dict[tuple[str, str], dict[str, np.ndarray]] = {}
    for name, level, ids in units:
        u = sums[:, ids].sum(axis=1)
        d: dict[str, np.ndarray] = {"matched": np.rint(u[:, -1]).astype(np.int64)}
        with np.errstate(invalid="ignore", divide="ignore"):
            for i, m in enumerate(CURVE_METRICS):
                d[m] = np.where(u[:, 2 * i + 1] > 0, u[:, 2 * i] / u[:, 2 * i + 1], np.nan)
        out[name, level] = d
    return out


def _curve_table(gates: FloatArray, units: list[tuple[str, str, list[int]]],
                 epa_curve: dict[tuple[str, str], dict[str, Any]],
                 pair_curve: dict[tuple[str, str], dict[str, np.ndarray]], e: EpaConfig) -> pa.Table:
    """The EPA curve (:data:`CURVE_COLUMNS`): per unit, EPA (:func:`epa_of` on the counts of
    each gate, one row per gate) and the counts and plain means of every gate."""
    cols: dict[str, list[Any]] = {c: [] for c in CURVE_COLUMNS}
    for name, level, _ in units:
        ec, pc = epa_curve[name, level], pair_curve[name, level]
        cols["gate"].append(gates)
        cols["unit"] += [name] * len(gates)
        cols["level"] += [level] * len(gates)
        per_gate = {"epa_hits": ec["hits"], "epa_fp": ec["false_positives"], "epa_gt": np.full(len(gates), ec["gt"]),
                    "epa_tp": ec["plain_matches"]}
        cols["epa"].append(np.asarray(epa_of({k: v[:, None] for k, v in per_gate.items()}, e), dtype=np.float64))
        for c in ("hits", "false_positives", "plain_matches"):
            cols[c].append(ec[c])
        cols["gt"].append(np.full(len(gates), ec["gt"], dtype=np.int64))
        for c in CURVE_METRICS + ("matched",):
            cols[c].append(pc[c])
    return pa.table({c: pa.array(v, pa.string()) if c in ("unit", "level") else np.concatenate(v)
                     for c, v in cols.items()})


def gate_summary(curve: pa.Table, profile_gate: float, profile_epa: float) -> dict[str, Any]:
    """The profile's gate and EPA of unit ``all`` and the curve's best gate there
    (:func:`gm.best_gate`: the highest EPA; on equal EPA the gate nearest the profile's, then the
    lower); ``best_gate`` / ``best_epa`` None when EPA is NaN at every gate (no ground truth)."""
    sel = np.asarray(curve.column("level").to_numpy(zero_copy_only=False) == ALL)
    best = gm.best_gate(curve.column("gate").to_numpy()[sel], curve.column("epa").to_numpy()[sel], profile_gate)
    return {"unit": ALL, "profile_gate": float(profile_gate), "profile_epa": float(profile_epa),
            "best_gate": None if best is None else best[0], "best_epa": None if best is None else best[1]}


def _within(x: FloatArray, threshold: float, inclusive: bool) -> BoolArray:
    return (x <= threshold) if inclusive else (x < threshold)


EPA_COUNTS: Final[tuple[str, ...]] = ("epa_hits", "epa_fp", "epa_gt", "epa_tp")
"""The per-scene EPA counts of a unit (columns of forecast_scenes.parquet), in the order of
:func:`algo.epa`'s arguments."""


def epa_of(counts: dict[str, np.ndarray], e: EpaConfig, weights: FloatArray | None = None) -> float | FloatArray:
    """:func:`algo.epa` of a unit's per-scene counts (S,) (:data:`EPA_COUNTS`) under the
    profile's EPA rules; scene weights (B, S) give the (B,) resampled values."""
    return algo.epa(*(counts[k] for k in EPA_COUNTS), fp_weight=e.fp_weight, epsilon=e.epsilon,
                    clip_at_zero=e.clip_at_zero, fp_zero_without_tp=e.fp_zero_without_tp, weights=weights)


def _forecast_map(pred: Predictions, trajs: FloatArray, prob: FloatArray, p_sample: IntArray, pk: IntArray,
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
    gidx = _group_index(cfg)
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
