"""``fsbench score``: import a results file as a run, score runs, write WORK/scores/NAME/.

Runs live under WORK/runs/NAME/ (predictions.parquet + meta.json, docs/formats.md); scores of a
run under WORK/scores/NAME/: metrics_summary.json and metrics_details.json (the devkit's
layout), detection.parquet, breakdown.parquet, matches.parquet, pr_curves.png, meta.json.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import logging
import re
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, TypeVar

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.parquet as pq

import fsbench
from fsbench.errors import ConfigError, DataError
from fsbench.eval.detection.config import DetectionConfig
from fsbench.eval.detection.evaluate import (
    DetectionResult,
    EvalGroundTruth,
    detection_rows,
    distance_breakdown,
    evaluate,
    load_ground_truth,
    recall_breakdowns,
)
from fsbench.eval.detection.render import pr_curves_png
from fsbench.eval.detection.submission import (
    NO_ATTRIBUTE,
    Predictions,
    read_submission_hashed,
)
from fsbench.eval.forecast.frames import ForecastFrame, parse_frame, to_global
from fsbench.eval.profiles import DEFAULT_PROFILE, Profile, load_profile
from fsbench.io.atomic import atomic_directory, atomic_write_bytes
from fsbench.io.parquet import read_table, write_table
from fsbench.nuscenes.categories import ATTRIBUTES, DETECTION_CLASSES
from fsbench.nuscenes.jsonio import sha256_of
from fsbench.timing import stopwatch

T = TypeVar("T")

if TYPE_CHECKING:  # the forecast modules (scipy) are imported when a run has forecasts
    from fsbench.eval.forecast.evaluate import ForecastResult

log = logging.getLogger(__name__)

RUNS_DIR: Final[str] = "runs"
SCORES_DIR: Final[str] = "scores"
_NAME: Final = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def check_name(name: str) -> str:
    if not _NAME.match(name):
        raise ConfigError(f"run name {name!r}: use letters, digits, '_', '-' and '.', starting with a letter or digit")
    return name


# ---------------------------------------------------------------------------- runs
def predictions_table(pred: Predictions) -> pa.Table:
    """The predictions as the run table (one row per box, submission order)."""
    cols: dict[str, Any] = {"sample_token": pa.array(pred.sample_tokens, pa.string()).take(pa.array(pred.sample))}
    for i, c in enumerate("xyz"):
        cols[f"translation_{c}"] = pred.translation[:, i]
    for i, c in enumerate("wlh"):
        cols[f"size_{c}"] = pred.size[:, i]
    for i, c in enumerate("wxyz"):
        cols[f"rotation_{c}"] = pred.rotation[:, i]
    cols["velocity_x"], cols["velocity_y"] = pred.velocity[:, 0], pred.velocity[:, 1]
    cols["detection_name"] = pa.array(DETECTION_CLASSES).take(pa.array(pred.detection_class))
    cols["detection_score"] = pred.score
    attrs = pa.array(list(ATTRIBUTES) + [""])
    cols["attribute_name"] = attrs.take(pa.array(np.where(pred.attribute == NO_ATTRIBUTE, len(ATTRIBUTES),
                                                          pred.attribute)))
    cols["num_pts"] = pa.array(pred.num_pts, pa.int64())
    if pred.trajs is None:
        return pa.table(cols)
    n, m, t = pred.trajs.shape[:3]
    raw = np.ascontiguousarray(pred.trajs, dtype="<f8")  # (P, M, T, 2) row-major: 16 x M x T bytes per box
    cols["trajs"] = pa.FixedSizeBinaryArray.from_buffers(pa.binary(m * t * 2 * 8), n, [None, pa.py_buffer(raw)])
    cols["trajs_prob"] = pa.FixedSizeListArray.from_arrays(pa.array(pred.trajs_prob.reshape(-1)), m)
    return pa.table(cols, metadata={FORECAST_SHAPE_KEY: json.dumps({"modes": m, "steps": t})})


def import_run(work: Path, name: str, source: Path, max_boxes_per_sample: int = 500) -> Predictions:
    """Read a nuScenes submission JSON (or a ``.parquet`` table in the runs' predictions layout)
    and write it as WORK/runs/NAME/ (atomically) before returning."""
    pred, _meta, written = start_import(work, name, source, max_boxes_per_sample)
    written.result()
    return pred


def start_import(work: Path, name: str, source: Path, max_boxes_per_sample: int = 500,
                 on_parse_start: Callable[[], object] | None = None
                 ) -> tuple[Predictions, dict[str, Any], concurrent.futures.Future[None]]:
    """Read ``source`` (as :func:`import_run`) and start writing WORK/runs/NAME/ in a thread:
    the predictions, the run's meta.json content, and the future of the write (its
    ``result()`` re-raises a failure; the run directory appears whole or not at all). Parquet
    encoding releases the GIL, so scoring can go on meanwhile. ``on_parse_start``: called
    when the reading leaves the GIL to pyarrow (see :func:`read_submission_hashed`)."""
    check_name(name)
    pool = concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="fsbench-import")
    digest: concurrent.futures.Future[str | None] = concurrent.futures.Future()
    try:
        with stopwatch(log, f"reading {source}"):
            if Path(source).suffix == ".parquet":
                digest = pool.submit(sha256_of, Path(source))  # hashlib releases the GIL: overlaps the reading
                if on_parse_start is not None:
                    on_parse_start()
                table = read_table(source)
                frame = (table.schema.metadata or {}).get(FORECAST_FRAME_KEY.encode())
                pred = predictions_from_table(table, Path(source), None,
                                              {} if frame is None else {"forecast_frame": frame.decode()})
            else:
                pred, sha = read_submission_hashed(source, max_boxes_per_sample, on_parse_start=on_parse_start)
                digest.set_result(sha)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    meta = {"fsbench_version": fsbench.__version__, "name": name, "kind": "imported",
            "source": {"path": str(source), "sha256": None}, "submission_meta": pred.meta,
            "frame": "global", "sample_tokens": pred.sample_tokens}
    if pred.trajs is not None:
        meta["forecast"] = {"modes": int(pred.trajs.shape[1]), "steps": int(pred.trajs.shape[2])}
    if isinstance(pred.meta, dict) and "forecast_frame" in pred.meta:
        meta["forecast_frame"] = pred.meta["forecast_frame"]

    def write() -> None:
        with stopwatch(log, "writing the run"), atomic_directory(Path(work) / RUNS_DIR / name, overwrite=True) as tmp:
            write_table(predictions_table(pred), tmp / "predictions.parquet",
                        dictionary=["sample_token", "detection_name", "attribute_name"],
                        row_group_rows=TRAJS_ROW_GROUP_ROWS)
            meta["source"]["sha256"] = digest.result()
            atomic_write_bytes(tmp / "meta.json", orjson.dumps(meta, option=orjson.OPT_INDENT_2))

    written = pool.submit(write)
    pool.shutdown(wait=False)
    return pred, meta, written


def read_run(work: Path, name: str) -> tuple[Predictions, dict[str, Any]]:
    """The predictions of WORK/runs/NAME/ and its meta.json."""
    folder = Path(work) / RUNS_DIR / check_name(name)
    if not folder.is_dir():
        known = sorted(p.name for p in (Path(work) / RUNS_DIR).glob("*") if p.is_dir())
        raise DataError(f"{folder} does not exist; runs under {Path(work) / RUNS_DIR}: "
                        f"{', '.join(known) if known else 'none'} (import one with --pred FILE --name NAME)")
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{folder / 'meta.json'}: missing or not valid JSON: {exc}") from None
    path = folder / "predictions.parquet"
    hint = "re-import or re-run it"
    with stopwatch(log, f"reading run {name}"):
        schema = read_schema(path, hint=hint)
        trajs = None
        if "trajs" in schema.names and pa.types.is_fixed_size_binary(schema.field("trajs").type):
            trajs = read_binary_trajs(path)
            table = read_table(path, hint=hint, columns=[c for c in schema.names if c != "trajs"])
            table = table.replace_schema_metadata(schema.metadata)
        else:
            table = read_table(path, hint=hint)
        return predictions_from_table(table, path, meta.get("sample_tokens"), meta.get("submission_meta", {}),
                                      trajs_values=trajs), meta


TRAJS_ROW_GROUP_ROWS: Final[int] = 1 << 17
"""Rows per row group of a run table with forecasts (read group by group into one array)."""


def read_schema(path: Path, hint: str = "") -> pa.Schema:
    """The Arrow schema of a Parquet file; DataError when it is missing or unreadable."""
    if not Path(path).is_file():
        raise DataError(f"{path} does not exist" + (f"; {hint}" if hint else ""))
    try:
        return pq.read_schema(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise DataError(f"{path} is not a readable Parquet file (corrupt or truncated?): {exc}") from None


def read_binary_trajs(path: Path) -> np.ndarray:
    """The ``trajs`` column of a run table (FixedSizeBinary of little-endian float64, 2 M T
    values per row) as one (rows, 2 M T) array, read row group by row group: one copy, and never
    the whole column as an Arrow table next to it."""
    try:
        pf = pq.ParquetFile(path)
        width = pf.schema_arrow.field("trajs").type.byte_width
        if width % 8:
            raise DataError(f"{path}: column trajs holds {width} bytes per row, not float64 values")
        per_row = width // 8
        out = np.empty((pf.metadata.num_rows, per_row), dtype=np.float64)
        lo = 0
        for g in range(pf.num_row_groups):
            col = pf.read_row_group(g, columns=["trajs"]).column(0)
            if col.null_count:
                raise DataError(f"{path}: column trajs has {col.null_count} null rows")
            for chunk in col.chunks:
                k = len(chunk)
                buf = np.frombuffer(chunk.buffers()[1], dtype="<f8", count=(chunk.offset + k) * per_row)
                out[lo:lo + k] = buf.reshape(-1, per_row)[chunk.offset:]
                lo += k
    except (pa.ArrowInvalid, OSError) as exc:
        raise DataError(f"{path} is not a readable Parquet file (corrupt or truncated?): {exc}") from None
    return out


FORECAST_FRAME_KEY: Final[str] = "fsbench.forecast_frame"
"""Parquet schema metadata key that declares the frame of the forecasts of a predictions table
given to ``--pred`` (a submission JSON declares it in ``meta.forecast_frame``)."""
FORECAST_SHAPE_KEY: Final[str] = "fsbench.forecast_shape"
"""Parquet schema metadata key of a run table with forecasts: ``{"modes": M, "steps": T}``."""
PREDICTION_COLUMNS: Final[tuple[str, ...]] = (
    "sample_token", "translation_x", "translation_y", "translation_z", "size_w", "size_l", "size_h",
    "rotation_w", "rotation_x", "rotation_y", "rotation_z", "velocity_x", "velocity_y", "detection_name",
    "detection_score", "attribute_name")


def predictions_from_table(table: pa.Table, path: Path, sample_tokens: list[str] | None,
                           meta: dict[str, Any], trajs_values: np.ndarray | None = None) -> Predictions:
    """Predictions from a table in the runs' predictions.parquet layout (docs/formats.md);
    ``sample_tokens`` lists the samples (empty ones included), default: those with boxes."""
    missing = [c for c in PREDICTION_COLUMNS if c not in table.column_names]
    if missing:
        raise DataError(f"{path}: missing columns {missing}; a predictions table has {list(PREDICTION_COLUMNS)} "
                        "(and optionally num_pts)")
    tokens = list(sample_tokens or dict.fromkeys(table.column("sample_token").to_pylist()))
    s = pa.compute.index_in(table.column("sample_token"), value_set=pa.array(tokens, pa.string()))
    if s.null_count:
        raise DataError(f"{path}: sample tokens missing from the run's sample_tokens list")

    def col(n: str) -> np.ndarray:
        return table.column(n).combine_chunks().to_numpy(zero_copy_only=False)

    cls = pa.compute.index_in(table.column("detection_name"), value_set=pa.array(DETECTION_CLASSES))
    attr = pa.compute.index_in(table.column("attribute_name"), value_set=pa.array(ATTRIBUTES))
    if cls.null_count:
        bad = table.column("detection_name").filter(cls.is_null())[0].as_py()
        raise DataError(f"{path}: detection_name {bad!r} is not a detection class; known: {', '.join(DETECTION_CLASSES)}")
    attr_names = table.column("attribute_name")
    unknown = pa.compute.and_(attr.is_null(), pa.compute.not_equal(attr_names, ""))
    if pa.compute.any(unknown).as_py():
        bad = attr_names.filter(unknown)[0].as_py()
        raise DataError(f"{path}: attribute_name {bad!r} is not a nuScenes attribute; known: '', {', '.join(ATTRIBUTES)}")
    score = col("detection_score").astype(np.float64)
    if np.any(~np.isfinite(score)) or np.any(score < 0):
        i = int(np.flatnonzero(~np.isfinite(score) | (score < 0))[0])
        raise DataError(f"{path}: row {i} detection_score = {score[i]!r}; scores must be finite and >= 0")
    return Predictions(
        sample_tokens=tokens, sample=s.combine_chunks().to_numpy(zero_copy_only=False).astype(np.int64),
        translation=np.stack([col(f"translation_{c}") for c in "xyz"], 1),
        size=np.stack([col(f"size_{c}") for c in "wlh"], 1),
        rotation=np.stack([col(f"rotation_{c}") for c in "wxyz"], 1),
        velocity=np.stack([col("velocity_x"), col("velocity_y")], 1),
        detection_class=cls.combine_chunks().to_numpy(zero_copy_only=False).astype(np.int64),
        score=score,
        attribute=attr.fill_null(NO_ATTRIBUTE).combine_chunks().to_numpy(zero_copy_only=False).astype(np.int64),
        num_pts=col("num_pts").astype(np.int64) if "num_pts" in table.column_names else np.full(table.num_rows, -1),
        meta=meta, **_forecast_columns(table, path, trajs_values))


def _fixed_size_values(table: pa.Table, name: str, path: Path) -> tuple[np.ndarray, int]:
    """The values (rows * size,) of a FixedSizeList<double> column (zero-copy when it is one
    chunk without nulls) and its list size."""
    col = table.column(name)
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        lengths = np.unique(pa.compute.list_value_length(col).to_numpy(zero_copy_only=False))
        if len(lengths) > 1 or col.null_count:
            raise DataError(f"{path}: column {name} must be a FixedSizeList<double> (lists of one length, no "
                            f"nulls); found lists of lengths {lengths[:5].tolist()}")
        col = col.cast(pa.list_(pa.float64(), int(lengths[0]) if len(lengths) else 1))
    if pa.types.is_fixed_size_binary(col.type) and col.type.byte_width % 8 == 0:  # a run's trajs
        if col.null_count:
            raise DataError(f"{path}: column {name} has {col.null_count} null rows")
        per_row = col.type.byte_width // 8
        arr = col.combine_chunks()
        values = np.frombuffer(arr.buffers()[1], dtype="<f8", count=(arr.offset + len(arr)) * per_row)
        return values[arr.offset * per_row:].astype(np.float64), per_row
    if not pa.types.is_fixed_size_list(col.type) or not (
            pa.types.is_floating(col.type.value_type) or pa.types.is_integer(col.type.value_type)):
        raise DataError(f"{path}: column {name} must be a FixedSizeList<double>, found {col.type}")
    if col.null_count:
        raise DataError(f"{path}: column {name} has {col.null_count} null rows")
    arr = col.chunk(0) if col.num_chunks == 1 else col.combine_chunks()
    values = arr.flatten()
    if values.null_count:
        raise DataError(f"{path}: column {name} has null values")
    if not pa.types.is_float64(values.type):
        values = values.cast(pa.float64())
    return values.to_numpy(zero_copy_only=False), col.type.list_size


def _forecast_columns(table: pa.Table, path: Path, trajs_values: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """trajs (P, M, T, 2) and trajs_prob (P, M) from the run table's FixedSizeList columns; M and
    T from the schema metadata key :data:`FORECAST_SHAPE_KEY` (else M = the trajs_prob list
    size, T = the trajs list size / 2M)."""
    has = [c for c in ("trajs", "trajs_prob") if c in table.column_names or (c == "trajs" and trajs_values is not None)]
    if not has:
        return {}
    if len(has) == 1:
        raise DataError(f"{path}: column {has[0]} without {({'trajs', 'trajs_prob'} - set(has)).pop()}; forecasts "
                        "need both")
    if trajs_values is not None:  # read_binary_trajs
        trajs, size = trajs_values.reshape(-1), trajs_values.shape[1]
    else:
        trajs, size = _fixed_size_values(table, "trajs", path)
    prob, m = _fixed_size_values(table, "trajs_prob", path)
    shape = (table.schema.metadata or {}).get(FORECAST_SHAPE_KEY.encode())
    if shape is not None:
        declared = json.loads(shape)
        if declared.get("modes") != m or size != 2 * m * declared.get("steps", -1):
            raise DataError(f"{path}: {FORECAST_SHAPE_KEY} says {declared} but trajs holds {size} and trajs_prob "
                            f"{m} values per row")
    if m < 1 or size % (2 * m) or size == 0:
        raise DataError(f"{path}: trajs holds {size} values per row, not M x T x 2 for the M = {m} of trajs_prob")
    n, t = table.num_rows, size // (2 * m)
    trajs, prob = trajs.reshape(n, m, t, 2), prob.reshape(n, m)
    bad = ~np.isfinite(trajs).all(axis=(1, 2, 3))
    if bad.any():
        raise DataError(f"{path}: row {int(np.flatnonzero(bad)[0])} trajs holds a NaN or infinite value")
    bad = ~(np.isfinite(prob) & (prob >= 0)).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DataError(f"{path}: row {i} trajs_prob = {prob[i].tolist()}: probabilities must be finite and >= 0")
    return {"trajs": trajs, "trajs_prob": prob}


# ---------------------------------------------------------------------------- scoring
@dataclasses.dataclass(frozen=True)
class ScoreOptions:
    """How to score: the profile (detection settings and forecast protocol) and the input policy."""

    profile: Profile = dataclasses.field(default_factory=lambda: load_profile(DEFAULT_PROFILE))
    missing_samples_empty: bool = False
    breakdowns: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.profile, str):
            object.__setattr__(self, "profile", load_profile(self.profile))

    @property
    def detection(self) -> DetectionConfig:
        return self.profile.detection


@dataclasses.dataclass
class RunScores:
    """The scores of one run: the detection part always, the forecast part when the profile has
    one and the run carries forecasts."""

    detection: DetectionResult
    forecast: ForecastResult | None


def _with_run(rows: list[dict[str, Any]], run: str, profile: str) -> pa.Table:
    table = pa.Table.from_pylist(rows)
    n = table.num_rows
    return table.add_column(0, "profile", pa.array([profile] * n, pa.string())).add_column(
        0, "run", pa.array([run] * n, pa.string()))


def forecast_frame(run_meta: dict[str, Any], source: str) -> ForecastFrame:
    """The frame the run's forecasts are written in, as its meta declares it."""
    value = run_meta.get("forecast_frame", run_meta.get("submission_meta", {}).get("forecast_frame"))
    return parse_frame(value, source)


