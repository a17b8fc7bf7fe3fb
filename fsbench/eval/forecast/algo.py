"""Forecast metrics as pure array functions.

Shapes: P matched agents (prediction / ground-truth pairs), M modes, T future steps, K modes
kept. Ground-truth positions are NaN where a step is not valid; ``valid`` says which steps
count. Every function is vectorised over agents; none loops over boxes.

The aggregate metrics (EPA, forecasting AP and mAP) take per-scene counts or per-prediction
flags, and optionally the scene weights (B, S) of B bootstrap resamples of S scenes (a scene
drawn k times weighs k): one definition for the point value (no weights: every scene once) and
for the paired bootstrap of ``--compare`` (:mod:`fsbench.eval.bootstrap`).

The rules that differ between protocols are parameters (the profiles of
:mod:`fsbench.eval.profiles` fix them): which step the endpoint is, whether a miss looks at the
largest error of any valid step or at the endpoint, strict or inclusive thresholds.
"""

from __future__ import annotations

import warnings

import numpy as np

from fsbench.eval import bootstrap as bs
from fsbench.eval.detection import algo as det
from fsbench.typing import BoolArray, FloatArray, IntArray


def displacement_errors(trajs: FloatArray, gt_xy: FloatArray) -> FloatArray:
    """xy L2 error (P, M, T) of every mode (P, M, T, 2) against the ground truth (P, T, 2)."""
    return det.center_distance(trajs, gt_xy[:, None, :, :])


def top_k_modes(prob: FloatArray, k: int) -> IntArray:
    """Indices (P, min(k, M)) of the k most probable modes of each agent (P, M), most probable
    first; on equal probabilities the lower mode index first."""
    order = np.argsort(-prob, axis=1, kind="stable")
    return order[:, :k]


def take_modes(x: np.ndarray, modes: IntArray) -> np.ndarray:
    """``x`` (P, M, ...) restricted to the modes (P, K) of each agent: (P, K, ...)."""
    idx = modes.reshape(modes.shape + (1,) * (x.ndim - 2))
    return np.take_along_axis(x, idx, axis=1)


def ade_per_mode(err: FloatArray, valid: BoolArray) -> FloatArray:
    """Mean error over the valid steps (P, M); NaN for an agent without a valid step."""
    n = valid.sum(axis=1)
    total = np.where(valid[:, None, :], err, 0.0).sum(axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n[:, None] > 0, total / n[:, None], np.nan)


def last_valid_step(valid: BoolArray) -> IntArray:
    """Index (P,) of the last valid step, -1 where none is valid."""
    t = valid.shape[1]
    rev = np.argmax(valid[:, ::-1], axis=1)
    return np.where(valid.any(axis=1), t - 1 - rev, -1)


def final_step(valid: BoolArray, step: int) -> IntArray:
    """``step`` (P,) where that step is valid, -1 elsewhere."""
    return np.where(valid[:, step], step, -1)


def at_step(err: FloatArray, step: IntArray) -> FloatArray:
    """Error (P, M) of every mode at each agent's step (P,); NaN where the step is -1."""
    out = np.take_along_axis(err, np.maximum(step, 0)[:, None, None], axis=2)[:, :, 0]
    return np.where(step[:, None] >= 0, out, np.nan)


def max_per_mode(err: FloatArray, valid: BoolArray) -> FloatArray:
    """Largest error over the valid steps (P, M); NaN without a valid step."""
    m = np.where(valid[:, None, :], err, -np.inf).max(axis=2)
    return np.where(valid.any(axis=1)[:, None], m, np.nan)


def nan_min_over_modes(x: FloatArray) -> FloatArray:
    """Minimum over modes (P,) of (P, M), NaN where the agent's row is all NaN."""
    filled = np.where(np.isnan(x), np.inf, x)
    m = filled.min(axis=1)
    return np.where(np.isinf(m) & np.isnan(x).all(axis=1), np.nan, m)


def exceeds(x: FloatArray, threshold: float, inclusive: bool) -> FloatArray:
    """1.0 where ``x`` > threshold (>= when ``inclusive``), 0.0 elsewhere, NaN where x is NaN."""
    hit = (x >= threshold) if inclusive else (x > threshold)
    return np.where(np.isnan(x), np.nan, hit.astype(np.float64))


def best_mode(x: FloatArray) -> IntArray:
    """Index (P,) of the mode with the smallest value (P, M), NaN last; the lower index on ties."""
    return np.argmin(np.where(np.isnan(x), np.inf, x), axis=1)


def brier_min_fde(fde: FloatArray, prob: FloatArray) -> FloatArray:
    """minFDE + (1 - p)^2 (P,) with p the normalised probability of the mode of smallest final
    error (the Argoverse 2 motion-forecasting metric); ``fde`` and ``prob`` (P, M)."""
    k = best_mode(fde)
    total = prob.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = np.where(total > 0, np.take_along_axis(prob, k[:, None], axis=1)[:, 0] / total, 0.0)
    return nan_min_over_modes(fde) + (1.0 - p) ** 2


def horizon_errors(err: FloatArray, valid: BoolArray, step: int) -> tuple[FloatArray, FloatArray]:
    """minADE over steps 0..step and minFDE at ``step`` (each (P,)), for agents whose ``step``
    is valid (NaN elsewhere); the best mode is chosen separately for each."""
    ok = valid[:, step]
    sub_valid = valid[:, :step + 1]
    ade = nan_min_over_modes(ade_per_mode(err[:, :, :step + 1], sub_valid))
    fde = nan_min_over_modes(at_step(err, np.where(ok, step, -1)))
    return np.where(ok, ade, np.nan), np.where(ok, fde, np.nan)


