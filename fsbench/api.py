"""The public Python API: ``import fsbench`` and call these (docs/api.md shows each at work).

Each function is a thin wrapper over the library function that does the work, the same one the
CLI command calls, so a result from Python and from ``fsbench`` are the same bytes:

- :func:`build_gt`: ``fsbench build-gt`` (:func:`fsbench.gt.build.build_gt`);
- :func:`read_run` / :func:`write_run`: a run as a :class:`Run` of pandas / numpy values
  (:mod:`fsbench.runs`), written as any imported run is: checked first, published in one rename;
- :func:`score`: ``fsbench score`` (:func:`fsbench.eval.score.score_command`), returning
  :class:`Scores`;
- :func:`evaluate`: the same numbers for a :class:`Run` in memory, writing nothing (for a
  training loop's validation).

Heavy modules (pandas, pyarrow, the scorers; torch never) are imported inside the functions, so
that ``import fsbench`` and ``fsbench --help`` stay quick.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np
    import pandas as pd

    from fsbench.eval.profiles import Profile
    from fsbench.eval.score import RunScores
    from fsbench.runs import Predictions, Workspace

__all__ = ["Run", "Scores", "build_gt", "evaluate", "read_run", "score", "write_run"]


@dataclasses.dataclass(frozen=True, eq=False)
class Run:
    """One run's predictions: ``boxes``, one row per box in the predictions schema
    (``sample_token``, ``translation_{x,y,z}``, ``size_{w,l,h}``, ``rotation_{w,x,y,z}``,
    ``velocity_{x,y}``, ``detection_name``, ``detection_score``, ``attribute_name``, ``num_pts``,
    optionally ``track_id``); ``trajs`` (n, M, T, 2) float64 forecast positions (in the frame
    ``meta["forecast_frame"]`` declares, global by default) and ``probs`` (n, M) their mode
    probabilities, both None for a detection-only run; ``meta``, the run's meta.json."""

    boxes: pd.DataFrame
    trajs: np.ndarray | None = None
    probs: np.ndarray | None = None
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True, eq=False)
class Scores:
    """Scores of one or more runs under one profile.

    ``detection``: every run's detection.parquet rows (run, profile, class, metric, value, ...);
    ``forecast``: every run's forecast.parquet rows (empty without forecasts); ``comparison``:
    comparison.parquet with a baseline, else None; ``folder``: WORK/scores/PROFILE where
    :func:`score` wrote them (None from :func:`evaluate`); ``runs``: each run's full
    :class:`~fsbench.eval.score.RunScores`."""

    detection: pd.DataFrame
    forecast: pd.DataFrame
    comparison: pd.DataFrame | None
    profile: Profile
    runs: dict[str, RunScores]
    folder: Path | None = None

    def summary(self, run: str) -> dict[str, Any]:
        """The headline metrics of ``run``: ``mean_ap`` and ``nd_score`` as metrics_summary.json
        names them (absent under a profile of given ground-truth agents), then the forecast
        metrics keyed as in forecast_summary.json's ``metrics`` (``epa/all``, ``min_ade/all``, ...)."""
        if run not in self.runs:
            from fsbench.errors import ConfigError

            raise ConfigError(f"run {run!r} was not scored here; scored: {', '.join(self.runs)}")
        scores, out = self.runs[run], {}
        if scores.detection is not None:
            out |= {"mean_ap": scores.detection.mean_ap, "nd_score": scores.detection.nd_score}
        if scores.forecast is not None:
            out |= scores.forecast.summary
        return out


def build_gt(dataroot: Path | str, work: Path | str, split: str = "val", version: str | None = None,
             **options: Any) -> Workspace:
    """``fsbench build-gt``: the forecasting ground truth of ``split`` of DATAROOT/VERSION written
    to WORK/gt/ (WORK made when missing, under its lock). ``version`` None: the version whose
    official splits include ``split`` (``mini_val``: v1.0-mini), else v1.0-trainval. ``options``:
    the fields of :class:`fsbench.gt.config.GtConfig` (``future_steps``, ``past_steps``, ...),
    ``maps`` (default True) and ``progress`` (default False)."""
    from fsbench.errors import ConfigError
    from fsbench.gt.build import build_gt as build
    from fsbench.gt.config import GtConfig
    from fsbench.nuscenes.splits import version_of_split
    from fsbench.runs.workspace import workspace

    maps, progress = bool(options.pop("maps", True)), bool(options.pop("progress", False))
    fields = {f.name for f in dataclasses.fields(GtConfig)}
    unknown = sorted(set(options) - fields)
    if unknown:
        raise ConfigError(f"build_gt: unknown options {unknown}; known: maps, progress, {', '.join(sorted(fields))}")
    config, ws = GtConfig(**options), workspace(work)
    with ws.lock("fsbench build-gt", create=True, reentrant=True):
        build(Path(dataroot), version or version_of_split(split), split, ws, config, progress=progress, maps=maps)
    return ws


