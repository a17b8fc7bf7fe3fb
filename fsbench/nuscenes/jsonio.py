"""Reading nuScenes JSON tables into columns, fast on tables of the real dataset's size.

Three ways, chosen per file:

- small files: ``orjson`` into records, then columns (this path also produces every error
  message: whenever a faster path meets anything unusual it falls back to it);
- big files: the JSON array of flat records is turned, in place, into a stream of objects (the
  opening and closing brackets and the comma after each record's ``}`` become spaces) that
  ``pyarrow.json`` parses into columns on all cores without creating a Python object per record;
- a selection of the records flagged ``true`` in one boolean field (the key frames of
  sample_data), optionally with a given value in another, or of a few records by token (their
  ego poses): numpy finds the record boundaries, Arrow's RE2 kernels search all records at once
  through a zero-copy view of the file, and only the few records needed are parsed.

Only nuScenes tables are read this way: arrays of flat records whose strings hold no braces. A
file that breaks that assumption is detected (brace counts) and read the slow, exact way.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import mmap
import re
import threading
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
_SCAN_CHUNK: Final[int] = 8 << 20
"""Bytes per numpy pass when finding record boundaries (keeps temporaries small)."""
_SEPARATORS: Final[bytes] = b" \t\r\n"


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


def _map(path: Path) -> Any:
    """The bytes of ``path``, memory-mapped read-only."""
    with open(path, "rb") as fh:
        if path.stat().st_size == 0:
            return bytearray()
        return mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)


def sha256_of(path: Path) -> str:
    """sha256 of the file's bytes."""
    data = _map(path)
    try:
        return hashlib.sha256(data).hexdigest()
    finally:
        if isinstance(data, mmap.mmap):
            data.close()


def _as_object_stream(buf: np.ndarray) -> bool:
    """Turn a JSON array of flat records (uint8 array or bytearray) into a whitespace-separated
    stream of objects, in place. False (buffer unchanged) when the content does not look like
    that."""
    arr = buf if isinstance(buf, np.ndarray) else np.frombuffer(buf, dtype=np.uint8)
    start, stop = _first_non_space(arr), _last_non_space(arr)
    if start < 0 or stop <= start or arr[start] != ord("[") or arr[stop] != ord("]"):
        return False
    close, n_open = [], 0
    for lo in range(0, len(arr), _SCAN_CHUNK):  # one pass: closing braces, and opening ones counted
        chunk = arr[lo:lo + _SCAN_CHUNK]
        close.append(np.flatnonzero(chunk == _CLOSE) + lo)
        n_open += int(np.count_nonzero(chunk == _OPEN))
    close = np.concatenate(close).astype(np.int64) if close else np.zeros(0, np.int64)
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


_EDGE: Final[int] = 1 << 16
"""Bytes looked at for the leading / trailing whitespace of a table (more: the exact path)."""
_WHITESPACE: Final[bytes] = b" \t\n\r\x0b\x0c"  # what bytes.strip() removes


def _first_non_space(arr: np.ndarray) -> int:
    """Offset of the first byte that is not ASCII whitespace within the first :data:`_EDGE`
    bytes, -1 if none."""
    head = arr[:_EDGE].tobytes()
    rest = len(head) - len(head.lstrip(_WHITESPACE))
    return rest if rest < len(head) else -1


def _last_non_space(arr: np.ndarray) -> int:
    """Offset of the last byte that is not ASCII whitespace within the last :data:`_EDGE` bytes,
    -1 if none."""
    tail = arr[-_EDGE:].tobytes() if len(arr) else b""
    kept = len(tail.rstrip(_WHITESPACE))
    return len(arr) - len(tail) + kept - 1 if kept else -1


def _read_into_memory(path: Path) -> np.ndarray:
    """The file's bytes in a writable uint8 array (one read; cheaper than a copy-on-write map
    that is then written to, and numpy asks for huge pages, so fewer page faults)."""
    return read_into(path, np.empty(path.stat().st_size, dtype=np.uint8))


