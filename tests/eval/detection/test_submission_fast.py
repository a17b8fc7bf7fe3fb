"""The in-place CSV path of the submission reader (:func:`submission._parse_raw`): the same
columns as the exact path on every layout it takes, None (and the file's bytes untouched) on
every file it must not take, so that the later paths or the exact path's error decide."""

from __future__ import annotations

import copy
import json
import math
import mmap
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fsbench.errors import DataError
from fsbench.eval.detection import submission as sb

TOKENS = ["a" * 32, "b" * 32, "c" * 32, "d" * 32]
FIELDS = ("sample", "translation", "size", "rotation", "velocity", "detection_class", "score", "attribute",
          "num_pts")


def _box(token: str, k: int) -> dict[str, Any]:
    return {"sample_token": token, "translation": [100.0 + k, -200.5 - k, 1.0 + 1e-7 * k],
            "size": [1.9, 4.5 + k, 1.6], "rotation": [0.9, 0.0, 0.0, -0.43 + 0.01 * k],
            "velocity": [1.0, -0.5 * k], "detection_name": ["car", "pedestrian", "barrier"][k % 3],
            "detection_score": round(0.9 - 0.013 * k, 3),
            "attribute_name": ["vehicle.moving", "pedestrian.standing", ""][k % 3]}


def _submission() -> dict[str, Any]:
    # an empty sample first, one in the middle and one last: the gaps between boxes differ
    results = {"e" * 32: [], TOKENS[0]: [_box(TOKENS[0], k) for k in range(3)], TOKENS[1]: [],
               TOKENS[2]: [_box(TOKENS[2], k) for k in range(3, 7)], TOKENS[3]: [_box(TOKENS[3], 7)],
               "f" * 32: []}
    return {"meta": {"use_camera": True, "use_lidar": False}, "results": results}


def _write(tmp_path: Path, text: str, name: str = "sub.json") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _compact(sub: dict[str, Any]) -> str:
    return json.dumps(sub, separators=(",", ":"))


def _raw(path: Path) -> tuple[sb.Predictions | None, bytes, bytes]:
    """The in-place path's result on a writable copy of the file, the copy's bytes before and
    after."""
    buf = sb._read(path)
    before = bytes(buf)
    pred = sb._parse_raw(buf, sb._skeleton(buf, 500))
    return pred, before, bytes(buf)


def _exact(path: Path) -> sb.Predictions:
    return sb._parse_exact(path, json.loads(path.read_bytes()), 500)


def _assert_same(a: sb.Predictions, b: sb.Predictions) -> None:
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and x.shape == y.shape, f
        np.testing.assert_array_equal(x, y, err_msg=f)
    assert a.sample_tokens == b.sample_tokens and a.meta == b.meta
    assert a.trajs is None and b.trajs is None


LAYOUTS = {
    "compact": _compact,
    "json.dump spacing": json.dumps,
    "num_pts": lambda sub: _compact(_with_num_pts(sub)),
    "nan velocity": lambda sub: json.dumps(_with_velocity(sub, [math.nan, math.inf], [-math.inf, 0.5])),
    "unicode tokens": lambda sub: json.dumps(_renamed(sub, "\u00e9t\u00e9-"), ensure_ascii=False,
                                             separators=(",", ":")),
    "exponents and integers": lambda sub: _compact(sub).replace("1.9,", "1.9e0,").replace("-200.5,", "-200.5E+0,")
    .replace('"size":[1.9e0,4.5,', '"size":[1.9e0,4.5e-0,').replace("[0.9,0.0,", "[9e-1,0,"),
}


