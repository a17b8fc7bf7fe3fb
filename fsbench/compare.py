"""``fsbench score --compare BASELINE``: an ablation table of scored runs against a baseline,
with paired bootstrap confidence intervals over scenes.

Reads WORK/scores/PROFILE/NAME/ of every run (scored under one profile; runs scored under
different profiles are never compared), writes WORK/scores/PROFILE/comparison.parquet (long form:
run, metric, class, value, baseline value, delta, 95 % interval of the delta), report.md (the
ablation table, then per run the samples where it loses most), sample_deltas.parquet (those
samples, from each run's samples.parquet), horizons.png (minADE / minFDE against the horizon per
run) and epa_curve.png (EPA against the score gate per run) beside them.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any, Final

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from fsbench.errors import ConfigError, DataError
from fsbench.eval import bootstrap as bs
from fsbench.eval.detection import algo as det
from fsbench.eval.detection.config import FORCED_NAN, TP_METRICS
from fsbench.eval.detection.evaluate import gt_keep
from fsbench.eval.forecast import algo as forecast_algo
from fsbench.eval.forecast.epa import EPA_COUNTS, epa_of
from fsbench.eval.forecast.selection import ALL, report_units
from fsbench.eval.ground_truth import EvalGroundTruth, load_ground_truth
from fsbench.eval.profiles import Aggregation, ForecastConfig, Profile
from fsbench.eval.samples import EPA_LOSS, LOSS_SCHEMA, sample_losses
from fsbench.io.atomic import atomic_write_bytes
from fsbench.io.parquet import read_table, write_table
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.nuscenes.jsonio import sha256_of
from fsbench.runs.publish import Publication, current_scores, gt_digests, publication
from fsbench.runs.workspace import Workspace, read_json_object, workspace

log = logging.getLogger(__name__)

MIN_SCENES_FOR_INTERVALS: Final[int] = 10
"""Fewer scenes than this: the bootstrap intervals are shaky (a warning says so)."""
HIGHER_IS_BETTER: Final[frozenset[str]] = frozenset({"mAP", "NDS", "epa", "forecast_map", "matched_recall"})
HEADLINE: Final[tuple[tuple[str, str], ...]] = (
    ("mAP", "mAP"), ("NDS", "NDS"), ("epa", "EPA"), ("min_ade", "minADE"), ("min_fde", "minFDE"),
    ("miss_rate", "MR"), ("min_ade_k1", "minADE@1"), ("brier_min_fde", "brier-minFDE"), ("forecast_map", "fmAP"))
"""(metric, column title) of the ablation table, for the unit 'all' (EPA also per group)."""


@dataclasses.dataclass(frozen=True)
class RunData:
    name: str
    folder: Path
    meta: dict[str, Any]
    detection: dict[str, float]  # mAP, NDS
    forecast: pa.Table | None  # forecast.parquet rows


def _load(ws: Workspace, name: str, profile: str, gt_sha256: dict[str, str | None]) -> RunData:
    folder, meta = current_scores(ws, name, profile, gt_sha256)  # one version, of the run and gt as they are
    hint = f"score run {name} again"
    if meta.get("detection_scored") is False:
        raise ConfigError(f"{ws.score(name, profile)}: profile {meta.get('profile')!r} scores given ground-truth "
                          "agents, which the comparison's bootstrap (detections, EPA) does not cover yet")
    summary = read_json_object(folder / "metrics_summary.json", hint)
    if not all(isinstance(summary.get(k), (int, float)) for k in ("mean_ap", "nd_score")):
        raise DataError(f"{folder / 'metrics_summary.json'}: no numeric mean_ap / nd_score; {hint}")
    fc = read_table(folder / "forecast.parquet") if (folder / "forecast.parquet").is_file() else None
    return RunData(name, folder, meta, {"mAP": summary["mean_ap"], "NDS": summary["nd_score"]}, fc)


@dataclasses.dataclass(frozen=True)
class _Scenes:
    """The split's samples and the index of each one's scene (scene tokens sorted, as in
    forecast_scenes.parquet)."""

    sample_tokens: pa.Array  # (S_samples,)
    sample_scene: np.ndarray  # (S_samples,)
    count: int

    @classmethod
    def of(cls, ws: Workspace) -> _Scenes:
        samples = read_table(ws.gt_samples, columns=["sample_token", "scene_token"])
        scenes, idx = np.unique(samples.column("scene_token").to_numpy(zero_copy_only=False).astype(object),
                                return_inverse=True)
        return cls(samples.column("sample_token").combine_chunks(), idx.astype(np.int64), len(scenes))

    def of_tokens(self, tokens: pa.Array | pa.ChunkedArray) -> np.ndarray:
        """Scene index of each sample token (one hash lookup for all)."""
        pos = pc.index_in(tokens, value_set=self.sample_tokens)
        return self.sample_scene[pos.fill_null(0).to_numpy(zero_copy_only=False)]


def _detection_stats(gt: EvalGroundTruth, run: RunData, profile: Profile, scenes: _Scenes,
                     w_scene: np.ndarray) -> dict[str, np.ndarray]:
    """(B,) mAP and NDS of one run for scene weights (B, S), from its matches.parquet: the
    detection metrics of :mod:`fsbench.eval.detection.algo` on the weighted curves."""
    cfg = profile.detection
    gk = np.flatnonzero(gt_keep(gt, cfg))
    gt_npos = np.zeros((scenes.count, len(DETECTION_CLASSES)))
    np.add.at(gt_npos, (scenes.of_tokens(gt.sample_tokens)[gt.sample[gk]], gt.detection_class[gk]), 1)
    m = read_table(run.folder / "matches.parquet")
    cls = pc.index_in(m.column("detection_class"), value_set=pa.array(DETECTION_CLASSES))
    cls = cls.to_numpy(zero_copy_only=False).astype(np.int64)
    scene = scenes.of_tokens(m.column("sample_token"))
    rank = m.column("rank").to_numpy()
    score = m.column("score").to_numpy()
    n_th = len(cfg.dist_ths_m)
    tp_flags = m.column("is_tp").combine_chunks().flatten().to_numpy(zero_copy_only=False).reshape(-1, n_th)
    errors = {e: m.column(e).to_numpy() for e in TP_METRICS}
    b = w_scene.shape[0]
    aps = np.zeros((b, len(cfg.class_names)))
    tp_err = {e: np.full((b, len(cfg.class_names)), np.nan) for e in TP_METRICS}
    t_tp = list(cfg.dist_ths_m).index(cfg.dist_th_tp_m)
    for k, name in enumerate(cfg.class_names):
        c = DETECTION_CLASSES.index(name)
        sel = np.flatnonzero(cls == c)
        sel = sel[np.argsort(rank[sel], kind="stable")]
        npos = w_scene @ gt_npos[:, c]
        for t in range(n_th):
            is_tp = tp_flags[sel, t].astype(bool)
            values = None
            if t == t_tp:
                values = {e: errors[e][sel][is_tp] for e in TP_METRICS if e not in FORCED_NAN.get(name, ())}
            prec, conf, curves = bs.weighted_curves(is_tp, score[sel], w_scene, scene[sel], npos, values)
            aps[:, k] += det.average_precision(prec, cfg.min_recall, cfg.min_precision)
            for e, curve in curves.items():
                tp_err[e][:, k] = det.mean_tp_error(conf, curve, cfg.min_recall)
    mean_ap = (aps / n_th).mean(axis=1)
    nds = det.nd_score(mean_ap, {e: np.nanmean(tp_err[e], axis=1) for e in TP_METRICS}, cfg.mean_ap_weight)
    return {"mAP": mean_ap, "NDS": nds}


def _forecast_stats(run: RunData, profile: Profile, w_scene: np.ndarray) -> dict[tuple[str, str], np.ndarray]:
    """(B,) resampled values of the decomposable forecast metrics per (metric, unit)."""
    cfg = profile.forecast
    path = run.folder / "forecast_scenes.parquet"
    if cfg is None or not path.is_file():
        return {}
    t = read_table(path).to_pandas()
    out: dict[tuple[str, str], np.ndarray] = {}
    for unit, g in t.groupby("unit", sort=False):
        g = g.sort_values("scene")
        if cfg.aggregation is Aggregation.MEAN:
            for col in g.columns:
                if col.endswith("_sum"):
                    m = col.removesuffix("_sum")
                    out[(m, str(unit))] = bs.ratio(w_scene, g[col].to_numpy(float), g[f"{m}_count"].to_numpy(float))
        out[("epa", str(unit))] = epa_of({c: g[c].to_numpy(float) for c in EPA_COUNTS}, cfg.epa, w_scene)
    return out


def _forecast_curve_stats(run: RunData, profile: Profile, w_scene: np.ndarray) -> dict[tuple[str, str], np.ndarray]:
    """(B,) resampled forecasting AP per class and mean, and (TP-curve profiles) the TP-curve
    metrics per unit, from the scored predictions in score order with per-scene weights."""
    cfg = profile.forecast
    out: dict[tuple[str, str], np.ndarray] = {}
    if cfg is None or not (run.folder / "forecast_ap_preds.parquet").is_file():
        return out
    counts = read_table(run.folder / "forecast_gt_counts.parquet").to_pandas()
    n_scenes = w_scene.shape[1]

    def npos(ids: list[str], column: str) -> np.ndarray:
        """The ground truth of the classes ``ids`` per scene (S,)."""
        sub = counts[counts["class"].isin(ids)].groupby("scene")[column].sum()
        per_scene = np.zeros(n_scenes)
        per_scene[sub.index.to_numpy()] = sub.to_numpy()
        return per_scene

    ap = read_table(run.folder / "forecast_ap_preds.parquet")
    cls = ap.column("class").to_numpy(zero_copy_only=False).astype(object)
    scene = ap.column("scene").to_numpy().astype(np.int64)
    n_th = len(cfg.forecast_map_thresholds_m)
    flags = ap.column("is_tp").combine_chunks().flatten().to_numpy(zero_copy_only=False).reshape(-1, n_th)
    class_aps = []
    for c in cfg.classes:
        sel = np.flatnonzero(cls == c)
        n_gt = npos([c], "gt_with_future")
        v = np.mean([forecast_algo.forecast_ap(flags[sel, t].astype(bool), n_gt, scene=scene[sel], weights=w_scene)
                     for t in range(n_th)], axis=0)
        out[("forecast_ap", c)] = v
        class_aps.append(v)
    out[("forecast_map", ALL)] = forecast_algo.forecast_map(np.stack(class_aps, axis=1))
    path = run.folder / "forecast_curve_preds.parquet"
    if cfg.aggregation is Aggregation.TP_CURVE and path.is_file():
        cur = read_table(path)
        c_cls = cur.column("class").to_numpy(zero_copy_only=False).astype(object)
        c_scene = cur.column("scene").to_numpy().astype(np.int64)
        c_score = cur.column("score").to_numpy()
        c_tp = cur.column("is_tp").to_numpy(zero_copy_only=False).astype(bool)
        metrics = [m for m in cur.column_names if m not in ("class", "scene", "score", "is_tp")]
        for name, _level, ids in report_units(cfg):
            names = [DETECTION_CLASSES[i] for i in ids]
            sel = np.flatnonzero(np.isin(c_cls, names))
            is_tp = c_tp[sel]
            values = {m: cur.column(m).to_numpy()[sel][is_tp] for m in metrics}
            _, conf, curves = bs.weighted_curves(is_tp, c_score[sel], w_scene, c_scene[sel],
                                                 w_scene @ npos(names, "gt"), values)
            for m in metrics:
                out[(m, name)] = det.mean_tp_error(conf, curves[m], cfg.min_recall)
    return out


def _point_values(run: RunData) -> dict[tuple[str, str], tuple[float, int]]:
    vals = {(m, ALL): (v, 0) for m, v in run.detection.items()}
    if run.forecast is not None:
        for r in run.forecast.select(["class", "metric", "value", "count"]).to_pylist():
            vals[(r["metric"], r["class"])] = (r["value"], r["count"])
    return vals


@dataclasses.dataclass(frozen=True)
class Resampled:
    """Scored runs under one profile and their metrics on the same scene resamples: ``points``
    {run: {(metric, unit): (value, count)}}, ``resampled`` {run: {(metric, unit): (B,) values}} for the
    decomposable metrics (B = ``n_resamples``; empty with 0). A difference between any two runs reads
    its interval off the same resamples (:meth:`interval`)."""

    data: list[RunData]
    profile: Profile
    points: dict[str, dict[tuple[str, str], tuple[float, int]]]
    resampled: dict[str, dict[tuple[str, str], np.ndarray]]
    n_resamples: int
    seed: int

    def interval(self, run: str, baseline: str, key: tuple[str, str]) -> tuple[float, float]:
        """95 % percentile interval of value(run) - value(baseline) for ``key`` (metric, unit); NaNs
        where either run lacks resamples of it."""
        a, b = self.resampled[run], self.resampled[baseline]
        if key not in a or key not in b:
            return float("nan"), float("nan")
        return bs.percentile_interval(a[key] - b[key])


def resample(work: Path | Workspace, runs: list[str], profile_name: str, n_resamples: int = bs.DEFAULT_RESAMPLES,
             seed: int = bs.DEFAULT_SEED, reference: str | None = None) -> Resampled:
    """Read ``runs`` (scored already under the profile ``profile_name``; the resolved profile of
    ``reference`` (default the first run) is the reference, a run scored under another is refused) and
    resample every one over the same scene weights (``bootstrap.scene_weights``)."""
    ws = workspace(work)
    gt_sha256 = gt_digests(ws)
    data = [_load(ws, r, profile_name, gt_sha256) for r in runs]
    base = next(d for d in data if d.name == (reference or runs[0]))
    ref = base.meta.get("resolved_profile")
    for d in data:
        if d.meta.get("resolved_profile") != ref:
            raise ConfigError(f"run {d.name} was scored under profile {d.meta.get('profile')!r} and baseline {base.name} "
                              f"under {base.meta.get('profile')!r} (or another version of it): runs scored under "
                              "different profiles are never compared; score them again with one --profile")
    profile = Profile.from_json(ref, f"{base.folder / 'meta.json'}")
    scenes = _Scenes.of(ws)
    n_scenes = scenes.count
    if n_resamples and n_scenes < MIN_SCENES_FOR_INTERVALS:
        log.warning("the comparison's bootstrap intervals rest on %d scenes (fewer than %d): read them as rough",
                    n_scenes, MIN_SCENES_FOR_INTERVALS)
    gt: EvalGroundTruth | None = None
    w = bs.scene_weights(n_scenes, n_resamples, seed)
    resampled: dict[str, dict[tuple[str, str], np.ndarray]] = {}
    by_matches: dict[str, dict[str, np.ndarray]] = {}
    for d in data:
        with_det: dict[str, np.ndarray] = {}
        if n_resamples:
            key = sha256_of(d.folder / "matches.parquet")
            if key not in by_matches:  # runs with the same detections (forecast ablations) share them
                gt = gt if gt is not None else load_ground_truth(ws)
                by_matches[key] = _detection_stats(gt, d, profile, scenes, w)
            with_det = by_matches[key]
        resampled[d.name] = ({(m, ALL): v for m, v in with_det.items()} | _forecast_stats(d, profile, w)
                             | (_forecast_curve_stats(d, profile, w) if n_resamples else {}))
    points = {d.name: _point_values(d) for d in data}
    return Resampled(data, profile, points, resampled, n_resamples, seed)


def better_direction(metric: str) -> str:
    """'higher' or 'lower': which way ``metric`` improves."""
    return "higher" if metric in HIGHER_IS_BETTER or metric.startswith("forecast_ap") else "lower"


def comparison_table(res: Resampled, baseline: str) -> pa.Table:
    """The long-form comparison (run, metric, class, value, baseline value, delta, 95 % interval) of every
    run of ``res`` against ``baseline``."""
    rows: list[dict[str, Any]] = []
    for d in res.data:
        for key, (value, count) in res.points[d.name].items():
            metric, unit = key
            bval = res.points[baseline].get(key, (float("nan"), 0))[0]
            lo, hi = res.interval(d.name, baseline, key)
            rows.append({"run": d.name, "baseline": baseline, "profile": res.profile.name, "metric": metric,
                         "class": unit, "value": value, "baseline_value": bval, "delta": value - bval, "ci_low": lo,
                         "ci_high": hi, "better": better_direction(metric), "count": count,
                         "resamples": res.n_resamples, "seed": res.seed})
    return pa.Table.from_pylist(rows)


def compare(work: Path | Workspace | Publication, runs: list[str], baseline: str, profile_name: str,
            n_resamples: int = bs.DEFAULT_RESAMPLES, seed: int = bs.DEFAULT_SEED) -> pa.Table:
    """The comparison table of ``runs`` against ``baseline`` (all scored already under the
    profile ``profile_name``); writes comparison.parquet, sample_deltas.parquet, report.md,
    horizons.png and epa_curve.png under WORK/scores/PROFILE/ (into the publication ``work``, or
    one published at once: the five files appear together) and returns the table."""
    if baseline not in runs:
        runs = [baseline] + list(runs)
    with publication(work) as pub:
        res = resample(pub, runs, profile_name, n_resamples, seed, reference=baseline)
        table = comparison_table(res, baseline)
        data, profile = res.data, res.profile
        deltas = sample_deltas(data, baseline, profile.name)
        report = (report_markdown(table, profile, baseline) + epa_gate_markdown(data, profile)
                  + losses_markdown(deltas, [d.name for d in data], baseline))
        folder = pub.comparison(profile_name)
        write_table(table, folder / "comparison.parquet", dictionary=["run", "baseline", "profile", "metric", "class"])
        write_table(deltas, folder / "sample_deltas.parquet", dictionary=["run", "baseline", "profile", "measure"])
        atomic_write_bytes(folder / "report.md", report.encode())
        atomic_write_bytes(folder / "horizons.png", horizon_png(data, profile))
        if profile.forecast is not None:
            atomic_write_bytes(folder / "epa_curve.png", epa_curve_png(data, profile))
    return table


def sample_deltas(data: list[RunData], baseline: str, profile: str) -> pa.Table:
    """sample_deltas.parquet: per run other than the baseline, the samples where it loses most
    against it (:func:`fsbench.eval.samples.sample_losses` of both samples.parquet tables)."""
    tables: dict[str, pa.Table] = {}
    for d in data:
        path = d.folder / "samples.parquet"
        if path.is_file():
            tables[d.name] = read_table(path)
        else:
            log.warning("%s does not exist (scored by an older fsbench?): no per-sample comparison for run %s; "
                        "score it again", path, d.name)
    parts, run = [LOSS_SCHEMA.empty_table()], []
    for d in data:
        if d.name != baseline and d.name in tables and baseline in tables:
            part = sample_losses(tables[d.name], tables[baseline], source=str(d.folder / "samples.parquet"))
            parts.append(part)
            run += [d.name] * part.num_rows
    losses = pa.concat_tables(parts)
    n = losses.num_rows
    return losses.add_column(0, "profile", pa.array([profile] * n, pa.string())).add_column(
        0, "baseline", pa.array([baseline] * n, pa.string())).add_column(0, "run", pa.array(run, pa.string()))


def losses_markdown(deltas: pa.Table, runs: list[str], baseline: str) -> str:
    """report.md's sections "Where RUN loses most": one per run other than the baseline, a table of
    its rows of sample_deltas.parquet."""
    recs = deltas.to_pylist()
    lines: list[str] = []
    for run in runs:
        if run == baseline:
            continue
        mine = [r for r in recs if r["run"] == run]
        lines += ["", f"## Where `{run}` loses most against `{baseline}`", ""]
        if not mine:
            lines.append(f"No sample where `{run}` loses against `{baseline}` (or no samples.parquet to compare).")
            continue
        epa = mine[0]["measure"] == EPA_LOSS
        what = ("drop of the sample's EPA contribution (its share of EPA[all])" if epa
                else "rise of the sample's missed ground truth + false positives")
        lines += [f"The {len(mine)} samples with the largest {what}, worst first.", ""]
        title = "EPA contribution" if epa else "missed GT + FP"
        lines += [f"| # | sample | scene | {title} `{run}` | `{baseline}` | delta | missed GT `{run}` | `{baseline}` |",
                  "|---|---|---|---|---|---|---|---|"]
        digits = ".3g" if epa else "g"
        for r in mine:
            scene = r["scene_name"] or r["scene_token"]
            lines.append(f"| {r['rank']} | `{r['sample_token']}` | {scene} | {r['value']:{digits}} | "
                         f"{r['baseline_value']:{digits}} | {r['delta']:+{digits}} | {r['missed_gt']} | "
                         f"{r['baseline_missed_gt']} |")
    return "\n".join(lines) + ("\n" if lines else "")


def _columns(profile: Profile, table: pa.Table) -> list[tuple[str, str, str]]:
    """(metric, unit, title) of the ablation table's columns present in ``table``."""
    present = set(zip(table.column("metric").to_pylist(), table.column("class").to_pylist()))
    cols: list[tuple[str, str, str]] = []
    for metric, title in HEADLINE:
        if (metric, ALL) in present:
            cols.append((metric, ALL, title))
        if metric == "epa" and profile.forecast is not None:
            cols += [(metric, g, f"EPA[{g}]") for g in profile.forecast.groups if (metric, g) in present]
    return cols


