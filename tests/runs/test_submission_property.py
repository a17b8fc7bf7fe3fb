"""Property test of the submission reader: a valid submission in three layouts (compact,
``json.dump``'s default, indented) with random byte edits is either refused with a DataError or
read exactly as Python's ``json`` reads it (same samples, boxes, values), whichever reader
(fast or exact) takes it."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fsbench.errors import DataError
from fsbench.nuscenes.categories import ATTRIBUTES, DETECTION_CLASSES
from fsbench.runs import submission as sb
from tests.helpers.json_edits import edited, python_reading

TOKENS = ["0a1b" * 8, "c2d3" * 8, "e4f5" * 8]


def _submission() -> dict[str, Any]:
    rng = np.random.default_rng(7)
    results: dict[str, list[dict[str, Any]]] = {}
    for s, token in enumerate(TOKENS):
        boxes = []
        for k in range(3 if s != 1 else 0):
            boxes.append({
                "sample_token": token, "translation": [round(float(x), 6) for x in rng.uniform(-500, 500, 3)],
                "size": [1.9, 4.5, 1.6], "rotation": [0.9, 0.0, 0.0, 0.43],
                "velocity": [float("nan"), 1.5] if k == 1 else [0.25, -12],
                "detection_name": DETECTION_CLASSES[k], "detection_score": 0.9 - 0.1 * k,
                "attribute_name": "" if k == 2 else "vehicle.moving", **({"num_pts": 12} if k == 0 else {})})
        results[token] = boxes
    return {"meta": {"use_camera": True, "note": "a:b"}, "results": results}


LAYOUTS = {
    "compact": lambda d: json.dumps(d, separators=(",", ":")),
    "json.dump": json.dumps,
    "indented": lambda d: json.dumps(d, indent=2),
}
PIECES = [b"0", b"1", b"9", b".", b"-", b"+", b"e", b"E", b" ", b"\n", b"\t", b'"', b",", b":", b"[", b"]", b"{",
          b"}", b"\\", b"x", b"NaN", b"null", b"Infinity", b"1e400", b"01", b"true", b"\xff", b"\\u003a", b'"a":1,',
          b'"size":[1,1,1],', b'"num_pts":3,']


def _assert_read_as_python_reads(pred: sb.Predictions, data: dict[str, Any]) -> None:
    results = data["results"]
    assert pred.sample_tokens == list(results)
    boxes = [b for v in results.values() for b in v]
    assert len(pred) == len(boxes)
    for i, b in enumerate(boxes):
        assert pred.sample_tokens[pred.sample[i]] == b["sample_token"]
        for field in ("translation", "size", "rotation", "velocity"):
            want = np.array([float(x) for x in b[field]])
            np.testing.assert_array_equal(getattr(pred, field)[i], want)  # NaN == NaN here
        assert DETECTION_CLASSES[pred.detection_class[i]] == b["detection_name"]
        assert pred.score[i] == float(b["detection_score"])
        attr = pred.attribute[i]
        assert (ATTRIBUTES[attr] if attr >= 0 else "") == b["attribute_name"]
        assert pred.num_pts[i] == b.get("num_pts", -1)
    assert pred.meta == data["meta"]


@pytest.fixture(params=["one process", "split"])
def split(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Read in one process, or with the second half of the samples decoded by a forked one."""
    if request.param == "split":
        monkeypatch.setattr(sb, "SPLIT_MIN_BYTES", 0)
    return request.param


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_edited_files_are_refused_or_read_as_python_reads_them(tmp_path: Path, layout: str, split: str,
                                                               data: st.DataObject) -> None:
    buf = edited(LAYOUTS[layout](_submission()).encode(), data, PIECES)
    path = tmp_path / "edited.json"
    path.write_bytes(buf)
    try:
        pred = sb.read_submission(path)
    except DataError as exc:
        assert str(exc).startswith(str(path)), exc  # refused, with a message naming the file
        return
    python = python_reading(buf)
    assert python is not None, "accepted a file that Python's json refuses (or with a key given twice)"
    _assert_read_as_python_reads(pred, python)


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_unedited_files_take_the_fast_reader(layout: str, split: str, tmp_path: Path) -> None:
    buf = LAYOUTS[layout](_submission()).encode()
    path = tmp_path / "ok.json"
    path.write_bytes(buf)
    assert sb._read_fast(path, buf, 500) is not None
    pred = sb.read_submission(path)
    _assert_read_as_python_reads(pred, json.loads(buf))
    assert math.isnan(pred.velocity[1, 0])


@pytest.mark.parametrize("where", [0, 2])  # the first half (this process) or the second (the forked one)
def test_split_reading_names_the_bad_box(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, where: int) -> None:
    monkeypatch.setattr(sb, "SPLIT_MIN_BYTES", 0)
    sub = _submission()
    sub["results"][TOKENS[where]][1]["size"] = [1.0, 0.0, 1.0]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(sub))
    with pytest.raises(DataError, match=rf'\$\.results\["{TOKENS[where]}"\]\[1\]\.size must be > 0'):
        sb.read_submission(path)
    sub = _submission()
    sub["results"][TOKENS[2]][0]["trajs"] = [[[1.0, 2.0]]]  # forecasts on one box of the second half only
    sub["results"][TOKENS[2]][0]["trajs_prob"] = [1.0]
    path.write_text(json.dumps(sub))
    with pytest.raises(DataError, match="the box has forecasts but the first box"):
        sb.read_submission(path)
