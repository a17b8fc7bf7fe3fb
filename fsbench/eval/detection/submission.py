"""Detection predictions: the nuScenes submission JSON and fsbench's Parquet form, read into
columns and validated.

A submission is ``{"meta": {...}, "results": {sample_token: [box, ...], ...}}``; each box has
``sample_token``, ``translation`` (3), ``size`` (3), ``rotation`` (4, w x y z), ``velocity``
(2; NaN allowed), ``detection_name``, ``detection_score``, ``attribute_name`` ('' allowed) and
optionally ``num_pts``. The boxes keep their order (samples in file order, then list order): the
row index breaks score ties exactly as the devkit does.

Boxes may carry forecasts: ``trajs`` (M x T x 2 nested lists: M modes of T [x, y] steps, in the
frame the submission's meta declares) and ``trajs_prob`` (M probabilities, finite and >= 0);
either every box has both, with one M and T, or no box has them.

Reading is fast on real sizes. The box objects are found with numpy (they are the innermost
objects three levels deep, list elements), the rest of the file (meta, sample keys, list lengths)
is parsed by orjson with every box replaced by ``0``. Then, fastest first:

1. Boxes on one line each in the first box's layout (compact or ``json.dump``'s default
   spacing; no forecasts): the file itself is parsed as CSV in place (:func:`_parse_raw`). Each
   box's braces become a newline and a comma and the bytes between boxes a filler, so that the
   box splits at its commas into pieces; every piece must be the first box's piece (key,
   colon, brackets, quotes, spaces) with another value, checked on every row, and the values
   are parsed by pyarrow (numbers) or looked up (names and sample tokens, read as dictionary
   columns).
2. Every box with the first box's keys, key order, layout and spacing (indented files too,
   forecasts): a byte translation turns the boxes into lines of CSV that pyarrow's CSV reader
   parses, chunk by chunk, while the next chunk is translated; the file's structure (every
   brace, bracket, colon, comma, quote, backslash and whitespace byte, in order) must equal the
   skeleton's with the first box's structure at each box, and every key, empty field and value
   is checked by column.
3. Otherwise pyarrow's JSON reader parses the boxes as a stream of objects.

Anything else (nested objects, wrong types or lengths, bad forecasts, NaN outside velocities)
goes to the exact path (Python's ``json``), which also produces every error message, naming the
file, the sample token, the box index and the field.
The fast paths accept a file only when the exact path would give the same columns; the one
leniency left is in number spellings JSON forbids but pyarrow reads (``+1``, ``.5``, ``1.``,
``01``, ``-NaN``), which no JSON writer produces.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import logging
import math
import mmap
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pcsv
import pyarrow.json as pj

from fsbench.errors import DataError
from fsbench.nuscenes.categories import ATTRIBUTES, DETECTION_CLASSES
from fsbench.nuscenes.jsonio import byte_positions, read_into, sha256_of
from fsbench.timing import stopwatch

BOX_FIELDS: Final[tuple[str, ...]] = ("sample_token", "translation", "size", "rotation", "velocity",
                                      "detection_name", "detection_score", "attribute_name")
VECTOR_SIZES: Final[dict[str, int]] = {"translation": 3, "size": 3, "rotation": 4, "velocity": 2}
_CLASS_INDEX: Final[dict[str, int]] = {c: i for i, c in enumerate(DETECTION_CLASSES)}
_ATTR_INDEX: Final[dict[str, int]] = {a: i for i, a in enumerate(ATTRIBUTES)}
NO_ATTRIBUTE: Final[int] = -1
log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Predictions:
    """Predicted boxes as columns, in submission order (P boxes, S samples with a key)."""

    sample_tokens: list[str]  # (S,) the results keys, in file order
    sample: np.ndarray  # (P,) int64 index into sample_tokens
    translation: np.ndarray  # (P, 3)
    size: np.ndarray  # (P, 3)
    rotation: np.ndarray  # (P, 4) w, x, y, z
    velocity: np.ndarray  # (P, 2), NaN allowed
    detection_class: np.ndarray  # (P,) int64 index into DETECTION_CLASSES
    score: np.ndarray  # (P,)
    attribute: np.ndarray  # (P,) int64 index into ATTRIBUTES, -1 for ''
    num_pts: np.ndarray  # (P,) int64, -1 where the submission gives none
    meta: dict[str, Any]
    trajs: np.ndarray | None = None  # (P, M, T, 2) forecast positions (or offsets, as the meta says)
    trajs_prob: np.ndarray | None = None  # (P, M) mode probabilities, finite and >= 0

    def __len__(self) -> int:
        return len(self.score)


# ---------------------------------------------------------------------------- exact path
def _where(path: Path, token: str, i: int, field: str | None = None) -> str:
    return f"{path}: sample {token} box {i}" + (f" field '{field}'" if field else "")


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _traj_shape(v: Any) -> tuple[int, int] | None:
    """(M, T) when ``v`` is an M x T x 2 nested list of numbers (M, T >= 1), else None."""
    if not isinstance(v, list) or not v or not isinstance(v[0], list) or not v[0]:
        return None
    steps = len(v[0])
    for mode in v:
        if not isinstance(mode, list) or len(mode) != steps:
            return None
        for xy in mode:
            if not isinstance(xy, list) or len(xy) != 2 or not (_number(xy[0]) and _number(xy[1])):
                return None
    return len(v), steps


def _short(v: Any, limit: int = 120) -> str:
    text = repr(v)
    return text if len(text) <= limit else text[:limit] + "..."


class _Forecasts:
    """The exact path's forecast columns: every box has 'trajs' and 'trajs_prob' with one shape,
    or no box has them."""

    def __init__(self, path: Path, n: int) -> None:
        self.path, self.n = path, n
        self.present: bool | None = None  # decided by the first box
        self.first = ""
        self.trajs: np.ndarray | None = None
        self.prob: np.ndarray | None = None

    def add(self, k: int, token: str, i: int, box: dict[str, Any]) -> None:
        where = functools.partial(_where, self.path, token, i)
        has_t, has_p = "trajs" in box, "trajs_prob" in box
        if has_t != has_p:
            have, lack = ("trajs", "trajs_prob") if has_t else ("trajs_prob", "trajs")
            raise DataError(f"{where(lack)} is missing: the box has '{have}'; forecasts need both 'trajs' "
                            "and 'trajs_prob'")
        if self.present is None:
            self.present, self.first = has_t, f"sample {token} box {i}"
        elif has_t != self.present:
            state = "has" if has_t else "has no"
            other = "has them" if self.present else "has none"
            raise DataError(f"{where('trajs')}: the box {state} forecasts but the first box ({self.first}) "
                            f"{other}; either every box has 'trajs' and 'trajs_prob' or none has")
        if not has_t:
            return
        trajs, prob = box["trajs"], box["trajs_prob"]
        shape = _traj_shape(trajs)
        if shape is None:
            raise DataError(f"{where('trajs')} must be an M x T x 2 nested list of numbers (M >= 1 modes of "
                            f"T >= 1 [x, y] steps, every mode as long), found {_short(trajs)}")
        if self.trajs is None:
            self.trajs = np.zeros((self.n, *shape, 2))
            self.prob = np.zeros((self.n, shape[0]))
        m, t = self.trajs.shape[1:3]
        if shape != (m, t):
            raise DataError(f"{where('trajs')} has M x T = {shape[0]} x {shape[1]} (modes x steps); the first "
                            f"box ({self.first}) has {m} x {t}: every box must have the same")
        if not all(math.isfinite(c) for mode in trajs for xy in mode for c in xy):
            raise DataError(f"{where('trajs')} holds a NaN or infinite value: {_short(trajs)}")
        if not isinstance(prob, list) or len(prob) != m or not all(_number(x) for x in prob):
            raise DataError(f"{where('trajs_prob')} must be a list of M = {m} numbers (one per mode of "
                            f"'trajs'), found {_short(prob)}")
        if not all(math.isfinite(x) and x >= 0 for x in prob):
            raise DataError(f"{where('trajs_prob')} = {_short(prob)}: probabilities must be finite and >= 0")
        self.trajs[k] = trajs
        assert self.prob is not None
        self.prob[k] = prob


def _parse_exact(path: Path, data: Any, max_boxes: int) -> Predictions:
    """Columns from the parsed JSON, checking every box; DataError names what is wrong."""
    if not isinstance(data, dict):
        raise DataError(f"{path}: a submission is a JSON object with 'meta' and 'results', found a "
                        f"{type(data).__name__}")
    for key in ("meta", "results"):
        if key not in data:
            raise DataError(f"{path}: no '{key}' field (a nuScenes submission has 'meta' and 'results')")
    if not isinstance(data["results"], dict):
        raise DataError(f"{path}: 'results' must map sample tokens to lists of boxes, found a "
                        f"{type(data['results']).__name__}")
    if not isinstance(data["meta"], dict):
        raise DataError(f"{path}: 'meta' must be an object, found a {type(data['meta']).__name__}")
    tokens = list(data["results"])
    n = sum(len(v) for v in data["results"].values() if isinstance(v, list))
    cols = {"sample": np.zeros(n, np.int64), "translation": np.zeros((n, 3)), "size": np.zeros((n, 3)),
            "rotation": np.zeros((n, 4)), "velocity": np.zeros((n, 2)), "detection_class": np.zeros(n, np.int64),
            "score": np.zeros(n), "attribute": np.zeros(n, np.int64), "num_pts": np.full(n, -1, np.int64)}
    forecasts = _Forecasts(path, n)
    k = 0
    for s, token in enumerate(tokens):
        boxes = data["results"][token]
        if not isinstance(boxes, list):
            raise DataError(f"{path}: sample {token}: expected a list of boxes, found a {type(boxes).__name__}")
        if len(boxes) > max_boxes:
            raise DataError(f"{path}: sample {token} has {len(boxes)} boxes; at most {max_boxes} per sample "
                            "are allowed (the nuScenes rule): keep the highest-scoring ones")
        for i, box in enumerate(boxes):
            if not isinstance(box, dict):
                raise DataError(f"{_where(path, token, i)} is a {type(box).__name__}, not an object")
            for field in BOX_FIELDS:
                if field not in box:
                    raise DataError(f"{_where(path, token, i)} has no field '{field}'")
            if box["sample_token"] != token:
                raise DataError(f"{_where(path, token, i, 'sample_token')} is {box['sample_token']!r}, not the "
                                "sample it is listed under")
            for field, size in VECTOR_SIZES.items():
                v = box[field]
                if not isinstance(v, list) or len(v) != size or not all(_number(x) for x in v):
                    raise DataError(f"{_where(path, token, i, field)} must be a list of {size} numbers, found {v!r}")
                if field != "velocity" and not all(math.isfinite(x) for x in v):
                    raise DataError(f"{_where(path, token, i, field)} holds a NaN or infinite value: {v!r}")
                cols[field][k] = v
            if not all(x > 0 for x in box["size"]):
                raise DataError(f"{_where(path, token, i, 'size')} must be > 0 in every dimension, found "
                                f"{box['size']!r}")
            if not any(x != 0 for x in box["rotation"]):
                raise DataError(f"{_where(path, token, i, 'rotation')} is the zero quaternion")
            name = box["detection_name"]
            if name not in _CLASS_INDEX:
                raise DataError(f"{_where(path, token, i, 'detection_name')} = {name!r} is not a detection "
                                f"class; known: {', '.join(DETECTION_CLASSES)}")
            attr = box["attribute_name"]
            if attr != "" and attr not in _ATTR_INDEX:
                raise DataError(f"{_where(path, token, i, 'attribute_name')} = {attr!r} is not a nuScenes "
                                f"attribute; known: '' (none), {', '.join(ATTRIBUTES)}")
            score = box["detection_score"]
            if not _number(score) or math.isnan(score):
                raise DataError(f"{_where(path, token, i, 'detection_score')} must be a number, found {score!r}")
            if score < 0 or math.isinf(score):
                raise DataError(
                    f"{_where(path, token, i, 'detection_score')} = {score!r}: scores must be finite and >= 0 "
                    "(the official devkit crashes on negative scores: its interpolated confidence ends "
                    "at 0, above them, and fails its 'descending' check); rescale the scores, e.g. "
                    "with a sigmoid")
            if "num_pts" in box:
                if not isinstance(box["num_pts"], int) or isinstance(box["num_pts"], bool):
                    raise DataError(f"{_where(path, token, i, 'num_pts')} must be an integer, found {box['num_pts']!r}")
                cols["num_pts"][k] = box["num_pts"]
            forecasts.add(k, token, i, box)
            cols["sample"][k] = s
            cols["detection_class"][k] = _CLASS_INDEX[name]
            cols["score"][k] = float(score)
            cols["attribute"][k] = _ATTR_INDEX.get(attr, NO_ATTRIBUTE)
            k += 1
    return Predictions(sample_tokens=tokens, meta=data["meta"], trajs=forecasts.trajs, trajs_prob=forecasts.prob,
                       **cols)


# ---------------------------------------------------------------------------- fast path
_OPEN, _CLOSE, _SPACE = ord("{"), ord("}"), ord(" ")
_WHITESPACE: Final[bytes] = b" \t\r\n"
_STRUCTURAL: Final[bytes] = b'{}[]:,"\\' + _WHITESPACE
_KEEP_IN_STRUCTURE: Final[bytes] = bytes(b for b in range(256) if b not in _STRUCTURAL + b"\x00")
"""Deleting these leaves a JSON text's structure: braces, brackets, colons, commas, quotes,
backslashes and whitespace (and the NUL that marks a box in the skeleton; raw NUL is invalid
JSON). With whitespace in it, a box has whitespace only where the first box has it: between
tokens, never inside a string or a number (checked on the first box), so that dropping it from
the CSV text changes no value."""
_TO_CSV: Final[bytes] = bytes.maketrans(b"{}[]:", b"\n\n,,,")
_WS_BYTES: Final[np.ndarray] = np.frombuffer(_WHITESPACE, dtype=np.uint8)
FORECAST_FIELDS: Final[tuple[str, str]] = ("trajs", "trajs_prob")


@dataclasses.dataclass(frozen=True)
class _Skeleton:
    """Where the box objects are, and the file without them (parsed by orjson)."""

    starts: np.ndarray  # (P,) offset of each box's '{'
    ends: np.ndarray  # (P,) offset after each box's '}'
    gap_index: np.ndarray  # offsets of every byte outside the boxes
    gap_bytes: np.ndarray  # those bytes
    marked: bytes  # the gap bytes with a NUL where each box was (raw NUL is not valid JSON)
    tokens: list[str]
    counts: list[int]
    meta: dict[str, Any]


def _skeleton(buf: Any, max_boxes: int) -> _Skeleton | None:
    arr = np.frombuffer(buf, dtype=np.uint8)
    where = byte_positions(arr, _OPEN, _CLOSE)
    if len(where) == 0:
        return None
    is_open = arr[where] == _OPEN
    level = np.cumsum(np.where(is_open, 1, -1), dtype=np.int64)
    if level.min() < 0 or level[-1] != 0:
        return None
    depth = level - is_open  # nesting depth of each opening brace (top-level object: 0)
    innermost = np.zeros(len(where), dtype=bool)
    innermost[:-1] = is_open[:-1] & ~is_open[1:]
    box = np.flatnonzero(innermost & (depth == 2))  # top -> results -> (list) -> box
    starts = where[box]
    # a box is a list element: '[' or ',' before it (a meta object's own object follows ':')
    prev = np.full(len(starts), _SPACE, dtype=np.uint8)
    look = np.arange(len(starts))
    for back in range(1, 17):
        at = starts[look] - back
        prev[look] = np.where(at >= 0, arr[np.maximum(at, 0)], ord(":"))
        look = look[np.isin(prev[look], _WS_BYTES)]
        if not len(look):
            break
    if len(look):
        return None
    box = box[(prev == ord("[")) | (prev == ord(","))]
    starts, ends = where[box], where[box + 1] + 1
    gap_lo = np.concatenate([[0], ends])
    gap_hi = np.concatenate([starts, [len(arr)]])
    lengths = gap_hi - gap_lo
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    idx = np.repeat(gap_lo - offsets, lengths) + np.arange(int(lengths.sum()))
    gaps = arr[idx]
    if not gaps.all():  # a raw NUL (invalid JSON) would pass for a box marker
        return None
    # the gaps with a NUL for each box: one copy, out[box_at + k] for box k
    box_at = np.cumsum(lengths)[:-1]
    out = np.zeros(len(gaps) + len(starts), dtype=np.uint8)
    keep = np.ones(len(out), dtype=bool)
    keep[box_at + np.arange(len(starts))] = False
    out[keep] = gaps
    marked = out.tobytes()
    try:
        skel = orjson.loads(marked.replace(b"\x00", b"0"))
    except orjson.JSONDecodeError:
        return None
    if not (isinstance(skel, dict) and isinstance(skel.get("results"), dict) and isinstance(skel.get("meta"), dict)):
        return None
    counts = []
    for v in skel["results"].values():
        if not isinstance(v, list) or v.count(0) != len(v) or len(v) > max_boxes:
            return None
        counts.append(len(v))
    if sum(counts) != len(starts):
        return None
    return _Skeleton(starts, ends, idx, gaps, marked, list(skel["results"]), counts, skel["meta"])


def _token_layout(box: dict[str, Any]) -> list[tuple[str, str, int]] | None:
    """The CSV fields the first box turns into (see :func:`_parse_csv`): per field (kind, box
    field, flat index), kind 'key', 'empty', 'num', 'int' or 'str'; None when the box is not of
    the canonical kind (a known field of the wrong type, an unknown field, nesting)."""
    out: list[tuple[str, str, int]] = []

    def value(field: str, v: Any, flat: list[int], depth: int) -> bool:
        if isinstance(v, list):
            if depth == 0 or not v:
                return False
            out.append(("empty", field, -1))
            for e in v:
                if not value(field, e, flat, depth - 1):
                    return False
            out.append(("empty", field, -1))
            return True
        if depth != 0:
            return False
        if isinstance(v, bool) or not isinstance(v, (int, float, str)):
            return False
        if field == "num_pts":
            if not isinstance(v, int):
                return False
            out.append(("int", field, 0))
        elif isinstance(v, str):
            out.append(("str", field, 0))
        else:
            out.append(("num", field, flat[0]))
            flat[0] += 1
        return True

    depths = {**dict.fromkeys(VECTOR_SIZES, 1), "trajs": 3, "trajs_prob": 1}
    kinds = {"sample_token": str, "detection_name": str, "attribute_name": str, "detection_score": float,
             "num_pts": int}
    for field, v in box.items():
        if field not in depths and field not in kinds:
            return None
        if field in kinds and isinstance(v, str) != (kinds[field] is str):
            return None
        out.append(("key", field, -1))
        if not value(field, v, [0], depths.get(field, 0)):
            return None
    return out


def _parse_csv(path: Path, buf: Any, sk: _Skeleton) -> Predictions | None:
    """The canonical layout, every box with the first box's keys, key order, list lengths and
    spacing: the boxes become lines of a CSV text parsed by pyarrow.

    A byte translation maps ``{`` and ``}`` to newlines and ``[``, ``]``, ``:`` to commas (and
    drops whitespace), so that each box is one line of fields: keys, values, and the empty
    fields between adjacent delimiters; the bytes between boxes become newlines. The file's
    structure (braces, brackets, colons, commas, quotes, backslashes, whitespace, in order) must
    equal the skeleton's with the first box's at every box, which pins every delimiter and quote
    to its JSON role and keeps whitespace out of values; the keys, the empty fields and every
    value are then checked by column."""
    if not len(sk.starts):
        return None
    first_bytes = bytes(buf[int(sk.starts[0]):int(sk.ends[0])])
    try:
        first = orjson.loads(first_bytes)
    except orjson.JSONDecodeError:
        return None
    if not isinstance(first, dict):
        return None
    layout = _token_layout(first)
    if layout is None or any(f not in first for f in BOX_FIELDS):
        return None
    if ("trajs" in first) != ("trajs_prob" in first):
        return None
    names = [f"f{i}" for i in range(len(layout))]
    types = {name: _CSV_TYPES[kind] for name, (kind, _, _) in zip(names, layout)}
    options = (pcsv.ReadOptions(column_names=names, block_size=1 << 20),
               pcsv.ParseOptions(newlines_in_values=False, double_quote=False),
               pcsv.ConvertOptions(column_types=types, null_values=[""], strings_can_be_null=False,
                                   quoted_strings_can_be_null=False))
    with stopwatch(log, "submission: structure check, CSV text and parse"):
        parsed = _csv_chunks(buf, sk, options)
    if parsed is None:
        return None
    structure, tables = parsed
    # every delimiter and quote where the skeleton and the first box put them
    expected = sk.marked.translate(None, _KEEP_IN_STRUCTURE).replace(
        b"\x00", first_bytes.translate(None, _KEEP_IN_STRUCTURE))
    if structure != expected:
        return None
    del structure, expected
    table = pa.concat_tables(tables)
    n = len(sk.starts)
    if table.num_rows != n:
        return None
    fields: dict[str, list[str]] = {}
    for name, (kind, field, _) in zip(names, layout):
        col = table.column(name)
        if kind == "key":
            if not pc.all(pc.equal(col, field)).as_py():
                return None
        elif kind != "empty":
            if col.null_count:
                return None
            fields.setdefault(field, []).append(name)

    def numbers(field: str) -> np.ndarray:
        """(n, k) float64 of the field's k number columns, chunks copied once into place."""
        names_ = fields[field]
        out = np.empty((n, len(names_)))
        for j, name in enumerate(names_):
            np.concatenate([c.to_numpy() for c in table.column(name).chunks], out=out[:, j])
        return out

    cols = {f: numbers(f) for f in VECTOR_SIZES}
    if any(cols[f].shape[1] != size for f, size in VECTOR_SIZES.items()):
        return None
    if not np.all(np.isfinite(cols["velocity"])):
        # NaN / Infinity literals (Python's json.dump); pyarrow also reads spellings JSON forbids
        v = cols["velocity"]
        if (np.count_nonzero(np.isnan(v)) != _count(buf, b"NaN")
                or np.count_nonzero(np.isinf(v)) != _count(buf, b"Infinity")):
            return None
    score = table.column(fields["detection_score"][0]).to_numpy()
    trajs = trajs_prob = None
    if "trajs" in first:
        shape = _traj_shape(first["trajs"])
        if shape is None or not isinstance(first["trajs_prob"], list):
            return None
        m, t = shape
        trajs = numbers("trajs")
        trajs_prob = numbers("trajs_prob")
        if (trajs.shape[1] != m * t * 2 or trajs_prob.shape[1] != m or not np.all(np.isfinite(trajs))
                or not np.all(np.isfinite(trajs_prob)) or np.any(trajs_prob < 0)):
            return None
        trajs = trajs.reshape(n, m, t, 2)
    num_pts = table.column(fields["num_pts"][0]).to_numpy() if "num_pts" in fields else None
    strings = {f: table.column(fields[f][0]) for f in ("sample_token", "detection_name", "attribute_name")}
    if any(col[0].as_py() != first[f] for f, col in strings.items()):
        return None  # whitespace (or an escape) inside one of the first box's strings
    return _checked(sk.tokens, np.repeat(np.arange(len(sk.counts)), sk.counts), sk.meta, cols, score, strings,
                    num_pts, trajs, trajs_prob)