TERMINAL_METRICS: Final[frozenset[str]] = frozenset({"mAP", "NDS", "epa", "min_ade", "min_fde", "miss_rate",
                                                     "forecast_map"})
"""The columns of the terminal table (report.md has every headline column)."""


def ablation_rows(table: pa.Table, profile: Profile, *, deltas: bool = True,
                  metrics: frozenset[str] | None = None) -> tuple[list[str], list[list[str]]]:
    """Header and cells of the ablation table: one row per run, arrows for the better direction,
    the best value of each column marked with '*'; with ``deltas`` the difference to the
    baseline and its interval after each value."""
    cols = [c for c in _columns(profile, table) if metrics is None or c[0] in metrics]
    recs = table.to_pylist()
    runs = list(dict.fromkeys(r["run"] for r in recs))
    by = {(r["run"], r["metric"], r["class"]): r for r in recs}
    header = ["run"] + [f"{t} {'↑' if m in HIGHER_IS_BETTER else '↓'}" for m, _, t in cols]
    best: dict[tuple[str, str], float] = {}
    for m, u, _ in cols:
        vals = [by[(r, m, u)]["value"] for r in runs if (r, m, u) in by and not np.isnan(by[(r, m, u)]["value"])]
        if vals:
            best[(m, u)] = max(vals) if m in HIGHER_IS_BETTER else min(vals)
    cells: list[list[str]] = []
    for r in runs:
        row = [r]
        for m, u, _ in cols:
            rec = by.get((r, m, u))
            if rec is None or np.isnan(rec["value"]):
                row.append("-")
                continue
            text = f"{rec['value']:.4f}" + ("*" if best.get((m, u)) == rec["value"] else "")
            if deltas and rec["run"] != rec["baseline"]:
                text += f" ({_delta(rec)})"
            row.append(text)
        cells.append(row)
    return header, cells


