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
A profile with a tracking part (``nuscenes-tracking``) scores the run's tracks only
(:mod:`fsbench.eval.tracking.scoring`); its folder is staged and published the same way, its
meta.json recording the same sha256 of the run and WORK/gt.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import orjson
import pyarrow as pa

from fsbench.version import __version__
from fsbench.errors import ConfigError, DataError
from fsbench.eval.detection.config import DetectionConfig
from fsbench.eval.detection.evaluate import (
    DetectionResult,
    detection_rows,
    distance_breakdown,
    evaluate,
    pred_ego_dist,
    recall_breakdowns,
    sample_index,
)
from fsbench.eval.forecast.frames import ForecastFrame, forecast_frame, to_global
from fsbench.eval.ground_truth import EvalGroundTruth, load_ground_truth
from fsbench.eval.profiles import DEFAULT_PROFILE, Agents, Profile, load_profile
from fsbench.io.atomic import atomic_write_bytes
from fsbench.io.parquet import write_table
from fsbench.runs import Predictions, Workspace
from fsbench.runs.publish import GT_FILES, RUN_FILES, Publication, file_digests, publication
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


def run_table(rows: list[dict[str, Any]], run: str, profile: str) -> pa.Table:
    """``rows`` (one dict per row) as a table led by the columns ``run`` and ``profile``: the
    layout of detection.parquet, forecast.parquet and the breakdowns."""
    table = pa.Table.from_pylist(rows)
    n = table.num_rows
    return table.add_column(0, "profile", pa.array([profile] * n, pa.string())).add_column(
        0, "run", pa.array([run] * n, pa.string()))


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
    from fsbench.eval.forecast.evaluate import evaluate_forecast
    from fsbench.eval.forecast.selection import load_forecast_ground_truth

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


@dataclasses.dataclass
class ScoreCommandResult:
    """What :func:`score_command` scored and wrote."""

    scored: list[tuple[RunScores, Path]]  # each run's scores and their folder
    comparison: pa.Table | None  # the comparison table (with a baseline)
    folder: Path  # WORK/scores/PROFILE


def comparable(profile: Profile) -> bool:
    """Whether ``--compare`` covers the profile: not one of given ground-truth agents or of tracks."""
    return not gt_agents(profile) and profile.tracking is None


def compare_refused(profile: Profile) -> str:
    """Why ``--compare`` refuses a profile of given ground-truth agents or of tracks."""
    what = "tracks" if profile.tracking is not None else "given ground-truth agents"
    return (f"--compare: profile {profile.name} scores {what}, which the comparison's bootstrap "
            "(detections, EPA) does not cover yet")


def score_command(work: Path | Workspace, options: ScoreOptions, *, pred_file: Path | None = None,
                  name: str | None = None, pred_format: str | None = None, allow_pickle: bool = False,
                  runs: tuple[str, ...] = (), baseline: str | None = None, resamples: int = 1000, seed: int = 0,
                  progress: bool = True) -> ScoreCommandResult:
    """``fsbench score``: import ``pred_file`` as run ``name`` (a submission or ``.parquet``
    table, or a file of format ``pred_format``), score it and ``runs`` under the options'
    profile, and with a ``baseline`` compare them (``runs`` default: every run). Everything is
    read and scored before anything is written, and the run, its scores and the comparison are
    published together (:class:`~fsbench.runs.publish.Publication`): a failed or killed command
    leaves every earlier run and score as it was."""
    from fsbench.runs import StagedRun, check_name, read_run
    from fsbench.timing import Phases

    ws = workspace(work)
    if (pred_file is None) != (name is None):
        raise ConfigError("--pred FILE and --name NAME go together (the run to import it as)")
    if baseline and not comparable(options.profile):
        raise ConfigError(compare_refused(options.profile))
    ws.require_gt()  # before anything is written (or WORK/runs created)
    with ws.lock("fsbench score"), contextlib.ExitStack() as stack:
        runs = tuple(dict.fromkeys(runs))
        if baseline and not runs and pred_file is None:
            runs = tuple(ws.run_names())
        todo: list[tuple[str, Predictions, dict[str, Any]]] = []
        gt = GroundTruthLoader(ws, threads=pred_file is None)  # one core beside a parse (which needs the GIL)
        gt.start()  # while the inputs are read
        try:
            if pred_file is not None and name is not None:
                check_name(name)
                pred, run_meta = _read_input(ws, name, pred_file, pred_format, allow_pickle, options)
                pub = stack.enter_context(Publication(ws))
                StagedRun(pub, name, pred, run_meta)  # written meanwhile
                todo.append((name, pred, run_meta))
            for run in runs:
                todo.append((run, *read_run(ws, run)))
            if not todo:
                raise ConfigError("nothing to score: pass --pred FILE --name NAME, --runs NAME or --compare BASELINE")
            if baseline and baseline not in [t[0] for t in todo]:
                todo.insert(0, (baseline, *read_run(ws, baseline)))
            bar = stack.enter_context(Phases(log, "score", 2 * len(todo) + bool(baseline), enabled=progress))
            scored = []
            for run, pred, meta in todo:
                with bar.phase(f"scoring {run}"):
                    scored.append(compute_scores(ws, run, pred, meta, options, gt=gt.result()))
        finally:
            gt.join()
        if pred_file is None:
            pub = stack.enter_context(Publication(ws))
        lines = []
        for scores in scored:
            with bar.phase(f"writing {scores.name}"):
                lines.append((scores, write_scores(pub, scores, options, gt.result())))
        table = None
        if baseline:
            from fsbench.compare import compare

            with bar.phase("comparing"):
                table = compare(pub, [t[0] for t in todo], baseline, options.profile.name, n_resamples=resamples,
                                seed=seed)
        pub.publish()
    return ScoreCommandResult(lines, table, ws.scores(options.profile.name))