_CSV_TYPES: Final[dict[str, pa.DataType]] = {"key": pa.string(), "str": pa.string(), "empty": pa.null(),
                                             "num": pa.float64(), "int": pa.int64()}
CSV_CHUNK: Final[int] = 16 << 20
"""Bytes of the submission turned into CSV text at once: each chunk's text is parsed (pyarrow,
GIL released) while the next one is translated (GIL held)."""


def _csv_chunks(buf: Any, sk: _Skeleton, options: tuple[Any, Any, Any]) -> tuple[bytes, list[pa.Table]] | None:
    """The structure of ``buf`` (its bytes of :data:`_STRUCTURAL`, in order) and its boxes parsed
    as CSV, chunk by chunk (chunks end at box starts, so that each holds whole boxes); None when
    pyarrow rejects a chunk."""
    n = len(sk.starts)
    targets = np.arange(1, max(1, len(buf) // CSV_CHUNK)) * CSV_CHUNK
    cut = np.unique(np.clip(np.searchsorted(sk.starts, targets), 1, n))
    cut = cut[cut < n]
    bounds = [0, *sk.starts[cut].tolist(), len(buf)]
    gap_at = np.searchsorted(sk.gap_index, bounds)
    structure: list[bytes] = []
    pending: list[concurrent.futures.Future[pa.Table]] = []
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="fsbench-csv") as parser:
        for k in range(len(bounds) - 1):
            lo, hi = bounds[k], bounds[k + 1]
            chunk = bytearray(memoryview(buf)[lo:hi])  # one copy
            structure.append(chunk.translate(None, _KEEP_IN_STRUCTURE))
            # the bytes between boxes -> '}' -> newlines: blank lines, which the CSV reader skips
            np.frombuffer(chunk, dtype=np.uint8)[sk.gap_index[gap_at[k]:gap_at[k + 1]] - lo] = _CLOSE
            text = chunk.translate(_TO_CSV, _WHITESPACE)
            del chunk
            pending.append(parser.submit(pcsv.read_csv, pa.py_buffer(text), *options))
        tables = []
        failed = False
        for fut in pending:
            try:
                tables.append(fut.result())
            except (pa.ArrowInvalid, pa.ArrowTypeError):
                failed = True
    if failed:
        return None
    return b"".join(structure), tables


def _checked(tokens: list[str], sample: np.ndarray, meta: dict[str, Any], cols: dict[str, np.ndarray],
             score: np.ndarray, strings: dict[str, Any], num_pts: np.ndarray | None, trajs: np.ndarray | None,
             trajs_prob: np.ndarray | None) -> Predictions | None:
    """Predictions from parsed columns (``strings``: the three string columns) when every value
    passes the exact path's checks, else None (the exact path then names the first bad box)."""
    cls_idx = pc.index_in(strings["detection_name"], value_set=pa.array(DETECTION_CLASSES))
    attrs = strings["attribute_name"]
    attr_idx = pc.index_in(attrs, value_set=pa.array(ATTRIBUTES))
    if cls_idx.null_count or pc.any(pc.and_(attr_idx.is_null(), pc.not_equal(attrs, ""))).as_py():
        return None
    if not _tokens_match(strings["sample_token"], tokens, np.bincount(sample, minlength=len(tokens))):
        return None
    return _predictions(tokens, sample, meta, cols, score, _indices(cls_idx), _indices(attr_idx.fill_null(NO_ATTRIBUTE)),
                        num_pts, trajs, trajs_prob)


def _predictions(tokens: list[str], sample: np.ndarray, meta: dict[str, Any], cols: dict[str, np.ndarray],
                 score: np.ndarray, detection_class: np.ndarray, attribute: np.ndarray, num_pts: np.ndarray | None,
                 trajs: np.ndarray | None, trajs_prob: np.ndarray | None) -> Predictions | None:
    """Predictions when the numbers pass the exact path's checks (finite, sizes > 0, no zero
    quaternion, scores finite and >= 0), else None."""
    if (not np.all(np.isfinite(cols["translation"])) or not np.all(np.isfinite(cols["size"]))
            or not np.all(np.isfinite(cols["rotation"])) or np.any(cols["size"] <= 0)
            or np.any(~np.any(cols["rotation"] != 0, axis=1))
            or not np.all(np.isfinite(score)) or np.any(score < 0)):
        return None
    n = len(sample)
    return Predictions(
        sample_tokens=tokens, sample=np.asarray(sample, np.int64), translation=cols["translation"],
        size=cols["size"], rotation=cols["rotation"], velocity=cols["velocity"],
        detection_class=detection_class, score=np.asarray(score, np.float64), attribute=attribute,
        num_pts=np.full(n, -1, np.int64) if num_pts is None else np.asarray(num_pts, np.int64),
        meta=meta, trajs=trajs, trajs_prob=trajs_prob)


def _tokens_match(col: Any, tokens: list[str], counts: np.ndarray) -> bool:
    """Whether the string column ``col`` (an array or chunked) holds ``tokens[0]`` ``counts[0]`` times, then
    ``tokens[1]`` ``counts[1]`` times, ...: offsets and bytes compared against the expected text
    (the boxes' own sample_token against the key they are listed under)."""
    if not pa.types.is_string(col.type) or col.null_count:
        return pc.all(pc.equal(col, pa.array(tokens, pa.string()).take(
            pa.array(np.repeat(np.arange(len(tokens)), counts))))).as_py() is True
    encoded = [t.encode() for t in tokens]
    expected = b"".join(t * int(c) for t, c in zip(encoded, counts))
    want = np.repeat(np.fromiter((len(t) for t in encoded), np.int64, len(encoded)), counts)
    got, parts, at = [], [], 0
    for chunk in col.chunks if isinstance(col, pa.ChunkedArray) else [col]:
        offsets = np.frombuffer(chunk.buffers()[1], dtype=np.int32)[chunk.offset:chunk.offset + len(chunk) + 1]
        got.append(np.diff(offsets))
        parts.append(memoryview(chunk.buffers()[2])[offsets[0]:offsets[-1]] if len(chunk) else b"")
        at += len(chunk)
    lengths = np.concatenate(got) if got else np.zeros(0, np.int64)
    return at == len(want) and np.array_equal(lengths, want) and b"".join(parts) == expected


def _indices(a: Any) -> np.ndarray:
    if isinstance(a, pa.ChunkedArray):
        a = a.combine_chunks()
    return a.to_numpy(zero_copy_only=False).astype(np.int64)


@dataclasses.dataclass(frozen=True)
class _RawField:
    """One comma-separated piece of the first box: a fixed prefix (key, ':', '[', opening
    quote, spaces), the value, a fixed suffix (closing quote, ']', spaces)."""

    kind: str  # 'num', 'int' or 'str'
    field: str  # the box field
    flat: int  # index within a number list, 0 otherwise
    prefix: bytes
    suffix: bytes


_RAW_PIECE: Final[re.Pattern[bytes]] = re.compile(
    rb'([ \t]*(?:"([^"\\]*)"[ \t]*:)?[ \t\[]*)("[^"\\]*"|[^ \t\[\]",:{}]+)([ \t\]]*)')
RAW_MAX_AFFIXED: Final[int] = 32
"""Pieces with a prefix or suffix cost a pass of string work each (a box of the detection
layout has 12); beyond this many (forecasts: one per step) the translated-CSV path is faster."""
_FILLER: Final[int] = _CLOSE
_INT_SPELLING: Final[str] = r"^-?(0|[1-9][0-9]*)$"


def _raw_layout(interior: bytes, layout: list[tuple[str, str, int]]) -> list[_RawField] | None:
    """The pieces of the first box's bytes between its braces, split at commas: one value each,
    in the order of ``layout`` (:func:`_token_layout`); None when a piece is not a key-and-value
    or value of that shape (a comma or escape in a string, a line break)."""
    values: list[tuple[str, str, int, str | None]] = []
    key: str | None = None
    for kind, field, flat in layout:
        if kind == "key":
            key = field
        elif kind != "empty":
            values.append((kind, field, flat, key))
            key = None
    pieces = interior.split(b",")
    if len(pieces) != len(values) or b"\n" in interior or b"\r" in interior:
        return None
    out = []
    for piece, (kind, field, flat, key) in zip(pieces, values):
        m = _RAW_PIECE.fullmatch(piece)
        if m is None or (m.group(2) is None) != (key is None) or (key is not None and m.group(2) != key.encode()):
            return None
        prefix, value, suffix = m.group(1), m.group(3), m.group(4)
        if (kind == "str") != value.startswith(b'"'):
            return None
        if kind == "str":
            prefix, suffix = prefix + b'"', b'"' + suffix
        out.append(_RawField(kind, field, flat, prefix, suffix))
    return out


def _parse_raw(buf: Any, sk: _Skeleton, on_parse_start: Callable[[], object] | None = None) -> Predictions | None:
    """The canonical layout on one line per box (compact or ``json.dump``'s spacing, no
    forecasts): the file's bytes are read as CSV, with a few bytes per box changed.

    Each box's ``{`` becomes a newline, its ``}`` a comma and the bytes between boxes a filler,
    so that every box is one line of comma-separated pieces (quoting off: a pure split) and one
    trailing field. Each piece must be the first box's piece with another value: its prefix
    (key, colon, brackets, opening quote, spaces) and suffix checked on every row, the value
    parsed from what lies between (numbers by pyarrow's parser, strings checked against the
    known names and the sample tokens). The line count equals the box count (a line break
    inside a box splits it into lines of the wrong width). So each box's bytes are the first
    box's with other values, which is valid JSON giving these columns. ``buf`` (writable) is
    edited in place, and restored unless the parse succeeds (nothing reads it then).
    ``on_parse_start``: called just before the parse."""
    if not len(sk.starts) or memoryview(buf).readonly:
        return None
    first = _first_box(buf, sk)
    if first is None or "trajs" in first or "trajs_prob" in first:
        return None
    layout = _token_layout(first)
    if layout is None or any(f not in first for f in BOX_FIELDS):
        return None
    pieces = _raw_layout(bytes(buf[int(sk.starts[0]) + 1:int(sk.ends[0]) - 1]), layout)
    if pieces is None or sum(1 for f in pieces if f.prefix or f.suffix) > RAW_MAX_AFFIXED:
        return None
    names = [f"f{i}" for i in range(len(pieces) + 1)]
    types = {name: pa.float64() if not (f.prefix or f.suffix) and f.kind == "num"
             else _DICT_BINARY if f.kind == "str" else pa.binary() for name, f in zip(names, pieces)}
    options = (pcsv.ReadOptions(column_names=names, block_size=1 << 20),
               pcsv.ParseOptions(quote_char=False, newlines_in_values=False, ignore_empty_lines=False),
               pcsv.ConvertOptions(column_types=types, include_columns=names[:-1], null_values=[],
                                   strings_can_be_null=False, check_utf8=False))
    arr = np.frombuffer(buf, dtype=np.uint8)
    with stopwatch(log, "submission: edits"):
        arr[sk.gap_index] = _FILLER
        arr[sk.starts] = ord("\n")
        arr[sk.ends - 1] = ord(",")

    def restore() -> None:
        arr[sk.gap_index] = sk.gap_bytes
        arr[sk.starts] = _OPEN
        arr[sk.ends - 1] = _CLOSE

    pred = None
    try:
        pred = _parse_edited(buf, sk, first, pieces, options, on_parse_start, restore)
    finally:
        if pred is None:  # the other paths read the original bytes (a parsed file is not read again)
            restore()
    return pred


def _parse_edited(buf: Any, sk: _Skeleton, first: dict[str, Any], pieces: list[_RawField], options: tuple[Any, Any, Any],
                  on_parse_start: Callable[[], object] | None, restore: Callable[[], None]) -> Predictions | None:
    """:func:`_parse_raw` once the bytes are edited: the CSV parse and the checks of every piece."""
    n = len(sk.starts)
    names = options[0].column_names
    body = pa.py_buffer(memoryview(buf)[int(sk.starts[0]) + 1:int(sk.ends[-1])])
    if on_parse_start is not None:
        on_parse_start()
    try:
        with stopwatch(log, "submission: CSV parse in place"):
            table = pcsv.read_csv(body, *options)  # one call: the GIL stays free for other threads
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return None
    finally:
        del body
    if table.num_rows != n or len({(f.field, f.flat) for f in pieces}) != len(pieces):
        return None
    sample = np.repeat(np.arange(len(sk.counts)), sk.counts)
    known = {"sample_token": {t.encode(): i for i, t in enumerate(sk.tokens)},
             "detection_name": {c.encode(): i for i, c in enumerate(DETECTION_CLASSES)},
             "attribute_name": {b"": NO_ATTRIBUTE, **{a.encode(): i for i, a in enumerate(ATTRIBUTES)}}}
    with stopwatch(log, "submission: prefixes, suffixes and values"):
        cols = {field: np.empty((n, size)) for field, size in VECTOR_SIZES.items()}
        cols["detection_score"] = np.empty((n, 1))
        if "num_pts" in first:
            cols["num_pts"] = np.empty((n, 1), dtype=np.int64)
        codes: dict[str, np.ndarray] = {}
        numbers: list[tuple[np.ndarray, pa.ChunkedArray, _RawField]] = []
        for name, piece in zip(names, pieces):
            if piece.kind == "str":
                code = _dictionary_codes(table.column(name), piece, known[piece.field])
                if code is None:
                    return None
                codes[piece.field] = code
            elif piece.field not in cols or piece.flat >= cols[piece.field].shape[1]:
                return None
            else:
                numbers.append((cols[piece.field][:, piece.flat], table.column(name), piece))
        if len(codes) != 3 or len(numbers) != sum(c.shape[1] for c in cols.values()):
            return None
        if not np.array_equal(codes["sample_token"], sample):
            return None  # a box listed under another sample
        with concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="fsbench-values") as pool:
            done = list(pool.map(lambda job: _raw_numbers(*job), numbers))  # pyarrow releases the GIL
        if not all(done):
            return None
    del table, numbers
    if not np.all(np.isfinite(cols["velocity"])):
        v = cols["velocity"]  # NaN / Infinity literals (Python's json.dump): one per value
        restore()  # counted in the original bytes
        if (np.count_nonzero(np.isnan(v)) != _count(buf, b"NaN")
                or np.count_nonzero(np.isinf(v)) != _count(buf, b"Infinity")):
            return None
    score = cols.pop("detection_score")[:, 0]
    num_pts = cols.pop("num_pts")[:, 0] if "num_pts" in cols else None
    return _predictions(sk.tokens, sample, sk.meta, cols, score, codes["detection_name"], codes["attribute_name"],
                        num_pts, None, None)


