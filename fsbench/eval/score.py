"""``fsbench score``: score runs under a protocol profile and write WORK/scores/PROFILE/NAME/.

Scoring is two steps, so that a failure leaves every earlier output as it was:
:func:`compute_scores` computes everything (and raises for anything wrong with the run),
:func:`write_scores` writes metrics_summary.json and metrics_details.json (the devkit's layout),
detection.parquet, breakdown.parquet, matches.parquet, samples.parquet, the forecast tables (with
the EPA curve over the score gate, epa_curve.parquet), the figures (:mod:`fsbench.plots`) and
meta.json into a stage that it publishes in one rename. Runs are read and written by
:mod:`fsbench.runs`.

A profile of given ground-truth agents (``forecast.agents: gt_agents``, ``nuscenes-prediction``)
has no detection part: nothing is matched or scored as a detection, and its folder holds the
forecast tables, prediction_metrics.json (the devkit's ``compute_metrics`` layout) and meta.json.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import orjson
import pyarrow as pa

import fsbench
from fsbench.errors import DataError
from fsbench.eval.detection.config import DetectionConfig
from fsbench.eval.detection.evaluate import (
    DetectionResult,
    EvalGroundTruth,
    detection_rows,
    distance_breakdown,
    evaluate,
    load_ground_truth,
    pred_ego_dist,
    recall_breakdowns,
    sample_index,
)
from fsbench.eval.forecast.frames import ForecastFrame, parse_frame, to_global
from fsbench.eval.profiles import DEFAULT_PROFILE, Agents, Profile, load_profile
from fsbench.io.atomic import StagedDirectory, atomic_write_bytes
from fsbench.io.parquet import write_table
from fsbench.nuscenes.jsonio import sha256_of
from fsbench.runs import Predictions, Workspace
from fsbench.runs.workspace import workspace
from fsbench.threads import Task
from fsbench.timing import stopwatch

if TYPE_CHECKING:  # the forecast modules (scipy) are imported when a run has forecasts
    from fsbench.eval.forecast.evaluate import ForecastResult
    from fsbench.eval.tracking.evaluate import TrackingResult

log = logging.getLogger(__name__)

FRAME_CHECK_MEDIAN_M: Final[float] = 10.0
"""A run whose forecasts' first step lies a median of more than this from their boxes is
probably in the wrong frame (warning; an error with ``strict``)."""


# ---------------------------------------------------------------------------- scoring
@dataclasses.dataclass(frozen=True)
class ScoreOptions:
    """How to score: the profile (detection settings and forecast protocol) and the input policy.

    ``strict``: forecasts that look like the wrong frame are an error instead of a warning."""

    profile: Profile = dataclasses.field(default_factory=lambda: load_profile(DEFAULT_PROFILE))
    missing_samples_empty: bool = False
    breakdowns: bool = True
    strict: bool = False

    @property
    def detection(self) -> DetectionConfig:
        return self.profile.detection


@dataclasses.dataclass
class RunScores:
    """The scores of one run: the detection part always, the forecast part when the profile has
    one and the run carries forecasts."""

    name: str
    detection: DetectionResult | None  # None under a profile of given ground-truth agents
    forecast: ForecastResult | None
    submission_meta: dict[str, Any]
    meta: dict[str, Any]  # the scores' meta.json
    samples: pa.Table | None = None  # samples.parquet (fsbench.eval.samples.sample_table)
    tracking: TrackingResult | None = None  # a tracking profile's (fsbench.eval.tracking.scoring)


def _with_run(rows: list[dict[str, Any]], run: str, profile: str) -> pa.Table:
    table = pa.Table.from_pylist(rows)
    n = table.num_rows
    return table.add_column(0, "profile", pa.array([profile] * n, pa.string())).add_column(
        0, "run", pa.array([run] * n, pa.string()))


def forecast_frame(run_meta: dict[str, Any], source: str) -> ForecastFrame:
    """The frame the run's forecasts are written in, as its meta declares it."""
    sub = run_meta.get("submission_meta", {})
    value = run_meta.get("forecast_frame", sub.get("forecast_frame") if isinstance(sub, dict) else None)
    return parse_frame(value, source)


