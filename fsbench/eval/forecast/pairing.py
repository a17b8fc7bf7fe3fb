"""Pairing the run's boxes with the evaluated ground truth at t0, pool by pool (sample x class key):
greedy or Hungarian (:mod:`fsbench.eval.forecast.matching`), at one gate or at every gate of the
EPA curve."""

from __future__ import annotations

from typing import Any

import numpy as np

from fsbench.eval.detection import algo as det
from fsbench.eval.forecast import matching as mt
from fsbench.eval.ground_truth import EvalGroundTruth
from fsbench.eval.profiles import Matching
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import Predictions
from fsbench.typing import IntArray


def _pool_keys(pk: IntArray, p_key: IntArray, p_sample: IntArray, gt: EvalGroundTruth, gk: IntArray,
               g_key: IntArray) -> tuple[IntArray, IntArray]:
    """The pools (sample x key) of the predictions ``pk`` and the ground truth ``gk``."""
    n_keys = len(DETECTION_CLASSES) + 1
    return p_sample[pk] * n_keys + p_key, gt.sample[gk] * n_keys + g_key


def match_keyed(pred: Predictions, pk: IntArray, p_key: IntArray, p_sample: IntArray, gt: EvalGroundTruth,
                gk: IntArray, g_key: IntArray, match_cfg: Any, accept: Any = None,
                order: IntArray | None = None) -> IntArray:
    """Pairs (len(pk),) rows of ``gk`` (-1: unmatched) within the same sample and key; ``order``:
    the score order of ``pk`` (greedy) when already known."""
    pkey, gkey = _pool_keys(pk, p_key, p_sample, gt, gk, g_key)
    pxy, gxy = pred.translation[pk, :2], gt.translation[gk, :2]
    if match_cfg.method is Matching.HUNGARIAN:
        return mt.hungarian(pkey, pxy, gkey, gxy, match_cfg.threshold_m, match_cfg.inclusive)
    return mt.greedy(pred.score[pk], pkey, pxy, gkey, gxy, match_cfg.threshold_m, match_cfg.inclusive, accept, order)


def sub_order(order: IntArray, sub: IntArray) -> IntArray:
    """The score order (:func:`det.score_order`) of the predictions at the ascending positions
    ``sub``, as positions into ``sub``, from the order ``order`` of them all (the same ties)."""
    pos = np.full(len(order), -1, dtype=np.int64)
    pos[sub] = np.arange(len(sub))
    o = pos[order]
    return o[o >= 0]


def near_pairs(pred: Predictions, pk: IntArray, n_present: IntArray, p_sample: IntArray, gt: EvalGroundTruth,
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


def match_by_gate(pred: Predictions, pk: IntArray, ps: IntArray, p_key: IntArray, n_present: IntArray,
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
        near = near_pairs(pred, pk, n_present, p_sample, gt, gk, match_cfg, cache)
        labels = mt.near_components(len(pk), len(gk), near.pred, near.gt)
        coarse = mt.hungarian_by_gate(p_sample[pk], pxy, gt.sample[gk], gxy, n_present, match_cfg.threshold_m,
                                      match_cfg.inclusive, near=near, components=labels)
        split = mt.splits_by_component(p_sample[pk], gt.sample[gk], near.pred, near.gt, match_cfg.threshold_m)
        cache[key] = coarse, labels[0], split
    near = near_pairs(pred, pk, n_present, p_sample, gt, gk, match_cfg, cache)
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