_DICT_BINARY: Final[pa.DataType] = pa.dictionary(pa.int32(), pa.binary())


def _dictionary_codes(col: pa.ChunkedArray, piece: _RawField, known: dict[bytes, int]) -> np.ndarray | None:
    """(n,) int64 codes of a string piece read as a dictionary column: each distinct value must
    be the piece's prefix, a known string and the suffix; None otherwise."""
    lo, hi = len(piece.prefix), len(piece.suffix)
    out, at = np.empty(len(col), dtype=np.int64), 0
    missing = 1 << 62  # no code
    for chunk in col.chunks:
        lut = np.empty(len(chunk.dictionary), dtype=np.int64)
        for j, v in enumerate(chunk.dictionary.to_pylist()):
            ok = len(v) >= lo + hi and v.startswith(piece.prefix) and v.endswith(piece.suffix)
            lut[j] = known.get(v[lo:len(v) - hi], missing) if ok else missing
        k = len(chunk)
        if chunk.null_count:
            return None
        out[at:at + k] = lut[np.frombuffer(chunk.indices.buffers()[1], dtype=np.int32, count=k,
                                           offset=chunk.indices.offset * 4)]
        at += k
    if at != len(out) or (len(out) and out.max() == missing):
        return None
    return out


def _raw_numbers(out: np.ndarray, col: pa.ChunkedArray, piece: _RawField) -> bool:
    """Parse one number piece's column into ``out`` (n,); False when a row differs from the
    first box's prefix and suffix or a value does not parse."""
    try:
        value = _raw_values(col, piece)
        if value is None:
            return False
        _fill(out, value)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return False
    return True