def check_frame(trajs: np.ndarray, translation: np.ndarray, frame: ForecastFrame, source: str, strict: bool) -> float:
    """The median distance (m) between each forecast's first step (global, every mode) and its
    box (trajs (P, M, T, 2), translation (P, 3)); above :data:`FRAME_CHECK_MEDIAN_M` a warning
    that names the likely cause (a DataError with ``strict``)."""
    if not len(trajs):
        return 0.0
    median = float(np.median(np.linalg.norm(trajs[:, :, 0, :] - translation[:, None, :2], axis=-1)))
    if median > FRAME_CHECK_MEDIAN_M:
        text = (f"{source}: the forecasts' first step lies a median {median:.1f} m from its box (declared frame "
                f"{frame.value}); an agent moves a few metres in one step. Likely causes: a wrong forecast_frame "
                "(e.g. lidar for global), or offsets given as positions (lidar for lidar_offsets) or positions as "
                "offsets")
        if strict:
            raise DataError(text + "; fix the frame or score without --strict")
        log.warning("%s; scoring them as declared (--strict makes this an error)", text)
    return median


def gt_agents(profile: Profile) -> bool:
    """Whether the profile scores forecasts of given ground-truth agents (no detection part)."""
    return profile.forecast is not None and profile.forecast.agents is Agents.GT_AGENTS


DETECTION_SKIPPED: Final[str] = ("not scored: the profile scores forecasts of given ground-truth agents "
                                 "(forecast.agents gt_agents), whose boxes are the ground truth itself; mAP / NDS "
                                 "would be trivially perfect on them and are neither computed nor written")


def _forecast(ws: Workspace, pred: Predictions, run_meta: dict[str, Any], gt: EvalGroundTruth, p_sample: np.ndarray,
              p_dist: np.ndarray, options: ScoreOptions, source: str) -> ForecastResult | None:
    """The forecast part; ``p_sample`` (P,) each box's sample in the ground truth, ``p_dist`` (P,)
    its ego distance."""
    cfg = options.profile.forecast
    if cfg is None:
        return None
    if (pred.trajs is None or pred.trajs_prob is None) and gt_agents(options.profile):
        raise DataError(f"{source}: the run has no forecasts (trajs, trajs_prob); profile {options.profile.name} "
                        "scores nothing but forecasts of given agents")
    if pred.trajs is None or pred.trajs_prob is None:
        log.warning("%s: the run has no forecasts (trajs, trajs_prob); profile %s scores its detection part only",
                    source, options.profile.name)
        return None
    from fsbench.eval.forecast.evaluate import (
        evaluate_forecast,
        load_forecast_ground_truth,
    )

    fgt = load_forecast_ground_truth(ws, gt)
    frame = forecast_frame(run_meta, source)
    trajs = to_global(pred.trajs, frame, p_sample, pred.translation, fgt.to_sensor, fgt.sensor_origin)
    check_frame(trajs, pred.translation, frame, source, options.strict)
    off_road = None
    if cfg.off_road:
        from fsbench.map.drivable import OffRoad

        off_road = OffRoad(ws, fgt.sample_scene, fgt.scene_tokens)
    with stopwatch(log, "forecast metrics"):
        return evaluate_forecast(pred, trajs, pred.trajs_prob, p_sample, p_dist, gt, fgt, cfg,
                                 dict(options.detection.class_range_m), off_road)


class GroundTruthLoader:
    """WORK/gt as :func:`load_ground_truth` reads it, loaded once in a thread that starts when
    :meth:`start` is called (e.g. while a submission is parsed) or at the first :meth:`result`.
    Without ``threads`` it decodes on its own thread only (leaving the other core to the parse)."""

    def __init__(self, work: Path | Workspace, *, threads: bool = True) -> None:
        self._ws = workspace(work)
        self._threads = threads
        self._task: Task[EvalGroundTruth] | None = None
        self._lock = threading.Lock()

    def start(self) -> Task[EvalGroundTruth]:
        with self._lock:
            if self._task is None:
                self._task = Task("gt", load_ground_truth, self._ws, threads=self._threads)
            return self._task

    def result(self) -> EvalGroundTruth:
        """The ground truth (re-raises the loader's error)."""
        return self.start().result()

    def join(self) -> None:
        if self._task is not None:
            self._task.join()


def score_run(work: Path | Workspace, name: str, pred: Predictions, run_meta: dict[str, Any], options: ScoreOptions,
              gt: EvalGroundTruth | None = None) -> RunScores:
    """:func:`compute_scores`, then :func:`write_scores`: score the run NAME and write
    WORK/scores/PROFILE/NAME/."""
    gt = gt if gt is not None else load_ground_truth(work)
    scores = compute_scores(work, name, pred, run_meta, options, gt)
    write_scores(work, scores, options, gt)
    return scores


