"""Reading nuScenes JSON tables into columns.

msgspec decodes each file against a typed model of just the fields asked for: strict JSON (RFC
8259, every byte validated, nesting bounded by the recursion limit), each field's JSON type
checked (tokens strings, counts and timestamps 64-bit integers, vectors lists of exactly 3 or 4
numbers), the other fields skipped without building them. The records a :class:`Selection`
keeps (the key frames of sample_data, the ego poses they use) are chosen from the decoded
records before any column is built, so that a 2.6M-record table costs one decode and two
vectorised filters. A refusal names the file, the record (with its token) and the field.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import gc
import hashlib
import itertools
import mmap
import os
import re
from collections.abc import Callable, Iterator
from operator import attrgetter
from pathlib import Path
from typing import Annotated, Any, Final

import msgspec
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from fsbench.errors import DataError
from fsbench.nuscenes.schema import VECTOR_COMPONENTS, TableSchema


@dataclasses.dataclass(frozen=True)
class Selection:
    """Which records and fields of a table to keep.

    ``fields`` None keeps every schema field. ``flag`` keeps only records whose boolean field of
    that name is true (e.g. ``"is_key_frame"``); ``token_in`` keeps records whose token is in the
    set; ``value_in`` = (field, set) keeps records whose string field is in the set.
    """

    fields: tuple[str, ...] | None = None
    flag: str | None = None
    token_in: frozenset[str] | None = None
    value_in: tuple[str, frozenset[str]] | None = None

    @property
    def is_everything(self) -> bool:
        return self.fields is None and self.flag is None and self.token_in is None and self.value_in is None

    @property
    def filters(self) -> tuple[tuple[str, frozenset[str]], ...]:
        """(string field, the values kept) of ``token_in`` and ``value_in``."""
        return ((("token", self.token_in),) if self.token_in is not None else ()) + (
            (self.value_in,) if self.value_in is not None else ())

    def mask(self, column: Callable[[str], Any], n: int) -> np.ndarray:
        """(n,) bool: the records this selection keeps, given ``column(field)``, the n values of a
        field (a list, or a pandas column)."""
        keep = np.ones(n, dtype=bool)
        if self.flag is not None:
            keep &= np.fromiter(column(self.flag), dtype=bool, count=n)
        for field, values in self.filters:
            found = pc.is_in(pa.array(column(field), pa.string(), from_pandas=True),
                             value_set=pa.array(sorted(values), pa.string()))
            keep &= found.to_numpy(zero_copy_only=False)
        return keep


EVERYTHING: Final[Selection] = Selection()

INTEGER_FIELDS: Final[frozenset[str]] = frozenset(
    {"timestamp", "nbr_annotations", "nbr_samples", "num_lidar_pts", "num_radar_pts", "height", "width"})
_INT64 = Annotated[int, msgspec.Meta(ge=-(1 << 63), le=(1 << 63) - 1)]


def _field_type(schema: TableSchema, field: str) -> Any:
    """The JSON type a field must have (``Any`` for free-form fields such as descriptions)."""
    if field in schema.vectors:
        width = len(VECTOR_COMPONENTS[field])
        return Annotated[list[float], msgspec.Meta(min_length=width, max_length=width)]
    if field in INTEGER_FIELDS:
        return _INT64
    if field == "is_key_frame":
        return bool
    if field.endswith("_tokens"):
        return list[str]
    if field.endswith("token") or field in ("prev", "next"):
        return str
    return Any


@functools.cache
def _decoder(schema: TableSchema, fields: tuple[str, ...]) -> msgspec.json.Decoder:
    model = msgspec.defstruct(f"{schema.name}_record", [(f, _field_type(schema, f)) for f in fields], gc=False)
    return msgspec.json.Decoder(list[model])


def read_table(path: Path, schema: TableSchema, selection: Selection = EVERYTHING) -> dict[str, Any]:
    """Columns of the records of ``path`` that ``selection`` keeps: a vector field becomes one
    float64 column per component (``translation_x`` ...), a count an int64 array, any other
    field a list of its values.

    Raises DataError naming the file, the record and the field for invalid JSON, a record that
    is not an object or lacks a field, or a field of the wrong type or length.
    """
    fields = schema.fields if selection.fields is None else selection.fields
    wanted = tuple(dict.fromkeys(fields + ((selection.flag,) if selection.flag else ())
                                 + tuple(f for f, _ in selection.filters)))
    with _mapped(path) as data, _no_gc():
        try:
            records = _decoder(schema, wanted).decode(data)
        except (msgspec.DecodeError, RecursionError) as exc:
            raise _refusal(path, data, exc) from None
    keep = selection.mask(lambda field: list(map(attrgetter(field), records)), len(records))
    if not keep.all():
        records = [records[i] for i in np.flatnonzero(keep).tolist()]
    columns: dict[str, Any] = {}
    for field in fields:
        values = list(map(attrgetter(field), records))
        if field in schema.vectors:
            comps = VECTOR_COMPONENTS[field]
            flat = np.fromiter(itertools.chain.from_iterable(values), dtype=np.float64, count=len(values) * len(comps))
            for j, comp in enumerate(comps):
                columns[f"{field}_{comp}"] = flat[j::len(comps)]
        elif field in INTEGER_FIELDS:
            columns[field] = np.array(values, dtype=np.int64)
        else:
            columns[field] = values
    return columns


_AT = re.compile(r"^(?P<reason>.*) - at `\$(?:\[(?P<record>\d+)\](?:\.(?P<field>\w+))?)?[^`]*`$", re.DOTALL)
_MISSING = re.compile(r"^Object missing required field `(?P<field>\w+)`$")


@contextlib.contextmanager
def _mapped(path: Path) -> Iterator[Any]:
    """The file's bytes, memory-mapped read-only (no copy)."""
    with open(path, "rb") as fh:
        if os.fstat(fh.fileno()).st_size == 0:
            yield b""
            return
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
            yield data


