"""Detection predictions: the nuScenes submission JSON and fsbench's Parquet form, read into
columns and validated.

A submission is ``{"meta": {...}, "results": {sample_token: [box, ...], ...}}``; each box has
``sample_token``, ``translation`` (3), ``size`` (3), ``rotation`` (4, w x y z), ``velocity``
(2; NaN allowed), ``detection_name``, ``detection_score``, ``attribute_name`` ('' allowed) and
optionally ``num_pts``. The boxes keep their order (samples in file order, then list order): the
row index breaks score ties exactly as the devkit does.

Reading is fast on real sizes: the box objects are found with numpy (they are the innermost
objects three levels deep), the rest of the file (meta, sample keys, list lengths) is parsed by
orjson with every box replaced by ``0``, and the boxes themselves are parsed by pyarrow as a
stream of objects. Anything unusual (``NaN`` literals, nested objects, wrong types or lengths)
goes to the exact path (Python's ``json``), which also produces every error message, naming the
file, the sample token, the box index and the field.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Final

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.json as pj

from fsbench.errors import DataError
from fsbench.nuscenes.categories import ATTRIBUTES, DETECTION_CLASSES
from fsbench.nuscenes.jsonio import byte_positions

BOX_FIELDS: Final[tuple[str, ...]] = ("sample_token", "translation", "size", "rotation", "velocity",
                                      "detection_name", "detection_score", "attribute_name")
VECTOR_SIZES: Final[dict[str, int]] = {"translation": 3, "size": 3, "rotation": 4, "velocity": 2}
_CLASS_INDEX: Final[dict[str, int]] = {c: i for i, c in enumerate(DETECTION_CLASSES)}
_ATTR_INDEX: Final[dict[str, int]] = {a: i for i, a in enumerate(ATTRIBUTES)}
NO_ATTRIBUTE: Final[int] = -1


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

    def __len__(self) -> int:
        return len(self.score)


# ---------------------------------------------------------------------------- exact path
def _where(path: Path, token: str, i: int, field: str | None = None) -> str:
    return f"{path}: sample {token} box {i}" + (f" field '{field}'" if field else "")


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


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
            cols["sample"][k] = s
            cols["detection_class"][k] = _CLASS_INDEX[name]
            cols["score"][k] = float(score)
            cols["attribute"][k] = _ATTR_INDEX.get(attr, NO_ATTRIBUTE)
            k += 1
    return Predictions(sample_tokens=tokens, meta=data["meta"], **cols)


# ---------------------------------------------------------------------------- fast path
_OPEN, _CLOSE, _SPACE, _ZERO = ord("{"), ord("}"), ord(" "), ord("0")


def _parse_fast(path: Path, buf: bytes, max_boxes: int) -> Predictions | None:
    """The fast path (see the module docstring); None when the file needs the exact path."""
    if b"NaN" in buf or b"Infinity" in buf:
        return None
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
    starts, ends = where[box], where[box + 1] + 1
    # the gaps between boxes: spaces in the stream for pyarrow, the skeleton for orjson
    gap_lo = np.concatenate([[0], ends])
    gap_hi = np.concatenate([starts, [len(buf)]])
    lengths = gap_hi - gap_lo
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    idx = np.repeat(gap_lo - offsets, lengths) + np.arange(int(lengths.sum()))
    skeleton = np.insert(arr[idx], np.cumsum(lengths)[:-1], _ZERO).tobytes()
    try:
        skel = orjson.loads(skeleton)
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
    table = None
    if len(starts):
        stream = bytearray(buf)
        np.frombuffer(stream, dtype=np.uint8)[idx] = _SPACE
        try:
            table = pj.read_json(pa.py_buffer(stream), parse_options=pj.ParseOptions(newlines_in_values=True),
                                 read_options=pj.ReadOptions(block_size=16 << 20))
        except pa.ArrowInvalid:
            return None
    sample = np.repeat(np.arange(len(counts)), counts)
    return _columns_from_arrow(table, list(skel["results"]), sample, skel["meta"])


def _columns_from_arrow(table: pa.Table | None, tokens: list[str], sample: np.ndarray,
                        meta: dict[str, Any]) -> Predictions | None:
    n = len(sample)
    if table is None:
        z = np.zeros
        return Predictions(tokens, sample.astype(np.int64), z((0, 3)), z((0, 3)), z((0, 4)), z((0, 2)),
                           z(0, np.int64), z(0), z(0, np.int64), z(0, np.int64), meta)
    if table.num_rows != n or any(f not in table.column_names for f in BOX_FIELDS):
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
    for field in ("sample_token", "detection_name", "attribute_name"):
        col = table.column(field)
        if col.null_count or not pa.types.is_string(col.type):
            return None
    score = table.column("detection_score")
    if score.null_count or not (pa.types.is_floating(score.type) or pa.types.is_integer(score.type)):
        return None
    score_np = score.combine_chunks().cast(pa.float64()).to_numpy()
    names = table.column("detection_name").combine_chunks()
    cls_idx = pc.index_in(names, value_set=pa.array(DETECTION_CLASSES))
    attrs = table.column("attribute_name").combine_chunks()
    attr_idx = pc.index_in(attrs, value_set=pa.array(ATTRIBUTES))
    if cls_idx.null_count or pc.sum(pc.and_(attr_idx.is_null(), pc.not_equal(attrs, ""))).as_py():
        return None
    key_tokens = pa.array(tokens, pa.string()).take(pa.array(sample))
    if not pc.all(pc.equal(table.column("sample_token").combine_chunks(), key_tokens)).as_py():
        return None
    if (not np.all(np.isfinite(cols["translation"])) or not np.all(np.isfinite(cols["size"]))
            or not np.all(np.isfinite(cols["rotation"])) or np.any(cols["size"] <= 0)
            or np.any(~np.any(cols["rotation"] != 0, axis=1))
            or not np.all(np.isfinite(score_np)) or np.any(score_np < 0)):
        return None
    num_pts = np.full(n, -1, dtype=np.int64)
    if "num_pts" in table.column_names:
        col = table.column("num_pts").combine_chunks()
        if not pa.types.is_integer(col.type) and not pa.types.is_null(col.type):
            return None
        if not pa.types.is_null(col.type):
            present = col.is_valid().to_numpy(zero_copy_only=False)
            num_pts[present] = col.filter(col.is_valid()).to_numpy()
    return Predictions(
        sample_tokens=tokens, sample=sample.astype(np.int64), translation=cols["translation"], size=cols["size"],
        rotation=cols["rotation"], velocity=cols["velocity"],
        detection_class=cls_idx.to_numpy(zero_copy_only=False).astype(np.int64), score=score_np,
        attribute=attr_idx.fill_null(NO_ATTRIBUTE).to_numpy(zero_copy_only=False).astype(np.int64),
        num_pts=num_pts, meta=meta)


def read_submission(path: Path, max_boxes_per_sample: int = 500) -> Predictions:
    """Read and check a nuScenes detection submission JSON (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path} does not exist")
    buf = path.read_bytes()
    fast = _parse_fast(path, buf, max_boxes_per_sample)
    if fast is not None:
        return fast
    try:
        data = json.loads(buf)  # Python's parser: it accepts the NaN the devkit's json.dump writes
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not valid JSON (truncated or corrupt file?): {exc}") from None
    return _parse_exact(path, data, max_boxes_per_sample)