def _with_num_pts(sub: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(sub)
    for k, box in enumerate(b for boxes in out["results"].values() for b in boxes):
        box["num_pts"] = [0, 7, -3, 1024][k % 4]
    return out


def _with_velocity(sub: dict[str, Any], *values: list[float]) -> dict[str, Any]:
    out = copy.deepcopy(sub)
    boxes = [b for boxes in out["results"].values() for b in boxes]
    for box, v in zip(boxes[1::3], values):
        box["velocity"] = v
    return out


def _renamed(sub: dict[str, Any], prefix: str) -> dict[str, Any]:
    out = copy.deepcopy(sub)
    out["results"] = {prefix + t: [{**b, "sample_token": prefix + t} for b in boxes]
                      for t, boxes in out["results"].items()}
    return out


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_in_place_path_equals_the_exact_path(tmp_path: Path, layout: str) -> None:
    path = _write(tmp_path, LAYOUTS[layout](_submission()))
    pred, before, after = _raw(path)
    assert pred is not None, "the in-place path should take this layout"
    exact = _exact(path)
    _assert_same(pred, exact)
    _assert_same(sb.read_submission(path), exact)


def test_in_place_values_by_hand(tmp_path: Path) -> None:
    path = _write(tmp_path, LAYOUTS["nan velocity"](_submission()))
    pred, _, _ = _raw(path)
    assert pred is not None
    assert pred.sample_tokens[0] == "e" * 32 and len(pred.sample_tokens) == 6
    assert pred.sample.tolist() == [1, 1, 1, 3, 3, 3, 3, 4]
    np.testing.assert_array_equal(pred.translation[4], [104.0, -204.5, 1.0 + 4e-7])
    assert pred.detection_class.tolist() == [0, 5, 9, 0, 5, 9, 0, 5]  # car, pedestrian, barrier
    assert pred.attribute.tolist()[:3] == [5, 4, -1]  # vehicle.moving, pedestrian.standing, ''
    assert pred.score[7] == 0.809
    assert np.isnan(pred.velocity[1, 0]) and pred.velocity[1, 1] == math.inf
    assert pred.velocity[4].tolist() == [-math.inf, 0.5]
    assert pred.num_pts.tolist() == [-1] * 8


def _edit_text(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


DECLINED = {  # (text edit on the compact file, what the full reader then does: None = same as exact)
    # the structure differs from the first box's: valid JSON for another path, or invalid
    "key order": (lambda t: _edit_text(t, '{"sample_token":"' + TOKENS[2] + '","translation":[103.0,-203.5,1.0000003],',
                                       '{"translation":[103.0,-203.5,1.0000003],"sample_token":"' + TOKENS[2] + '",'),
                  None),
    "extra space in one box": (lambda t: _edit_text(t, '"size":[1.9,5.5,', '"size": [1.9,5.5,'), None),
    "newline in one box": (lambda t: _edit_text(t, '"size":[1.9,5.5,', '"size":[1.9,\n5.5,'), None),
    "colon for comma": (lambda t: _edit_text(t, '"size":[1.9,5.5,', '"size",[1.9,5.5,'), "not valid JSON"),
    "bracket for comma": (lambda t: _edit_text(t, "[1.9,5.5,", "[1.9[5.5,"), "not valid JSON"),
    "missing bracket": (lambda t: _edit_text(t, '1.6],"rotation":[0.9,0.0,0.0,-0.42]', '1.6,"rotation":[0.9,0.0,0.0,-0.42]'),
                        "not valid JSON"),
    "quoted number": (lambda t: _edit_text(t, '"detection_score":0.887', '"detection_score":"0.887"'),
                      r"field 'detection_score' must be a number, found '0.887'"),
    "comma in a name": (lambda t: _edit_text(t, '"detection_name":"pedestrian"', '"detection_name":"pedes,trian"'),
                        r"'pedes,trian' is not a detection class"),
    "escape in a name": (lambda t: _edit_text(t, '"detection_name":"pedestrian"', '"detection_name":"pedes\\u0074rian"'),
                         None),
    "unknown class": (lambda t: _edit_text(t, '"detection_name":"pedestrian"', '"detection_name":"person"'),
                      r"'person' is not a detection class"),
    "unknown attribute": (lambda t: _edit_text(t, '"attribute_name":"pedestrian.standing"', '"attribute_name":"x.y"'),
                          r"'x.y' is not a nuScenes attribute"),
    "box under another sample": (lambda t: _edit_text(t, '{"sample_token":"' + TOKENS[2] + '","translation":[104',
                                                      '{"sample_token":"' + TOKENS[0] + '","translation":[104'),
                                 r"is '" + TOKENS[0] + "', not the sample it is listed under"),
    "hex number": (lambda t: _edit_text(t, "-203.5,", "-0x10,"), "not valid JSON"),
    "nan position": (lambda t: _edit_text(t, "-203.5,", "NaN,"), r"field 'translation' holds a NaN"),
    "lowercase nan": (lambda t: _edit_text(t, '"velocity":[1.0,-1.5]', '"velocity":[1.0,nan]'), "not valid JSON"),
    "negative score": (lambda t: _edit_text(t, '"detection_score":0.887', '"detection_score":-0.887'),
                       "scores must be finite and >= 0"),
    "zero size": (lambda t: _edit_text(t, "[1.9,5.5,", "[0,5.5,"), "must be > 0 in every dimension"),
}


@pytest.mark.parametrize("case", list(DECLINED))
def test_in_place_path_declines(tmp_path: Path, case: str) -> None:
    edit, outcome = DECLINED[case]
    path = _write(tmp_path, edit(_compact(_submission())))
    pred, before, after = _raw(path)
    assert pred is None
    assert after == before  # the bytes are restored for the other paths
    if outcome is None:  # valid: another path reads what the exact path reads
        _assert_same(sb.read_submission(path), _exact(path))
    else:
        with pytest.raises(DataError, match=outcome):
            sb.read_submission(path)


def test_integer_spelling_of_num_pts(tmp_path: Path) -> None:
    text = _compact(_with_num_pts(_submission()))
    for bad in ('"num_pts":1.0', '"num_pts":+7', '"num_pts":07'):
        path = _write(tmp_path, _edit_text(text, '"num_pts":7', bad), name="pts.json")
        assert _raw(path)[0] is None, bad


def test_forecasts_and_indentation_take_the_translating_path(tmp_path: Path) -> None:
    sub = _submission()
    for boxes in sub["results"].values():
        for box in boxes:
            box["trajs"], box["trajs_prob"] = [[[1.0, 2.0], [3.0, 4.0]]], [1.0]
    for name, text in (("forecasts.json", _compact(sub)), ("indented.json", json.dumps(_submission(), indent=2))):
        path = _write(tmp_path, text, name=name)
        buf = sb._read(path)
        sk = sb._skeleton(buf, 500)
        assert sb._parse_raw(buf, sk) is None
        assert sb._parse_csv(path, buf, sk) is not None


def test_read_only_buffers_are_left_to_the_other_paths(tmp_path: Path) -> None:
    path = _write(tmp_path, _compact(_submission()))
    data = path.read_bytes()
    assert sb._parse_raw(data, sb._skeleton(data, 500)) is None  # bytes: immutable
    with open(path, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mapped:
        assert sb._parse_raw(mapped, sb._skeleton(mapped, 500)) is None
    _assert_same(sb._parse_fast(path, bytearray(data), 500), _exact(path))


def test_the_hook_runs_once_and_the_digest_is_the_files(tmp_path: Path) -> None:
    import hashlib

    path = _write(tmp_path, _compact(_submission()))
    calls = []
    pred, sha = sb.read_submission_hashed(path, on_parse_start=lambda: calls.append(1))
    assert calls == [1] and sha == hashlib.sha256(path.read_bytes()).hexdigest()
    _assert_same(pred, _exact(path))
    calls.clear()
    broken = _write(tmp_path, _compact(_submission())[:-5], name="broken.json")
    with pytest.raises(DataError, match="not valid JSON"):
        sb.read_submission_hashed(broken, on_parse_start=lambda: calls.append(1))
    assert calls == [1]  # called when the fast paths give up, before the exact path