def _forecast(work: Path, pred: Predictions, run_meta: dict[str, Any], gt: EvalGroundTruth, detection: DetectionResult,
              options: ScoreOptions, source: str) -> ForecastResult | None:
    cfg = options.profile.forecast
    if cfg is None:
        return None
    trajs, prob = getattr(pred, "trajs", None), getattr(pred, "trajs_prob", None)
    if trajs is None or prob is None:
        log.warning("%s: the run has no forecasts (trajs, trajs_prob); profile %s scores its detection part only",
                    source, options.profile.name)
        return None
    from fsbench.eval.forecast.evaluate import (
        evaluate_forecast,
        load_forecast_ground_truth,
    )

    fgt = load_forecast_ground_truth(work, gt)
    _, _, p_sample, p_dist, _ = detection.context  # each box's sample and ego distance, as the detection part found
    frame = forecast_frame(run_meta, source)
    trajs = to_global(trajs, frame, p_sample, pred.translation, fgt.to_sensor, fgt.sensor_origin)
    with stopwatch(log, "forecast metrics"):
        return evaluate_forecast(pred, trajs, prob, p_sample, p_dist, gt, fgt, cfg, dict(options.detection.class_range_m))


def _in_thread(name: str, fn: Callable[..., T], *args: Any) -> concurrent.futures.Future[T]:
    """``fn(*args)`` in a thread of its own (named ``name``); its future."""
    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=name)
    future = pool.submit(fn, *args)
    pool.shutdown(wait=False)
    return future