def _raw_values(col: pa.ChunkedArray, piece: _RawField) -> pa.ChunkedArray | None:
    """The values of one number piece's column: float64 numbers or int64 integers; None when a
    row's prefix or suffix differs from the first box's, or an integer is not spelled as JSON
    spells one. A value that does not parse raises ArrowInvalid."""
    if col.type == pa.float64():
        return col
    lo, hi = len(piece.prefix), len(piece.suffix)
    if len(col) and pc.min(pc.binary_length(col)).as_py() < lo + hi:
        return None
    if lo and not pc.all(pc.starts_with(col, piece.prefix.decode())).as_py():
        return None
    if hi and not pc.all(pc.ends_with(col, piece.suffix.decode())).as_py():
        return None
    value = pc.binary_slice(col, lo, -hi if hi else 1 << 30) if lo or hi else col
    if piece.kind == "num":
        return pc.cast(value, pa.float64())
    if not pc.all(pc.match_substring_regex(value, _INT_SPELLING)).as_py():
        return None
    return pc.cast(value, pa.int64())


def _fill(out: np.ndarray, col: pa.ChunkedArray) -> None:
    """Copy a number column without nulls into ``out`` (n,), chunk by chunk, from the buffers."""
    if col.null_count:
        raise pa.ArrowInvalid("null in a number column")
    at = 0
    for chunk in col.chunks:
        k = len(chunk)
        out[at:at + k] = np.frombuffer(chunk.buffers()[1], dtype=out.dtype, count=k,
                                       offset=chunk.offset * out.itemsize)
        at += k
    if at != len(out):
        raise pa.ArrowInvalid("column length")