def read_run(work: Path | str | Workspace, name: str) -> Run:
    """WORK/runs/NAME as a :class:`Run` (its boxes as a DataFrame, its forecasts as arrays)."""
    from fsbench.runs import read_run as read
    from fsbench.runs.tables import predictions_table
    from fsbench.runs.workspace import workspace

    pred, meta = read(workspace(work), name)
    boxes = predictions_table(dataclasses.replace(pred, trajs=None, trajs_prob=None)).to_pandas()
    return Run(boxes, pred.trajs, pred.trajs_prob, meta)


def write_run(work: Path | str | Workspace, name: str, run: Run) -> Path:
    """Write ``run`` as WORK/runs/NAME (replacing one of that name, whose scores are then
    dropped) and return its path. Checked first as an imported run is (columns, names, finite
    values, forecast shapes: a DataError naming the box and field), then published in one
    rename: a refused run writes nothing. meta.json is ``run.meta`` with ``name``,
    ``sample_tokens`` and ``forecast`` (modes, steps) set from the run."""
    from fsbench.runs import StagedRun, check_name, publication
    from fsbench.runs.workspace import workspace

    check_name(name)
    ws = workspace(work)
    pred, meta = _predictions(run, f"run {name}", name)
    with ws.lock("fsbench write_run", reentrant=True), publication(ws) as pub:
        StagedRun(pub, name, pred, meta)
    return ws.run(name)


def score(work: Path | str | Workspace, runs: str | Iterable[str] = (), profile: str | Path | Profile = "foresight",
          compare: str | None = None, bootstrap: int = 1000, *, seed: int = 0, missing_samples_empty: bool = False,
          breakdowns: bool = True, strict: bool = False, pred: Path | str | None = None, name: str | None = None,
          pred_format: str | None = None, allow_pickle: bool = False, progress: bool = False) -> Scores:
    """``fsbench score``: score ``runs`` (names under WORK/runs) under ``profile`` (a preset
    name, a profile .json or a :class:`~fsbench.eval.profiles.Profile`) and write
    WORK/scores/PROFILE/NAME/ for each; with ``compare`` (a baseline run) also the comparison
    (``runs`` default: every run), resampled ``bootstrap`` times with ``seed``. ``pred`` and
    ``name``: first import the results file ``pred`` (of ``pred_format``, default a submission
    or ``.parquet``) as run ``name``. Every keyword is the CLI option of that name. Everything
    is scored before anything is written, and published together."""
    from fsbench.eval.score import ScoreOptions, score_command

    options = ScoreOptions(profile=_profile(profile), missing_samples_empty=missing_samples_empty,
                           breakdowns=breakdowns, strict=strict)
    result = score_command(work, options, pred_file=None if pred is None else Path(pred), name=name,
                           pred_format=pred_format, allow_pickle=allow_pickle,
                           runs=(runs,) if isinstance(runs, str) else tuple(runs), baseline=compare,
                           resamples=bootstrap, seed=seed, progress=progress)
    return _scores([s for s, _ in result.scored], options.profile, result.comparison, result.folder)


def evaluate(work: Path | str | Workspace, run: Run, profile: str | Path | Profile = "foresight", *,
             name: str = "run", missing_samples_empty: bool = False, strict: bool = False) -> Scores:
    """Score ``run`` in memory against WORK/gt under ``profile`` and write nothing: the numbers
    :func:`score` writes for the same run (``Scores.summary(name)``, ``.detection``,
    ``.forecast``), checked as :func:`write_run` checks a run. For a training loop's validation."""
    from fsbench.eval.score import ScoreOptions, compute_scores
    from fsbench.runs.workspace import workspace

    ws = workspace(work)
    ws.require_gt()
    options = ScoreOptions(profile=_profile(profile), missing_samples_empty=missing_samples_empty, strict=strict)
    pred, meta = _predictions(run, f"run {name}", name)
    return _scores([compute_scores(ws, name, pred, meta, options)], options.profile, None, None)


def _profile(profile: str | Path | Profile) -> Profile:
    from fsbench.eval.profiles import Profile, load_profile

    return profile if isinstance(profile, Profile) else load_profile(str(profile))