def compute_scores(work: Path | Workspace, name: str, pred: Predictions, run_meta: dict[str, Any],
                   options: ScoreOptions, gt: EvalGroundTruth | None = None) -> RunScores:
    """Score ``pred`` (the run NAME) against WORK/gt (``gt``: as :func:`load_ground_truth` reads
    it, when already loaded) under the options' profile; writes nothing (see :func:`write_scores`)."""
    ws = workspace(work)
    profile = options.profile
    if gt is None:
        gt = load_ground_truth(ws)
    if profile.tracking is not None:  # the run's tracks, nothing else
        from fsbench.eval.tracking.scoring import compute_tracking_scores

        return compute_tracking_scores(ws, name, pred, run_meta, options, gt)
    with Task("gt-sha256", sha256_of, ws.gt_boxes) as gt_sha256:  # while scoring (no GIL)
        source = str(run_meta.get("source", {}).get("path", name))
        result: DetectionResult | None = None
        if gt_agents(profile):  # no detection part: the boxes' samples and ego distances only
            p_sample = sample_index(pred, gt, source, allow_missing=True)
            p_dist = pred_ego_dist(pred, p_sample, gt)
        else:
            result = evaluate(pred, gt, options.detection, source=source, allow_missing=options.missing_samples_empty)
            _, _, p_sample, p_dist, _ = result.context  # each box's sample and ego distance, as the detection found
        fc = _forecast(ws, pred, run_meta, gt, p_sample, p_dist, options, source)
        gt_meta = ws.gt_meta
        meta = {"fsbench_version": fsbench.__version__, "run": name, "profile": profile.name,
                "profile_version": profile.version, "resolved_profile": profile.to_json(),
                "detection_config": options.detection.to_json(),
                "missing_samples_empty": options.missing_samples_empty,
                "forecast_scored": fc is not None,
                "detection_scored": result is not None,
                **({} if result is not None else {"detection": DETECTION_SKIPPED}),
                "inputs": {"run": run_meta.get("source", {"path": str(ws.run(name))}),
                           "gt_boxes_sha256": gt_sha256.result(),
                           "gt_split": gt_meta.get("split"), "gt_version": gt_meta.get("version")},
                "matches_thresholds_m": list(options.detection.dist_ths_m),
                "frames": {"translation, ego_dist": "global (ego_dist: 2-D distance to the LIDAR_TOP ego pose)",
                           "forecasts": "global (converted from the run's declared forecast_frame)"}}
    samples = None if result is None else _samples(ws, gt, result, fc, profile)
    return RunScores(name, result, fc, pred.meta, meta, samples)


def _samples(ws: Workspace, gt: EvalGroundTruth, result: DetectionResult, fc: ForecastResult | None,
             profile: Profile) -> pa.Table:
    """samples.parquet of the run: one row per sample, its counts and badness rank."""
    from fsbench.eval.samples import read_sample_info, sample_table

    with stopwatch(log, "per-sample table"):
        return sample_table(read_sample_info(ws.gt_samples, gt.sample_tokens), gt, result, fc, profile)


def write_scores(work: Path | Workspace, scores: RunScores, options: ScoreOptions, gt: EvalGroundTruth) -> Path:
    """Write WORK/scores/PROFILE/NAME/ (staged, then published in one rename); returns it."""
    ws = workspace(work)
    if scores.tracking is not None:
        from fsbench.eval.tracking.scoring import write_tracking_scores

        return write_tracking_scores(ws, scores, options)
    name, profile, result, fc = scores.name, options.profile, scores.detection, scores.forecast
    with stopwatch(log, "writing scores"), StagedDirectory(ws.score(name, profile.name), overwrite=True) as stage:
        tmp = stage.tmp
        if result is None:  # given ground-truth agents: the forecast part alone
            if fc is not None and profile.forecast is not None:
                _write_forecast(tmp, fc, name, profile, options.breakdowns)
                atomic_write_bytes(tmp / "prediction_metrics.json",
                                   json.dumps(prediction_metrics(fc, profile.forecast), indent=2).encode())
            atomic_write_bytes(tmp / "meta.json",
                               orjson.dumps(scores.meta, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY))
            return stage.publish()
        # the biggest table is encoded in a thread (releasing the GIL) while the breakdowns are computed
        with Task("scores-matches", write_table, result.matches, tmp / "matches.parquet",
                  dictionary=["detection_class"]) as matches:
            atomic_write_bytes(tmp / "metrics_summary.json",
                               json.dumps(result.summary(scores.submission_meta), indent=2).encode())
            atomic_write_bytes(tmp / "metrics_details.json", json.dumps(result.details(), indent=2).encode())
            write_table(_with_run(detection_rows(result), name, profile.name), tmp / "detection.parquet",
                        dictionary=["run", "profile", "class", "metric"])
            if options.breakdowns:
                rows = distance_breakdown(result, gt) + recall_breakdowns(result, gt)
                write_table(_with_run(rows, name, profile.name), tmp / "breakdown.parquet",
                            dictionary=["run", "profile", "breakdown", "bin", "class", "metric"])
            if fc is not None:
                _write_forecast(tmp, fc, name, profile, options.breakdowns)
            if scores.samples is not None:
                write_table(scores.samples, tmp / "samples.parquet")
            _write_figures(tmp, scores, result, options)
            atomic_write_bytes(tmp / "meta.json",
                               orjson.dumps(scores.meta, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY))
            matches.result()
        return stage.publish()


