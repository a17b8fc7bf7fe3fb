"""Reading nuScenes JSON tables into columns, fast on tables of the real dataset's size.

Three ways, chosen per file:

- small files: ``orjson`` into records, then columns (this path also produces every error
  message: whenever a faster path meets anything unusual it falls back to it);
- big files: the JSON array of flat records is turned, in place, into a stream of objects (the
  opening and closing brackets and the comma after each record's ``}`` become spaces) that
  ``pyarrow.json`` parses into columns on all cores without creating a Python object per record;
- a selection of the records flagged ``true`` in one boolean field (the key frames of
  sample_data), optionally with a given value in another, or of a few records by token (their
  ego poses): a scan finds the few records needed and only those are parsed.

Only nuScenes tables are read this way: arrays of flat records whose strings hold no braces. A
file that breaks that assumption is detected (brace counts) and read the slow, exact way.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import mmap
import re
from pathlib import Path
from typing import Any, Final

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.json as pj

from fsbench.errors import DataError
from fsbench.nuscenes.schema import VECTOR_COMPONENTS, TableSchema

ARROW_MIN_BYTES: Final[int] = 32 << 20
"""Files at least this big are parsed with pyarrow."""
_OPEN, _CLOSE, _COMMA, _SPACE = ord("{"), ord("}"), ord(","), ord(" ")


@dataclasses.dataclass(frozen=True)
class Selection:
    """Which records and fields of a table to keep.

    ``fields`` None keeps every schema field. ``flag`` keeps only records whose boolean field of
    that name is true (e.g. ``"is_key_frame"``); ``token_in`` keeps records whose token is in the
    set; ``value_in`` = (field, set) keeps records whose string field is in the set. Records that
    a filter drops are not checked for missing fields.
    """

    fields: tuple[str, ...] | None = None
    flag: str | None = None
    token_in: frozenset[str] | None = None
    value_in: tuple[str, frozenset[str]] | None = None

    @property
    def is_everything(self) -> bool:
        return self.fields is None and self.flag is None and self.token_in is None and self.value_in is None


EVERYTHING: Final[Selection] = Selection()


def _label(records: list[Any], i: int) -> str:
    rec = records[i]
    token = rec.get("token") if isinstance(rec, dict) else None
    return f"record {i}" + (f" (token {token})" if isinstance(token, str) else "")


def _vector_ok(v: Any, size: int) -> bool:
    return (isinstance(v, list) and len(v) == size
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v))


def records_to_columns(path: Path, records: Any, schema: TableSchema, selection: Selection) -> dict[str, Any]:
    """Columns of the selected records; DataError naming the record and field otherwise."""
    if not isinstance(records, list):
        raise DataError(f"{path}: expected a JSON array of records, found a {type(records).__name__}")
    for i, rec in enumerate(records):
        if not isinstance(rec, dict):
            raise DataError(f"{path}: {_label(records, i)} is a {type(rec).__name__}, not an object")
    keep = None
    if selection.flag is not None:
        keep = [i for i, r in enumerate(records) if _get(path, records, i, selection.flag) is True]
    for field, wanted in ((("token", selection.token_in),) if selection.token_in is not None else ()) + (
            (selection.value_in,) if selection.value_in is not None else ()):
        rows = keep if keep is not None else range(len(records))
        keep = [i for i in rows if _get(path, records, i, field) in wanted]
    fields = schema.fields if selection.fields is None else selection.fields
    rows = list(range(len(records))) if keep is None else keep
    columns: dict[str, Any] = {}
    for field in fields:
        values = [_get(path, records, i, field) for i in rows]
        if field in schema.vectors:
            comps = VECTOR_COMPONENTS[field]
            for i, v in zip(rows, values):
                if not _vector_ok(v, len(comps)):
                    raise DataError(f"{path}: {_label(records, i)} field '{field}' must be a list of "
                                    f"{len(comps)} numbers, found {v!r}")
            arr = np.asarray(values, dtype=np.float64).reshape(len(values), len(comps))
            for j, comp in enumerate(comps):
                columns[f"{field}_{comp}"] = arr[:, j]
        else:
            columns[field] = values
    return columns


def _get(path: Path, records: list[dict[str, Any]], i: int, field: str) -> Any:
    try:
        return records[i][field]
    except KeyError:
        raise DataError(f"{path}: {_label(records, i)} has no field '{field}'") from None


def _loads(path: Path, data: bytes | bytearray) -> Any:
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON (truncated or corrupt file?): {exc}") from None


def _map(path: Path, writable: bool) -> Any:
    """The bytes of ``path``: a memory map (private copy-on-write when ``writable``)."""
    with open(path, "rb") as fh:
        if path.stat().st_size == 0:
            return bytearray()
        return mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_COPY if writable else mmap.ACCESS_READ)


def sha256_of(path: Path) -> str:
    """sha256 of the file's bytes."""
    data = _map(path, writable=False)
    try:
        return hashlib.sha256(data).hexdigest()
    finally:
        if isinstance(data, mmap.mmap):
            data.close()


