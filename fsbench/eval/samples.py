"""Where a run loses: the per-sample table of a scored run (WORK/scores/PROFILE/NAME/samples.parquet),
its worst-first ``badness`` rank, and the samples where a run loses most against a baseline.

Everything here re-counts what the scoring already decided, per sample of the split (S samples,
in the ground truth's order): the detection part's matching at its TP threshold, the forecast
part's t0 pairs and the EPA flags of the unit ``all`` (``ForecastResult.sample_epa``). The
counting functions are pure and vectorised (bincounts over sample indices, one lexsort);
:func:`sample_table` assembles them. Rules: docs/protocols.md, "Worst cases"; columns:
docs/formats.md, samples.parquet and sample_deltas.parquet.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import pyarrow as pa

from fsbench.errors import ConfigError, DataError
from fsbench.eval.filters import passes_gate
from fsbench.io.parquet import open_parquet
from fsbench.typing import BoolArray, FloatArray, IntArray

if TYPE_CHECKING:
    import pandas as pd

    from fsbench.eval.detection.evaluate import DetectionResult
    from fsbench.eval.forecast.evaluate import ForecastResult
    from fsbench.eval.ground_truth import EvalGroundTruth
    from fsbench.eval.profiles import EpaConfig, Profile

INFO_COLUMNS: Final[tuple[str, ...]] = ("sample_token", "scene_token", "scene_name", "timestamp")
"""The columns samples.parquet copies from WORK/gt/samples.parquet (``scene_name`` where the
ground truth has it)."""
EPA_LOSS: Final[str] = "epa_contribution"
DETECTION_LOSS: Final[str] = "missed_gt+false_positives"
"""The two measures of :func:`sample_losses`: the drop of a sample's EPA contribution (both runs
scored with forecasts), else the rise of its missed ground truth plus false positives."""
LOSSES_PER_RUN: Final[int] = 10


# ---------------------------------------------------------------------------- pure counting
def per_sample_count(sample: IntArray, n_samples: int, mask: BoolArray | None = None) -> IntArray:
    """c_s = #{i : sample_i = s and mask_i} (S,) of items with the sample index ``sample`` (n,)."""
    return np.bincount(sample if mask is None else sample[mask], minlength=n_samples).astype(np.int64)


def per_sample_mean(sample: IntArray, values: FloatArray, n_samples: int) -> FloatArray:
    """m_s = sum_{i in I_s} v_i / |I_s| (S,), I_s = {i : sample_i = s, v_i not NaN}; NaN where
    I_s is empty. ``sample``, ``values`` (n,)."""
    ok = ~np.isnan(values)
    total = np.bincount(sample[ok], weights=values[ok], minlength=n_samples)
    count = np.bincount(sample[ok], minlength=n_samples)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def per_sample_argmax(sample: IntArray, values: FloatArray, n_samples: int) -> IntArray:
    """a_s = argmax_{i in I_s} v_i (S,), I_s = {i : sample_i = s, v_i not NaN}, the lowest i
    among equal values; -1 where I_s is empty. ``sample``, ``values`` (n,). One lexsort."""
    ok = np.flatnonzero(~np.isnan(values))
    out = np.full(n_samples, -1, dtype=np.int64)
    if not len(ok):
        return out
    s = sample[ok]
    order = np.lexsort((-ok, values[ok], s))  # by sample, then value; the lowest index last among equals
    last = order[np.r_[s[order][1:] != s[order][:-1], True]]
    out[s[last]] = ok[last]
    return out


def badness_rank(missed_gt: IntArray, false_positives: IntArray, epa_contribution: FloatArray | None = None,
                 worst_min_ade: FloatArray | None = None) -> IntArray:
    """Rank (S,) of each sample, 1 = the worst, every rank once. Keys, in order, ties falling to
    the next (the last: the sample's position in the split):

    - with forecasts: lowest ``epa_contribution`` (NaN read as 0), most ``missed_gt``, largest
      ``worst_min_ade`` (NaN, no pair, after every value), most ``false_positives``;
    - detection only (``epa_contribution`` None): most ``missed_gt + false_positives``, most
      ``missed_gt``.
    """
    n = len(missed_gt)
    missed, fp = np.asarray(missed_gt, np.int64), np.asarray(false_positives, np.int64)
    if epa_contribution is None:
        keys: tuple[np.ndarray, ...] = (np.arange(n), -missed, -(missed + fp))
    else:
        worst = np.full(n, -np.inf) if worst_min_ade is None else np.nan_to_num(worst_min_ade, nan=-np.inf)
        keys = (np.arange(n), -fp, -worst, -missed, np.nan_to_num(epa_contribution, nan=0.0))
    rank = np.empty(n, dtype=np.int64)
    rank[np.lexsort(keys)] = np.arange(1, n + 1)
    return rank