def prediction_metrics(fc: ForecastResult, cfg: Any) -> dict[str, dict[str, list[float]]]:
    """The forecast metrics of unit ``all`` in the layout of nuscenes-devkit's prediction
    ``compute_metrics``: {MinFDEK, MinADEK, MissRateTopK_<tolerance>: {RowMean: [value per k]}},
    k ascending over 1, the profile's ``modes`` and its ``extra_modes`` (the devkit's
    ``k_to_report`` [1, 5, 10] under nuscenes-prediction); with ``forecast.off_road`` also
    OffRoadRate {RowMean: [value]} (the devkit's config order: it comes last)."""
    ks = sorted({1, cfg.modes, *cfg.extra_modes})

    def values(metric: str) -> list[float]:
        return [fc.summary[f"{metric if k == cfg.modes else f'{metric}_k{k}'}/all"] for k in ks]

    out = {"MinFDEK": {"RowMean": values("min_fde")}, "MinADEK": {"RowMean": values("min_ade")},
           f"MissRateTopK_{cfg.miss_threshold_m:g}": {"RowMean": values("miss_rate")}}
    if cfg.off_road:
        out["OffRoadRate"] = {"RowMean": [fc.summary["off_road_rate/all"]]}
    return out


def _write_figures(tmp: Path, scores: RunScores, result: DetectionResult, options: ScoreOptions) -> None:
    """pr_curves.png (detection: ``result``) and, with forecasts, forecast_pr_curves.png (forecasting AP)."""
    from fsbench import plots

    cfg, where = options.detection, f"run {scores.name}, profile {options.profile.name}"
    curves = {k: (md.recall, md.precision) for k, md in result.metric_data.items()}
    fig = plots.pr_curves_figure(curves, cfg.class_names, cfg.dist_ths_m, f"Detection precision-recall ({where})",
                                 ap=result.mean_dist_aps)
    atomic_write_bytes(tmp / "pr_curves.png", plots.png_bytes(fig))
    if scores.forecast is not None and options.profile.forecast is not None:
        from fsbench.eval.forecast.evaluate import forecast_pr_curves

        fcfg = options.profile.forecast
        curves, ap = forecast_pr_curves(scores.forecast, fcfg)
        fig = plots.pr_curves_figure(curves, fcfg.classes, fcfg.forecast_map_thresholds_m,
                                     f"Forecasting precision-recall: matched at t0, endpoint within the threshold "
                                     f"({where})", ap=ap)
        atomic_write_bytes(tmp / "forecast_pr_curves.png", plots.png_bytes(fig))


def _write_forecast(tmp: Path, fc: ForecastResult, name: str, profile: Profile, breakdowns: bool) -> None:
    from fsbench.eval.forecast.breakdown import forecast_breakdown_rows

    write_table(_with_run(fc.rows, name, profile.name), tmp / "forecast.parquet",
                dictionary=["run", "profile", "class", "level", "metric"])
    write_table(fc.pairs, tmp / "forecast_pairs.parquet", dictionary=["class", "group"])
    write_table(fc.scene_stats, tmp / "forecast_scenes.parquet", dictionary=["unit"])
    for stem, table in fc.resampling.items():
        write_table(table, tmp / f"{stem}.parquet", dictionary=["class"])
    if breakdowns:
        write_table(_with_run(forecast_breakdown_rows(fc.pairs), name, profile.name),
                    tmp / "forecast_breakdown.parquet",
                    dictionary=["run", "profile", "breakdown", "bin", "class", "metric"])
    write_table(fc.curve, tmp / "epa_curve.parquet", dictionary=["unit", "level"])
    atomic_write_bytes(tmp / "forecast_summary.json", json.dumps(
        {"profile": profile.name, "run": name, "metrics": fc.summary, "epa_gate": fc.gate}, indent=2).encode())
