"""Parquet tables: atomic writes and reads with clear errors."""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from fsbench.errors import DataError
from fsbench.io.atomic import atomic_open
from fsbench.threads import Task


def write_table(table: pa.Table, path: Path, *, dictionary: list[str] | None = None,
                row_group_rows: int | None = None) -> None:
    """Write ``table`` to ``path`` atomically as snappy-compressed Parquet.

    Only the columns named in ``dictionary`` (few distinct values: class names, labels) are
    dictionary-encoded; tokens and numbers are not, which keeps big tables fast to write.
    ``row_group_rows`` bounds the rows per row group (readers that go group by group then hold
    one small group at a time).
    """
    with atomic_open(path) as fh:
        pq.write_table(table, fh, compression="snappy", use_dictionary=dictionary or False,
                       write_statistics=False, row_group_size=row_group_rows)


def write_batches(batches: Iterable[pa.RecordBatch], path: Path, *, dictionary: list[str] | None = None) -> None:
    """Write record batches (one row group each, all of the first batch's schema) to ``path``
    atomically, with the options of :func:`write_table`.

    The next batch is computed in a worker thread while the current one is encoded, so that
    producing and writing overlap (both release the GIL for most of their work).
    """
    it = iter(batches)
    first = next(it, None)
    if first is None:
        raise ValueError(f"{path}: no record batches to write")
    with atomic_open(path) as fh, pq.ParquetWriter(
            fh, first.schema, compression="snappy", use_dictionary=dictionary or False,
            write_statistics=False) as writer:
        batch: pa.RecordBatch | None = first
        while batch is not None:
            with Task("batches", next, it, None) as pending:
                writer.write_batch(batch, row_group_size=max(batch.num_rows, 1))
                batch = pending.result()


@contextlib.contextmanager
def open_parquet(path: Path, hint: str = "") -> Iterator[pq.ParquetFile]:
    """A Parquet file open for reading; DataError when it is missing or not a readable Parquet
    file (on opening or while it is read). ``hint`` says how to make the file (e.g. "run fsbench
    build-gt first")."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path} does not exist" + (f"; {hint}" if hint else ""))
    try:
        # ParquetFile, not pq.read_table: that goes through pyarrow.dataset, whose import (pandas
        # with it) takes 0.3 s and holds the GIL, stalling the other threads of a command
        with pq.ParquetFile(path) as pf:
            yield pf
    except (pa.ArrowInvalid, OSError) as exc:
        raise DataError(f"{path} is not a readable Parquet file (corrupt or truncated?): {exc}") from None


def read_table(path: Path, *, hint: str = "", columns: list[str] | None = None, threads: bool = True) -> pa.Table:
    """Read a Parquet table (DataError as :func:`open_parquet` says); ``threads``: decode on
    pyarrow's threads (every core), else on the calling thread."""
    with open_parquet(path, hint) as pf:
        if columns is not None:
            missing = [c for c in columns if c not in pf.schema_arrow.names]
            if missing:
                raise DataError(f"{path} has no column {missing[0]!r}; it has {pf.schema_arrow.names}")
        return pf.read(columns=columns, use_threads=threads)
