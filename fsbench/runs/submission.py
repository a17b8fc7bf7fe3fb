"""The nuScenes detection submission JSON, read into :class:`Predictions` columns.

A submission is ``{"meta": {...}, "results": {sample_token: [box, ...], ...}}``; each box has
``sample_token`` (its key), ``translation`` (3), ``size`` (3), ``rotation`` (4, w x y z),
``velocity`` (2; NaN allowed, as the devkit's ``json.dump`` writes an unknown velocity),
``detection_name``, ``detection_score``, ``attribute_name`` ('' allowed) and optionally
``num_pts`` (an integer). Boxes may carry forecasts: ``trajs`` (M x T x 2: M modes of T [x, y]
steps, in the frame ``meta.forecast_frame`` declares) and ``trajs_prob`` (M); either every box has
both, with one M and T, or none has. The boxes keep their order (samples in file order, then
list order): the row index breaks score ties exactly as the devkit does.

What is accepted is JSON (RFC 8259, UTF-8) as Python's ``json`` reads it, with ``NaN`` allowed
only in velocities, no key given twice in one object, nesting bounded by the interpreter's
recursion limit and numbers within float64 / int64. Everything else is refused with a message
naming the file and the JSON path of the bad field.

Two readers, one typed model (:class:`_Box`, msgspec):

- **exact** (:func:`_read_exact`): Python's ``json`` with a hook that refuses duplicate keys,
  then ``msgspec.convert`` into the typed model. It accepts every valid file and writes every
  error message.
- **fast** (:func:`_read_fast`): ``msgspec`` validates the whole file (every sample's list of
  boxes kept as raw bytes), then decodes the boxes straight into the typed model, several times
  faster than the exact reader (docs/benchmarks.md); in files of :data:`SPLIT_MIN_BYTES` or more the
  second half of the samples is decoded by a forked process, which sends its columns back
  through a pipe (``.npy`` arrays). It accepts a file only when it can prove the exact reader
  gives the same columns, and otherwise hands the file to the exact reader:

  1. msgspec is a strict RFC 8259 parser: any text it decodes, Python's ``json`` decodes to the
     same values (Python only accepts more: NaN, Infinity, lone surrogates, huge numbers);
  2. the file holds no backslash, so every string's bytes are its characters (no escapes) and a
     ``:`` byte is either inside a decoded string or follows a key;
  3. unknown fields are refused (the exact reader ignores them), so every string and key of the
     file is decoded somewhere we can see;
  4. the ``:`` bytes of the file equal the keys decoded plus the ``:`` inside decoded strings.
     A key given twice loses one key (and what its value held) in the decoded objects, so the
     count would fall short: equality proves no key was given twice;
  5. ``NaN`` (which msgspec does not read) is rewritten to ``null`` only in a file without
     ``null``; velocities admit null, and the count of nulls decoded in velocities must equal
     the count of ``NaN`` rewritten (a ``NaN`` inside a string makes no null, so it fails), with
     no null elsewhere (and none at all in a file without ``NaN``).

  A bad value found by the fast reader is reported by it (the exact reader would read the same
  value); one found in a split read is found again in one process, so that the message names
  the box in the whole file's terms.

  tests/runs/test_submission_property.py checks the claim with random byte edits of valid files.
"""

from __future__ import annotations

import gc
import io
import itertools
import json
import logging
import math
import os
import signal
import sys
from operator import attrgetter
from pathlib import Path
from typing import Any, Final, Literal, TypeVar

import msgspec
import numpy as np

from fsbench.errors import DataError
from fsbench.io import strictjson
from fsbench.nuscenes.categories import ATTRIBUTES, DETECTION_CLASSES
from fsbench.runs.predictions import NO_ATTRIBUTE, NO_NUM_PTS, Predictions, check_values
from fsbench.timing import stopwatch

T = TypeVar("T")

log = logging.getLogger(__name__)

