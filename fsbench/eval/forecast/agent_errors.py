"""The per-agent forecast errors of matched pairs under a profile's rules (minADE, minFDE, miss rate,
Brier-minFDE, per horizon and over the top k modes), from the pure functions of
:mod:`fsbench.eval.forecast.algo`."""

from __future__ import annotations

from typing import Final

import numpy as np

from fsbench.eval.detection import algo as det
from fsbench.eval.forecast import algo
from fsbench.eval.profiles import Endpoint, ForecastConfig, MissRule, NoFuture
from fsbench.typing import BoolArray, FloatArray, IntArray

PAIR_METRICS: Final[tuple[str, ...]] = ("min_ade", "min_fde", "miss_rate", "min_ade_k1", "min_fde_k1",
                                        "miss_rate_k1", "brier_min_fde")
"""Per matched agent; ``_k1``: the most probable mode only. The K of the others is the profile's
(``_kK`` columns for the profile's ``extra_modes`` come beside them)."""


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
