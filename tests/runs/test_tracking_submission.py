"""The tracking submission reader decodes through the strict JSON reader every JSON input shares
(fsbench.io.strictjson): what a JSON reader would read silently or differently is one line naming
the file, the JSON path and the field; NaN only in a velocity."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fsbench.errors import DataError
from fsbench.runs.tracking_submission import read_tracking_submission

TOKEN = "a" * 32
_BOX = ('{"sample_token": "%s", "translation": [1.0, 2.0, 0.5], "size": [1.8, 4.2, 1.5], '
        '"rotation": [1.0, 0.0, 0.0, 0.0], "velocity": %s, "tracking_id": %s, "tracking_name": "car", '
        '"tracking_score": %s%s}')


def _file(tmp_path: Path, *, velocity: str = "[0.5, 0.0]", tracking_id: str = '"7"', score: str = "0.9",
          extra: str = "", meta: str = '{"use_camera": false}', second_id: str = '"8"') -> Path:
    boxes = [_BOX % (TOKEN, velocity, tracking_id, score, extra), _BOX % (TOKEN, "[0.0, 0.0]", second_id, "0.5", "")]
    path = tmp_path / "tracks.json"
    path.write_bytes(('{"meta": %s, "results": {"%s": [%s]}}' % (meta, TOKEN, ", ".join(boxes))).encode())
    return path


def test_a_valid_file_and_a_nan_velocity(tmp_path: Path) -> None:
    pred = read_tracking_submission(_file(tmp_path, velocity="[NaN, 1.0]"))
    assert pred.sample_tokens == [TOKEN] and pred.track_id.tolist() == [0, 1]
    assert np.isnan(pred.velocity[0, 0]) and pred.velocity[0, 1] == 1.0 and pred.score.tolist() == [0.9, 0.5]
    assert pred.meta == {"use_camera": False}


BOX = f'$.results["{TOKEN}"][0]'


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"extra": ', "tracking_score": 0.4'}, f"{BOX}: the key 'tracking_score' is given twice in one object"),
    ({"meta": '{"a": 1, "a": 2}'}, "$.meta: the key 'a' is given twice in one object"),
    ({"score": "Infinity"}, f"{BOX}.tracking_score: Infinity is not a number (JSON has no infinity)"),
    ({"velocity": "[-Infinity, 0.0]"}, f"{BOX}.velocity[0]: -Infinity is not a number"),
    ({"score": "1e400"}, f"{BOX}.tracking_score: the number 1e400 is beyond float64"),
    ({"tracking_id": str(1 << 64), "second_id": "8"}, f"{BOX}.tracking_id: the integer 18446744073709551616 (20 "
                                                      "digits) does not fit 64 bits"),
    ({"extra": f', "num_pts": {-(1 << 70)}'}, f"{BOX}.num_pts: the integer -1180591620717411303424 (22 digits) "
                                               "does not fit 64 bits"),
    ({"extra": f', "num_pts": {1 << 63}'}, f"{BOX}.num_pts = 9223372036854775808 does not fit a 64-bit integer"),
    ({"tracking_id": '"\\ud800"'}, f"{BOX}.tracking_id: '\\ud800' holds a lone surrogate"),
    ({"extra": ', "\\udfff": 1'}, f"{BOX}: the key '\\udfff' holds a lone surrogate"),
    ({"meta": '{"x": NaN}'}, "$.meta.x is NaN; NaN stands only for an unknown value of velocity"),
    ({"score": "NaN"}, f"{BOX}.tracking_score must be finite and >= 0, found nan"),
    ({"velocity": "[NaN]"}, f"{BOX}.velocity: Expected `array` of length 2, got 1"),
    ({"score": '"0.9"'}, f"{BOX}.tracking_score: Expected `float`, got `str`"),
    ({"tracking_id": "true"}, f"{BOX}.tracking_id: Expected `int | str`, got `bool`"),
])
def test_refused_with_one_line_naming_file_path_and_field(tmp_path: Path, kwargs: dict[str, str], message: str) -> None:
    path = _file(tmp_path, **kwargs)
    with pytest.raises(DataError) as exc:
        read_tracking_submission(path)
    text = str(exc.value)
    assert "\n" not in text and text.startswith(f"{path}: "), text
    assert message in text, text


def test_not_utf8_and_not_json(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_bytes(b'{"meta": {}, "results": {"\xff": []}}')
    with pytest.raises(DataError, match="not UTF-8 text at byte 26"):
        read_tracking_submission(path)
    path.write_bytes(json.dumps({"meta": {}, "results": {}}).encode()[:-3])
    with pytest.raises(DataError, match="not valid JSON"):
        read_tracking_submission(path)