def _delta(rec: dict[str, Any], digits: int = 4) -> str:
    ci = "" if np.isnan(rec["ci_low"]) else f" [{rec['ci_low']:+.{digits}f}, {rec['ci_high']:+.{digits}f}]"
    return f"{rec['delta']:+.{digits}f}{ci}"


def report_markdown(table: pa.Table, profile: Profile, baseline: str) -> str:
    header, cells = ablation_rows(table, profile)
    n = table.column("resamples")[0].as_py() if table.num_rows else 0
    lines = [f"# Comparison against `{baseline}` (profile `{profile.name}` v{profile.version})", "",
             (f"Values for the unit 'all' (EPA also per group). `*`: the best value of the column. In parentheses: "
              f"the difference to `{baseline}` and its 95 % paired bootstrap interval over scenes ({n} resamples)."),
             "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(c) + " |" for c in cells]
    if profile.forecast is not None:
        lines += per_class_markdown(table, profile.forecast)
    lines += ["", "## Figures", "", "![minADE and minFDE against the horizon, per run](horizons.png)", ""]
    for run in dict.fromkeys(table.column("run").to_pylist()):
        lines += [f"`{run}`: [detection PR curves]({run}/pr_curves.png)"
                  + (f", [forecasting PR curves]({run}/forecast_pr_curves.png)" if profile.forecast else ""), ""]
    return "\n".join(lines) + "\n"


PER_CLASS: Final[tuple[tuple[str, str], ...]] = (
    ("epa", "EPA"), ("min_ade", "minADE (m)"), ("min_fde", "minFDE (m)"), ("miss_rate", "MR"),
    ("forecast_ap", "forecasting AP"))
"""The per-class forecast tables of report.md: (metric, title)."""


def per_class_markdown(table: pa.Table, cfg: ForecastConfig) -> list[str]:
    """report.md's per-class forecast tables: one per metric of :data:`PER_CLASS`, a row per
    class and class group, a column per run (with the difference to the baseline and its
    interval), '-' where the unit has no value."""
    recs = table.to_pylist()
    by = {(r["run"], r["metric"], r["class"]): r for r in recs}
    runs = list(dict.fromkeys(r["run"] for r in recs))
    # a group named like a class (pedestrian) is one unit of comparison.parquet: listed once
    units = {c: c for c in cfg.classes} | {g: f"{g} (group)" for g in cfg.groups if g not in cfg.classes}
    lines: list[str] = []
    for metric, title in PER_CLASS:
        rows = [u for u in units if any((r, metric, u) in by for r in runs)]
        if not rows:
            continue
        lines += ["", f"### {title} per class {'↑' if metric in HIGHER_IS_BETTER or metric == 'forecast_ap' else '↓'}",
                  "", "| class | " + " | ".join(runs) + " |", "|" + "---|" * (len(runs) + 1)]
        for u in rows:
            cells = []
            for r in runs:
                rec = by.get((r, metric, u))
                if rec is None or np.isnan(rec["value"]):
                    cells.append("-")
                else:
                    cells.append(f"{rec['value']:.4f}" + (f" ({_delta(rec)})" if r != rec["baseline"] else ""))
            lines.append(f"| {units[u]} | " + " | ".join(cells) + " |")
    return (["", "## Forecast metrics per class"] + lines) if lines else []


def _aligned(header: list[str], cells: list[list[str]]) -> list[str]:
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(header)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    return [fmt.format(*header), fmt.format(*("-" * w for w in widths))] + [fmt.format(*c) for c in cells]


def terminal_table(table: pa.Table, profile: Profile) -> str:
    """The ablation table for a terminal: the values (best marked '*'), then the differences to
    the baseline with their 95 % intervals, for the columns of :data:`TERMINAL_METRICS`."""
    header, cells = ablation_rows(table, profile, deltas=False, metrics=TERMINAL_METRICS)
    lines = _aligned(header, cells)
    recs = table.to_pylist()
    by = {(r["run"], r["metric"], r["class"]): r for r in recs}
    cols = [c for c in _columns(profile, table) if c[0] in TERMINAL_METRICS]
    others = [r for r in dict.fromkeys(r["run"] for r in recs) if by.get((r, "mAP", ALL), {}).get("baseline") != r]
    if others:
        baseline = by[(others[0], "mAP", ALL)]["baseline"]
        d_cells = [[r] + [(_delta(by[(r, m, u)], 3) if (r, m, u) in by and not np.isnan(by[(r, m, u)]["value"])
                           else "-") for m, u, _ in cols] for r in others]
        lines += ["", f"difference to {baseline} [95 % interval]:"] + _aligned(header, d_cells)
    return "\n".join(lines)


def horizon_png(data: list[RunData], profile: Profile) -> bytes:
    """minADE (left) and minFDE (right) of the unit 'all' against the horizon, one line per run
    in the order of the comparison table."""
    from fsbench import plots

    horizons = profile.forecast.horizons_s if profile.forecast is not None else ()
    series = {}
    for d in data:
        if d.forecast is None:
            continue
        vals = {(r["metric"], r["class"]): r["value"] for r in d.forecast.select(["metric", "class", "value"]).to_pylist()}
        series[d.name] = {k: np.array([vals.get((f"{k}@{h:g}s", ALL), np.nan) for h in horizons]) for k in ("ade", "fde")}
    title = f"Forecast error against the horizon (profile {profile.name}, unit 'all', matched agents)"
    return plots.png_bytes(plots.horizons_figure(horizons, series, title))


def _epa_curve(run: RunData) -> tuple[np.ndarray, np.ndarray] | None:
    """The gates and EPA of the unit 'all' from the run's epa_curve.parquet (None without one:
    no forecasts, or scored by an older fsbench)."""
    path = run.folder / "epa_curve.parquet"
    if not path.is_file():
        return None
    t = read_table(path, columns=["gate", "level", "epa"])
    sel = t.column("level").to_numpy(zero_copy_only=False) == ALL
    return t.column("gate").to_numpy()[sel], t.column("epa").to_numpy()[sel]


def epa_curve_png(data: list[RunData], profile: Profile) -> bytes:
    """EPA of the unit 'all' against the score gate, one line per run with forecasts."""
    from fsbench import plots

    gate = profile.forecast.score_gate if profile.forecast is not None else 0.0
    curves = {d.name: c for d in data if (c := _epa_curve(d)) is not None}
    title = f"EPA against the score gate (profile {profile.name}, unit 'all')"
    return plots.png_bytes(plots.epa_curve_figure(curves, gate, title))


def epa_gate_markdown(data: list[RunData], profile: Profile) -> str:
    """report.md's EPA-gate section: per run, EPA at the profile's gate and the curve's best gate
    and EPA (from forecast_summary.json), and the figure."""
    if profile.forecast is None:
        return ""
    lines = ["", "## EPA against the score gate", "",
             (f"EPA of the unit 'all' with the profile's gate ({profile.forecast.score_gate:g}) and at the best "
              "gate of epa_curve.parquet (gates 0, 0.01, ..., 1)."), "",
             "| run | EPA at the profile's gate | best gate | EPA there |", "|---|---|---|---|"]
    for d in data:
        path = d.folder / "forecast_summary.json"
        g = read_json_object(path, f"score run {d.name} again").get("epa_gate") if path.is_file() else None
        if not isinstance(g, dict) or g.get("best_gate") is None:
            lines.append(f"| {d.name} | - | - | - |")
            continue
        lines.append(f"| {d.name} | {g['profile_epa']:.4f} | {g['best_gate']:g} | {g['best_epa']:.4f} |")
    lines += ["", "![EPA against the score gate, per run](epa_curve.png)", ""]
    return "\n".join(lines)
