"""EPA (ViP3D's end-to-end prediction accuracy) at the profile's gate and over the score-gate grid, and
the EPA curve of the matched pairs (epa_curve.parquet)."""

from __future__ import annotations

from typing import Any, Final

import numpy as np
import pyarrow as pa

from fsbench.eval.forecast import algo
from fsbench.eval.forecast import gates as gm
from fsbench.eval.forecast.agent_errors import endpoint_error, pair_errors
from fsbench.eval.forecast.pairing import match_by_gate, match_keyed, near_pairs, sub_order
from fsbench.eval.forecast.selection import ALL, ForecastGroundTruth, pool_key
from fsbench.eval.ground_truth import EvalGroundTruth
from fsbench.eval.profiles import EpaConfig, EpaDenominator, ForecastConfig, Matching, Pooling
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import Predictions
from fsbench.typing import BoolArray, FloatArray, IntArray


def epa_metrics(pred: Predictions, trajs: FloatArray, prob: FloatArray, p_sample: IntArray, pk: IntArray,
                gated: BoolArray, n_present: IntArray, n_gates: int, gt: EvalGroundTruth, gk: IntArray,
                g_xy: FloatArray, g_valid: BoolArray, fgt: ForecastGroundTruth, cfg: ForecastConfig,
                units: list[tuple[str, str, list[int]]], by_gate: dict[tuple[Any, ...], Any], order: IntArray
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
            near = near_pairs(pred, pk, n_present, p_sample, gt, gk, e.match, by_gate)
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
            order_s = sub_order(order, ps)
            plain_s = match_keyed(pred, pk[ps], p_key[ps], p_sample, gt, gk[gs], g_key[gs], e.match, order=order_s)
            if e.rejected_pair_frees_gt:
                def accept(pi: IntArray, gi: IntArray) -> BoolArray:
                    return hits_of(ps[pi], gs[gi])
                hit_s = match_keyed(pred, pk[ps], p_key[ps], p_sample, gt, gk[gs], g_key[gs], e.match, accept,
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
            plain_g = match_keyed(pred, pk[pg], p_key[pg], p_sample, gt, gk[gs], g_key[gs], e.match)
            m = np.flatnonzero(plain_g >= 0)
            hit[pg[m]] = near_hits_of(pg[m], gs[plain_g[m]])
            fp[pg], tp[pg] = (plain_g < 0) & may_fp[gated[ps]], plain_g >= 0
            pi, gi, lo, hi = match_by_gate(pred, pk, ps, p_key[ps], n_present, p_sample, gt, gk, gs, g_key[gs],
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


def pair_curve(curve_pairs: tuple[IntArray, ...], prof_p: IntArray, prof_g: IntArray, errs: dict[str, FloatArray],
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


def curve_table(gates: FloatArray, units: list[tuple[str, str, list[int]]],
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
