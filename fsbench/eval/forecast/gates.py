"""Forecast metrics over a grid of score gates, from one pass over the predictions.

A grid of gates g_0 < g_1 < ... < g_{G-1} (:func:`gate_grid`). A prediction of score s passes
gate g when s >= g (s > g for a strict gate), so it passes exactly the gates j < n (its gate
count, :func:`gates_passed`): the predictions that pass gate j shrink as j grows, and a gate
removes the lowest scores first. Every per-gate quantity is then a sum over items (a flag of a
prediction, the error of a matched pair) that each hold on a range of gates lo <= j < hi
(:func:`interval_sums`): for greedy matching every item of prediction p holds on 0 <= j < n_p
(:func:`prefix_sums`; the matching is prefix-stable, :mod:`fsbench.eval.forecast.evaluate`), for
Hungarian matching on the gates where the assignment pairs it
(:func:`fsbench.eval.forecast.matching.hungarian_by_gate`).

Shapes: P predictions, G gates, Q items, K keys (e.g. detection classes), W weights per item.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from fsbench.typing import FloatArray, IntArray

GRID_STEPS: Final[int] = 100
"""The grid is 0, 1 / GRID_STEPS, ..., 1 (plus the profile's own gate)."""


def gate_grid(profile_gate: float) -> FloatArray:
    """The gates (G,) ascending: 0.00, 0.01, ..., 1.00 (each i / 100, the double nearest the
    decimal) and the profile's own gate, once."""
    return np.unique(np.append(np.arange(GRID_STEPS + 1) / GRID_STEPS, float(profile_gate)))


def gates_passed(score: FloatArray, gates: FloatArray, inclusive: bool) -> IntArray:
    """Gate count n (P,) of each score (P,) on the ascending grid (G,): the number of gates it
    passes, so that it passes gate j exactly when j < n:

        n = #{j : g_j <= s}  (inclusive gate, s >= g),   n = #{j : g_j < s}  (strict, s > g)
    """
    return np.searchsorted(gates, score, side="right" if inclusive else "left").astype(np.int64, copy=False)


def prefix_sums(n: IntArray, key: IntArray, weight: FloatArray, n_gates: int, n_keys: int) -> FloatArray:
    """Per gate and key the sum of the weights of the items present there, item i at the gates
    j < n_i (a prediction and its gate count): (G, K, W) (or (G, K) for weights (Q,))

        S[j, k, w] = sum_i [j < n_i] [key_i = k] weight[i, w]

    one bincount per weight, then sums from the highest gate down (additions only)."""
    w = np.asarray(weight, dtype=np.float64)
    flat = w.ndim == 1
    w = w[:, None] if flat else w
    cell = np.asarray(n, dtype=np.int64) * n_keys + np.asarray(key, dtype=np.int64)
    at = np.stack([np.bincount(cell, weights=w[:, c], minlength=(n_gates + 1) * n_keys)
                   for c in range(w.shape[1])], axis=-1).reshape(n_gates + 1, n_keys, w.shape[1])
    out = np.cumsum(at[::-1], axis=0)[::-1][1:]  # S[j] = sum over counts n > j
    return out[..., 0] if flat else out


def interval_sums(lo: IntArray, hi: IntArray, key: IntArray, weight: FloatArray, n_gates: int,
                  n_keys: int) -> FloatArray:
    """Per gate and key the sum of the weights of the items that hold there: (G, K, W)

        S[j, k, w] = sum_i [lo_i <= j < hi_i] [key_i = k] weight[i, w]

    of Q items with ranges ``lo``, ``hi`` (Q,) in 0..G, keys (Q,) in 0..K-1 and weights (Q, W)
    (or (Q,): then (G, K)). Items are first summed per range and key (bincounts over the
    (G + 1)^2 ranges), then the ranges that hold at each gate: additions only, so integer
    weights give exact counts.
    """
    w = np.asarray(weight, dtype=np.float64)
    flat = w.ndim == 1
    w = w[:, None] if flat else w
    n_spans = (n_gates + 1) * (n_gates + 1)
    span = np.asarray(lo, dtype=np.int64) * (n_gates + 1) + np.asarray(hi, dtype=np.int64)
    spans = np.flatnonzero(np.bincount(span, minlength=n_spans))  # the ranges some item has
    cell = span * n_keys + np.asarray(key, dtype=np.int64)
    per_span = np.stack([np.bincount(cell, weights=w[:, c], minlength=n_spans * n_keys).reshape(n_spans, n_keys)[spans]
                         for c in range(w.shape[1])], axis=-1).reshape(len(spans), n_keys * w.shape[1])
    s_lo, s_hi = np.divmod(spans, n_gates + 1)
    j = np.arange(n_gates)[:, None]
    holds = ((s_lo[None, :] <= j) & (j < s_hi[None, :])).astype(np.float64)  # (G, spans)
    out = (holds @ per_span).reshape(n_gates, n_keys, w.shape[1])
    return out[..., 0] if flat else out


def best_gate(gates: FloatArray, values: FloatArray, profile_gate: float) -> tuple[float, float] | None:
    """(gate, value) of the largest value (G,) over the gates (G,), NaN left out; among equal
    values the gate nearest ``profile_gate`` (distances to 1e-9), then the lower. None when every
    value is NaN."""
    ok = ~np.isnan(values)
    if not ok.any():
        return None
    top = np.flatnonzero(ok & (values == np.max(values[ok])))
    near = np.round(np.abs(gates[top] - profile_gate), 9)  # 0.3 and 0.1 are equally near 0.2
    i = top[np.lexsort((gates[top], near))[0]]
    return float(gates[i]), float(values[i])