def _scores(scored: list[RunScores], profile: Profile, comparison: Any, folder: Path | None) -> Scores:
    """:class:`Scores` of scored runs: the rows their detection.parquet and forecast.parquet hold."""
    import pyarrow as pa

    from fsbench.eval.detection.evaluate import detection_rows
    from fsbench.eval.score import run_table

    def frame(tables: list[pa.Table]) -> pd.DataFrame:
        return pa.concat_tables(tables, promote_options="default").to_pandas() if tables \
            else run_table([], "", profile.name).to_pandas()

    det = [run_table(detection_rows(s.detection), s.name, profile.name) for s in scored if s.detection is not None]
    fc = [run_table(s.forecast.rows, s.name, profile.name) for s in scored if s.forecast is not None]
    return Scores(frame(det), frame(fc), None if comparison is None else comparison.to_pandas(), profile,
                  {s.name: s for s in scored}, folder)


def _predictions(run: Run, where: str, name: str) -> tuple[Predictions, dict[str, Any]]:
    """``run`` as the :class:`~fsbench.runs.Predictions` an imported table gives, checked by the
    same reader (:func:`fsbench.runs.tables.predictions_from_table`), and the meta.json it is
    written with; DataError naming ``where``, the box and the field for anything it refuses."""
    import json

    import numpy as np
    import orjson
    import pandas as pd
    import pyarrow as pa

    from fsbench.errors import DataError
    from fsbench.runs.store import META_OPTIONS
    from fsbench.runs.tables import FORECAST_SHAPE_KEY, predictions_from_table
    from fsbench.version import __version__

    if not isinstance(run, Run) or not isinstance(run.boxes, pd.DataFrame) or not isinstance(run.meta, dict):
        raise DataError(f"{where}: expected a fsbench.Run with a pandas DataFrame of boxes and a meta dict")
    inline = [c for c in ("trajs", "trajs_prob") if c in run.boxes.columns]
    if inline:
        raise DataError(f"{where}: boxes has columns {inline}; forecasts go in Run.trajs and Run.probs")
    if (run.trajs is None) != (run.probs is None):
        raise DataError(f"{where}: trajs and probs go together (both arrays, or both None for no forecasts)")
    try:
        # NaN stays a number (an unknown velocity is NaN); pandas' own conversion would make it null
        table = pa.table({str(c): pa.array(col.to_numpy(), from_pandas=False) if col.dtype.kind == "f"
                          else pa.array(col) for c, col in run.boxes.items()})
    except (pa.ArrowException, TypeError, ValueError) as exc:
        raise DataError(f"{where}: boxes does not convert to the predictions table: {exc}") from None
    n = len(run.boxes)
    if run.trajs is not None and run.probs is not None:
        try:
            trajs, probs = np.asarray(run.trajs, np.float64), np.asarray(run.probs, np.float64)
        except (TypeError, ValueError) as exc:
            raise DataError(f"{where}: trajs and probs must be arrays of numbers: {exc}") from None
        if trajs.ndim != 4 or trajs.shape[0] != n or trajs.shape[3] != 2 or 0 in trajs.shape:
            raise DataError(f"{where}: trajs has shape {trajs.shape}; it must be (n, M, T, 2) with n = {n} boxes "
                            "and M, T >= 1")
        if probs.shape != trajs.shape[:2]:
            raise DataError(f"{where}: probs has shape {probs.shape}; it must be (n, M) = {trajs.shape[:2]}, "
                            "as trajs")
        m, t = trajs.shape[1:3]
        table = table.append_column("trajs", pa.FixedSizeListArray.from_arrays(pa.array(trajs.reshape(-1)), 2 * m * t))
        table = table.append_column("trajs_prob", pa.FixedSizeListArray.from_arrays(pa.array(probs.reshape(-1)), m))
        table = table.replace_schema_metadata({FORECAST_SHAPE_KEY: json.dumps({"modes": int(m), "steps": int(t)})})
    tokens = run.meta.get("sample_tokens")
    if tokens is not None and "sample_token" in run.boxes.columns:  # the run's empty samples kept, new ones added
        tokens = list(dict.fromkeys([*tokens, *run.boxes["sample_token"].astype(str)]))
    submission_meta = run.meta.get("submission_meta", {})
    if not isinstance(submission_meta, dict):
        raise DataError(f"{where}: meta['submission_meta'] must be a dict")
    pred = predictions_from_table(table, Path(where), tokens, submission_meta)
    meta = {"fsbench_version": __version__, "kind": "written"} if not run.meta else dict(run.meta)
    meta |= {"name": name, "sample_tokens": pred.sample_tokens}
    if pred.trajs is None:
        meta.pop("forecast", None)
    else:
        meta["forecast"] = {**run.meta.get("forecast", {}), "modes": int(pred.trajs.shape[1]),
                            "steps": int(pred.trajs.shape[2])}
    try:
        orjson.dumps(meta, option=META_OPTIONS)
    except TypeError as exc:
        raise DataError(f"{where}: meta does not serialise as JSON: {exc}") from None
    return pred, meta
