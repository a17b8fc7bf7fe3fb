"""Pairing predictions with ground truth at t0 for the forecast metrics.

Two rules from the published protocols (``fsbench.eval.profiles.Matching``):

- greedy (nuScenes devkit, UniAD, SparseDrive): within a pool (sample x class key), predictions
  in score order (ties: later in the submission first), each taking the nearest ground truth not
  yet taken when it lies within the threshold; optionally conditional on the pair (UniAD's EPA:
  a pair whose forecast misses is rejected and its ground truth stays free);
- Hungarian (ViP3D): per sample and pool, the assignment of minimum total xy distance
  (scipy's ``linear_sum_assignment``), then pairs beyond the threshold dropped;
- at the centre (the prediction challenge's given agents, :func:`at_centre`): each prediction
  is the forecast of the nearest ground truth of its pool, no assignment (several predictions
  may share one).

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
           accept: Callable[[IntArray, IntArray], BoolArray] | None = None, order: IntArray | None = None) -> IntArray:
    """Greedy matching by score (the devkit's order and tie rules, :func:`det.greedy_match`).

    ``pred_pool`` (P,) / ``gt_pool`` (G,) are integer keys (e.g. sample * n_classes + class);
    ``accept(pred_index, gt_index) -> (C,) bool`` makes a pair conditional: a prediction whose
    nearest free ground truth fails it stays unmatched, and that ground truth stays free.
    ``order``: ``det.score_order(score, np.arange(P))`` when already known.
    """
    n = len(score)
    if n == 0 or len(gt_pool) == 0:
        return np.full(n, -1, dtype=np.int64)
    if order is None:
        order = det.score_order(score, np.arange(n))
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    limit = _limit(threshold_m, inclusive)
    cands = det.candidate_pairs_in_strips(pred_pool, pred_xy, gt_pool, gt_xy, limit)
    ok = None if accept is None else np.asarray(accept(cands.pred, cands.gt), dtype=bool)
    return det.greedy_match(rank, pred_pool, cands, np.array([limit]), len(gt_pool), accept=ok)[0]


def at_centre(pred_pool: IntArray, pred_xy: FloatArray, gt_pool: IntArray, gt_xy: FloatArray,
              threshold_m: float) -> IntArray:
    """The ground truth (P,) at each prediction's centre: argmin_g |pred_xy[p] - gt_xy[g]| over
    the ground truth of the same pool within ``threshold_m`` (<=), ties to the lower index, -1
    for none. Not an assignment: predictions of one agent all take it."""
    out = np.full(len(pred_pool), -1, dtype=np.int64)
    c = near_pairs(pred_pool, pred_xy, gt_pool, gt_xy, threshold_m, inclusive=True)
    if len(c.pred):
        order = np.lexsort((c.gt, c.dist, c.pred))  # per prediction: nearest first, then the lower index
        first = order[np.r_[True, c.pred[order][1:] != c.pred[order][:-1]]]
        out[c.pred[first]] = c.gt[first]
    return out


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


def near_pairs(pred_pool: IntArray, pred_xy: FloatArray, gt_pool: IntArray, gt_xy: FloatArray, threshold_m: float,
               inclusive: bool = True) -> det.Candidates:
    """The pairs of equal pool within the threshold (<=, < when not ``inclusive``): the entries
    of ViP3D's cost matrix that are not :data:`FAR_COST` (:func:`hungarian`)."""
    return det.candidate_pairs_in_strips(pred_pool, pred_xy, gt_pool, gt_xy, _limit(threshold_m, inclusive))


def hungarian_by_gate(pred_pool: IntArray, pred_xy: FloatArray, gt_pool: IntArray, gt_xy: FloatArray,
                      n_present: IntArray, threshold_m: float, inclusive: bool = True,
                      near: det.Candidates | None = None, components: tuple[IntArray, IntArray] | None = None
                      ) -> tuple[IntArray, IntArray, IntArray, IntArray]:
    """:func:`hungarian` at every gate of a grid at once: prediction p takes part at the gates
    j < ``n_present[p]`` (its gate count, :func:`fsbench.eval.forecast.gates.gates_passed`).
    Returns the pairs (Q,) ``pred``, ``gt`` with the gates ``lo`` <= j < ``hi`` on which the
    pairing of the predictions present at j holds them (a pair may hold on several ranges).
    ``near``: :func:`near_pairs` of these boxes when already known, or of coarser pools (pairs
    across this call's pools are dropped); ``components``: :func:`near_components` of ``near``
    when known (and every pair of ``near`` is kept).

    Hungarian matching is not prefix-stable (dropping a prediction can re-pair the others), so
    each gate is solved exactly, by components rather than by pools: every cost beyond the
    threshold is :data:`FAR_COST`, and while a pool's near pairs total less than that
    (min(predictions, ground truth with a near pair) x threshold < FAR_COST) the minimum-cost
    assignment first has the most near pairs (distance within the threshold) and then their
    smallest total distance. That matching splits over the connected components of the graph
    of near pairs (a box without a near pair is never paired), and in a component the
    predictions present at gate j are those with n_present > j, one set per distinct gate count:

    - a component with one ground truth pairs it with its nearest present prediction (a running
      minimum over its predictions by decreasing gate count, vectorised);
    - one with one prediction pairs it with its nearest ground truth while it is present;
    - any other is assigned as :func:`hungarian` does (scipy's assignment of its cost matrix,
      far pairs dropped) for its present predictions, again only when a paired prediction drops
      out (the others' assignment stays optimal without an unpaired one).

    Equal to :func:`hungarian` of the predictions present at each gate, unless two assignments
    tie in total distance (exactly, or to the rounding of costs near FAR_COST), where either
    solver may break the tie its own way. A pool too large for the argument is solved gate by
    gate with :func:`hungarian`.
    """
    empty = np.zeros(0, dtype=np.int64)
    n, m = len(pred_pool), len(gt_pool)
    live = n_present > 0
    if not live.any() or m == 0:
        return empty, empty, empty, empty
    if near is None:
        near = near_pairs(pred_pool, pred_xy, gt_pool, gt_xy, threshold_m, inclusive)
    keep = live[near.pred] & (pred_pool[near.pred] == gt_pool[near.gt])
    ep, eg, ed = near.pred[keep], near.gt[keep], near.dist[keep]
    if len(ep) == 0:
        return empty, empty, empty, empty
    if not splits_by_component(pred_pool, gt_pool, ep, eg, threshold_m):
        return _hungarian_gate_by_gate(pred_pool, pred_xy, gt_pool, gt_xy, n_present, threshold_m, inclusive)
    preds, gts = np.unique(ep), np.unique(eg)
    label_p, label_g = components if components is not None else near_components(n, m, ep, eg)
    comps, comp = np.unique(label_p[ep], return_inverse=True)  # component (E,) of each near pair
    comp = comp.reshape(-1)
    n_comp = len(comps)
    comp_of_pred = np.searchsorted(comps, label_p[preds])
    comp_of_gt = np.searchsorted(comps, label_g[gts])
    preds_in = np.bincount(comp_of_pred, minlength=n_comp)
    gts_in = np.bincount(comp_of_gt, minlength=n_comp)
    out = [_one_gt_components(np.flatnonzero(gts_in[comp] == 1), ep, eg, ed, comp, n_present, n_comp),
           _one_pred_components(np.flatnonzero((preds_in[comp] == 1) & (gts_in[comp] > 1)), ep, eg, ed, n_present)]
    general = (preds_in >= 2) & (gts_in >= 2)
    if general.any():
        gp, gg = general[comp_of_pred], general[comp_of_gt]
        out.append(_general_components(np.flatnonzero(general[comp]), ep, eg, ed, comp, preds[gp], comp_of_pred[gp],
                                       gts[gg], comp_of_gt[gg], n_present, n, m))
    p, g, lo, hi = (np.concatenate(parts) for parts in zip(*out))
    return p, g, lo, hi


def splits_by_component(pred_pool: IntArray, gt_pool: IntArray, ep: IntArray, eg: IntArray,
                        threshold_m: float) -> bool:
    """Whether every pool's near pairs (``ep``, ``eg``) total less than :data:`FAR_COST`: at most
    min(predictions, ground truth with a near pair) x threshold, so that the assignment splits
    by components (:func:`hungarian_by_gate`)."""
    if len(ep) == 0:
        return True
    has_p, has_g = np.zeros(len(pred_pool), dtype=bool), np.zeros(len(gt_pool), dtype=bool)
    has_p[ep], has_g[eg] = True, True
    pp, gp = pred_pool[has_p], gt_pool[has_g]
    lo, hi = min(int(pp.min()), int(gp.min())), max(int(pp.max()), int(gp.max()))
    if hi - lo < (1 << 24):  # pool counts by bincount
        worst = int(np.max(np.minimum(np.bincount(pp - lo, minlength=hi - lo + 1),
                                      np.bincount(gp - lo, minlength=hi - lo + 1))))
    else:
        pools_p, count_p = np.unique(pp, return_counts=True)
        pools_g, count_g = np.unique(gp, return_counts=True)
        _, ip, ig = np.intersect1d(pools_p, pools_g, assume_unique=True, return_indices=True)
        worst = int(np.max(np.minimum(count_p[ip], count_g[ig]), initial=0))
    return worst * threshold_m < FAR_COST


def near_components(n_pred: int, n_gt: int, pred: IntArray, gt: IntArray) -> tuple[IntArray, IntArray]:
    """Connected components (labels (n_pred,), (n_gt,)) of the bipartite graph of the pairs
    ``pred``, ``gt`` (E,); a box without a pair is a component of its own."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(pred), dtype=np.int8), (pred, n_pred + gt)), shape=(n_pred + n_gt,) * 2)
    _, label = connected_components(graph, directed=False)
    return label[:n_pred].astype(np.int64), label[n_pred:].astype(np.int64)


def refine_by_gate(coarse: tuple[IntArray, IntArray, IntArray, IntArray], near: det.Candidates, label: IntArray,
                   split: bool, pred_pool: IntArray, pred_xy: FloatArray, gt_pool: IntArray, gt_xy: FloatArray,
                   n_present: IntArray, threshold_m: float, inclusive: bool, pred_in: BoolArray, gt_in: BoolArray
                   ) -> tuple[IntArray, IntArray, IntArray, IntArray]:
    """:func:`hungarian_by_gate` of the predictions ``pred_in`` and ground truth ``gt_in`` under
    finer pools (``pred_pool``, ``gt_pool``, each within one coarse pool), from the result
    ``coarse`` of every box under the coarse pools: their near pairs ``near`` (present
    predictions only), the component ``label`` of each prediction (:func:`near_components`) and
    whether they split by component (``split``, :func:`splits_by_component`). Pairs as indices
    of all the boxes.

    A coarse component all of whose near pairs stay (both ends kept, equal fine pools) is a
    component of the fine graph with the same near pairs, so it has the same pairs at every gate
    (the per-component rules of :func:`hungarian_by_gate` see the same boxes in the same order);
    only the other components are solved again.
    """
    kept = pred_in[near.pred] & gt_in[near.gt] & (pred_pool[near.pred] == gt_pool[near.gt])
    if not split:  # ``coarse`` was solved gate by gate: solve the fine pools on their own
        pi, gi = np.flatnonzero(pred_in), np.flatnonzero(gt_in)
        p, g, lo, hi = hungarian_by_gate(pred_pool[pi], pred_xy[pi], gt_pool[gi], gt_xy[gi], n_present[pi],
                                         threshold_m, inclusive)
        return pi[p], gi[g], lo, hi
    changed = np.zeros(len(pred_pool) + len(gt_pool), dtype=bool)
    changed[label[near.pred[~kept]]] = True
    same = ~changed[label[coarse[0]]]
    redo = kept & changed[label[near.pred]]
    p, g, lo, hi = hungarian_by_gate(pred_pool, pred_xy, gt_pool, gt_xy, n_present, threshold_m, inclusive,
                                     near=det.Candidates(near.pred[redo], near.gt[redo], near.dist[redo]))
    return (np.concatenate([coarse[0][same], p]), np.concatenate([coarse[1][same], g]),
            np.concatenate([coarse[2][same], lo]), np.concatenate([coarse[3][same], hi]))


def _one_gt_components(sel: IntArray, ep: IntArray, eg: IntArray, ed: FloatArray, comp: IntArray, n_present: IntArray,
                       n_comp: int) -> tuple[IntArray, IntArray, IntArray, IntArray]:
    """Components of one ground truth (their near pairs ``sel``): at each distinct gate count the
    nearest prediction among those present (gate count >= it), by a running minimum of the
    distance rank within the component (keys offset per component, so one accumulate serves all;
    equal distances: the earlier pair)."""
    if len(sel) == 0:
        return (np.zeros(0, dtype=np.int64),) * 4
    e = len(sel)
    by_rank = sel[np.argsort(ed[sel], kind="stable")]
    rank = np.empty(len(ep), dtype=np.int64)
    rank[by_rank] = np.arange(e)
    c, npres = comp[sel], n_present[ep[sel]]
    order = np.lexsort((rank[sel], -npres, c))
    c, npres = c[order], npres[order]
    offset = (n_comp - c) * e  # earlier components get larger keys: the running minimum restarts
    best = by_rank[np.minimum.accumulate(rank[sel][order] + offset) - offset]
    last = np.ones(e, dtype=bool)
    last[:-1] = (c[1:] != c[:-1]) | (npres[1:] != npres[:-1])
    same_next = np.zeros(e, dtype=bool)
    same_next[:-1] = c[1:] == c[:-1]
    lo = np.where(same_next, np.append(npres[1:], 0), 0)
    i = np.flatnonzero(last)
    return ep[best[i]], eg[best[i]], lo[i], npres[i]


def _one_pred_components(sel: IntArray, ep: IntArray, eg: IntArray, ed: FloatArray, n_present: IntArray
                         ) -> tuple[IntArray, IntArray, IntArray, IntArray]:
    """Components of one prediction and several ground truths (near pairs ``sel``): the nearest
    ground truth (equal distances: the lower index) while the prediction is present."""
    order = sel[np.lexsort((eg[sel], ed[sel], ep[sel]))]
    first = np.ones(len(order), dtype=bool)
    first[1:] = ep[order[1:]] != ep[order[:-1]]
    e = order[first]
    return ep[e], eg[e], np.zeros(len(e), dtype=np.int64), n_present[ep[e]]


def _general_components(sel: IntArray, ep: IntArray, eg: IntArray, ed: FloatArray, comp: IntArray, preds: IntArray,
                        p_comp: IntArray, gts: IntArray, g_comp: IntArray, n_present: IntArray, n: int, m: int
                        ) -> tuple[IntArray, IntArray, IntArray, IntArray]:
    """Components of at least two predictions and two ground truths (near pairs ``sel``, their
    ``preds`` and ``gts`` with components ``p_comp``, ``g_comp``): the loop runs over these
    components (a few per sample) and the gates where a paired prediction drops out. Each
    cost matrix is :data:`FAR_COST` but at the near pairs, whose distances are those
    :func:`hungarian` computes."""
    po = np.lexsort((-n_present[preds], p_comp))  # rows: by decreasing gate count
    preds, p_comp = preds[po], p_comp[po]
    go = np.lexsort((gts, g_comp))
    gts, g_comp = gts[go], g_comp[go]
    eo = sel[np.argsort(comp[sel], kind="stable")]
    comps = np.unique(p_comp)
    p_lo, p_hi = np.searchsorted(p_comp, comps, "left"), np.searchsorted(p_comp, comps, "right")
    g_lo, g_hi = np.searchsorted(g_comp, comps, "left"), np.searchsorted(g_comp, comps, "right")
    e_lo, e_hi = np.searchsorted(comp[eo], comps, "left"), np.searchsorted(comp[eo], comps, "right")
    row, col = np.zeros(n, dtype=np.int64), np.zeros(m, dtype=np.int64)
    row[preds] = np.arange(len(preds)) - np.repeat(p_lo, p_hi - p_lo)
    col[gts] = np.arange(len(gts)) - np.repeat(g_lo, g_hi - g_lo)
    er, ec, dist = row[ep[eo]], col[eg[eo]], ed[eo]
    counts_all = n_present[preds].tolist()
    from scipy.optimize import linear_sum_assignment

    def assign(cost: FloatArray, far: BoolArray) -> tuple[IntArray, IntArray]:
        """The pairs :func:`hungarian` keeps: the assignment's rows and columns that are not far."""
        r, c = linear_sum_assignment(cost)
        keep = ~far[r, c]
        return r[keep], c[keep]

    out_p: list[IntArray] = []
    out_g: list[IntArray] = []
    out_lo: list[int] = []
    out_hi: list[int] = []
    for a, b, c, d, x, y in zip(p_lo.tolist(), p_hi.tolist(), g_lo.tolist(), g_hi.tolist(), e_lo.tolist(),
                                e_hi.tolist()):
        pi, gi = preds[a:b], gts[c:d]
        counts = counts_all[a:b]  # decreasing
        cost = np.full((b - a, d - c), FAR_COST)
        cost[er[x:y], ec[x:y]] = dist[x:y]
        far = cost == FAR_COST
        rows, cols = assign(cost, far)  # every prediction of the component present
        start = 0
        for gate in sorted(set(counts)):  # from gate `gate` on, the predictions of that count are out
            k = sum(1 for v in counts if v > gate)  # those still present: pi[:k]
            if len(rows) and int(rows.max()) >= k:  # a paired one drops out: the assignment so far ends here
                out_p.append(pi[rows])
                out_g.append(gi[cols])
                out_lo += [start] * len(rows)
                out_hi += [gate] * len(rows)
                start = gate
                rows, cols = assign(cost[:k], far[:k]) if k else (rows[:0], cols[:0])
    if not out_p:
        return (np.zeros(0, dtype=np.int64),) * 4
    return (np.concatenate(out_p), np.concatenate(out_g), np.array(out_lo, dtype=np.int64),
            np.array(out_hi, dtype=np.int64))


def _hungarian_gate_by_gate(pred_pool: IntArray, pred_xy: FloatArray, gt_pool: IntArray, gt_xy: FloatArray,
                            n_present: IntArray, threshold_m: float, inclusive: bool
                            ) -> tuple[IntArray, IntArray, IntArray, IntArray]:
    """:func:`hungarian_by_gate` by solving every gate with :func:`hungarian` (the slow path)."""
    out = []
    for j in range(int(n_present.max())):
        present = np.flatnonzero(n_present > j)
        match = hungarian(pred_pool[present], pred_xy[present], gt_pool, gt_xy, threshold_m, inclusive)
        paired = np.flatnonzero(match >= 0)
        out.append((present[paired], match[paired], np.full(len(paired), j), np.full(len(paired), j + 1)))
    p, g, lo, hi = (np.concatenate(parts).astype(np.int64) for parts in zip(*out))
    return p, g, lo, hi
