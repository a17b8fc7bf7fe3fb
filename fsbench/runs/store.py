"""Reading predictions inputs and reading / writing runs (``WORK/runs/NAME/``).

A run is written in two steps so that nothing is lost when a command fails: :class:`StagedRun`
encodes the table into a new version of the run in a :class:`~fsbench.runs.publish.Publication`
(in a thread, while the caller goes on validating and scoring), and the publication makes it
``WORK/runs/NAME``, with whatever else it stages (the run's scores, a comparison), in one
rename once everything has been checked. An unpublished stage is removed.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import orjson

from fsbench.version import __version__
from fsbench.errors import DataError
from fsbench.io.atomic import atomic_write_bytes
from fsbench.io.parquet import write_table
from fsbench.nuscenes.jsonio import sha256_of
from fsbench.runs.predictions import Predictions
from fsbench.runs.publish import Publication, publication
from fsbench.runs.submission import read_submission
from fsbench.runs.tables import (
    DICTIONARY_COLUMNS,
    TRAJS_ROW_GROUP_ROWS,
    predictions_table,
    read_predictions_parquet,
    read_run_table,
)
from fsbench.runs.workspace import Workspace, check_name, workspace
from fsbench.threads import Task
from fsbench.timing import stopwatch

log = logging.getLogger(__name__)

META_OPTIONS = orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY


def read_predictions(path: Path, max_boxes_per_sample: int = 500, *, tracking: bool = False
                     ) -> tuple[Predictions, str]:
    """A predictions input (a submission JSON, or a ``.parquet`` predictions table) and the
    sha256 of its bytes (hashed in a thread while it is parsed); with ``tracking`` a JSON file
    is a tracking submission (:mod:`fsbench.runs.tracking_submission`)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path} does not exist (a nuScenes detection submission JSON or a .parquet "
                        "predictions table)")
    with Task("sha256", sha256_of, path) as digest, stopwatch(log, f"reading {path}"):
        if path.suffix == ".parquet":
            pred = read_predictions_parquet(path)
        elif tracking:
            from fsbench.runs.tracking_submission import read_tracking_submission

            pred = read_tracking_submission(path, max_boxes_per_sample)
        else:
            pred = read_submission(path, max_boxes_per_sample)
        return pred, digest.result()


def imported_meta(name: str, source: Path, sha256: str, pred: Predictions) -> dict[str, Any]:
    """The meta.json of a run imported from a results file."""
    meta: dict[str, Any] = {"fsbench_version": __version__, "name": name, "kind": "imported",
                            "source": {"path": str(source), "sha256": sha256}, "submission_meta": pred.meta,
                            "frame": "global", "sample_tokens": pred.sample_tokens}
    if pred.trajs is not None:
        meta["forecast"] = {"modes": int(pred.trajs.shape[1]), "steps": int(pred.trajs.shape[2])}
    if "forecast_frame" in pred.meta:
        meta["forecast_frame"] = pred.meta["forecast_frame"]
    return meta


class StagedRun:
    """A run being written, in a thread, into a publication's new version of WORK/runs/NAME (see
    the module docstring); the publication waits for it before it publishes."""

    def __init__(self, pub: Publication, name: str, pred: Predictions, meta: dict[str, Any]) -> None:
        self.folder = pub.run(name)
        self._written = Task("run-write", self._write, pred, meta)
        pub.track(self._written)

    def _write(self, pred: Predictions, meta: dict[str, Any]) -> None:
        with stopwatch(log, "writing the run"):
            write_table(predictions_table(pred), self.folder / "predictions.parquet",
                        dictionary=DICTIONARY_COLUMNS, row_group_rows=TRAJS_ROW_GROUP_ROWS)
            write_meta(self.folder, meta)


def write_meta(folder: Path, meta: dict[str, Any]) -> None:
    """``folder/meta.json`` (indented, numpy values as numbers)."""
    atomic_write_bytes(Path(folder) / "meta.json", orjson.dumps(meta, option=META_OPTIONS))


def import_run(work: Path | Workspace, name: str, source: Path, max_boxes_per_sample: int = 500) -> Predictions:
    """Read a results file (a submission JSON or a ``.parquet`` predictions table) and write it
    as WORK/runs/NAME/ (published atomically) before returning its predictions."""
    ws = workspace(work)
    check_name(name)
    pred, sha256 = read_predictions(source, max_boxes_per_sample)
    with publication(ws) as pub:
        StagedRun(pub, name, pred, imported_meta(name, source, sha256, pred))
    return pred


def read_run(work: Path | Workspace, name: str) -> tuple[Predictions, dict[str, Any]]:
    """The predictions of WORK/runs/NAME/ and its meta.json."""
    folder, meta = workspace(work).run_meta(name)
    tokens = meta.get("sample_tokens")
    submission_meta = meta.get("submission_meta", {})
    if tokens is not None and not (isinstance(tokens, list) and all(isinstance(t, str) for t in tokens)):
        raise DataError(f"{folder / 'meta.json'}: sample_tokens must be a list of strings; re-import or re-run it")
    if not isinstance(submission_meta, dict):
        raise DataError(f"{folder / 'meta.json'}: submission_meta must be an object; re-import or re-run it")
    with stopwatch(log, f"reading run {name}"):
        pred = read_run_table(folder / "predictions.parquet", tokens, submission_meta, hint="re-import or re-run it")
    return pred, meta