def _as_object_stream(buf: bytearray) -> bool:
    """Turn a JSON array of flat records into a whitespace-separated stream of objects, in place.
    False (buffer unchanged) when the content does not look like that."""
    arr = np.frombuffer(buf, dtype=np.uint8)
    start, stop = buf.find(b"["), buf.rfind(b"]")
    if start < 0 or stop < start or buf[:start].strip() or buf[stop + 1:].strip():
        return False
    close = np.flatnonzero(arr == _CLOSE)
    n_open = int(np.count_nonzero(arr == _OPEN))
    if len(close) == 0 or n_open != len(close):
        return False
    after = close[:-1] + 1
    commas = after[arr[after] == _COMMA]
    if len(commas) != len(close) - 1:  # whitespace before a comma, or braces inside strings
        return False
    arr[commas] = _SPACE
    arr[start] = _SPACE
    arr[stop] = _SPACE
    return True


def _arrow_columns(table: pa.Table, schema: TableSchema, fields: tuple[str, ...]) -> dict[str, Any] | None:
    """Columns from a pyarrow table, or None when a field is missing, null or of the wrong
    length somewhere (the exact path then says where)."""
    columns: dict[str, Any] = {}
    for field in fields:
        if field not in table.column_names:
            return None
        col = table.column(field).combine_chunks()
        if col.null_count:
            return None
        if field in schema.vectors:
            comps = VECTOR_COMPONENTS[field]
            if not pa.types.is_list(col.type) or not pa.types.is_floating(col.type.value_type) and not pa.types.is_integer(col.type.value_type):
                return None
            lengths = pc.list_value_length(col)
            if len(col) and (pc.min(lengths).as_py() != len(comps) or pc.max(lengths).as_py() != len(comps)):
                return None
            flat = col.flatten().cast(pa.float64()).to_numpy().reshape(len(col), len(comps))
            for j, comp in enumerate(comps):
                columns[f"{field}_{comp}"] = flat[:, j]
        elif field in schema.lists:
            columns[field] = col.to_pylist()
        elif pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            columns[field] = col.to_pandas()
        elif pa.types.is_integer(col.type) or pa.types.is_floating(col.type) or pa.types.is_boolean(col.type):
            columns[field] = col.to_numpy(zero_copy_only=False)
        else:
            return None
    return columns


_FLAG_CACHE: dict[str, re.Pattern[bytes]] = {}


def _enclosing_record(buf: Any, start: int, end: int) -> bytes | None:
    """The bytes of the flat record around ``buf[start:end]``; None when it is not one."""
    a, b = buf.rfind(b"{", 0, start), buf.find(b"}", end)
    if a < 0 or b < 0:
        return None
    record = buf[a:b + 1]
    if b"}" in record[:-1] or b"{" in record[1:]:
        return None
    return record


def _scan_records(buf: Any, pattern: re.Pattern[bytes], keep) -> list[Any] | None:
    """Parse the records around the matches of ``pattern`` for which ``keep(match, record)``;
    None when the file does not look like an array of flat records (the exact path then reads
    it)."""
    out = []
    for m in pattern.finditer(buf):
        record = _enclosing_record(buf, m.start(), m.end())
        if record is None:
            return None
        verdict = keep(m, record)
        if verdict is None:
            return None
        if verdict:
            try:
                out.append(orjson.loads(record))
            except orjson.JSONDecodeError:
                return None
    return out