# ---------------------------------------------------------------------------- aggregate metrics
def scene_total(x: FloatArray, weights: FloatArray | None = None) -> FloatArray:
    """sum_s w_s x_s of per-scene values ``x`` (S,): the plain total () without ``weights`` (of
    values (..., S): the totals (...) over the last axis), one per resample (B,) with scene
    weights (B, S)."""
    if weights is not None:
        return weights @ x
    return np.sum(x, axis=-1) if np.ndim(x) else np.sum(x)


def epa(hits: FloatArray, fp: FloatArray, n_gt: FloatArray, n_tp: FloatArray, *, fp_weight: float,
        epsilon: float = 0.0, clip_at_zero: bool = False, fp_zero_without_tp: bool = False,
        weights: FloatArray | None = None) -> FloatArray:
    """End-to-end prediction accuracy (UniAD, ViP3D) from per-scene counts (S,) (or totals):

        H = sum_s w_s hits_s,   F = sum_s w_s fp_s,   N = sum_s w_s n_gt_s,   M = sum_s w_s n_tp_s
        EPA = (H - fp_weight * F) / (N + epsilon)

    ``hits``: predictions matched at t0 whose forecast endpoint lies within the threshold;
    ``fp``: predictions matched to no ground truth; ``n_gt``: the ground truth of the
    denominator; ``n_tp``: the plain t0 matches. With ``fp_zero_without_tp`` F = 0 where M = 0
    (UniAD's ``accumulate`` returns early, EPA 0); with ``clip_at_zero`` max(EPA, 0). NaN where
    N + epsilon = 0. Without ``weights`` every scene once, a () array (counts (..., S), e.g. one
    row per score gate: (...)); scene weights (B, S): (B,).
    """
    h, f, n, m = (scene_total(np.asarray(x), weights) for x in (hits, fp, n_gt, n_tp))
    if fp_zero_without_tp:
        f = np.where(m == 0, 0.0, f)
    den = n + epsilon
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.where(den > 0, (h - fp_weight * f) / den, np.nan)
    return np.maximum(v, 0.0) if clip_at_zero else v


def epa_contributions(hits: FloatArray, fp: FloatArray, n_gt: FloatArray, n_tp: FloatArray, *, fp_weight: float,
                      epsilon: float = 0.0, fp_zero_without_tp: bool = False) -> FloatArray:
    """Each part's share (S,) of :func:`epa` from per-part counts (S,) (e.g. per sample):

        c_s = (hits_s - fp_weight * fp_s) / (N + epsilon),   N = sum_s n_gt_s

    with fp_s = 0 everywhere when ``fp_zero_without_tp`` and sum_s n_tp_s = 0, as :func:`epa`
    does; NaN where N + epsilon = 0. sum_s c_s is :func:`epa` of the same counts before its clip
    at zero (equal to it wherever the EPA is not clipped).
    """
    h, f = np.asarray(hits, dtype=np.float64), np.asarray(fp, dtype=np.float64)
    if fp_zero_without_tp and np.sum(n_tp) == 0:
        f = np.zeros_like(f)
    den = np.sum(n_gt) + epsilon
    if den <= 0:
        return np.full(h.shape, np.nan)
    return (h - fp_weight * f) / den


def forecast_ap(is_tp: BoolArray, npos: FloatArray, *, scene: IntArray | None = None,
                weights: FloatArray | None = None) -> float | FloatArray:
    """Forecasting AP of one class at one threshold (Argoverse 2's AP_F, FutureDet): predictions
    ``is_tp`` (P,) in score order, true where matched at t0 with a forecast that ends within
    the threshold; ``npos`` the ground truth per scene (S,) (or its total):

        TP_i = sum_{j <= i} w_{s_j} tp_j,   FP_i = sum_{j <= i} w_{s_j} (1 - tp_j),   N = sum_s w_s npos_s
        p_i = TP_i / (TP_i + FP_i),   r_i = TP_i / N
        AP = (1 / 101) sum_{k=0}^{100} p(k / 100)

    with p(r) the precision interpolated linearly in recall between the (r_i, p_i) (0 beyond
    the highest recall reached; no min-recall cut, as in AV2). NaN where N = 0, 0 without a true
    positive. Without ``weights`` every scene once (the devkit's accumulate,
    :func:`det.accumulate`): a float; scene weights (B, S) with the ``scene`` (P,) of each
    prediction (:func:`bs.weighted_curves`): (B,).
    """
    n = scene_total(npos, weights)
    no_score = np.zeros(len(is_tp))  # AP reads the order, not the scores
    if weights is None:
        if n == 0:
            return float("nan")
        return float(np.mean(det.accumulate(is_tp, no_score, n, None).precision))
    prec, _, _ = bs.weighted_curves(is_tp, no_score, weights, scene, n)
    return np.where(n > 0, prec.mean(axis=1), np.nan)


def forecast_map(class_ap: FloatArray) -> FloatArray:
    """Forecasting mAP (...,): the mean of the class APs (..., C) over the classes with ground
    truth (not NaN); NaN where no class has any."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # no class with ground truth: NaN
        return np.nanmean(class_ap, axis=-1)