def read_into(path: Path, buf: Any) -> Any:
    """Fill the writable buffer ``buf`` (as long as the file) with the file's bytes and return
    it; DataError when the file turns out shorter."""
    with open(path, "rb", buffering=0) as fh:
        view, done = memoryview(buf), 0
        try:
            while done < len(view):
                n = fh.readinto(view[done:])
                if not n:
                    raise DataError(f"{path}: the file shrank while it was being read")
                done += n
        finally:
            view.release()
    return buf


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
            if not pa.types.is_list(col.type) or not (pa.types.is_string(col.type.value_type)
                                                      or pa.types.is_null(col.type.value_type)):
                return None
            import pandas as pd  # the table reader's columns are pandas; scoring never gets here

            columns[field] = col.cast(pa.list_(pa.string())).to_pandas(types_mapper=pd.ArrowDtype)
        elif pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            columns[field] = col.to_pandas()
        elif pa.types.is_integer(col.type) or pa.types.is_floating(col.type) or pa.types.is_boolean(col.type):
            columns[field] = col.to_numpy(zero_copy_only=False)
        else:
            return None
    return columns


@dataclasses.dataclass(frozen=True)
class _Records:
    """The records of a JSON array of flat objects, located without parsing them.

    ``array[i]`` holds the bytes from just after record i-1's closing brace (just after the
    opening bracket for i = 0) to record i's closing brace, separators included, as a zero-copy
    Arrow view of the file, so that RE2 kernels can search all records without a Python loop.
    """

    buf: Any
    ends: np.ndarray  # (N,) offset just past each record's closing brace
    starts: np.ndarray  # (N,) offset where array[i] starts
    array: pa.LargeBinaryArray

    def text(self, rows: np.ndarray) -> bytes | None:
        """The records of ``rows`` as a stream of objects (one per line); None when one of them
        is not exactly one flat object after a comma (the exact path then reads the file)."""
        out = []
        buf = self.buf
        for i in rows.tolist():
            piece = buf[self.starts[i]:self.ends[i]]
            j = piece.find(b"{")
            if j < 0 or piece.find(b"{", j + 1) >= 0 or piece[:j].strip(_SEPARATORS) != (b"," if i else b""):
                return None
            out.append(piece[j:])
        return b"\n".join(out)


def byte_positions(arr: np.ndarray, *values: int) -> np.ndarray:
    """Offsets (in order) of every byte of ``arr`` (uint8) equal to one of ``values``, found in
    chunks that stay in cache, with the masks reused (fresh temporaries cost a page fault
    every 4 KiB)."""
    found = []
    hit = np.empty(min(len(arr), _POSITION_CHUNK), dtype=bool)
    more = np.empty_like(hit) if len(values) > 1 else hit
    for lo in range(0, len(arr), _POSITION_CHUNK):
        chunk = arr[lo:lo + _POSITION_CHUNK]
        h = hit[:len(chunk)]
        np.equal(chunk, values[0], out=h)
        for v in values[1:]:
            m = more[:len(chunk)]
            np.equal(chunk, v, out=m)
            h |= m
        found.append(np.flatnonzero(h) + lo)
    return np.concatenate(found).astype(np.int64) if found else np.zeros(0, np.int64)


_POSITION_CHUNK: Final[int] = 1 << 18


def _closing_braces(arr: np.ndarray) -> np.ndarray:
    """Offsets of every ``}`` byte."""
    return byte_positions(arr, _CLOSE)


def _locate_records(buf: Any) -> _Records | None:
    """Record boundaries of a JSON array of flat objects (its closing braces, found with
    numpy); None when the bytes do not look like one.

    A brace inside a string splits a record in two; that is harmless because every record a
    caller parses is checked to be exactly one object (:meth:`_Records.parse`), and a piece
    without its token makes the token search fall back.
    """
    ends = _closing_braces(np.frombuffer(buf, dtype=np.uint8)) + 1
    first = buf.find(b"[")
    if len(ends) == 0 or first < 0 or buf[:first].strip(_SEPARATORS):
        return None
    if buf[int(ends[-1]):].strip(_SEPARATORS) != b"]":
        return None
    starts = np.concatenate([[first + 1], ends[:-1]]).astype(np.int64)
    offsets = np.concatenate([starts, ends[-1:]])
    array = pa.LargeBinaryArray.from_buffers(pa.large_binary(), len(ends), [None, pa.py_buffer(offsets),
                                                                            pa.py_buffer(buf)])
    return _Records(buf, ends, starts, array)


def _string_value(records: pa.Array, field: str) -> pa.Array:
    """The value of string field ``field`` in each record (null where it is absent or holds an
    escape sequence)."""
    pattern = r'"' + re.escape(field) + r'"\s*:\s*"(?P<v>[^"\\]*)"'
    return pc.struct_field(pc.extract_regex(records, pattern), [0])


_TEMPLATE: Final = re.compile(rb'(\s*,\s*\{\s*"token"\s*:\s*")([^"\\]*)"')


