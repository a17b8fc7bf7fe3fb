"""Forecast fields in submissions (``trajs`` M x T x 2, ``trajs_prob`` M): read by the fast
and the exact reader alike, clear errors naming the file and the JSON path of the field, and the run
table round trip (trajs as FixedSizeBinary of float64, trajs_prob a FixedSizeList, M and T in the
schema metadata and meta.json; a FixedSizeList trajs column is read too)."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fsbench.errors import DataError
from fsbench.runs import store as sc
from fsbench.runs import submission as sb
from fsbench.runs import tables as tb

TOKENS = ["a" * 32, "b" * 32, "c" * 32]
FIELDS = ("sample", "translation", "size", "rotation", "velocity", "detection_class", "score", "attribute",
          "num_pts")


def _box(token: str, k: int, modes: int = 2, steps: int = 3, forecast: bool = True) -> dict:
    box = {"sample_token": token, "translation": [100.0 + k, 200.5 - k, 1.0], "size": [1.9, 4.5, 1.6],
           "rotation": [0.9, 0.0, 0.0, 0.43], "velocity": [1.0, -0.5], "detection_name": "car",
           "detection_score": 0.9 - 0.01 * k, "attribute_name": "vehicle.moving" if k % 2 else ""}
    if forecast:
        box["trajs"] = [[[100.0 + k + s + 0.25 * m, 200.0 - s * 1e-3 - m] for s in range(steps)] for m in range(modes)]
        box["trajs_prob"] = [1.0 / modes] * modes
    return box


def _submission(forecast: bool = True, **kw) -> dict:
    results = {TOKENS[0]: [_box(TOKENS[0], k, forecast=forecast, **kw) for k in range(3)], TOKENS[1]: [],
               TOKENS[2]: [_box(TOKENS[2], k, forecast=forecast, **kw) for k in range(3, 5)]}
    return {"meta": {"use_camera": True, "forecast_frame": {"kind": "global"}}, "results": results}


def _write(tmp_path: Path, sub: dict, name: str = "sub.json", compact: bool = True) -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(sub, separators=(",", ":")) if compact else json.dumps(sub))
    return path


def _both(path: Path) -> tuple[sb.Predictions | None, sb.Predictions]:
    data = path.read_bytes()
    return sb._read_fast(path, data, 500), sb._columns(path, *sb._read_exact(path, data), 500)


def _assert_same(a: sb.Predictions, b: sb.Predictions) -> None:
    for f in FIELDS + ("trajs", "trajs_prob"):
        x, y = getattr(a, f), getattr(b, f)
        if x is None or y is None:
            assert x is None and y is None, f
            continue
        assert x.dtype == y.dtype and x.shape == y.shape, f
        np.testing.assert_array_equal(x, y, err_msg=f)
    assert a.sample_tokens == b.sample_tokens and a.meta == b.meta


@pytest.mark.parametrize("compact", [True, False])
def test_valid_forecasts_fast_equals_exact(tmp_path: Path, compact: bool) -> None:
    path = _write(tmp_path, _submission(), compact=compact)
    fast, exact = _both(path)
    assert fast is not None
    _assert_same(fast, exact)
    assert fast.trajs.shape == (5, 2, 3, 2) and fast.trajs.dtype == np.float64
    assert fast.trajs_prob.shape == (5, 2)
    sub = _submission()
    box = sub["results"][TOKENS[2]][1]  # row 4
    np.testing.assert_array_equal(fast.trajs[4], np.array(box["trajs"]))
    np.testing.assert_array_equal(fast.trajs_prob[4], [0.5, 0.5])
    assert list(fast.sample) == [0, 0, 0, 2, 2]


def test_no_forecasts_gives_none(tmp_path: Path) -> None:
    fast, exact = _both(_write(tmp_path, _submission(forecast=False)))
    assert fast is not None and fast.trajs is None and fast.trajs_prob is None
    _assert_same(fast, exact)


def test_nan_velocity_literals_take_the_fast_reader(tmp_path: Path) -> None:
    sub = _submission(forecast=False)
    sub["results"][TOKENS[0]][1]["velocity"] = [float("nan"), 2.0]
    path = _write(tmp_path, sub, compact=False)  # Python's json writes NaN
    fast, exact = _both(path)
    assert fast is not None
    _assert_same(fast, exact)
    assert np.isnan(fast.velocity[1, 0]) and fast.velocity[1, 1] == 2.0
    sub["results"][TOKENS[0]][1]["velocity"] = [float("nan"), float("inf")]  # infinity is not a velocity
    with pytest.raises(DataError, match=r'\$\.results\["a+"\]\[1\]\.velocity\[1\]: Infinity is not a number'):
        sb.read_submission(_write(tmp_path, sub, name="inf.json", compact=False))


def _edit(sub: dict, sample: int, box: int, **fields) -> dict:
    out = copy.deepcopy(sub)
    target = out["results"][TOKENS[sample]][box]
    for k, v in fields.items():
        if v is _DROP:
            target.pop(k)
        else:
            target[k] = v
    return out


_DROP = object()
_NO_FORECAST = _submission(forecast=False)
BAD = {
    "trajs without prob": (_edit(_submission(), 0, 1, trajs_prob=_DROP), 0, 1, "trajs_prob",
                           r"is missing: the box has 'trajs'"),
    "prob without trajs": (_edit(_submission(), 2, 0, trajs=_DROP), 2, 0, "trajs", r"is missing: the box has 'trajs_prob'"),
    "later box without": (_edit(_submission(), 2, 1, trajs=_DROP, trajs_prob=_DROP), 2, 1, "trajs",
                          r"the box has no forecasts but the first box \(\$\.results\[\"a+\"\]\[0\]\) has them"),
    "later box with": (_edit(_NO_FORECAST, 0, 2, trajs=[[[1.0, 2.0]]], trajs_prob=[1.0]), 0, 2, "trajs",
                       r"the box has forecasts but the first box \(\$\.results\[\"a+\"\]\[0\]\) has none"),
    "ragged modes": (_edit(_submission(), 0, 1, trajs=[[[1.0, 2.0], [1.0, 2.0], [3.0, 4.0]], [[1.0, 2.0]]]), 0, 1,
                     "trajs", r"has M x T = 2 x 3 \(modes x steps, some modes may differ\)"),
    "three coordinates": (_edit(_submission(), 2, 0, trajs=[[[1.0, 2.0, 3.0]] * 3] * 2), 2, 0, "trajs",
                          r"\.trajs\[0\]\[0\]: Expected `array` of length 2, got 3"),
    "not numbers": (_edit(_submission(), 0, 0, trajs=[[[1.0, "x"]] * 3] * 2), 0, 0, "trajs",
                    r"\.trajs\[0\]\[0\]\[1\]: Expected `float`, got `str`"),
    "boolean": (_edit(_submission(), 0, 2, trajs=[[[1.0, True]] * 3] * 2), 0, 2, "trajs", r"Expected `float`, got `bool`"),
    "empty": (_edit(_submission(), 0, 1, trajs=[], trajs_prob=[]), 0, 1, "trajs", r"every box needs the same M >= 1 and T >= 1"),
    "other shape": (_edit(_submission(), 2, 1, trajs=[[[1.0, 2.0]] * 4] * 2), 2, 1, "trajs",
                    r"has M x T = 2 x 4 \(modes x steps, some modes may differ\); the first box \(\$\.results\[\"a+\"\]\[0\]\) has 2 x 3"),
    "nan position": (_edit(_submission(), 0, 1, trajs=[[[1.0, float("nan")]] * 3] * 2), 0, 1, "trajs",
                     r"holds a NaN or infinite value"),
    "infinite position": (_edit(_submission(), 2, 0, trajs=[[[float("inf"), 1.0]] * 3] * 2), 2, 0, "trajs",
                          r"trajs\[0\]\[0\]\[0\]: Infinity is not a number"),
    "negative prob": (_edit(_submission(), 0, 1, trajs_prob=[0.5, -0.1]), 0, 1, "trajs_prob",
                      r"holds a probability that is not finite and >= 0, found \[0.5, -0.1\]"),
    "nan prob": (_edit(_submission(), 2, 1, trajs_prob=[float("nan"), 0.5]), 2, 1, "trajs_prob",
                 r"holds a probability that is not finite and >= 0"),
    "prob length": (_edit(_submission(), 0, 2, trajs_prob=[1.0]), 0, 2, "trajs_prob",
                    r"must be a list of M = 2 numbers \(one per mode of 'trajs'\)"),
    "prob not a list": (_edit(_submission(), 0, 0, trajs_prob=0.5), 0, 0, "trajs_prob", r"Expected `array`, got `float`"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_forecasts_are_clear_errors(tmp_path: Path, case: str) -> None:
    sub, sample, box, field, message = BAD[case]
    path = _write(tmp_path, sub, name=case.replace(" ", "_") + ".json")
    with pytest.raises(DataError) as err:
        sb.read_submission(path)
    text = str(err.value)
    assert text.startswith(f'{path}: $.results["{TOKENS[sample]}"][{box}].{field}'), text
    assert re.search(message, text), text


def test_run_round_trip(tmp_path: Path) -> None:
    path = _write(tmp_path, _submission())
    work = tmp_path / "work"
    pred = sc.import_run(work, "fc", path)
    meta = json.loads((work / "runs" / "fc" / "meta.json").read_text())
    assert meta["forecast"] == {"modes": 2, "steps": 3}
    assert meta["forecast_frame"] == {"kind": "global"}
    table = pq.read_table(work / "runs" / "fc" / "predictions.parquet")
    assert table.schema.field("trajs").type.byte_width == 12 * 8 and table.schema.field("trajs_prob").type.list_size == 2
    assert json.loads(table.schema.metadata[tb.FORECAST_SHAPE_KEY.encode()]) == {"modes": 2, "steps": 3}
    back, run_meta = sc.read_run(work, "fc")
    _assert_same(pred, back)
    assert back.trajs.shape == (5, 2, 3, 2) and back.trajs.flags.c_contiguous
    # a table without the metadata key: M and T from the list sizes
    bare = tb.predictions_from_table(table.replace_schema_metadata(None), path, pred.sample_tokens, pred.meta)
    _assert_same(pred, bare)
    # a FixedSizeList<double> trajs column (another tool's table) reads to the same arrays
    i = table.column_names.index("trajs")
    listed = table.set_column(i, "trajs", pa.FixedSizeListArray.from_arrays(pa.array(pred.trajs.reshape(-1)), 12))
    _assert_same(pred, tb.predictions_from_table(listed, path, pred.sample_tokens, pred.meta))


def test_run_without_forecasts_has_no_columns(tmp_path: Path) -> None:
    path = _write(tmp_path, _submission(forecast=False))
    work = tmp_path / "work"
    sc.import_run(work, "plain", path)
    table = pq.read_table(work / "runs" / "plain" / "predictions.parquet")
    assert "trajs" not in table.column_names and tb.FORECAST_SHAPE_KEY.encode() not in (table.schema.metadata or {})
    assert "forecast" not in json.loads((work / "runs" / "plain" / "meta.json").read_text())
    back, _ = sc.read_run(work, "plain")
    assert back.trajs is None and back.trajs_prob is None


def test_bad_run_table_forecasts(tmp_path: Path) -> None:
    path = _write(tmp_path, _submission())
    pred = sb.read_submission(path)
    table = tb.predictions_table(pred)
    with pytest.raises(DataError, match="column trajs without trajs_prob"):
        tb.predictions_from_table(table.drop_columns(["trajs_prob"]), path, None, {})
    bad = sb.Predictions(**{**{f: getattr(pred, f) for f in FIELDS}, "sample_tokens": pred.sample_tokens,
                            "meta": {}, "trajs": pred.trajs.copy(), "trajs_prob": pred.trajs_prob.copy()})
    bad.trajs_prob[3, 1] = -1.0
    with pytest.raises(DataError, match=r"row 3 trajs_prob holds a probability that is not finite and >= 0, found \[0.5, -1.0\]"):
        tb.predictions_from_table(tb.predictions_table(bad), path, None, {})
    bad.trajs[2, 0, 1, 0] = np.nan
    with pytest.raises(DataError, match="row 2 trajs holds a NaN"):
        tb.predictions_from_table(tb.predictions_table(bad), path, None, {})


def test_pretty_printed_takes_the_fast_reader(tmp_path: Path) -> None:
    path = tmp_path / "indent.json"
    path.write_text(json.dumps(_submission(), indent=2))
    fast, exact = _both(path)
    assert fast is not None
    _assert_same(fast, exact)


def test_what_json_rejects_is_refused(tmp_path: Path) -> None:
    text = json.dumps(_submission(), separators=(",", ":"))
    quoted = tmp_path / "quoted.json"
    quoted.write_text(text.replace('"detection_score":0.88', '"detection_score":"0.88"', 1))
    assert sb._read_fast(quoted, quoted.read_bytes(), 500) is None
    with pytest.raises(DataError, match=r'\]\[2\]\.detection_score: Expected `float`, got `str`'):
        sb.read_submission(quoted)
    for old, new in (('"size":[', '"size",['), ('[1.9,4.5', '[1.9[4.5')):
        broken = tmp_path / "broken.json"
        broken.write_text(text.replace(old, new, 1))
        assert sb._read_fast(broken, broken.read_bytes(), 500) is None
        with pytest.raises(DataError, match="not valid JSON"):
            sb.read_submission(broken)
    # keys in another order are JSON all the same
    sub = _submission(forecast=False)
    box = sub["results"][TOKENS[2]][0]
    sub["results"][TOKENS[2]][0] = {"size": box.pop("size"), **box}
    fast, exact = _both(_write(tmp_path, sub, name="order.json"))
    assert fast is not None
    _assert_same(fast, exact)


@pytest.mark.parametrize("token", ["d" * 32, "a" * 31, "a" * 33])
def test_box_listed_under_another_sample(tmp_path: Path, token: str) -> None:
    sub = _submission(forecast=False)
    sub["results"][TOKENS[2]][1]["sample_token"] = token
    path = _write(tmp_path, sub)
    with pytest.raises(DataError, match=rf'\$\.results\["{TOKENS[2]}"\]\[1\]\.sample_token is \'{token}\', not the sample'):
        sb.read_submission(path)


def test_unicode_sample_tokens(tmp_path: Path) -> None:
    sub = _submission()
    sub["results"] = {"\u00e9t\u00e9-" + t: [{**b, "sample_token": "\u00e9t\u00e9-" + t} for b in boxes]
                      for t, boxes in sub["results"].items()}
    path = tmp_path / "utf8.json"
    path.write_text(json.dumps(sub, ensure_ascii=False, separators=(",", ":")), encoding="utf-8")
    fast, exact = _both(path)
    assert fast is not None
    _assert_same(fast, exact)


def test_num_pts(tmp_path: Path) -> None:
    sub = _submission()
    for k, box in enumerate(b for boxes in sub["results"].values() for b in boxes):
        box["num_pts"] = k * 3
    fast, exact = _both(_write(tmp_path, sub, name="pts.json"))
    assert fast is not None and list(fast.num_pts) == [0, 3, 6, 9, 12]
    _assert_same(fast, exact)
    # num_pts on some boxes only: -1 where it is missing
    sub = _submission(forecast=False)
    sub["results"][TOKENS[0]][1]["num_pts"] = 7
    fast, exact = _both(_write(tmp_path, sub, name="some_pts.json"))
    assert fast is not None and list(fast.num_pts) == [-1, 7, -1, -1, -1]
    _assert_same(fast, exact)
    sub["results"][TOKENS[0]][1]["num_pts"] = 1 << 64
    with pytest.raises(DataError, match=r"\[1\]\.num_pts = 18446744073709551616 does not fit a 64-bit integer"):
        sb.read_submission(_write(tmp_path, sub, name="big_pts.json"))


@pytest.mark.parametrize(("box", "field", "value", "message"), [
    (0, "detection_name", "car ", r"\.detection_name = 'car ' is not a detection class"),
    (1, "detection_name", "car ", r"\.detection_name = 'car ' is not a detection class"),
    (2, "attribute_name", "vehicle. moving", r"\.attribute_name = 'vehicle. moving' is not a nuScenes attribute"),
    (1, "attribute_name", "vehicle.\tmoving", r"not valid JSON"),  # a raw tab in a string
])
def test_whitespace_inside_strings_is_kept(tmp_path: Path, box: int, field: str, value: str, message: str) -> None:
    sub = _submission()
    sub["results"][TOKENS[0]][box][field] = value
    text = json.dumps(sub, separators=(",", ":")).replace("\\t", "\t")
    path = tmp_path / "ws.json"
    path.write_text(text)
    with pytest.raises(DataError, match=message):
        sb.read_submission(path)
