"""Property test of the JSON import formats (uniad, vip3d, mfeval, nuscenes-prediction), the
submission reader's test applied to each: a valid file with random byte edits is either refused
with a DataError naming the file, or read exactly as Python's ``json`` reads it (no key given
twice; the values this test extracts from Python's reading by each format's rules)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fsbench.errors import DataError
from fsbench.formats import base, read_file
from fsbench.formats.base import Context
from fsbench.gt.build import build_gt
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs import Workspace, read_predictions
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world
from tests.helpers.json_edits import edited, python_reading

WORLD = SynthConfig(scenes=1, seed=3, samples_per_scene=3, detector_presets=("strong",))
JSON_FORMATS = ("uniad", "vip3d", "mfeval", "nuscenes-prediction")
PIECES = [b"0", b"1", b"9", b".", b"-", b"+", b"e", b"E", b" ", b"\n", b'"', b",", b":", b"[", b"]", b"{", b"}",
          b"\\", b"x", b"NaN", b"null", b"Infinity", b"1e400", b"123456789012345678901", b"01", b"true", b'"0.5"',
          b"\xff", b"\\ud800", b"\\u0041", b'"a":1,', b'"velocity":[1,2],', b'"attribute_name":"",']


def _number(v: Any) -> float:
    assert isinstance(v, (int, float)) and not isinstance(v, bool), v
    return float(v)


def _vector(v: Any, n: int | None = None) -> list[float]:
    assert isinstance(v, list) and (n is None or len(v) == n), v
    return [_number(x) for x in v]


def _modes(v: Any) -> np.ndarray:
    assert isinstance(v, list) and v and all(isinstance(m, list) and m for m in v), v
    return np.array([[_vector(p, 2) for p in m] for m in v])


def _expected(fmt: str, data: Any, frames: base.Frames, ws: Workspace) -> dict[str, Any]:
    """The columns a reader following the format's rules makes of Python's reading."""
    if fmt == "nuscenes-prediction":
        assert isinstance(data, list)
        return {"sample_tokens": list(dict.fromkeys(r["sample"] for r in data)),
                "trajs": np.array([_modes(r["prediction"]) for r in data]),
                "trajs_prob": np.array([_vector(r["probabilities"]) for r in data])}
    results = data["results"] if isinstance(data, dict) and "results" in data else data
    keys = {"uniad": ("detection_name", "detection_score", "predict_traj", "predict_traj_score"),
            "vip3d": ("tracking_name", "tracking_score", "pred_outputs", "pred_probs"),
            "mfeval": ("class_name", "detection_score", "traj", "traj_prob")}[fmt]
    boxes = [(t, b) for t, v in results.items() for b in v]
    out: dict[str, Any] = {"sample_tokens": list(results)}
    cols: dict[str, list[Any]] = {k: [] for k in ("translation", "velocity", "class", "score", "trajs", "prob")}
    for token, b in boxes:
        xyz = _vector(b["translation"])
        if fmt == "mfeval" and len(xyz) == 2:
            xyz.append(_number(b.get("translation_z", 0.0)))
        cols["translation"].append(xyz)
        cols["velocity"].append(_vector(b["velocity"], 2) if "velocity" in b else [math.nan, math.nan])
        cols["class"].append(DETECTION_CLASSES.index(b[keys[0]]))
        cols["score"].append(_number(b[keys[1]]))
        cols["trajs"].append(_modes(b[keys[2]]))
        prob = np.array(_vector(b[keys[3]]))
        cols["prob"].append(prob if fmt == "mfeval" else np.exp(prob))
    out |= {k: np.array(v) for k, v in cols.items()}
    if fmt == "uniad" and boxes:
        sample = frames.positions([t for t, _ in boxes], ws.root)
        out["trajs"] = base.lidar_trajs_to_global(out["trajs"], sample, out["translation"], frames)
    return out


def _assert_read_as_python(pred: Any, want: dict[str, Any], fmt: str) -> None:
    assert pred.sample_tokens == want["sample_tokens"]
    np.testing.assert_allclose(pred.trajs, want["trajs"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(pred.trajs_prob, want["trajs_prob"] if fmt == "nuscenes-prediction"
                                  else want["prob"])
    if fmt != "nuscenes-prediction":
        np.testing.assert_array_equal(pred.translation, want["translation"])
        np.testing.assert_array_equal(pred.velocity, want["velocity"])  # NaN == NaN here
        np.testing.assert_array_equal(pred.detection_class, want["class"])
        np.testing.assert_array_equal(pred.score, want["score"])


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Context, dict[str, bytes]]:
    """A tiny WORK and, per format, a valid file of two boxes per sample with two modes of two
    steps (fsbench's exporter on an imported run), one velocity NaN."""
    from fsbench.formats import FORMATS

    base_dir = tmp_path_factory.mktemp("fmtprop")
    write_world(WORLD, base_dir / "world", progress=False, workers=1)
    build_gt(base_dir / "world", WORLD.version, "val", base_dir / "work")
    ws = Workspace(base_dir / "work")
    sub = json.loads((base_dir / "world" / "detections" / "strong_val.json").read_text())
    rng = np.random.default_rng(5)
    for token, boxes in sub["results"].items():
        sub["results"][token] = boxes[:2]
        for b in boxes[:2]:
            b["trajs"] = (np.array(b["translation"][:2]) + rng.normal(0, 1, (2, 2, 2))).round(3).tolist()
            b["trajs_prob"] = [0.75, 0.25]
    first = next(iter(sub["results"].values()))
    first[0]["velocity"] = [float("nan"), 1.0]
    src = base_dir / "sub.json"
    src.write_text(json.dumps(sub))
    pred, _ = read_predictions(src)
    ctx = Context(base_dir / "x.json", ws)
    out = {}
    for fmt in JSON_FORMATS:
        if fmt == "nuscenes-prediction":  # forecasts of given agents: two annotations per sample
            boxes = ws.gt_boxes
            import pyarrow.parquet as pq

            gt = pq.read_table(boxes, columns=["sample_token", "instance_token", "detection_class"]).to_pylist()
            recs, seen = [], {}
            for r in gt:
                if r["detection_class"] is not None and seen.get(r["sample_token"], 0) < 2:
                    seen[r["sample_token"]] = seen.get(r["sample_token"], 0) + 1
                    recs.append({"instance": r["instance_token"], "sample": r["sample_token"],
                                 "prediction": rng.normal(0, 5, (2, 2, 2)).round(3).tolist(),
                                 "probabilities": [0.6, 0.4]})
            out[fmt] = json.dumps(recs).encode()
        else:
            out[fmt] = json.dumps(FORMATS[fmt].write(pred, ctx)).encode()
    return ctx, out


@pytest.mark.parametrize("fmt", JSON_FORMATS)
def test_unedited_files_read_as_python_reads_them(files: tuple[Context, dict[str, bytes]], fmt: str,
                                                  tmp_path: Path) -> None:
    ctx, blobs = files
    path = tmp_path / f"ok.{fmt}.json"
    path.write_bytes(blobs[fmt])
    pred, form = read_file(dataclasses.replace(ctx, path=path), fmt)
    assert form.name == fmt
    _assert_read_as_python(pred, _expected(fmt, json.loads(blobs[fmt]), ctx.frames, ctx.ws), fmt)


@pytest.mark.parametrize("fmt", JSON_FORMATS)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_edited_files_are_refused_or_read_as_python_reads_them(files: tuple[Context, dict[str, bytes]], fmt: str,
                                                               tmp_path: Path, data: st.DataObject) -> None:
    ctx, blobs = files
    buf = edited(blobs[fmt], data, PIECES)
    path = tmp_path / "edited.json"
    path.write_bytes(buf)
    try:
        pred, _ = read_file(dataclasses.replace(ctx, path=path), fmt)
    except DataError as exc:
        assert str(exc).startswith(str(path)), exc  # refused, with a message naming the file
        assert "\n" not in str(exc)
        return
    python = python_reading(buf)
    assert python is not None, "accepted a file that Python's json refuses (or with a key given twice)"
    try:
        want = _expected(fmt, python, ctx.frames, ctx.ws)
    except (AssertionError, KeyError, ValueError, TypeError) as exc:
        raise AssertionError(f"accepted a file whose fields do not follow the format: {exc!r}") from None
    _assert_read_as_python(pred, want, fmt)
