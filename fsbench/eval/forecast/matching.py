"""Pairing predictions with ground truth at t0 for the forecast metrics.

Two rules from the published protocols (``fsbench.eval.profiles.Matching``):

- greedy (nuScenes devkit, UniAD, SparseDrive): within a pool (sample x class key), predictions
  in score order (ties: later in the submission first), each taking the nearest ground truth not
  yet taken when it lies within the threshold; optionally conditional on the pair (UniAD's EPA:
  a pair whose forecast misses is rejected and its ground truth stays free);
- Hungarian (ViP3D): per sample and pool, the assignment of minimum total xy distance
  (scipy's ``linear_sum_assignment``), then pairs beyond the threshold dropped.

Shapes: P predictions, G ground-truth boxes. Every function returns ``(P,)`` int64: the index
of the ground truth each prediction is paired with, -1 for none.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Final

import numpy as np

from fsbench.eval.detection import algo as det
from fsbench.typing import BoolArray, FloatArray, IntArray

FAR_COST: Final[float] = 10000.0
"""The cost ViP3D's ``prediction_eval.py`` gives pairs beyond its matching threshold."""


def _limit(threshold: float, inclusive: bool) -> float:
    """The strict bound equivalent to ``d < threshold`` (or ``d <= threshold``)."""
    return float(np.nextafter(threshold, np.inf)) if inclusive else float(threshold)


def greedy(score: FloatArray, pred_pool: IntArray, pred_xy: FloatArray, gt_pool: IntArray, gt_xy: FloatArray,
           threshold_m: float, inclusive: bool = False,
           accept: Callable[[IntArray, IntArray], BoolArray] | None = None) -> IntArray:
    """Greedy matching by score (the devkit's order and tie rules, :func:`det.greedy_match`).

    ``pred_pool`` (P,) / ``gt_pool`` (G,) are integer keys (e.g. sample * n_classes + class);
    ``accept(pred_index, gt_index) -> (C,) bool`` makes a pair conditional: a prediction whose
    nearest free ground truth fails it stays unmatched, and that ground truth stays free.
    """
    n = len(score)
    if n == 0 or len(gt_pool) == 0:
        return np.full(n, -1, dtype=np.int64)
    order = det.score_order(score, np.arange(n))
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    limit = _limit(threshold_m, inclusive)
    cands = det.candidate_pairs_in_strips(pred_pool, pred_xy, gt_pool, gt_xy, limit)
    ok = None if accept is None else np.asarray(accept(cands.pred, cands.gt), dtype=bool)
    return det.greedy_match(rank, pred_pool, cands, np.array([limit]), len(gt_pool), accept=ok)[0]


def hungarian(pred_pool: IntArray, pred_xy: FloatArray, gt_pool: IntArray, gt_xy: FloatArray, threshold_m: float,
              inclusive: bool = True) -> IntArray:
    """ViP3D's pairing: per pool, xy centre distances with every cost beyond the threshold
    replaced by :data:`FAR_COST`, the minimum-cost assignment of that matrix, then the pairs
    within the threshold kept (``<=`` with ``inclusive``, as ViP3D keeps cost <= 2 m).

    The loop runs over pools (samples), not boxes; each pool's cost matrix is built at once.
    """
    from scipy.optimize import (
        linear_sum_assignment,  # imported here: only ViP3D-style profiles need it
    )

    n = len(pred_pool)
    match = np.full(n, -1, dtype=np.int64)
    if n == 0 or len(gt_pool) == 0:
        return match
    p_order = np.argsort(pred_pool, kind="stable")
    g_order = np.argsort(gt_pool, kind="stable")
    pools = np.intersect1d(pred_pool, gt_pool)
    p_lo = np.searchsorted(pred_pool[p_order], pools, "left")
    p_hi = np.searchsorted(pred_pool[p_order], pools, "right")
    g_lo = np.searchsorted(gt_pool[g_order], pools, "left")
    g_hi = np.searchsorted(gt_pool[g_order], pools, "right")
    for a, b, c, d in zip(p_lo.tolist(), p_hi.tolist(), g_lo.tolist(), g_hi.tolist()):
        pi, gi = p_order[a:b], g_order[c:d]
        cost = det.center_distance(pred_xy[pi][:, None, :], gt_xy[gi][None, :, :])
        far = cost > threshold_m if inclusive else cost >= threshold_m
        cost[far] = FAR_COST
        rows, cols = linear_sum_assignment(cost)
        keep = ~far[rows, cols]
        match[pi[rows[keep]]] = gi[cols[keep]]
    return match