def _read_input(ws: Workspace, name: str, path: Path, fmt: str | None, allow_pickle: bool,
                options: ScoreOptions) -> tuple[Predictions, dict[str, Any]]:
    """``--pred FILE``: its predictions and the meta.json of the run it becomes."""
    from fsbench.runs import imported_meta, read_predictions

    if fmt is not None:
        from fsbench.formats import read_formatted

        return read_formatted(ws, name, path, fmt, allow_pickle)
    pred, sha256 = read_predictions(path, options.detection.max_boxes_per_sample,
                                    tracking=options.profile.tracking is not None)
    if pred.trajs is None and options.profile.forecast is not None:
        from fsbench.formats import forecast_fields_format

        found = forecast_fields_format(path)
        if found is not None:
            raise ConfigError(f"{path}: its boxes carry forecasts in the {found} layout, which a submission does not "
                              f"read; pass --format {found} to score them")
    return pred, imported_meta(name, path, sha256, pred)


def score_run(work: Path | Workspace | Publication, name: str, pred: Predictions, run_meta: dict[str, Any],
              options: ScoreOptions, gt: EvalGroundTruth | None = None) -> RunScores:
    """:func:`compute_scores`, then :func:`write_scores`: score the run NAME (``pred``, its
    predictions) and write WORK/scores/PROFILE/NAME/. Without a run NAME in WORK, ``pred`` and
    ``run_meta`` are written as that run, published with its scores."""
    from fsbench.runs import StagedRun

    gt = gt if gt is not None else load_ground_truth(workspace(work))
    scores = compute_scores(work, name, pred, run_meta, options, gt)
    with publication(work) as pub:
        if not pub.view.run(name).is_dir():
            StagedRun(pub, name, pred, run_meta)
        write_scores(pub, scores, options, gt)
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

        tracking, meta = compute_tracking_scores(ws, name, pred, run_meta, profile, gt,
                                                 missing_samples_empty=options.missing_samples_empty)
        return RunScores(name, None, None, pred.meta, meta, tracking=tracking)
    with Task("gt-sha256", file_digests, ws.gt.resolve(), GT_FILES) as gt_sha256:  # while scoring (no GIL)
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
        meta = {"fsbench_version": __version__, "run": name, "profile": profile.name,
                "profile_version": profile.version, "resolved_profile": profile.to_json(),
                "detection_config": options.detection.to_json(),
                "missing_samples_empty": options.missing_samples_empty,
                "forecast_scored": fc is not None,
                "detection_scored": result is not None,
                **({} if result is not None else {"detection": DETECTION_SKIPPED}),
                "inputs": {"run": run_meta.get("source", {"path": str(ws.run(name))}),
                           "gt_sha256": gt_sha256.result(), "gt_boxes_sha256": gt_sha256.result()["boxes.parquet"],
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


def write_scores(work: Path | Workspace | Publication, scores: RunScores, options: ScoreOptions,
                 gt: EvalGroundTruth) -> Path:
    """Write WORK/scores/PROFILE/NAME/ into a publication (``work`` itself, or one published at
    once), with the sha256 of the run's files in meta.json; returns the folder's WORK path."""
    with publication(work) as pub, stopwatch(log, "writing scores"):
        _write_scores(pub, scores, options, gt)
    return pub.ws.score(scores.name, options.profile.name)


def _write_scores(pub: Publication, scores: RunScores, options: ScoreOptions, gt: EvalGroundTruth) -> None:
    name, profile, result, fc = scores.name, options.profile, scores.detection, scores.forecast
    tmp = pub.scores(name, profile.name)
    pub.finished()  # a run staged in the same publication is written: its sha256 is taken now
    run = pub.view.run(name)
    if not run.is_dir():
        raise DataError(f"{run} does not exist: scores are written beside their run")
    scores.meta["inputs"]["run_sha256"] = file_digests(run.resolve(), RUN_FILES)
    meta = orjson.dumps(scores.meta, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY)
    if scores.tracking is not None:  # a tracking profile: the run's tracks only
        from fsbench.eval.tracking.scoring import write_tracking_files

        write_tracking_files(tmp, scores.tracking, scores.submission_meta, name, profile.name)
        atomic_write_bytes(tmp / "meta.json", meta)
        return
    if result is None:  # given ground-truth agents: the forecast part alone
        if fc is not None and profile.forecast is not None:
            _write_forecast(tmp, fc, name, profile, options.breakdowns)
            atomic_write_bytes(tmp / "prediction_metrics.json",
                               json.dumps(prediction_metrics(fc, profile.forecast), indent=2).encode())
        atomic_write_bytes(tmp / "meta.json", meta)
        return
    # the biggest table is encoded in a thread (releasing the GIL) while the breakdowns are computed
    with Task("scores-matches", write_table, result.matches, tmp / "matches.parquet",
              dictionary=["detection_class"]) as matches:
        atomic_write_bytes(tmp / "metrics_summary.json",
                           json.dumps(result.summary(scores.submission_meta), indent=2).encode())
        atomic_write_bytes(tmp / "metrics_details.json", json.dumps(result.details(), indent=2).encode())
        write_table(run_table(detection_rows(result), name, profile.name), tmp / "detection.parquet",
                    dictionary=["run", "profile", "class", "metric"])
        if options.breakdowns:
            rows = distance_breakdown(result, gt) + recall_breakdowns(result, gt)
            write_table(run_table(rows, name, profile.name), tmp / "breakdown.parquet",
                        dictionary=["run", "profile", "breakdown", "bin", "class", "metric"])
        if fc is not None:
            _write_forecast(tmp, fc, name, profile, options.breakdowns)
        if scores.samples is not None:
            write_table(scores.samples, tmp / "samples.parquet")
        _write_figures(tmp, scores, result, options)
        atomic_write_bytes(tmp / "meta.json", meta)
        matches.result()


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
    import fsbench.plots as plots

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

    write_table(run_table(fc.rows, name, profile.name), tmp / "forecast.parquet",
                dictionary=["run", "profile", "class", "level", "metric"])
    write_table(fc.pairs, tmp / "forecast_pairs.parquet", dictionary=["class", "group"])
    write_table(fc.scene_stats, tmp / "forecast_scenes.parquet", dictionary=["unit"])
    for stem, table in fc.resampling.items():
        write_table(table, tmp / f"{stem}.parquet", dictionary=["class"])
    if breakdowns:
        write_table(run_table(forecast_breakdown_rows(fc.pairs), name, profile.name),
                    tmp / "forecast_breakdown.parquet",
                    dictionary=["run", "profile", "breakdown", "bin", "class", "metric"])
    write_table(fc.curve, tmp / "epa_curve.parquet", dictionary=["unit", "level"])
    atomic_write_bytes(tmp / "forecast_summary.json", json.dumps(
        {"profile": profile.name, "run": name, "metrics": fc.summary, "epa_gate": fc.gate}, indent=2).encode())