def _leading_tokens(records: _Records) -> tuple[pa.Array, np.ndarray]:
    """The ``token`` of every record that starts like the second one does (e.g.
    ``,\\n  {\\n    "token": "`` and a value of the same length), read with one numpy gather,
    and a mask of the records read that way (the others hold nulls)."""
    n = len(records.ends)
    known = np.zeros(n, dtype=bool)
    m = _TEMPLATE.match(records.buf[records.starts[1]:records.ends[1]]) if n > 1 else None
    if m is None:
        return pa.nulls(n, pa.large_binary()), known
    prefix = np.frombuffer(m.group(1), dtype=np.uint8)
    width, length = len(prefix), len(m.group(2))
    arr = np.frombuffer(records.buf, dtype=np.uint8)
    starts = records.starts[1:]
    starts = starts[starts + width + length < len(arr)]
    windows = np.lib.stride_tricks.sliding_window_view(arr, width + length + 1)[starts]  # (n-1, W) copy
    value = windows[:, width:width + length]
    ok = ((windows[:, :width] == prefix).all(axis=1) & (windows[:, -1] == ord('"'))
          & ~((value == ord('"')) | (value == ord("\\"))).any(axis=1))
    known[1:1 + len(starts)] = ok
    fixed = np.zeros((n, length), dtype=np.uint8)
    fixed[1:1 + len(starts)] = value
    tokens = pa.FixedSizeBinaryArray.from_buffers(pa.binary(length), n, [None, pa.py_buffer(fixed)])
    return tokens.cast(pa.large_binary()), known


def _template_values(records: _Records, rows: np.ndarray, field: str, width: int | None
                     ) -> tuple[np.ndarray, np.ndarray] | None:
    """The bytes that follow the key ``"field":`` in the records of ``rows``, where that key
    lies at the same offset from the record's start as in the second record (the template),
    read with one numpy gather: ``width`` bytes (None: the template's string value, quotes
    included). Returns the (R, W) bytes and a mask of the records read that way (the others
    hold zeros); None when the template lacks the key.

    Any ``"field"`` followed by a colon is the key itself (a quote never occurs unescaped inside
    a JSON string), so a record with the key at the template's offset has that value (unless it
    repeats the key).
    """
    if len(records.ends) < 2:
        return None
    template = bytes(records.buf[records.starts[1]:records.ends[1]])
    m = re.search(rb'"' + re.escape(field.encode()) + rb'"\s*:\s*', template)
    if m is None:
        return None
    if width is None:
        value = re.match(rb'"[^"\\]*"', template[m.end():])
        if value is None:
            return None
        width = value.end()
    key = np.frombuffer(m.group(0), dtype=np.uint8)
    at = records.starts[rows] + m.start()
    fits = np.flatnonzero(at + len(key) + width <= records.ends[rows])
    arr = np.frombuffer(records.buf, dtype=np.uint8)
    windows = np.lib.stride_tricks.sliding_window_view(arr, len(key) + width)[at[fits]]  # (R, W) copy
    known = np.zeros(len(rows), dtype=bool)
    known[fits] = (windows[:, :len(key)] == key).all(axis=1)
    values = np.zeros((len(rows), width), dtype=np.uint8)
    values[fits] = windows[:, len(key):]
    return values, known


_AFTER_VALUE: Final[bytes] = b",} \t\r\n"


def _flags(records: _Records, field: str) -> np.ndarray:
    """Which records hold ``"field": true`` (the RE2 pattern ``"field"\\s*:\\s*true\\b``), read
    at the template's offset (:func:`_template_values`) where the record has the key there and
    ``true`` or ``false`` after it, with RE2 for the others."""
    n = len(records.ends)
    pattern = r'"' + re.escape(field) + r'"\s*:\s*true\b'
    found = _template_values(records, np.arange(n), field, 6)
    if found is None:
        return pc.match_substring_regex(records.array, pattern).to_numpy(zero_copy_only=False)
    values, known = found
    after = np.frombuffer(_AFTER_VALUE, dtype=np.uint8)
    true = (values[:, :4] == np.frombuffer(b"true", np.uint8)).all(axis=1) & np.isin(values[:, 4], after)
    false = (values[:, :5] == np.frombuffer(b"false", np.uint8)).all(axis=1) & np.isin(values[:, 5], after)
    known &= true | false
    flags = known & true
    others = np.flatnonzero(~known)
    if len(others):
        flags[others] = pc.match_substring_regex(records.array.take(pa.array(others)), pattern).to_numpy(
            zero_copy_only=False)
    return flags