def epa_contributions(counts: dict[str, IntArray], e: EpaConfig) -> FloatArray:
    """Each sample's share (S,) of the EPA of the unit ``all``, from its per-sample counts
    (``ForecastResult.sample_epa``) under the profile's EPA rules
    (:func:`fsbench.eval.forecast.algo.epa_contributions`): they sum to that EPA before its clip
    at zero."""
    from fsbench.eval.forecast import algo
    from fsbench.eval.forecast.epa import EPA_COUNTS

    return algo.epa_contributions(*(counts[k] for k in EPA_COUNTS), fp_weight=e.fp_weight, epsilon=e.epsilon,
                                  fp_zero_without_tp=e.fp_zero_without_tp)


# ---------------------------------------------------------------------------- the table
def read_sample_info(gt_samples: Path, sample_tokens: pa.Array) -> pa.Table:
    """:data:`INFO_COLUMNS` of WORK/gt/samples.parquet; DataError unless its samples are
    ``sample_tokens`` (the ground truth scored against), in that order."""
    with open_parquet(gt_samples, "run `fsbench build-gt` first") as pf:
        names = pf.schema_arrow.names
        missing = [c for c in INFO_COLUMNS if c != "scene_name" and c not in names]
        if missing:
            raise DataError(f"{gt_samples} has no column {missing[0]!r}; rebuild it with `fsbench build-gt`")
        info = pf.read(columns=[c for c in INFO_COLUMNS if c in names])
    if not info.column("sample_token").combine_chunks().equals(sample_tokens):
        raise DataError(f"{gt_samples}: its samples are not those the run was scored against (changed while "
                        "scoring?); rerun")
    return info


def sample_table(info: pa.Table, gt: EvalGroundTruth, detection: DetectionResult, forecast: ForecastResult | None,
                 profile: Profile) -> pa.Table:
    """samples.parquet: one row per sample of ``info`` (:func:`read_sample_info`, the ground
    truth's order) with the detection counts at the TP threshold, the forecast pairs' minADE and
    the EPA counts and contribution (with ``forecast``), and the ``badness`` rank."""
    pred, pk, p_sample, _, gk = detection.context
    cfg = detection.config
    n = len(gt.sample_tokens)
    n_th = len(cfg.dist_ths_m)
    t_tp = list(cfg.dist_ths_m).index(cfg.dist_th_tp_m)
    is_tp = detection.matches.column("is_tp").combine_chunks().flatten().to_numpy(zero_copy_only=False)
    is_tp = is_tp.reshape(-1, n_th)[:, t_tp]  # (len(pk),) matched at the TP threshold
    candidate = ~is_tp if profile.forecast is None else ~is_tp & passes_gate(pred.score[pk], profile.forecast)
    g_sample, pk_sample = gt.sample[gk], p_sample[pk]
    cols: dict[str, Any] = {name: info.column(name) for name in info.column_names}
    missed = per_sample_count(g_sample, n, ~detection.gt_matched[t_tp, gk])
    fps = per_sample_count(pk_sample, n, candidate)
    cols |= {"gt": per_sample_count(g_sample, n), "pred": per_sample_count(pk_sample, n),
             "missed_gt": missed, "false_positives": fps}
    contribution = worst = None
    if forecast is not None and profile.forecast is not None:
        gt_row = forecast.pairs.column("gt_row").to_numpy()
        min_ade = forecast.pairs.column("min_ade").to_numpy()
        pair_sample = gt.sample[gt_row]
        worst_pair = per_sample_argmax(pair_sample, min_ade, n)  # -1: none, which reads the sentinels below
        worst = np.append(min_ade, np.nan)[worst_pair]
        tokens = forecast.pairs.column("annotation_token").combine_chunks().cast(pa.string())
        tokens = pa.concat_arrays([tokens, pa.nulls(1, pa.string())])
        contribution = epa_contributions(forecast.sample_epa, profile.forecast.epa)
        cols |= {"matched": per_sample_count(pair_sample, n), "min_ade_mean": per_sample_mean(pair_sample, min_ade, n),
                 "worst_min_ade": worst,
                 "worst_annotation_token": tokens.take(pa.array(np.where(worst_pair >= 0, worst_pair, len(min_ade)))),
                 "epa_hits": forecast.sample_epa["epa_hits"].astype(np.int64),
                 "epa_fp": forecast.sample_epa["epa_fp"].astype(np.int64),
                 "epa_gt": forecast.sample_epa["epa_gt"].astype(np.int64),
                 "epa_contribution": contribution}
    cols["badness"] = badness_rank(missed, fps, contribution, worst)
    return pa.table(cols)


