"""Paired bootstrap over scenes: weighted re-aggregation of already matched results.

Matching never crosses a sample, so drawing scenes with replacement does not change any match:
a scene drawn k times weighs k in every sum. Each statistic is therefore recomputed from the
per-scene sums (plain means, EPA) or from the matched predictions with per-prediction weights
(AP, the nuScenes TP errors and NDS, the TP-curve forecast metrics). This module weighs (the
sums, the precision / confidence / TP-error curves of :func:`weighted_curves`); the metrics of
those are the evaluation's own functions, called on the batch of resamples
(:mod:`fsbench.eval.detection.algo`: AP, TP error, NDS; :mod:`fsbench.eval.forecast.algo`: EPA,
forecasting AP). The same draws are used for every run, which makes the intervals of the
differences paired.

Shapes: B resamples, S scenes, P predictions of one class in score order.
"""

from __future__ import annotations

from typing import Final

import numpy as np
from scipy import sparse

from fsbench.eval.detection.config import N_RECALL_POINTS
from fsbench.typing import BoolArray, FloatArray, IntArray

DEFAULT_RESAMPLES: Final[int] = 1000
DEFAULT_SEED: Final[int] = 0


def scene_weights(n_scenes: int, n_resamples: int, seed: int) -> FloatArray:
    """(B, S) multiplicities of each scene in each resample (multinomial draws, seeded)."""
    rng = np.random.default_rng(seed)
    return rng.multinomial(n_scenes, np.full(n_scenes, 1.0 / n_scenes), size=n_resamples).astype(np.float64)


def ratio(weights: FloatArray, sums: FloatArray, counts: FloatArray) -> FloatArray:
    """(B,) weighted mean sum/count per resample; NaN where the weighted count is 0."""
    num, den = weights @ sums, weights @ counts
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def interp_rows(x: FloatArray, xp: FloatArray, fp: FloatArray, right: float | None = None) -> FloatArray:
    """``np.interp(x, xp[b], fp[b], right=right)`` for every row b at once: (B, len(x)).

    ``x`` (Q,) increasing (the recall grid); ``xp`` (B, P) nondecreasing rows; ``fp`` (B, P) or
    (P,) shared. Exact, without a loop over rows: the number of row entries <= x[k] is a
    cumulative histogram of each entry's position in the grid; then np.interp's rule (the last
    xp <= x, linear to the next point; below the first point fp[0]; beyond the last ``right``,
    at it fp[-1])."""
    b, p = xp.shape
    q = len(x)
    h = np.searchsorted(x, xp, side="left")  # grid points below each entry: entry <= x[k] iff h <= k
    counts = np.bincount((np.arange(b)[:, None] * (q + 1) + h).reshape(-1), minlength=b * (q + 1))
    j = np.cumsum(counts.reshape(b, q + 1), axis=1)[:, :q] - 1  # (B, Q) last entry <= x[k], -1 if none
    fpb = fp if fp.ndim == 2 else np.broadcast_to(fp, (b, p))
    rows = np.arange(b)[:, None]
    jj = np.clip(j, 0, p - 1)
    j1 = np.minimum(jj + 1, p - 1)
    x0, x1 = xp[rows, jj], xp[rows, j1]
    y0, y1 = fpb[rows, jj], fpb[rows, j1]
    dx = x1 - x0
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(dx > 0, (x[None, :] - x0) / dx, 0.0)
    val = y0 + t * (y1 - y0)
    at_end = jj == p - 1
    beyond = at_end & (x[None, :] > x0)
    val = np.where(at_end, y0, val)
    if right is not None:
        val = np.where(beyond, right, val)
    return np.where(j < 0, fpb[:, :1], val)


def interp_shared(x: FloatArray, xp: FloatArray, fp: FloatArray) -> FloatArray:
    """``np.interp(x[b], xp, fp[b])`` for every row b at once: queries ``x`` (B, Q), a shared
    increasing ``xp`` (P,), values ``fp`` (B, P); (B, Q)."""
    b, p = fp.shape
    j = np.searchsorted(xp, x, side="right") - 1
    jj = np.clip(j, 0, p - 1)
    rows = np.arange(b)[:, None]
    j1 = np.minimum(jj + 1, p - 1)
    dx = xp[j1] - xp[jj]
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(dx > 0, (x - xp[jj]) / dx, 0.0)
    val = fp[rows, jj] + t * (fp[rows, j1] - fp[rows, jj])
    val = np.where(jj == p - 1, fp[rows, p - 1], val)
    return np.where(j < 0, fp[rows, 0], val)