class GroundTruthLoader:
    """WORK/gt as :func:`load_ground_truth` reads it, loaded once in a thread that starts when
    :meth:`start` is called (e.g. while a submission is parsed) or at the first :meth:`result`."""

    def __init__(self, work: Path) -> None:
        self._work = Path(work)
        self._future: concurrent.futures.Future[EvalGroundTruth] | None = None
        self._lock = threading.Lock()

    def start(self) -> concurrent.futures.Future[EvalGroundTruth]:
        with self._lock:
            if self._future is None:
                self._future = _in_thread("fsbench-gt", load_ground_truth, self._work)
            return self._future

    def result(self) -> EvalGroundTruth:
        """The ground truth (re-raises the loader's error)."""
        return self.start().result()


def score_run(work: Path, name: str, pred: Predictions, run_meta: dict[str, Any], options: ScoreOptions,
              gt: EvalGroundTruth | None = None) -> RunScores:
    """Score ``pred`` (the run NAME) against WORK/gt (``gt``: as :func:`load_ground_truth` reads
    it, when already loaded) under the options' profile and write WORK/scores/NAME/ atomically."""
    work = Path(work)
    profile = options.profile
    if gt is None:
        gt = load_ground_truth(work)
    gt_sha256 = _in_thread("fsbench-gt-sha256", sha256_of, work / "gt" / "boxes.parquet")  # while scoring (no GIL)
    source = str(run_meta.get("source", {}).get("path", name))
    result = evaluate(pred, gt, options.detection, source=source, allow_missing=options.missing_samples_empty)
    fc = _forecast(work, pred, run_meta, gt, result, options, source)
    gt_meta_path = work / "gt" / "meta.json"
    gt_meta = json.loads(gt_meta_path.read_text()) if gt_meta_path.is_file() else {}
    meta = {"fsbench_version": fsbench.__version__, "run": name, "profile": profile.name,
            "profile_version": profile.version, "resolved_profile": profile.to_json(),
            "detection_config": options.detection.to_json(),
            "missing_samples_empty": options.missing_samples_empty,
            "forecast_scored": fc is not None,
            "inputs": {"run": run_meta.get("source", {"path": str(work / RUNS_DIR / name)}),
                       "gt_boxes_sha256": gt_sha256.result(),
                       "gt_split": gt_meta.get("split"), "gt_version": gt_meta.get("version")},
            "matches_thresholds_m": list(options.detection.dist_ths_m),
            "frames": {"translation, ego_dist": "global (ego_dist: 2-D distance to the LIDAR_TOP ego pose)",
                       "forecasts": "global (converted from the run's declared forecast_frame)"}}
    with (stopwatch(log, "writing scores"), atomic_directory(work / SCORES_DIR / name, overwrite=True) as tmp,
          concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="fsbench-scores") as writer):
        # the biggest table is encoded in a thread (releasing the GIL) while the breakdowns are computed
        matches = writer.submit(write_table, result.matches, tmp / "matches.parquet", dictionary=["detection_class"])
        atomic_write_bytes(tmp / "metrics_summary.json",
                           json.dumps(result.summary(pred.meta), indent=2).encode())
        atomic_write_bytes(tmp / "metrics_details.json", json.dumps(result.details(), indent=2).encode())
        write_table(_with_run(detection_rows(result), name, profile.name), tmp / "detection.parquet",
                    dictionary=["run", "profile", "class", "metric"])
        if options.breakdowns:
            rows = distance_breakdown(result, gt) + recall_breakdowns(result, gt)
            write_table(_with_run(rows, name, profile.name), tmp / "breakdown.parquet",
                        dictionary=["run", "profile", "breakdown", "bin", "class", "metric"])
        if fc is not None:
            from fsbench.eval.forecast.breakdown import forecast_breakdown_rows

            write_table(_with_run(fc.rows, name, profile.name), tmp / "forecast.parquet",
                        dictionary=["run", "profile", "class", "level", "metric"])
            write_table(fc.pairs, tmp / "forecast_pairs.parquet", dictionary=["class", "group"])
            write_table(fc.scene_stats, tmp / "forecast_scenes.parquet", dictionary=["unit"])
            for stem, table in fc.resampling.items():
                write_table(table, tmp / f"{stem}.parquet", dictionary=["class"])
            if options.breakdowns:
                write_table(_with_run(forecast_breakdown_rows(fc.pairs), name, profile.name),
                            tmp / "forecast_breakdown.parquet",
                            dictionary=["run", "profile", "breakdown", "bin", "class", "metric"])
            atomic_write_bytes(tmp / "forecast_summary.json", json.dumps(
                {"profile": profile.name, "run": name, "metrics": fc.summary}, indent=2).encode())
        atomic_write_bytes(tmp / "pr_curves.png", pr_curves_png(result.metric_data, options.detection.class_names,
                                                                options.detection.dist_ths_m))
        atomic_write_bytes(tmp / "meta.json", orjson.dumps(meta, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY))
        matches.result()
    return RunScores(result, fc)
