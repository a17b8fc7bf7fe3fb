"""Argoverse 2's end-to-end forecasting evaluation (av2 0.3.6,
``av2.evaluation.forecasting.eval.evaluate``) on fsbench's ground truth and runs.

The rules (read from av2 0.3.6 ``eval.py``, ``utils.py``, ``constants.py``; the wording and the
code are fsbench's):

- **Ground truth**: the object in the next ``T`` samples (T = 6 at 0.5 s), cut at the first
  sample where it is missing (``future: consecutive``); a box without any future step is left
  out, and so are the predictions of a sample without such a box. Boxes and predictions
  farther than 50 m from the ego are dropped (``range_filter: radius``).
- **Motion profile** of a ground truth with n future steps (:func:`gt_motion_profile`): static
  when its last position lies within 1 m + s_n v_c of its current one, else linear when it
  lies within that of the constant-velocity extrapolation, else non-linear; v_c the category's
  mean speed, s_n = n / T (av2's ``FORECAST_SCALAR``).
- **Matching**, per category, motion profile and threshold d in {0.5, 1, 2, 4} m: predictions of
  the category in score order take the nearest untaken ground truth of that profile in their
  sample (strict < d). A matched prediction is scored with the mode of smallest ADE among its
  first ``top_k`` (5) modes ranked by probability; it is a true positive when that mode's error
  at the last valid step is < d + s_n v_c. Unmatched predictions are false positives of the
  profile of their most probable mode (:func:`prediction_motion_profile`).
- **Metrics** per (category, profile): AP at each d (101 recall points, no min-recall cut), mAP_F
  their mean; ADE / FDE the mean over the matches at 2 m of the chosen mode's errors, capped
  at 50 m; AP 0 and ADE = FDE = 50 when no prediction is a true positive; NaN without ground
  truth. The overall values are the NaN-skipping means over every (category, profile) cell
  (av2's runner: ``mean_mAP_F``, ``mean_ADE``, ``mean_FDE``).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from fsbench.eval.detection import algo as det
from fsbench.eval.forecast import algo
from fsbench.eval.ground_truth import EvalGroundTruth
from fsbench.eval.profiles import AV2_MOTION_PROFILES, ForecastConfig
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import Predictions
from fsbench.typing import BoolArray, FloatArray, IntArray

STATIC, LINEAR, NON_LINEAR = 0, 1, 2


def step_scalars(steps: int) -> FloatArray:
    """s_i = i / steps for i = 0 .. steps (steps + 1,): the fraction of the horizon elapsed at
    step i, which scales a category's mean speed into a distance (av2's ``FORECAST_SCALAR``,
    the same floats: ``linspace(0, 1, steps + 1)``)."""
    return np.linspace(0.0, 1.0, steps + 1)


def _profile(current: FloatArray, velocity: FloatArray, final: FloatArray, elapsed_s: FloatArray,
             threshold: FloatArray) -> IntArray:
    static = det.center_distance(final, current) < threshold
    linear = det.center_distance(final, current + elapsed_s[:, None] * velocity) < threshold
    return np.where(static, STATIC, np.where(linear, LINEAR, NON_LINEAR))


def gt_motion_profile(current: FloatArray, future: FloatArray, valid: BoolArray, speed: FloatArray, step_s: float,
                      base_m: float) -> IntArray:
    """Motion profile (n,) of ground truth with a valid prefix of n_i >= 1 future steps:

        v = (f_0 - c) / step_s,   D = base_m + s_{n_i} speed_i   (s of :func:`step_scalars`)
        static      if |f_{n_i - 1} - c| < D
        linear      elif |f_{n_i - 1} - (c + n_i step_s v)| < D
        non-linear  otherwise

    ``current`` (n, 2), ``future`` (n, T, 2), ``valid`` (n, T), ``speed`` (n,) the category's
    mean speed; codes :data:`STATIC`, :data:`LINEAR`, :data:`NON_LINEAR`."""
    steps = future.shape[1]
    n = valid.sum(axis=1)
    last = np.maximum(n - 1, 0)
    rows = np.arange(len(n))
    velocity = (future[:, 0] - current) / step_s
    threshold = base_m + step_scalars(steps)[n] * speed
    return _profile(current, velocity, future[rows, last], n * step_s, threshold)


def prediction_motion_profile(current: FloatArray, mode: FloatArray, n_modes: int, speed: FloatArray, step_s: float,
                              base_m: float) -> IntArray:
    """Motion profile (P,) of predictions' most probable mode ``mode`` (P, T, 2) from their
    centres ``current`` (P, 2), as av2 0.3.6 computes it for a submission of ``n_modes`` modes:

        v = (m_0 - c) / step_s,   D = base_m + s_{n_modes} speed   (the mode count, not T, picks s)
        static if |m_{T-1} - c| < D, linear elif |m_{T-1} - (c + T step_s v)| < D, else non-linear
    """
    steps = mode.shape[1]
    velocity = (mode[:, 0] - current) / step_s
    threshold = base_m + step_scalars(steps)[n_modes] * speed
    return _profile(current, velocity, mode[:, -1], np.full(len(current), steps * step_s), threshold)


def min_ade_mode(err: FloatArray, valid: BoolArray) -> tuple[FloatArray, FloatArray]:
    """ADE and FDE (n,) of the mode with the smallest ADE (the first on ties) of errors
    ``err`` (n, K, T) over each agent's valid prefix ``valid`` (n, T) of n_i >= 1 steps:

        ADE_k = (1 / n_i) sum_{t < n_i} e_{k,t},   k* = argmin_k ADE_k,   FDE = e_{k*, n_i - 1}

    The sum runs step by step from 0 (T is 6: a loop over steps, not boxes), as av2's mean of
    its list of per-step distances."""
    total = np.zeros(err.shape[:2])
    for t in range(err.shape[2]):
        total = total + np.where(valid[:, None, t], err[:, :, t], 0.0)
    n = valid.sum(axis=1)
    ade_k = total / n[:, None]
    k = np.argmin(ade_k, axis=1)
    rows = np.arange(len(n))
    return ade_k[rows, k], err[rows, k, np.maximum(n - 1, 0)]


def _nanmean(x: FloatArray) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # every cell NaN: NaN
        return float(np.nanmean(x)) if np.size(x) else float("nan")


def av2_rows(pred: Predictions, trajs: FloatArray, prob: FloatArray, p_sample: IntArray, pk: IntArray,
             gt: EvalGroundTruth, gk: IntArray, g_xy: FloatArray, g_valid: BoolArray,
             cfg: ForecastConfig) -> list[dict[str, Any]]:
    """Argoverse 2's metrics (module docstring) of the evaluated predictions ``pk`` (every
    score) against the evaluated ground truth ``gk`` with futures ``g_xy`` / ``g_valid`` (the
    profile's ``consecutive`` steps): per class (its Argoverse 2 category) and motion profile
    ``av2_map_f_P``, ``av2_ade_P``, ``av2_fde_P``; per class ``av2_map_f`` / ``av2_ade`` /
    ``av2_fde``, the NaN-skipping mean over its profiles; for ``all`` the same per profile over the
    classes and overall over every (class, profile) cell (av2's ``mean_mAP_F`` etc.)."""
    a = cfg.av2
    assert a is not None
    n_cls = len(DETECTION_CLASSES)
    speed = np.zeros(n_cls)
    for c, cat in a.categories.items():
        speed[DETECTION_CLASSES.index(c)] = a.category_speed_m_s[cat]
    has = g_valid.any(axis=1)
    gk, g_xy, g_valid = gk[has], g_xy[has], g_valid[has]
    g_cls = gt.detection_class[gk]
    g_cur = gt.translation[gk, :2]
    g_prof = gt_motion_profile(g_cur, g_xy, g_valid, speed[g_cls], cfg.step_s, a.profile_threshold_m)
    g_n = g_valid.sum(axis=1)
    live = np.zeros(len(gt.sample_tokens), dtype=bool)
    live[gt.sample[gk]] = True
    pk = pk[live[p_sample[pk]]]  # av2 visits only the samples with ground truth that has a future
    p_cls = pred.detection_class[pk]
    p_cur = pred.translation[pk, :2]
    order = det.score_order(pred.score[pk], pk)
    rank = np.empty(len(pk), dtype=np.int64)
    rank[order] = np.arange(len(pk))
    ranked = algo.top_k_modes(prob[pk], a.max_modes)  # the modes the av2 submission stores, by probability
    n_stored = ranked.shape[1]
    first = trajs[pk, ranked[:, 0]] if len(pk) else np.zeros((0,) + trajs.shape[2:])
    p_prof = prediction_motion_profile(p_cur, first, n_stored, speed[p_cls], cfg.step_s, a.profile_threshold_m)
    k = min(a.top_k, n_stored)
    ths = np.array(a.thresholds_m)
    scal = step_scalars(cfg.future_steps)
    p_pool = p_sample[pk] * n_cls + p_cls
    cls_ids = [DETECTION_CLASSES.index(c) for c in cfg.classes]
    n_prof = len(AV2_MOTION_PROFILES)
    cells = {m: np.full((len(cls_ids), n_prof), np.nan) for m in ("map_f", "ade", "fde")}
    npos = np.zeros((len(cls_ids), n_prof), dtype=np.int64)
    p_cls_sorted = p_cls[order]
    for prof in range(n_prof):
        gs = np.flatnonzero(g_prof == prof)
        g_pool = gt.sample[gk[gs]] * n_cls + g_cls[gs]
        cands = det.candidate_pairs_in_strips(p_pool, p_cur, g_pool, g_cur[gs], float(ths.max()))
        match = det.greedy_match(rank, p_pool, cands, ths, len(gs))  # (thresholds, predictions)
        aps = np.full((len(ths), len(cls_ids)), np.nan)
        for t, th in enumerate(ths):
            m = np.flatnonzero(match[t] >= 0)
            gi = gs[match[t, m]]
            modes = ranked[m, :k]
            err = det.center_distance(trajs[pk[m][:, None], modes], g_xy[gi][:, None, :, :])  # (n, k, T)
            ade, fde = min_ade_mode(err, g_valid[gi])
            is_tp = np.zeros(len(pk), dtype=bool)
            is_tp[m] = fde < th + scal[g_n[gi]] * speed[g_cls[gi]]
            counted = (match[t] >= 0) | (p_prof == prof)  # an unmatched one counts in its own profile
            tp_sorted, counted_sorted = is_tp[order], counted[order]
            for j, c in enumerate(cls_ids):
                n_gt = int(np.count_nonzero(g_cls[gs] == c))
                npos[j, prof] = n_gt
                sel = counted_sorted & (p_cls_sorted == c)
                aps[t, j] = algo.forecast_ap(tp_sorted[sel], n_gt)
                if th == a.tp_threshold_m and n_gt:
                    in_c = p_cls[m] == c
                    if tp_sorted[sel].any():
                        cells["ade"][j, prof] = min(float(np.mean(ade[in_c])), a.max_displacement_m)
                        cells["fde"][j, prof] = min(float(np.mean(fde[in_c])), a.max_displacement_m)
                    else:
                        cells["ade"][j, prof] = cells["fde"][j, prof] = a.max_displacement_m
        cells["map_f"][:, prof] = aps.mean(axis=0)  # NaN without ground truth
    rows: list[dict[str, Any]] = []
    for j, c in enumerate(cfg.classes):
        for prof, pname in enumerate(AV2_MOTION_PROFILES):
            rows += [{"class": c, "level": "class", "metric": f"av2_{m}_{pname}", "value": float(cells[m][j, prof]),
                      "count": int(npos[j, prof])} for m in cells]
        rows += [{"class": c, "level": "class", "metric": f"av2_{m}", "value": _nanmean(cells[m][j]),
                  "count": int(npos[j].sum())} for m in cells]
    for prof, pname in enumerate(AV2_MOTION_PROFILES):
        rows += [{"class": "all", "level": "all", "metric": f"av2_{m}_{pname}", "value": _nanmean(cells[m][:, prof]),
                  "count": int(npos[:, prof].sum())} for m in cells]
    rows += [{"class": "all", "level": "all", "metric": f"av2_{m}", "value": _nanmean(cells[m]),
              "count": int(npos.sum())} for m in cells]
    return rows
