"""The run table (``WORK/runs/NAME/predictions.parquet``) and Parquet predictions inputs.

One row per box in input order: ``sample_token``, ``translation_{x,y,z}``, ``size_{w,l,h}``,
``rotation_{w,x,y,z}``, ``velocity_{x,y}``, ``detection_name``, ``detection_score``,
``attribute_name``, optionally ``num_pts`` and ``track_id`` (int64, -1 or null for untracked boxes;
written for models that track, read back, ignored by scoring), and with forecasts ``trajs`` (FixedSizeBinary of
2 M T little-endian float64 per row, or a FixedSizeList<double>) and ``trajs_prob``
(FixedSizeList<double> of M). A Parquet file given to ``--pred`` / ``--detections`` is read by
the same code and checked like a submission JSON (:func:`fsbench.runs.predictions.check_values`),
column types and nulls first.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Final

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from fsbench.errors import DataError
from fsbench.io.parquet import open_parquet, read_table
from fsbench.nuscenes.categories import ATTRIBUTES, DETECTION_CLASSES
from fsbench.runs.predictions import NO_ATTRIBUTE, NO_NUM_PTS, Predictions, check_values

FORECAST_FRAME_KEY: Final[str] = "fsbench.forecast_frame"
"""Parquet schema metadata key that declares the frame of the forecasts of a predictions table
given to ``--pred`` (a submission JSON declares it in ``meta.forecast_frame``)."""
FORECAST_SHAPE_KEY: Final[str] = "fsbench.forecast_shape"
"""Parquet schema metadata key of a run table with forecasts: ``{"modes": M, "steps": T}``."""
TRAJS_ROW_GROUP_ROWS: Final[int] = 1 << 17
"""Rows per row group of a run table with forecasts (read group by group into one array)."""
VECTORS: Final[tuple[tuple[str, str], ...]] = (("translation", "xyz"), ("size", "wlh"), ("rotation", "wxyz"),
                                               ("velocity", "xy"))
"""The vector fields of :class:`Predictions` and the components of their columns (``size_w``, ...)."""
NUMBER_COLUMNS: Final[tuple[str, ...]] = (*(f"{f}_{c}" for f, comps in VECTORS for c in comps), "detection_score")
STRING_COLUMNS: Final[tuple[str, ...]] = ("sample_token", "detection_name", "attribute_name")
PREDICTION_COLUMNS: Final[tuple[str, ...]] = ("sample_token", *NUMBER_COLUMNS[:-1], "detection_name",
                                              "detection_score", "attribute_name")
DICTIONARY_COLUMNS: Final[list[str]] = ["sample_token", "detection_name", "attribute_name"]


def predictions_table(pred: Predictions) -> pa.Table:
    """The predictions as the run table (one row per box, input order)."""
    cols: dict[str, Any] = {"sample_token": pa.array(pred.sample_tokens, pa.string()).take(pa.array(pred.sample))}
    for field, comps in VECTORS:
        for i, c in enumerate(comps):
            cols[f"{field}_{c}"] = getattr(pred, field)[:, i]
    cols["detection_name"] = pa.array(DETECTION_CLASSES).take(pa.array(pred.detection_class))
    cols["detection_score"] = pred.score
    attrs = pa.array(list(ATTRIBUTES) + [""])
    cols["attribute_name"] = attrs.take(pa.array(np.where(pred.attribute == NO_ATTRIBUTE, len(ATTRIBUTES),
                                                          pred.attribute)))
    cols["num_pts"] = pa.array(pred.num_pts, pa.int64())
    if pred.track_id is not None:
        cols["track_id"] = pa.array(np.asarray(pred.track_id, np.int64), pa.int64())
    if pred.trajs is None or pred.trajs_prob is None:
        return pa.table(cols)
    n, m, t = pred.trajs.shape[:3]
    raw = np.ascontiguousarray(pred.trajs, dtype="<f8")  # (P, M, T, 2) row-major: 16 x M x T bytes per box
    cols["trajs"] = pa.FixedSizeBinaryArray.from_buffers(pa.binary(m * t * 2 * 8), n, [None, pa.py_buffer(raw)])
    cols["trajs_prob"] = pa.FixedSizeListArray.from_arrays(pa.array(pred.trajs_prob.reshape(-1)), m)
    return pa.table(cols, metadata={FORECAST_SHAPE_KEY: json.dumps({"modes": m, "steps": t})})


def read_predictions_parquet(path: Path) -> Predictions:
    """A Parquet predictions table given as an input (``--pred``, ``--detections``); its schema
    metadata may declare the forecasts' frame (:data:`FORECAST_FRAME_KEY`)."""
    table = read_table(path)
    frame = (table.schema.metadata or {}).get(FORECAST_FRAME_KEY.encode())
    return predictions_from_table(table, Path(path), None, {} if frame is None else {"forecast_frame": frame.decode()})