def worst_samples(table: pa.Table | pd.DataFrame, n: int) -> list[str]:
    """The sample tokens of the ``n`` worst samples of a samples.parquet table (its ``badness``
    rank, worst first); all of them when the table has fewer."""
    if n < 0:
        raise ConfigError(f"the number of worst samples must be >= 0, not {n}")
    if not isinstance(table, pa.Table):
        table = pa.Table.from_pandas(table, preserve_index=False)
    for column in ("sample_token", "badness"):
        if column not in table.column_names:
            raise DataError(f"the samples table has no column {column!r}; it has {table.column_names} "
                            "(score the run again to write samples.parquet)")
    rank = table.column("badness").to_numpy()
    order = np.argsort(rank, kind="stable")[:n]
    return [str(t) for t in table.column("sample_token").take(pa.array(order, pa.int64())).to_pylist()]


# ---------------------------------------------------------------------------- against a baseline
LOSS_SCHEMA: Final[pa.Schema] = pa.schema([
    ("rank", pa.int64()), ("sample_token", pa.string()), ("scene_token", pa.string()), ("scene_name", pa.string()),
    ("timestamp", pa.int64()), ("measure", pa.string()), ("value", pa.float64()), ("baseline_value", pa.float64()),
    ("delta", pa.float64()), ("loss", pa.float64()), ("missed_gt", pa.int64()), ("baseline_missed_gt", pa.int64()),
    ("false_positives", pa.int64()), ("baseline_false_positives", pa.int64())])
"""The columns of :func:`sample_losses` (sample_deltas.parquet adds run, baseline, profile)."""


def sample_losses(run: pa.Table, baseline: pa.Table, n: int = LOSSES_PER_RUN, source: str = "samples.parquet"
                  ) -> pa.Table:
    """The (at most) ``n`` samples where ``run`` loses most against ``baseline`` (both
    samples.parquet tables of the same split), worst first, only those where it loses
    (loss > 0): by the drop of ``epa_contribution`` when both have it (loss = baseline_value -
    value), else by the rise of ``missed_gt + false_positives`` (loss = value - baseline_value);
    ties in the split's order. ``delta`` = value - baseline_value. Columns: :data:`LOSS_SCHEMA`."""
    tokens = run.column("sample_token").combine_chunks()
    if not tokens.equals(baseline.column("sample_token").combine_chunks()):
        raise DataError(f"{source}: the run and the baseline were scored on different samples; score both "
                        "against the same ground truth")

    def num(table: pa.Table, name: str) -> np.ndarray:
        return table.column(name).to_numpy().astype(np.float64)

    if EPA_LOSS in run.column_names and EPA_LOSS in baseline.column_names:
        measure = EPA_LOSS
        value, base = num(run, EPA_LOSS), num(baseline, EPA_LOSS)
        loss = base - value
    else:
        measure = DETECTION_LOSS
        value = num(run, "missed_gt") + num(run, "false_positives")
        base = num(baseline, "missed_gt") + num(baseline, "false_positives")
        loss = value - base
    loss = np.nan_to_num(loss, nan=0.0)
    order = np.lexsort((np.arange(len(loss)), -loss))
    take = order[loss[order] > 0][:n]
    idx = pa.array(take, pa.int64())

    def column(table: pa.Table, name: str) -> pa.Array | pa.ChunkedArray:
        return table.column(name).take(idx) if name in table.column_names else pa.nulls(len(take), pa.string())

    return pa.Table.from_pydict({
        "rank": np.arange(1, len(take) + 1), "sample_token": tokens.take(idx),
        "scene_token": column(run, "scene_token"), "scene_name": column(run, "scene_name"),
        "timestamp": column(run, "timestamp"), "measure": [measure] * len(take),
        "value": value[take], "baseline_value": base[take], "delta": value[take] - base[take], "loss": loss[take],
        "missed_gt": column(run, "missed_gt"), "baseline_missed_gt": column(baseline, "missed_gt"),
        "false_positives": column(run, "false_positives"),
        "baseline_false_positives": column(baseline, "false_positives")}, schema=LOSS_SCHEMA)