def _first_box(buf: Any, sk: _Skeleton) -> dict[str, Any] | None:
    try:
        first = orjson.loads(bytes(buf[int(sk.starts[0]):int(sk.ends[0])]))
    except orjson.JSONDecodeError:
        return None
    return first if isinstance(first, dict) else None


def _parse_json_stream(buf: Any, sk: _Skeleton) -> Predictions | None:
    """Any key order and layout (no NaN, no forecasts): pyarrow's JSON reader parses the boxes as
    a stream of objects (the bytes between them turned into spaces)."""
    if buf.find(b"NaN") >= 0 or buf.find(b"Infinity") >= 0:
        return None
    sample = np.repeat(np.arange(len(sk.counts)), sk.counts)
    n = len(sample)
    if n == 0:
        z = np.zeros
        return Predictions(sk.tokens, sample.astype(np.int64), z((0, 3)), z((0, 3)), z((0, 4)), z((0, 2)),
                           z(0, np.int64), z(0), z(0, np.int64), z(0, np.int64), sk.meta)
    stream = bytearray(buf)
    np.frombuffer(stream, dtype=np.uint8)[sk.gap_index] = _SPACE
    try:
        table = pj.read_json(pa.py_buffer(stream), parse_options=pj.ParseOptions(newlines_in_values=True),
                             read_options=pj.ReadOptions(block_size=16 << 20))
    except pa.ArrowInvalid:
        return None
    del stream
    if (table.num_rows != n or any(f not in table.column_names for f in BOX_FIELDS)
            or any(f in table.column_names for f in FORECAST_FIELDS)):
        return None
    cols: dict[str, np.ndarray] = {}
    for field, size in VECTOR_SIZES.items():
        col = table.column(field).combine_chunks()
        if col.null_count or not pa.types.is_list(col.type) or not (
                pa.types.is_floating(col.type.value_type) or pa.types.is_integer(col.type.value_type)):
            return None
        lengths = pc.list_value_length(col).to_numpy()
        if np.any(lengths != size):
            return None
        values = col.flatten()
        if values.null_count:
            return None
        cols[field] = values.cast(pa.float64()).to_numpy().reshape(n, size)
    strings = {}
    for field in ("sample_token", "detection_name", "attribute_name"):
        col = table.column(field)
        if col.null_count or not pa.types.is_string(col.type):
            return None
        strings[field] = col.combine_chunks()
    score = table.column("detection_score")
    if score.null_count or not (pa.types.is_floating(score.type) or pa.types.is_integer(score.type)):
        return None
    score_np = score.combine_chunks().cast(pa.float64()).to_numpy()
    num_pts = None
    if "num_pts" in table.column_names:
        col = table.column("num_pts").combine_chunks()
        if not pa.types.is_integer(col.type) and not pa.types.is_null(col.type):
            return None
        num_pts = np.full(n, -1, dtype=np.int64)
        if not pa.types.is_null(col.type):
            present = col.is_valid().to_numpy(zero_copy_only=False)
            num_pts[present] = col.filter(col.is_valid()).to_numpy()
    return _checked(sk.tokens, sample, sk.meta, cols, score_np, strings, num_pts, None, None)