def _string_values(records: _Records, rows: np.ndarray, field: str) -> pa.Array:
    """The value of string field ``field`` in the records of ``rows`` as :func:`_string_value`
    finds it, read at the template's offset where possible (RE2 for the others)."""
    found = _template_values(records, rows, field, None)
    if found is None:
        return _string_value(records.array.take(pa.array(rows)), field)
    values, known = found
    inner = values[:, 1:-1]
    known &= (values[:, 0] == ord('"')) & (values[:, -1] == ord('"'))
    known &= ~((inner == ord('"')) | (inner == ord("\\"))).any(axis=1)
    width = inner.shape[1]
    fixed = pa.FixedSizeBinaryArray.from_buffers(pa.binary(width), len(rows),
                                                 [None, pa.py_buffer(np.ascontiguousarray(inner))])
    out = fixed.cast(pa.large_binary())
    others = np.flatnonzero(~known)
    if len(others):
        later = _string_value(records.array.take(pa.array(rows[others])), field)
        mask = np.zeros(len(rows), dtype=bool)
        mask[others] = True
        out = pc.replace_with_mask(out, pa.array(mask), later.cast(pa.large_binary()))
    return out


def _flagged_records(buf: Any, field: str, value_in: tuple[str, frozenset[str]] | None) -> bytes | None:
    """The records of ``buf`` in which ``field`` is ``true`` (and, with ``value_in``, whose other
    string field is in the set), as a stream of objects; None when the file needs the exact
    path. The caller parses them and checks that they pass the selection."""
    records = _locate_records(buf)
    if records is None:
        return None
    rows = np.flatnonzero(_flags(records, field))
    if value_in is not None:
        values = _string_values(records, rows, value_in[0])
        if values.null_count:
            return None
        wanted = pa.array(sorted(v.encode() for v in value_in[1]), type=pa.large_binary())
        rows = rows[pc.is_in(values, value_set=wanted).to_numpy(zero_copy_only=False)]
    return records.text(rows)


def _records_with_tokens(buf: Any, wanted: frozenset[str]) -> bytes | None:
    """The records of ``buf`` whose ``token`` is in ``wanted``, as a stream of objects; None
    when the file needs the exact path."""
    records = _locate_records(buf)
    if records is None:
        return None
    tokens, known = _leading_tokens(records)
    if not known.all():  # records laid out differently from the template: RE2 search
        missing = pa.array(np.flatnonzero(~known))
        later = _string_value(records.array.take(missing), "token")
        if later.null_count:
            return None
        tokens = pc.replace_with_mask(tokens, pa.array(~known), later)
    keys = pa.array(sorted(t.encode() for t in wanted), type=pa.large_binary())
    rows = np.flatnonzero(pc.is_in(tokens, value_set=keys).to_numpy(zero_copy_only=False))
    return records.text(rows)


class TableReader:
    """Reads nuScenes tables into columns (see the module docstring for the strategy).

    File checksums are computed in a background thread. With ``defer_checksums`` that thread
    waits until :meth:`start_checksums` (so that hashing uses a core the parsing leaves idle,
    rather than competing with it); asking a checksum future for its result before that is a
    deadlock, which :attr:`NuScenesTables.checksums` avoids by starting them. Use the reader as
    a context manager (or call :meth:`close`) to stop that thread.
    """

    def __init__(self, *, defer_checksums: bool = False) -> None:
        self._hashing = cf.ThreadPoolExecutor(1, thread_name_prefix="fsbench-sha256")
        self._go = threading.Event()
        if not defer_checksums:
            self._go.set()

    def __enter__(self) -> TableReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start_checksums(self) -> None:
        """Let the deferred checksums run."""
        self._go.set()

    def close(self) -> None:
        self._go.set()
        self._hashing.shutdown(wait=True, cancel_futures=True)

    def _sha256_when_allowed(self, path: Path) -> str:
        self._go.wait()
        return sha256_of(path)

    def read(self, path: Path, schema: TableSchema, selection: Selection = EVERYTHING
             ) -> tuple[dict[str, Any], cf.Future[str]]:
        """Columns of the records of ``path`` that ``selection`` keeps, and (a future of) the
        file's sha256.

        Raises DataError naming the file, the record and the field for invalid JSON, a record
        that is not an object or lacks a field, or a vector field of the wrong length.
        """
        digest = self._hashing.submit(self._sha256_when_allowed, path)
        size = path.stat().st_size
        fields = schema.fields if selection.fields is None else selection.fields
        if size >= ARROW_MIN_BYTES and (selection.flag is not None or selection.token_in is not None
                                        and len(selection.token_in) < 200_000):
            if selection.flag is not None:
                text = _flagged_records(_map(path), selection.flag, selection.value_in)
            else:
                text = _records_with_tokens(_map(path), selection.token_in)
            columns = None if text is None else _selected_columns(text, schema, selection, fields)
            if columns is not None:
                return columns, digest
        elif size >= ARROW_MIN_BYTES:
            buf = _read_into_memory(path)
            table = _parse_stream(buf, arrow_types(schema)) if _as_object_stream(buf) else None
            table = None if table is None else _filter(table, selection)
            columns = None if table is None else _arrow_columns(table, schema, fields)
            if columns is not None:
                return columns, digest
        return records_to_columns(path, _loads(path, path.read_bytes()), schema, selection), digest