def read_run_table(path: Path, sample_tokens: list[str] | None, meta: dict[str, Any], hint: str = "") -> Predictions:
    """The predictions of a run table (``trajs`` stored as FixedSizeBinary read group by group)."""
    with open_parquet(path, hint) as pf:
        schema, trajs = pf.schema_arrow, None
        if "trajs" in schema.names and pa.types.is_fixed_size_binary(schema.field("trajs").type):
            trajs = read_binary_trajs(pf, path)
            table = pf.read(columns=[c for c in schema.names if c != "trajs"]).replace_schema_metadata(schema.metadata)
        else:
            table = pf.read()
    return predictions_from_table(table, path, sample_tokens, meta, trajs_values=trajs)


def read_binary_trajs(pf: pq.ParquetFile, path: Path) -> np.ndarray:
    """The ``trajs`` column of a run table (FixedSizeBinary of little-endian float64, 2 M T
    values per row) as one (rows, 2 M T) array, read row group by row group: one copy, and never
    the whole column as an Arrow table next to it."""
    width = pf.schema_arrow.field("trajs").type.byte_width
    if width % 8:
        raise DataError(f"{path}: column trajs holds {width} bytes per row, not float64 values")
    out = np.empty((pf.metadata.num_rows, width // 8), dtype=np.float64)
    lo = 0
    for g in range(pf.num_row_groups):
        col = pf.read_row_group(g, columns=["trajs"]).column(0)
        if col.null_count:
            raise DataError(f"{path}: column trajs has {col.null_count} null rows")
        for chunk in col.chunks:
            out[lo:lo + len(chunk)] = _binary_rows(chunk)
            lo += len(chunk)
    return out


def _binary_rows(arr: pa.FixedSizeBinaryArray) -> np.ndarray:
    """(rows, byte width / 8) float64: the values of a FixedSizeBinary array of little-endian float64."""
    per_row = arr.type.byte_width // 8
    values = np.frombuffer(arr.buffers()[1], dtype="<f8", count=(arr.offset + len(arr)) * per_row)
    return values.reshape(-1, per_row)[arr.offset:]


def _check_columns(table: pa.Table, path: Path) -> None:
    """Column presence, types and nulls (values are checked with the JSON's rules afterwards)."""
    missing = [c for c in PREDICTION_COLUMNS if c not in table.column_names]
    if missing:
        raise DataError(f"{path}: missing columns {missing}; a predictions table has {list(PREDICTION_COLUMNS)} "
                        "(and optionally num_pts, trajs, trajs_prob)")
    kinds = [(c, "number", lambda t: pa.types.is_floating(t) or pa.types.is_integer(t)) for c in NUMBER_COLUMNS]
    kinds += [(c, "string", lambda t: pa.types.is_string(t) or pa.types.is_large_string(t)
               or (pa.types.is_dictionary(t) and pa.types.is_string(t.value_type))) for c in STRING_COLUMNS]
    if "num_pts" in table.column_names:
        kinds.append(("num_pts", "integer", pa.types.is_integer))
    if "track_id" in table.column_names and not pa.types.is_integer(table.column("track_id").type) \
            and not pa.types.is_null(table.column("track_id").type):
        raise DataError(f"{path}: column track_id must hold integers (-1 or null for untracked boxes), found "
                        f"{table.column('track_id').type}")
    for name, kind, ok in kinds:
        col = table.column(name)
        if not ok(col.type):
            raise DataError(f"{path}: column {name} must hold {kind}s, found {col.type}")
        if col.null_count:
            row = int(np.argmax(col.is_null().to_numpy(zero_copy_only=False)))
            raise DataError(f"{path}: row {row} column {name} is null")


def predictions_from_table(table: pa.Table, path: Path, sample_tokens: list[str] | None,
                           meta: dict[str, Any], trajs_values: np.ndarray | None = None) -> Predictions:
    """Predictions from a table in the runs' predictions.parquet layout, checked as a submission
    JSON is; ``sample_tokens`` lists the samples (empty ones included), default: those with boxes."""
    _check_columns(table, path)
    tok_col = table.column("sample_token").cast(pa.string())
    tokens = list(sample_tokens or pc.unique(tok_col).to_pylist())  # (in the order of first appearance)
    s = pc.index_in(tok_col, value_set=pa.array(tokens, pa.string()))
    if s.null_count:
        row = int(np.argmax(s.is_null().to_numpy(zero_copy_only=False)))
        raise DataError(f"{path}: row {row} sample_token {tok_col[row].as_py()!r} is not in the run's sample_tokens list")

    def col(n: str) -> np.ndarray:
        return table.column(n).combine_chunks().to_numpy(zero_copy_only=False)

    names = table.column("detection_name").cast(pa.string())
    cls = pc.index_in(names, value_set=pa.array(DETECTION_CLASSES))
    if cls.null_count:
        bad = names.filter(cls.is_null())[0].as_py()
        raise DataError(f"{path}: detection_name {bad!r} is not a detection class; known: {', '.join(DETECTION_CLASSES)}")
    attr_names = table.column("attribute_name").cast(pa.string())
    attr = pc.index_in(attr_names, value_set=pa.array(ATTRIBUTES))
    unknown = pc.and_(attr.is_null(), pc.not_equal(attr_names, ""))
    if pc.any(unknown).as_py():
        bad = attr_names.filter(unknown)[0].as_py()
        raise DataError(f"{path}: attribute_name {bad!r} is not a nuScenes attribute; known: '', {', '.join(ATTRIBUTES)}")
    num_pts = _int64_column(table, "num_pts", path) if "num_pts" in table.column_names \
        else np.full(table.num_rows, NO_NUM_PTS)
    track_id = _int64_column(table, "track_id", path) if "track_id" in table.column_names else None
    pred = Predictions(
        sample_tokens=tokens, sample=s.combine_chunks().to_numpy(zero_copy_only=False).astype(np.int64),
        **{f: np.stack([col(f"{f}_{c}") for c in comps], 1).astype(np.float64) for f, comps in VECTORS},
        detection_class=cls.combine_chunks().to_numpy(zero_copy_only=False).astype(np.int64),
        score=col("detection_score").astype(np.float64),
        attribute=attr.fill_null(NO_ATTRIBUTE).combine_chunks().to_numpy(zero_copy_only=False).astype(np.int64),
        num_pts=num_pts, meta=meta, track_id=track_id, **_forecast_columns(table, path, trajs_values))
    check_values(pred, lambda row, field: f"{path}: row {row} {field}")
    return pred


def _int64_column(table: pa.Table, name: str, path: Path) -> np.ndarray:
    """An integer column as int64 (null: -1), DataError naming the first row whose value int64
    cannot hold (a uint64 beyond 2**63 - 1 is refused, never wrapped)."""
    col = table.column(name)
    if pa.types.is_unsigned_integer(col.type) and col.type.bit_width == 64 and len(col):
        too_big = pc.greater(col, pa.scalar(2**63 - 1, pa.uint64())).fill_null(False)
        if pc.any(too_big).as_py():
            row = int(np.argmax(too_big.to_numpy(zero_copy_only=False)))
            raise DataError(f"{path}: row {row} {name} {col[row].as_py()} does not fit the schema's int64 "
                            f"(at most {2**63 - 1})")
    return col.cast(pa.int64()).fill_null(-1).combine_chunks().to_numpy(zero_copy_only=False).astype(np.int64)


def _fixed_size_values(table: pa.Table, name: str, path: Path) -> tuple[np.ndarray, int]:
    """The values (rows * size,) of a FixedSizeList<double> column (zero-copy when it is one
    chunk without nulls) and its list size."""
    col = table.column(name)
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        lengths = np.unique(pc.list_value_length(col).to_numpy(zero_copy_only=False))
        if len(lengths) > 1 or col.null_count:
            raise DataError(f"{path}: column {name} must be a FixedSizeList<double> (lists of one length, no "
                            f"nulls); found lists of lengths {lengths[:5].tolist()}")
        col = col.cast(pa.list_(col.type.value_type, int(lengths[0]) if len(lengths) else 1))
    if pa.types.is_fixed_size_binary(col.type) and col.type.byte_width % 8 == 0:  # a run's trajs
        if col.null_count:
            raise DataError(f"{path}: column {name} has {col.null_count} null rows")
        return _binary_rows(col.combine_chunks()).reshape(-1).astype(np.float64), col.type.byte_width // 8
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
    """trajs (P, M, T, 2) and trajs_prob (P, M) from the run table's columns; M and T from the
    schema metadata key :data:`FORECAST_SHAPE_KEY` (else M = the trajs_prob list size, T = the
    trajs list size / 2M). Finiteness is checked with the other values."""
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
        try:
            declared = json.loads(shape)
            steps = int(declared["steps"]) if isinstance(declared, dict) else -1
        except (ValueError, KeyError, TypeError):
            raise DataError(f"{path}: schema metadata {FORECAST_SHAPE_KEY} is not {{\"modes\": M, \"steps\": T}}: "
                            f"{shape[:80]!r}") from None
        if declared.get("modes") != m or size != 2 * m * steps:
            raise DataError(f"{path}: {FORECAST_SHAPE_KEY} says {declared} but trajs holds {size} and trajs_prob "
                            f"{m} values per row")
    if m < 1 or size % (2 * m) or size == 0:
        raise DataError(f"{path}: trajs holds {size} values per row, not M x T x 2 for the M = {m} of trajs_prob")
    n, t = table.num_rows, size // (2 * m)
    return {"trajs": trajs.reshape(n, m, t, 2), "trajs_prob": prob.reshape(n, m)}