BOX_FIELDS: Final[tuple[str, ...]] = ("sample_token", "translation", "size", "rotation", "velocity",
                                      "detection_name", "detection_score", "attribute_name")
_CLASS_INDEX: Final[dict[str, int]] = {c: i for i, c in enumerate(DETECTION_CLASSES)}
_ATTR_INDEX: Final[dict[str, int]] = {"": NO_ATTRIBUTE, **{a: i for i, a in enumerate(ATTRIBUTES)}}
_UNKNOWN: Final[int] = -99
_INT64: Final[int] = 1 << 63
_UNSET = msgspec.UNSET
_OPTIONAL: Final[tuple[str, ...]] = ("num_pts", "trajs", "trajs_prob")
_Unset = msgspec.UnsetType


class _Box(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    """One box as the fast reader decodes it (velocity null = a rewritten NaN)."""

    sample_token: str
    translation: tuple[float, float, float]
    size: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    velocity: tuple[float | None, float | None]
    detection_name: Literal[DETECTION_CLASSES]  # type: ignore[valid-type]
    detection_score: float
    attribute_name: Literal[("", *ATTRIBUTES)]  # type: ignore[valid-type]
    num_pts: int | _Unset = _UNSET
    trajs: list[list[tuple[float, float]]] | _Unset = _UNSET
    trajs_prob: list[float] | _Unset = _UNSET


_LOOSE_TYPES: Final[dict[str, Any]] = {"velocity": tuple[float, float], "detection_name": str, "attribute_name": str}
_LooseBox = msgspec.defstruct(
    "_LooseBox", [(f.name, _LOOSE_TYPES.get(f.name, f.type), *(() if f.required else (f.default,)))
                  for f in msgspec.structs.fields(_Box)], gc=False)
"""One box as the exact reader converts it: :class:`_Box` with other fields ignored (as the devkit
does), any string for the names (the checks name the bad one) and no null velocity."""


class _Submission(msgspec.Struct, forbid_unknown_fields=True):
    """The top level as the fast reader decodes it: each sample's list of boxes kept as raw,
    validated JSON, decoded later (in two processes for big files)."""

    meta: dict[str, Any]
    results: dict[str, msgspec.Raw]


_TOP: Final = msgspec.json.Decoder(_Submission)
_BOXES: Final = msgspec.json.Decoder(list[_Box])
_DECODE_ERRORS: Final = (msgspec.DecodeError, msgspec.ValidationError, RecursionError)
SPLIT_MIN_BYTES: Final[int] = 64 << 20
"""Files at least this big have the second half of their samples decoded by a forked process."""
_PARTS: Final[tuple[str, ...]] = ("sample", "translation", "size", "rotation", "velocity", "detection_class", "score",
                                  "attribute", "num_pts", "trajs", "trajs_prob")


def read_submission(path: Path, max_boxes_per_sample: int = 500) -> Predictions:
    """Read and check a nuScenes detection submission JSON (see the module docstring)."""
    path = Path(path)
    try:
        buf = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{path}: cannot read the submission: {exc.strerror or exc}") from None
    gc.disable()  # millions of small objects: the collector would walk them again and again
    try:
        with stopwatch(log, "submission: fast read"):
            pred = _read_fast(path, buf, max_boxes_per_sample)
        if pred is not None:
            return pred
        with stopwatch(log, "submission: exact read"):
            meta, results = _read_exact(path, buf)
        del buf
        return _columns(path, meta, results, max_boxes_per_sample)
    finally:
        gc.enable()


# ---------------------------------------------------------------------------- fast
def _read_fast(path: Path, buf: bytes, max_boxes: int) -> Predictions | None:
    """The predictions when the fast reader proves it reads ``buf`` as the exact one does; else
    None. DataError for a bad value (the exact reader would read the same value)."""
    if b"\\" in buf:
        return None
    nans = 0
    try:
        with stopwatch(log, "submission: the top level (every byte validated)"):
            top = _TOP.decode(buf)
    except _DECODE_ERRORS:
        nans = buf.count(b"NaN")  # msgspec does not read NaN: retry with null, which velocities admit
        if not nans or b"null" in buf:
            return None
        buf = buf.replace(b"NaN", b"null")
        try:
            top = _TOP.decode(buf)
        except _DECODE_ERRORS:
            return None
    meta_keys, meta_colons, meta_nulls = _walk(top.meta)
    if (meta_nulls and nans) or strictjson.first_refused(top.meta) is not None:
        return None  # (the exact reader names the integer beyond 64 bits)
    tokens, raws, meta = list(top.results), list(top.results.values()), top.meta
    del top
    split = len(tokens) // 2 if len(buf) >= SPLIT_MIN_BYTES and hasattr(os, "fork") else len(tokens)
    try:
        try:
            cols, keys = _merged(_decoded_parts(path, tokens, raws, split, max_boxes), split)
        except (DataError, _PartsDiffer):
            if split == len(tokens):
                raise
            cols, keys = _merged(_decoded_parts(path, tokens, raws, len(tokens), max_boxes), len(tokens))  # the
            # error again, in one process: named in the terms of the whole file (its first box, ...)
    except _NotFast:
        return None
    if buf.count(b":") != 2 + meta_keys + meta_colons + len(tokens) + keys:
        return None  # a key given twice (or a box under another sample, which the exact reader refuses)
    if np.count_nonzero(np.isnan(cols["velocity"])) != nans:
        return None  # a null in the file, or a NaN inside a string
    return Predictions(sample_tokens=tokens, meta=meta, **cols)


def _merged(parts: tuple[tuple[Predictions, int], tuple[Predictions, int]], split: int
            ) -> tuple[dict[str, np.ndarray], int]:
    """The columns of both parts, and their key counts added up."""
    (first, keys_a), (second, keys_b) = parts
    nonempty = [(p, offset) for p, offset in ((first, 0), (second, split)) if len(p)] or [(first, 0)]
    if len({None if p.trajs is None else p.trajs.shape[1:] for p, _ in nonempty}) > 1:
        raise _PartsDiffer()
    cols = {f: np.concatenate([getattr(p, f) + (offset if f == "sample" else 0) for p, offset in nonempty])
            for f in _PARTS if getattr(nonempty[0][0], f) is not None}
    return cols, keys_a + keys_b


def _decoded_parts(path: Path, tokens: list[str], raws: list[Any], split: int, max_boxes: int
                   ) -> tuple[tuple[Predictions, int], tuple[Predictions, int]]:
    """The columns and key counts of the samples before and after ``split``; those after it in
    a forked process when there are any (it sends its arrays back through a pipe)."""
    if split == len(tokens):
        return _part(path, tokens, raws, max_boxes), _part(path, [], [], max_boxes)
    read, write = os.pipe()
    pid = os.fork()  # other threads (hashing, the ground truth) may be running: the child uses only
    # msgspec, numpy and the pipe, never their locks, and leaves with os._exit
    if pid == 0:  # the child: decode, send, exit without the parent's cleanup
        try:
            os.close(read)
            pred, keys = _part(path, tokens[split:], raws[split:], max_boxes)
            out = io.BytesIO()  # (np.save needs a seekable file)
            for f in _PARTS:
                np.save(out, np.zeros(0) if getattr(pred, f) is None else getattr(pred, f), allow_pickle=False)
            np.save(out, np.array([keys, pred.trajs is None]), allow_pickle=False)
            with os.fdopen(write, "wb") as pipe:
                pipe.write(out.getbuffer())
        finally:
            os._exit(0)
    os.close(write)
    with os.fdopen(read, "rb") as inp:
        try:
            first = _part(path, tokens[:split], raws[:split], max_boxes)
        except BaseException:
            os.kill(pid, signal.SIGKILL)
            raise
        finally:
            with stopwatch(log, "submission: the other half's columns (waited for and received)"):
                received = _receive(inp)
            os.waitpid(pid, 0)
    if received is None:  # the child failed: decode that half here (for its error message)
        return first, _part(path, tokens[split:], raws[split:], max_boxes)
    arrays, (keys, no_trajs) = received[:-1], received[-1].tolist()
    cols = dict(zip(_PARTS, arrays)) | ({"trajs": None, "trajs_prob": None} if no_trajs else {})
    return first, (Predictions(sample_tokens=tokens[split:], meta={}, **cols), int(keys))


def _receive(inp: Any) -> list[np.ndarray] | None:
    """The child's arrays (None when it failed: it sent less)."""
    data = io.BytesIO(inp.read())  # (np.load needs a seekable file)
    try:
        return [np.load(data, allow_pickle=False) for _ in range(len(_PARTS) + 1)]
    except (ValueError, OSError, EOFError):
        return None


def _part(path: Path, tokens: list[str], raws: list[Any], max_boxes: int) -> tuple[Predictions, int]:
    """The columns of some samples' boxes, and their keys plus the ':' in their tokens."""
    try:
        with stopwatch(log, f"submission: boxes of {len(tokens)} samples"):
            results = {t: _BOXES.decode(r) for t, r in zip(tokens, raws)}
    except _DECODE_ERRORS:
        raise _NotFast() from None
    boxes = list(itertools.chain.from_iterable(results.values()))
    keys = len(BOX_FIELDS) * len(boxes) + sum(len(boxes) - list(map(attrgetter(f), boxes)).count(_UNSET)
                                               for f in _OPTIONAL)
    keys += sum(t.count(":") * (1 + len(v)) for t, v in results.items() if ":" in t)
    return _columns(path, {}, results, max_boxes), keys


class _NotFast(Exception):
    """A part the fast reader cannot decode (the exact reader decides)."""


class _PartsDiffer(Exception):
    """The two parts' forecasts differ (presence or shape): read again in one process, which names the box."""


def _walk(value: Any) -> tuple[int, int, int]:
    """(keys, ':' inside strings, nulls) of a decoded JSON value, iteratively."""
    keys = colons = nulls = 0
    stack = [value]
    while stack:
        v = stack.pop()
        if isinstance(v, dict):
            keys += len(v)
            colons += sum(k.count(":") for k in v)
            stack.extend(v.values())
        elif isinstance(v, list):
            stack.extend(v)
        elif isinstance(v, str):
            colons += v.count(":")
        elif v is None:
            nulls += 1
    return keys, colons, nulls


# ---------------------------------------------------------------------------- exact
def _read_exact(path: Path, buf: bytes) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    """(meta, results) by the strict reader every JSON input shares (:mod:`fsbench.io.strictjson`:
    Python's json refusing a key given twice, infinity, numbers beyond float64 / 64-bit integers
    and lone surrogates) and msgspec.convert; DataError names what is wrong and where."""
    doc = strictjson.loads(buf, path)
    meta, results = submission_parts(path, doc.value)
    out = convert_boxes(path, results, _LooseBox)
    velocity_nans = sum(math.isnan(v) for boxes in out.values() for b in boxes for v in b.velocity)
    if doc.nans != velocity_nans:
        _columns(path, meta, out, sys.maxsize)  # a NaN in a box's field: that field's own message
        doc.check_nans(velocity_nans)  # else the NaN is elsewhere (meta, a field the reader ignores)
    return meta, out


def submission_parts(path: Path, data: Any, kind: str = "submission") -> tuple[dict[str, Any], dict[str, Any]]:
    """(meta, results) of a decoded submission of ``kind`` (for the messages); DataError unless
    it is an object with an object ``meta`` and a ``results`` mapping."""
    if not isinstance(data, dict):
        raise DataError(f"{path}: a {kind} is a JSON object with 'meta' and 'results', found a "
                        f"{type(data).__name__}")
    for key in ("meta", "results"):
        if key not in data:
            raise DataError(f"{path}: no '{key}' field (a nuScenes {kind} has 'meta' and 'results')")
    meta, results = data["meta"], data["results"]
    if not isinstance(meta, dict):
        raise DataError(f"{path}: $.meta must be an object, found a {type(meta).__name__}")
    if not isinstance(results, dict):
        raise DataError(f"{path}: $.results must map sample tokens to lists of boxes, found a "
                        f"{type(results).__name__}")
    return meta, results


def convert_boxes(path: Path, results: dict[str, Any], box: type[T]) -> dict[str, list[T]]:
    """Every sample's box list as ``box`` structs (:func:`fsbench.io.strictjson.convert`);
    DataError naming the box and field."""
    return {token: strictjson.convert(boxes, list[box], path, _token_path(token)) for token, boxes in results.items()}


def _token_path(token: str) -> str:
    return f"$.results[{json.dumps(token)}]"


# ---------------------------------------------------------------------------- columns
def flat_boxes(path: Path, results: dict[str, list[T]], max_boxes: int
               ) -> tuple[list[str], list[T], np.ndarray, np.ndarray]:
    """(tokens (S,), boxes (P,) in file order, sample (P,) index into tokens, starts (S + 1,)
    each sample's first box) of decoded results (structs with a ``sample_token``); DataError
    naming a sample with more than ``max_boxes`` boxes, or a box listed under another sample."""
    tokens = list(results)
    counts = np.fromiter(map(len, results.values()), np.int64, len(tokens))
    if len(counts) and counts.max() > max_boxes:
        s = int(np.argmax(counts > max_boxes))
        raise DataError(f"{path}: {_token_path(tokens[s])} has {counts[s]} boxes; at most {max_boxes} per sample "
                        "are allowed (the nuScenes rule): keep the highest-scoring ones")
    boxes = list(itertools.chain.from_iterable(results.values()))
    sample = np.repeat(np.arange(len(tokens), dtype=np.int64), counts)
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    expected = list(itertools.chain.from_iterable(itertools.repeat(t, c) for t, c in zip(tokens, counts.tolist())))
    listed = list(map(attrgetter("sample_token"), boxes))
    if listed != expected:
        row = next(i for i, (a, b) in enumerate(zip(listed, expected)) if a != b)
        s = int(sample[row])
        raise DataError(f"{path}: {_token_path(tokens[s])}[{row - starts[s]}].sample_token is {listed[row]!r}, not "
                        "the sample it is listed under")
    return tokens, boxes, sample, starts


def _columns(path: Path, meta: dict[str, Any], results: dict[str, list[Any]], max_boxes: int) -> Predictions:
    """The Predictions of decoded boxes, every value checked."""
    tokens, boxes, sample, starts = flat_boxes(path, results, max_boxes)
    n = len(boxes)

    def json_path(row: int, field: str | None = None) -> str:
        s = int(sample[row])
        return f"{_token_path(tokens[s])}[{row - starts[s]}]" + (f".{field}" if field else "")

    def where(row: int, field: str | None = None) -> str:
        return f"{path}: {json_path(row, field)}"

    def vectors(field: str, width: int) -> np.ndarray:
        values = itertools.chain.from_iterable(map(attrgetter(field), boxes))
        try:
            return np.fromiter(values, np.float64, n * width).reshape(n, width)
        except TypeError:  # a velocity None: a NaN that the fast reader rewrote
            values = itertools.chain.from_iterable(map(attrgetter(field), boxes))
            return np.fromiter((math.nan if v is None else v for v in values), np.float64, n * width).reshape(n, width)

    cols = {f: vectors(f, w) for f, w in (("translation", 3), ("size", 3), ("rotation", 4), ("velocity", 2))}
    score = np.fromiter(map(attrgetter("detection_score"), boxes), np.float64, n)
    names: dict[str, np.ndarray] = {}
    for field, index in (("detection_name", _CLASS_INDEX), ("attribute_name", _ATTR_INDEX)):
        values = list(map(attrgetter(field), boxes))
        names[field] = np.fromiter(map(index.get, values, itertools.repeat(_UNKNOWN)), np.int64, n)
        if n and names[field].min() == _UNKNOWN:
            row = int(np.argmax(names[field] == _UNKNOWN))
            known = ", ".join(DETECTION_CLASSES) if field == "detection_name" else "'' (none), " + ", ".join(ATTRIBUTES)
            raise DataError(f"{where(row, field)} = {values[row]!r} is not a "
                            f"{'detection class' if field == 'detection_name' else 'nuScenes attribute'}; known: {known}")
    num_pts = _num_pts(boxes, where)
    trajs, prob = _forecasts(boxes, where, json_path(0) if n else "")
    pred = Predictions(sample_tokens=tokens, sample=sample, detection_class=names["detection_name"], score=score,
                       attribute=names["attribute_name"], num_pts=num_pts, meta=meta, trajs=trajs, trajs_prob=prob,
                       **cols)
    check_values(pred, where)
    return pred


def _num_pts(boxes: list[Any], where: Any) -> np.ndarray:
    values = list(map(attrgetter("num_pts"), boxes))
    if values.count(_UNSET) == len(values):
        return np.full(len(boxes), NO_NUM_PTS, np.int64)
    for row, v in enumerate(values):
        if v is not _UNSET and not -_INT64 <= v < _INT64:
            raise DataError(f"{where(row, 'num_pts')} = {v} does not fit a 64-bit integer")
    return np.fromiter((NO_NUM_PTS if v is _UNSET else v for v in values), np.int64, len(values))


def _forecasts(boxes: list[Any], where: Any, first_box: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """trajs (P, M, T, 2) and trajs_prob (P, M), or (None, None) when no box has forecasts."""
    trajs_values, prob_values = list(map(attrgetter("trajs"), boxes)), list(map(attrgetter("trajs_prob"), boxes))
    if trajs_values.count(_UNSET) == prob_values.count(_UNSET) == len(boxes):
        return None, None
    has_t = [v is not _UNSET for v in trajs_values]
    has_p = [v is not _UNSET for v in prob_values]
    for row, (t, p) in enumerate(zip(has_t, has_p)):
        if t != p:
            have, lack = ("trajs", "trajs_prob") if t else ("trajs_prob", "trajs")
            raise DataError(f"{where(row, lack)} is missing: the box has '{have}'; forecasts need both 'trajs' "
                            "and 'trajs_prob'")
    if not all(has_t):
        row = has_t.index(not has_t[0])
        state, other = ("has no", "has them") if has_t[0] else ("has", "has none")
        raise DataError(f"{where(row, 'trajs')}: the box {state} forecasts but the first box ({first_box}) {other}; either "
                        "every box has 'trajs' and 'trajs_prob' or none has")
    first = boxes[0].trajs
    m, t = len(first), len(first[0]) if first else 0
    for row, b in enumerate(boxes):
        if len(b.trajs) != m or not m or any(len(mode) != t for mode in b.trajs) or not t:
            shape = f"{len(b.trajs)} x {len(b.trajs[0]) if b.trajs else 0}"
            raise DataError(f"{where(row, 'trajs')} has M x T = {shape} (modes x steps, some modes may differ); "
                            f"the first box ({first_box}) has {m} x {t}: every box needs the same M >= 1 and T >= 1")
        if len(b.trajs_prob) != m:
            raise DataError(f"{where(row, 'trajs_prob')} must be a list of M = {m} numbers (one per mode of "
                            f"'trajs'), found {len(b.trajs_prob)}")
    trajs = np.array([b.trajs for b in boxes], dtype=np.float64).reshape(len(boxes), m, t, 2)
    prob = np.array([b.trajs_prob for b in boxes], dtype=np.float64).reshape(len(boxes), m)
    return trajs, prob