_INTEGER_FIELDS: Final[frozenset[str]] = frozenset(
    {"timestamp", "nbr_annotations", "nbr_samples", "num_lidar_pts", "num_radar_pts", "height", "width"})
_BOOLEAN_FIELDS: Final[frozenset[str]] = frozenset({"is_key_frame"})
_TOKEN_LISTS: Final[frozenset[str]] = frozenset({"attribute_tokens"})


def arrow_types(schema: TableSchema) -> pa.Schema:
    """The Arrow types of the fields of ``schema`` whose JSON type is known: tokens (and
    ``prev``/``next``) strings, counts and timestamps int64, flags bool, vectors lists of float64,
    token lists lists of strings. The others are left to pyarrow's inference.

    Parsing with these types skips most of the inference (a quarter less CPU on
    sample_annotation.json); a value of another JSON type makes pyarrow refuse the file, which
    then takes the exact path, as does a missing field (a null).
    """
    types = []
    for field in schema.fields:
        if field in schema.vectors:
            types.append((field, pa.list_(pa.float64())))
        elif field in _TOKEN_LISTS:
            types.append((field, pa.list_(pa.string())))
        elif field.endswith("token") or field in ("prev", "next"):
            types.append((field, pa.string()))
        elif field in _INTEGER_FIELDS:
            types.append((field, pa.int64()))
        elif field in _BOOLEAN_FIELDS:
            types.append((field, pa.bool_()))
    return pa.schema(types)


def _parse_stream(buf: Any, types: pa.Schema | None = None) -> pa.Table | None:
    """pyarrow's parse of a stream of JSON objects (fields of ``types`` parsed as those types,
    the others inferred); None when it refuses it."""
    try:
        options = pj.ParseOptions(newlines_in_values=True, explicit_schema=types,
                                  unexpected_field_behavior="infer")
        return pj.read_json(pa.py_buffer(buf), parse_options=options,
                            read_options=pj.ReadOptions(block_size=32 << 20))
    except pa.ArrowInvalid:
        return None


def _filter(table: pa.Table, selection: Selection) -> pa.Table | None:
    """The rows of ``table`` that ``selection`` keeps; None when a field it filters on is
    missing or not of the expected type."""
    filters = []
    if selection.token_in is not None:
        filters.append(("token", selection.token_in))
    if selection.value_in is not None:
        filters.append(selection.value_in)
    for field, wanted in filters:
        if field not in table.column_names or not pa.types.is_string(table.schema.field(field).type):
            return None
        table = table.filter(pc.is_in(table.column(field), value_set=pa.array(sorted(wanted), pa.string())))
    if selection.flag is not None:
        if selection.flag not in table.column_names or not pa.types.is_boolean(table.schema.field(selection.flag).type):
            return None
        table = table.filter(pc.equal(table.column(selection.flag), True))
    return table


def _selected_columns(text: bytes, schema: TableSchema, selection: Selection,
                      fields: tuple[str, ...]) -> dict[str, Any] | None:
    """Columns of the records a scan selected; None (exact path) unless every one of them
    passes the selection and parses cleanly."""
    if not text:
        return _empty_columns(schema, fields)
    table = _parse_stream(text, arrow_types(schema))
    if table is None:
        return None
    kept = _filter(table, selection)
    if kept is None or kept.num_rows != table.num_rows:
        return None
    return _arrow_columns(table, schema, fields)


def _empty_columns(schema: TableSchema, fields: tuple[str, ...]) -> dict[str, Any]:
    return records_to_columns(Path("<none>"), [], schema, Selection(fields=fields))