CHUNK_VALUES: Final[int] = 1 << 23
"""Resample x prediction weights held at once (bounds the memory of the weighted curves)."""


def weighted_curves(is_tp: BoolArray, score: FloatArray, w_scene: FloatArray, scene: IntArray, npos: FloatArray,
                    values: dict[str, FloatArray] | None = None) -> tuple[FloatArray, FloatArray, dict[str, FloatArray]]:
    """The devkit's accumulate with weights: precision (B, 101), confidence (B, 101) and each TP
    value's cumulative-mean curve (B, 101), for predictions ``is_tp``/``score`` (P,) in score
    order in scenes ``scene`` (P,), with scene weights ``w_scene`` (B, S) and ground-truth counts
    ``npos`` (B,). ``values`` map names to (n_tp,) values at the TPs (NaN skipped). Without
    any TP, the devkit's curves of no prediction (precision and confidence 0, values 1); a
    resample that draws no TP has precision 0 and a confidence 0 from recall 0.01 on, which
    give the same AP (0) and TP errors (1).

    Only the points the interpolation can read are kept: every TP, the prediction just before a
    TP, and the last one (between them recall is flat). The weight of each run of false
    positives is a sparse scene-count matrix times the weights, so the work per resample is
    the number of kept points, not of predictions. Resamples go in chunks of at most
    :data:`CHUNK_VALUES` values.
    """
    n = len(is_tp)
    n_b = w_scene.shape[0]
    if not is_tp.any():
        zeros = np.zeros((n_b, N_RECALL_POINTS))
        return zeros, zeros.copy(), {k: np.ones((n_b, N_RECALL_POINTS)) for k in (values or {})}
    keep = is_tp.copy()
    keep[:-1] |= is_tp[1:]
    keep[-1] = True
    kept = np.flatnonzero(keep)
    seg = np.searchsorted(kept, np.arange(n), side="left")  # the kept point that closes each run
    counts = sparse.csr_matrix((np.ones(n), (seg, scene)), shape=(len(kept), w_scene.shape[1]))
    tp_kept = is_tp[kept]
    scene_kept = scene[kept]
    step = max(1, CHUNK_VALUES // len(kept))
    parts = []
    for lo in range(0, n_b, step):
        w = w_scene[lo:lo + step]
        seg_w = np.asarray((counts @ w.T).T)  # (b, K) weight of each run
        seg_tp = w[:, scene_kept] * tp_kept  # (b, K) a TP closes its own run
        parts.append(_curves(seg_w, seg_tp, score[kept], tp_kept, npos[lo:lo + step], values))
    prec = np.concatenate([p[0] for p in parts])
    conf = np.concatenate([p[1] for p in parts])
    curves = {k: np.concatenate([p[2][k] for p in parts]) for k in (values or {})}
    return prec, conf, curves


def _curves(seg_w: FloatArray, seg_tp: FloatArray, score: FloatArray, is_tp: BoolArray, npos: FloatArray,
            values: dict[str, FloatArray] | None) -> tuple[FloatArray, FloatArray, dict[str, FloatArray]]:
    rec_pts = np.linspace(0, 1, N_RECALL_POINTS)
    cum_w = np.cumsum(seg_w, axis=1)
    tp = np.cumsum(seg_tp, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        prec = np.where(cum_w > 0, tp / cum_w, 0.0)
        rec = tp / np.maximum(npos, 1e-300)[:, None]
    prec_i = interp_rows(rec_pts, rec, prec, right=0)
    conf_i = interp_rows(rec_pts, rec, score, right=0)
    curves: dict[str, FloatArray] = {}
    if values:
        wt = seg_tp[:, is_tp]  # the weight of each TP
        tp_conf = score[is_tp][::-1]
        for name, v in values.items():
            ok = ~np.isnan(v)
            num = np.cumsum(wt * np.where(ok, v, 0.0), axis=1)
            den = np.cumsum(wt * ok, axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                cm = np.where(den > 0, num / den, 0.0)
            if not ok.any():
                cm = np.ones_like(cm)
            curves[name] = interp_shared(conf_i[:, ::-1], tp_conf, cm[:, ::-1])[:, ::-1]
    return prec_i, conf_i, curves


def percentile_interval(samples: FloatArray, level: float = 0.95) -> tuple[float, float]:
    """The percentile interval of the non-NaN resampled values (NaN, NaN without any)."""
    ok = samples[~np.isnan(samples)]
    if len(ok) == 0:
        return float("nan"), float("nan")
    lo, hi = np.quantile(ok, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)