def _parse_fast(path: Path, buf: Any, max_boxes: int, on_parse_start: Callable[[], object] | None = None
                ) -> Predictions | None:
    """The fast paths (see the module docstring); None when the file needs the exact path."""
    with stopwatch(log, "submission: skeleton"):
        sk = _skeleton(buf, max_boxes)
    started = False

    def start() -> None:
        nonlocal started
        if on_parse_start is not None and not started:
            started = True
            on_parse_start()

    pred = None if sk is None else _parse_raw(buf, sk, start)
    start()  # (when the in-place path did not run)
    if sk is None or pred is not None:
        return pred
    pred = _parse_csv(path, buf, sk)
    return pred if pred is not None else _parse_json_stream(buf, sk)


def read_submission(path: Path, max_boxes_per_sample: int = 500) -> Predictions:
    """Read and check a nuScenes detection submission JSON (see the module docstring)."""
    return read_submission_hashed(path, max_boxes_per_sample, hashed=False)[0]


def read_submission_hashed(path: Path, max_boxes_per_sample: int = 500, *, hashed: bool = True,
                           on_parse_start: Callable[[], object] | None = None) -> tuple[Predictions, str | None]:
    """:func:`read_submission` and the sha256 of the file's bytes (hashed in a thread while the
    file is parsed; None without ``hashed``).

    ``on_parse_start`` is called once the boxes are located, when the parse goes on mostly in
    pyarrow's threads without the GIL: the moment to start other work in a thread (before it,
    a thread holding the GIL slows the numpy scan of the file)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path} does not exist")
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="fsbench-sha256") as pool:
        digest = pool.submit(sha256_of, path) if hashed else None  # the file's pages; hashlib releases the GIL
        with stopwatch(log, "submission: file read"):
            buf = _read(path)
        fast = _parse_fast(path, buf, max_boxes_per_sample, on_parse_start)
        with stopwatch(log, "submission: the rest of the sha256"):
            sha = digest.result() if digest is not None else None
    if fast is not None:
        return fast, sha
    try:  # Python's parser: it accepts the NaN the devkit's json.dump writes
        data = json.loads(buf if isinstance(buf, (bytes, bytearray)) else bytes(buf))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not valid JSON (truncated or corrupt file?): {exc}") from None
    return _parse_exact(path, data, max_boxes_per_sample), sha


def _read(path: Path) -> Any:
    """The file's bytes in a writable buffer (the in-place CSV path edits and restores them):
    an anonymous memory map, which, unlike a ``bytearray``, is not zeroed before it is read
    into (the kernel's zeroed pages are written once); the read releases the GIL. (A private
    map of the file costs the same: the edits touch every page, and each is copied then.)"""
    size = path.stat().st_size
    return read_into(path, mmap.mmap(-1, size)) if size else bytearray()


def _count(buf: Any, sub: bytes) -> int:
    """``buf.count(sub)`` for any bytes-like buffer (a memory map has no ``count``)."""
    return buf.count(sub) if isinstance(buf, (bytes, bytearray)) else bytes(buf).count(sub)
