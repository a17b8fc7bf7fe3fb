"""Strict, typed JSON decoding: what every JSON results file of fsbench is read through.

:func:`loads` is Python's ``json`` (RFC 8259 as Python reads it) with hooks that refuse what a
JSON reader would otherwise read silently or differently from another reader:

- a key given twice in one object (Python keeps the last value, other readers the first);
- ``Infinity``, ``-Infinity`` and numbers beyond float64 (``1e400``, which Python reads as inf);
- integers beyond 64 bits (outside [-2**63, 2**64): no 64-bit reader, orjson included, holds them);
- a lone surrogate escape (``"\\ud800"``: not a character, not writable as UTF-8);
- bytes that are not UTF-8, and nesting beyond the interpreter's recursion limit.

``NaN`` is read as a float NaN and counted (:attr:`Document.nans`): a reader that allows it in
some fields (velocities) checks with :meth:`Document.check_nans` that every NaN of the file is in
one of them. :func:`convert` types a decoded value with ``msgspec.convert`` (strict: ``"0.95"``
and ``true`` are not numbers); every error is one line naming the file, the JSON path
(``$.results["<token>"][3].size[0]``) and what is wrong.

The hooks cost little: the number hooks are installed only when the bytes hold a 20-digit run
or a 3-digit exponent (anything else fits), and the search for the path of a refused value
walks the document only when there is one.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Final, TypeVar

import msgspec

from fsbench.errors import DataError

T = TypeVar("T")

INT_MIN: Final[int] = -(1 << 63)
INT_LIMIT: Final[int] = 1 << 64
"""Integers are read in [INT_MIN, INT_LIMIT): int64 and uint64, what orjson and msgspec hold."""
_NUMBER_HOOKS: Final = re.compile(rb"\d{20}|[eE][+-]?0*[1-9]\d\d")
"""Bytes that may hold a number beyond 64 bits or float64 (else no number hook is needed)."""
_SURROGATE: Final = re.compile(rb"\\u[dD][89a-fA-F]")
"""A surrogate escape (paired ones make one character; lone ones are refused)."""
_LONE: Final = re.compile("[\ud800-\udfff]")
_FIELD_NAME: Final = re.compile(r"[A-Za-z_]{1,24}")
"""A key written ``.key`` in a JSON path (a field name); tokens (32 characters) and others as ``["key"]``."""


class _Refused:
    """A value the strict reader refuses; its JSON path is found after the parse."""

    __slots__ = ("reason",)

    def __init__(self, reason: str) -> None:
        self.reason = reason


class _Duplicated(dict):  # type: ignore[type-arg]
    """An object with a key given twice (the key in :attr:`key`)."""

    key: str = ""


@dataclasses.dataclass(frozen=True)
class Document:
    """A decoded JSON file: its value, and how many ``NaN`` literals it holds."""

    source: Path | str
    value: Any
    nans: int

    def check_nans(self, allowed: int, fields: tuple[str, ...] = ("velocity",)) -> None:
        """DataError naming the first NaN outside ``fields`` unless all ``nans`` of the file are
        the ``allowed`` NaNs the reader found in those fields."""
        if self.nans == allowed:
            return
        for path, value, parents in _walk(self.value):
            if isinstance(value, float) and math.isnan(value) and not any(f in fields for f in parents):
                raise DataError(f"{self.source}: {path} is NaN; NaN stands only for an unknown value of "
                                f"{', '.join(fields) or 'no field'} (elsewhere it is not a number)")
        raise DataError(f"{self.source}: {self.nans} NaN values, {allowed} of them read; NaN stands only for an "
                        f"unknown value of {', '.join(fields)}")


def loads(buf: bytes, source: Path | str) -> Document:
    """Decode ``buf`` strictly (see the module docstring); DataError naming ``source``."""
    try:
        text = buf.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(f"{source}: not UTF-8 text at byte {exc.start} (JSON files are UTF-8)") from None
    state = {"refused": False, "nans": 0}

    def pairs(items: list[tuple[str, Any]]) -> dict[str, Any]:
        out = dict(items)
        if len(out) != len(items):
            seen: set[str] = set()
            dup = _Duplicated(out)
            dup.key = next(k for k, _ in items if k in seen or seen.add(k))  # type: ignore[func-returns-value]
            state["refused"] = True
            return dup
        return out

    def constant(name: str) -> Any:
        if name == "NaN":
            state["nans"] += 1
            return math.nan
        state["refused"] = True
        return _Refused(f"{name} is not a number (JSON has no infinity)")

    hooks: dict[str, Any] = {}
    if _NUMBER_HOOKS.search(buf):
        def integer(s: str) -> Any:
            v = int(s) if len(s) <= 21 else None
            if v is None or not INT_MIN <= v < INT_LIMIT:
                state["refused"] = True
                return _Refused(f"the integer {s[:24]}{'...' if len(s) > 24 else ''} ({len(s.lstrip('-'))} digits) "
                                "does not fit 64 bits")
            return v

        def number(s: str) -> Any:
            v = float(s)
            if not math.isfinite(v):
                state["refused"] = True
                return _Refused(f"the number {s[:24]}{'...' if len(s) > 24 else ''} is beyond float64 (its largest "
                                "is about 1.8e308)")
            return v

        hooks = {"parse_int": integer, "parse_float": number}
    try:
        value = json.loads(text, object_pairs_hook=pairs, parse_constant=constant, **hooks)
    except RecursionError:
        raise DataError(f"{source}: nested too deeply (arrays or objects inside each other beyond the parser's "
                        "recursion limit)") from None
    except ValueError as exc:  # JSONDecodeError
        raise DataError(f"{source}: not valid JSON (truncated or corrupt file?): {exc}") from None
    if state["refused"] or _SURROGATE.search(buf):
        found = first_refused(value)
        if found is not None:
            raise DataError(f"{source}: {found[0]}: {found[1]}")
    return Document(source, value, int(state["nans"]))


def first_refused(value: Any) -> tuple[str, str] | None:
    """(JSON path, reason) of the first value in document order that the strict reader refuses:
    a :class:`_Refused` number, an object with a key given twice, a string or key holding a lone
    surrogate, an integer beyond 64 bits (values decoded by another reader, e.g. msgspec)."""
    for path, v, _ in _walk(value):
        if isinstance(v, _Refused):
            return path, v.reason
        if isinstance(v, _Duplicated):
            return path, (f"the key {v.key!r} is given twice in one object (a JSON reader keeps only one of them); "
                          "remove the duplicate")
        if isinstance(v, dict):
            bad = next((k for k in v if _LONE.search(k)), None)
            if bad is not None:
                return path, f"the key {bad!r} holds a lone surrogate (\\ud800-\\udfff), which is not a character"
        elif isinstance(v, str) and _LONE.search(v):
            return path, f"{v[:40]!r} holds a lone surrogate (\\ud800-\\udfff), which is not a character"
        elif isinstance(v, int) and not isinstance(v, bool) and not INT_MIN <= v < INT_LIMIT:
            return path, f"the integer {str(v)[:24]}... does not fit 64 bits"
    return None


def _walk(value: Any) -> Iterator[tuple[str, Any, tuple[str, ...]]]:
    """(JSON path, value, keys on the way) of every value, in document order (iteratively)."""
    stack: list[tuple[str, Any, tuple[str, ...]]] = [("$", value, ())]
    while stack:
        path, v, keys = stack.pop()
        yield path, v, keys
        if isinstance(v, dict):
            stack.extend((path + key_path(k), c, (*keys, k)) for k, c in reversed(v.items()))
        elif isinstance(v, list):
            stack.extend((f"{path}[{i}]", c, keys) for i, c in reversed(list(enumerate(v))))


def key_path(key: str) -> str:
    """``.key`` for a field name, ``["key"]`` otherwise (tokens, names with digits or other characters)."""
    return f".{key}" if _FIELD_NAME.fullmatch(key) else f"[{json.dumps(key)}]"


def convert(value: Any, kind: type[T] | Any, source: Path | str, path: str = "$") -> T:
    """``value`` as ``kind`` by ``msgspec.convert`` (strict types); DataError naming the file
    and the JSON path of the first value that does not fit (``path`` is where ``value`` is)."""
    try:
        return msgspec.convert(value, kind)  # type: ignore[no-any-return]
    except msgspec.ValidationError as exc:
        raise DataError(located(source, path, str(exc))) from None


def located(source: Path | str, path: str, message: str) -> str:
    """A msgspec message ("Expected ... - at `$[3].size[0]`") with the full JSON path."""
    text, _, at = message.rpartition(" - at `")
    if not at:
        return f"{source}: {path}: {message}"
    return f"{source}: {path}{at.rstrip('`')[1:]}: {text}"