def _flagged_records(buf: Any, field: str, value_in: tuple[str, frozenset[str]] | None) -> list[Any] | None:
    """The records of ``buf`` in which ``field`` is ``true`` (and, with ``value_in``, whose other
    string field is in the set)."""
    pat = _FLAG_CACHE.setdefault(field, re.compile(rb'"' + re.escape(field.encode()) + rb'"\s*:\s*true\b'))
    if value_in is None:
        return _scan_records(buf, pat, lambda m, record: True)
    value_pat = re.compile(rb'"' + re.escape(value_in[0].encode()) + rb'"\s*:\s*"([^"]*)"')
    wanted = {v.encode() for v in value_in[1]}

    def keep(m: re.Match[bytes], record: bytes) -> bool | None:
        v = value_pat.search(record)
        return None if v is None else v.group(1) in wanted  # None: the exact path reports it

    return _scan_records(buf, pat, keep)


_TOKEN_PAT: Final = re.compile(rb'"token"\s*:\s*"([^"]*)"')


def _records_with_tokens(buf: Any, wanted: frozenset[str]) -> list[Any] | None:
    """The records of ``buf`` whose ``token`` is in ``wanted``."""
    keys = {t.encode() for t in wanted}
    out = []
    for m in _TOKEN_PAT.finditer(buf):
        if m.group(1) in keys:
            record = _enclosing_record(buf, m.start(), m.end())
            if record is None:
                return None
            try:
                out.append(orjson.loads(record))
            except orjson.JSONDecodeError:
                return None
    return out


class TableReader:
    """Reads nuScenes tables into columns (see the module docstring for the strategy).

    File checksums are computed in a background thread while the tables are parsed; use the
    reader as a context manager (or call :meth:`close`) to stop that thread.
    """

    def __init__(self) -> None:
        self._hashing = cf.ThreadPoolExecutor(1, thread_name_prefix="fsbench-sha256")

    def __enter__(self) -> TableReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._hashing.shutdown(wait=True)

    def read(self, path: Path, schema: TableSchema, selection: Selection = EVERYTHING
             ) -> tuple[dict[str, Any], cf.Future[str]]:
        """Columns of the records of ``path`` that ``selection`` keeps, and (a future of) the
        file's sha256.

        Raises DataError naming the file, the record and the field for invalid JSON, a record
        that is not an object or lacks a field, or a vector field of the wrong length.
        """
        digest = self._hashing.submit(sha256_of, path)
        size = path.stat().st_size
        fields = schema.fields if selection.fields is None else selection.fields
        if size >= ARROW_MIN_BYTES and selection.flag is not None and selection.token_in is None:
            buf = _map(path, writable=False)
            records = _flagged_records(buf, selection.flag, selection.value_in)
            if records is not None:
                try:
                    return records_to_columns(path, records, schema,
                                              dataclasses.replace(selection, flag=None, value_in=None)), digest
                except DataError:
                    pass  # the exact path below names the record by its index in the file
        elif size >= ARROW_MIN_BYTES and selection.token_in is not None and len(selection.token_in) < 200_000:
            records = _records_with_tokens(_map(path, writable=False), selection.token_in)
            if records is not None:
                try:
                    return records_to_columns(path, records, schema,
                                              dataclasses.replace(selection, token_in=None)), digest
                except DataError:
                    pass
        elif size >= ARROW_MIN_BYTES:
            columns = self._read_arrow(path, schema, selection, fields)
            if columns is not None:
                return columns, digest
        return records_to_columns(path, _loads(path, path.read_bytes()), schema, selection), digest

    @staticmethod
    def _read_arrow(path: Path, schema: TableSchema, selection: Selection,
                    fields: tuple[str, ...]) -> dict[str, Any] | None:
        buf = _map(path, writable=True)
        if not _as_object_stream(buf):
            return None
        try:
            table = pj.read_json(pa.py_buffer(buf), parse_options=pj.ParseOptions(newlines_in_values=True),
                                 read_options=pj.ReadOptions(block_size=32 << 20))
        except pa.ArrowInvalid:
            return None
        filters = []
        if selection.token_in is not None:
            filters.append(("token", selection.token_in))
        if selection.value_in is not None:
            filters.append(selection.value_in)
        for field, wanted in filters:
            if field not in table.column_names:
                return None
            table = table.filter(pc.is_in(table.column(field), value_set=pa.array(sorted(wanted))))
        if selection.flag is not None:
            if selection.flag not in table.column_names:
                return None
            table = table.filter(pc.equal(table.column(selection.flag), True))
        return _arrow_columns(table, schema, fields)