@contextlib.contextmanager
def _no_gc() -> Iterator[None]:
    """The cyclic garbage collector paused: a decode makes millions of lists (the vectors) that
    hold no cycles, and each collection would walk them all (it halves the decode's time)."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _refusal(path: Path, data: Any, exc: Exception) -> DataError:
    """The error for a file the typed decode refused, naming the record and the field."""
    try:  # (the typed decode may have stopped at a wrong type before a syntax error further on)
        records = msgspec.json.decode(data, type=list[msgspec.Raw])
    except RecursionError:
        return DataError(f"{path}: not a nuScenes table: its JSON is nested too deeply")
    except msgspec.ValidationError:
        pass
    except msgspec.DecodeError as syntax:
        return DataError(f"{path}: not valid JSON (truncated or corrupt file?): {syntax}")
    match = _AT.match(str(exc))
    if match is None or match["record"] is None:
        return DataError(f"{path}: expected a JSON array of records ({exc})")
    i = int(match["record"])
    record = msgspec.json.decode(records[i])
    token = record.get("token") if isinstance(record, dict) else None
    where = f"{path}: record {i}" + (f" (token {token})" if isinstance(token, str) else "")
    missing = _MISSING.match(match["reason"])
    if missing is not None:
        return DataError(f"{where} has no field '{missing['field']}'")
    field = match["field"]
    if field is None:
        return DataError(f"{where}: {match['reason']}")
    value = record[field]
    if field in VECTOR_COMPONENTS:
        return DataError(f"{where} field '{field}' must be a list of {len(VECTOR_COMPONENTS[field])} numbers, found {value!r}")
    return DataError(f"{where} field '{field}': {match['reason'].replace('Expected', 'expected')}, found {value!r}")


def sha256_of(path: Path) -> str:
    """sha256 of the file's bytes."""
    with _mapped(path) as data:
        return hashlib.sha256(data).hexdigest()


__all__ = ["EVERYTHING", "INTEGER_FIELDS", "Selection", "read_table", "sha256_of"]
