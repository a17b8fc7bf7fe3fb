"""Paired bootstrap over scenes: weighted re-aggregation of already matched results.

Matching never crosses a sample, so drawing scenes with replacement does not change any match:
a scene drawn k times weighs k in every sum. Each statistic is therefore recomputed from the
per-scene sums (plain means, EPA) or from the matched predictions with per-prediction weights
(AP, the nuScenes TP errors and NDS, the TP-curve forecast metrics). The same draws are used for
every run, which makes the intervals of the differences paired.

Shapes: B resamples, S scenes, P predictions of one class in score order.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from fsbench.typing import BoolArray, FloatArray, IntArray

DEFAULT_RESAMPLES: Final[int] = 1000
DEFAULT_SEED: Final[int] = 0
N_RECALL: Final[int] = 101


def scene_weights(n_scenes: int, n_resamples: int, seed: int) -> FloatArray:
    """(B, S) multiplicities of each scene in each resample (multinomial draws, seeded)."""
    rng = np.random.default_rng(seed)
    return rng.multinomial(n_scenes, np.full(n_scenes, 1.0 / n_scenes), size=n_resamples).astype(np.float64)


def ratio(weights: FloatArray, sums: FloatArray, counts: FloatArray) -> FloatArray:
    """(B,) weighted mean sum/count per resample; NaN where the weighted count is 0."""
    num, den = weights @ sums, weights @ counts
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def _interp_rows(x: FloatArray, xp: FloatArray, fp: FloatArray, right: float | None = None) -> FloatArray:
    out = np.empty((xp.shape[0], len(x)))
    for b in range(xp.shape[0]):
        out[b] = np.interp(x, xp[b], fp[b] if fp.ndim == 2 else fp, right=right)
    return out


CHUNK_VALUES: Final[int] = 1 << 23
"""Resample x prediction weights held at once (bounds the memory of the weighted curves)."""


def weighted_curves(is_tp: BoolArray, score: FloatArray, w_scene: FloatArray, scene: IntArray, npos: FloatArray,
                    values: dict[str, FloatArray] | None = None) -> tuple[FloatArray, FloatArray, dict[str, FloatArray]]:
    """The devkit's accumulate with weights: precision (B, 101), confidence (B, 101) and each TP
    value's cumulative-mean curve (B, 101), for predictions ``is_tp``/``score`` (P,) in score
    order in scenes ``scene`` (P,), with scene weights ``w_scene`` (B, S) and ground-truth counts
    ``npos`` (B,). ``values`` map names to (n_tp,) values at the TPs (NaN skipped). Resamples
    are processed in chunks of at most :data:`CHUNK_VALUES` weights."""
    n_b = w_scene.shape[0]
    step = max(1, CHUNK_VALUES // max(len(is_tp), 1))
    parts = [_weighted_curves(is_tp, score, w_scene[lo:hi][:, scene], npos[lo:hi], values) for lo, hi in chunks(n_b, step)]
    prec = np.concatenate([p[0] for p in parts]) if parts else np.zeros((0, N_RECALL))
    conf = np.concatenate([p[1] for p in parts]) if parts else np.zeros((0, N_RECALL))
    curves = {k: np.concatenate([p[2][k] for p in parts]) for k in (values or {})} if parts else {}
    return prec, conf, curves


def _weighted_curves(is_tp: BoolArray, score: FloatArray, w: FloatArray, npos: FloatArray,
                     values: dict[str, FloatArray] | None) -> tuple[FloatArray, FloatArray, dict[str, FloatArray]]:
    b = w.shape[0]
    rec_pts = np.linspace(0, 1, N_RECALL)
    tp = np.cumsum(w * is_tp, axis=1)
    fp = np.cumsum(w * ~is_tp, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        prec = np.where(tp + fp > 0, tp / (tp + fp), 0.0)
        rec = tp / np.maximum(npos, 1e-300)[:, None]
    prec_i = _interp_rows(rec_pts, rec, prec, right=0)
    conf_i = _interp_rows(rec_pts, rec, score, right=0)
    curves: dict[str, FloatArray] = {}
    if values:
        wt = w[:, is_tp]
        tp_conf = score[is_tp]
        for name, v in values.items():
            ok = ~np.isnan(v)
            num = np.cumsum(wt * np.where(ok, v, 0.0), axis=1)
            den = np.cumsum(wt * ok, axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                cm = np.where(den > 0, num / den, 0.0)
            if not ok.any():
                cm = np.ones_like(cm)
            out = np.empty((b, N_RECALL))
            for r in range(b):
                out[r] = np.interp(conf_i[r][::-1], tp_conf[::-1], cm[r][::-1])[::-1]
            curves[name] = out
    return prec_i, conf_i, curves


def weighted_ap(prec_i: FloatArray, min_recall: float, min_precision: float) -> FloatArray:
    """(B,) the devkit's calc_ap on each resample's interpolated precision."""
    p = prec_i[:, round(100 * min_recall) + 1:] - min_precision
    return np.clip(p, 0, None).mean(axis=1) / (1.0 - min_precision)


def weighted_tp(conf_i: FloatArray, curve: FloatArray, min_recall: float) -> FloatArray:
    """(B,) the devkit's calc_tp: mean of the curve from min_recall to the last recall point
    with a nonzero confidence, 1.0 when that point comes before min_recall."""
    first = round(100 * min_recall) + 1
    nz = conf_i > 0
    last = np.where(nz.any(axis=1), N_RECALL - 1 - np.argmax(nz[:, ::-1], axis=1), 0)
    idx = np.arange(N_RECALL)
    sel = (idx[None, :] >= first) & (idx[None, :] <= last[:, None])
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (curve * sel).sum(axis=1) / sel.sum(axis=1)
    return np.where(last < first, 1.0, mean)


def percentile_interval(samples: FloatArray, level: float = 0.95) -> tuple[float, float]:
    """The percentile interval of the non-NaN resampled values (NaN, NaN without any)."""
    ok = samples[~np.isnan(samples)]
    if len(ok) == 0:
        return float("nan"), float("nan")
    lo, hi = np.quantile(ok, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)


def chunks(n: int, size: int) -> list[tuple[int, int]]:
    return [(lo, min(lo + size, n)) for lo in range(0, n, size)]
