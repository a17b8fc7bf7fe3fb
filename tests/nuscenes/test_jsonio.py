"""The table reader reads exactly what Python's json reads, or refuses with a message that names
the record and the field; selections equal filtering the whole table."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fsbench.errors import DataError
from fsbench.nuscenes.jsonio import Selection, read_table
from fsbench.nuscenes.schema import SCHEMAS, VECTOR_COMPONENTS
from tests.helpers.tiny_world import tiny_tables, write_tiny_dataroot

VERSION = "v1.0-mini"


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_dataroot(tmp_path_factory.mktemp("jsonio") / "d")


def expected_columns(records: list[dict], table: str) -> dict[str, list]:
    """The columns as Python's json reads them."""
    schema = SCHEMAS[table]
    out: dict[str, list] = {}
    for field in schema.fields:
        if field in schema.vectors:
            for j, comp in enumerate(VECTOR_COMPONENTS[field]):
                out[f"{field}_{comp}"] = [float(r[field][j]) for r in records]
        else:
            out[field] = [r[field] for r in records]
    return out


def as_lists(columns: dict) -> dict[str, list]:
    return {k: np.asarray(v).tolist() if isinstance(v, np.ndarray) else list(v) for k, v in columns.items()}


@pytest.mark.parametrize("table", ["sample_annotation", "sample_data", "ego_pose", "calibrated_sensor", "scene"])
def test_columns_equal_pythons_json(root: Path, table: str) -> None:
    path = root / VERSION / f"{table}.json"
    assert as_lists(read_table(path, SCHEMAS[table])) == expected_columns(json.loads(path.read_text()), table)


def test_selections_equal_filtering_the_whole_table(tmp_path: Path) -> None:
    tables = tiny_tables()
    more = [dict(r, token=f"{r['token']}-cam", calibrated_sensor_token="cs-cam") for r in tables["sample_data"]]
    tables["sample_data"] += more
    tables["sample_data"][1]["is_key_frame"] = False
    path = write_tiny_dataroot(tmp_path / "d", tables=tables) / VERSION / "sample_data.json"
    records = json.loads(path.read_text())
    sensors = frozenset({"cs-lidar"})
    fields = ("token", "is_key_frame", "timestamp")
    got = read_table(path, SCHEMAS["sample_data"], Selection(fields=fields, flag="is_key_frame",
                                                             value_in=("calibrated_sensor_token", sensors)))
    kept = [r for r in records if r["is_key_frame"] and r["calibrated_sensor_token"] in sensors]
    assert 0 < len(kept) < len(records)
    assert as_lists(got) == {f: [r[f] for r in kept] for f in fields}
    tokens = frozenset(r["token"] for r in records[1::3])
    got = read_table(path, SCHEMAS["sample_data"], Selection(fields=("token",), token_in=tokens))
    assert got["token"] == [r["token"] for r in records if r["token"] in tokens]


def test_extra_fields_are_skipped_and_a_repeated_key_keeps_the_last_as_json_does(tmp_path: Path) -> None:
    path = tmp_path / "ego_pose.json"
    path.write_text('[{"token": "e0", "timestamp": 1, "timestamp": 5, "extra": {"deep": [[1]]},'
                    ' "translation": [1, 2, 3], "rotation": [1, 0, 0, 0]}]')
    got = as_lists(read_table(path, SCHEMAS["ego_pose"]))
    assert got == expected_columns(json.loads(path.read_text()), "ego_pose") and got["timestamp"] == [5]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[{"token": "e0", "timestamp": 1, "translation": [1, 2, 3], "rotation": [1, 0, 0, NaN]}]',
         "not valid JSON"),
        ('[{"token": "e0", "timestamp": 1e3, "translation": [1, 2, 3], "rotation": [1, 0, 0, 0]}]',
         "record 0 (token e0) field 'timestamp': expected `int`, got `float`, found 1000.0"),
        ('[{"token": "e0", "timestamp": 99999999999999999999, "translation": [1, 2, 3], "rotation": [1, 0, 0, 0]}]',
         "record 0 (token e0) field 'timestamp'"),
        ('[{"token": "e0", "timestamp": 1, "translation": [1, 2, 3], "rotation": [1, 0, 0]}]',
         "record 0 (token e0) field 'rotation' must be a list of 4 numbers, found [1, 0, 0]"),
        ('[{"token": 7, "timestamp": 1, "translation": [1, 2, 3], "rotation": [1, 0, 0, 0]}]',
         "record 0 field 'token': expected `str`, got `int`, found 7"),
        ('[{"token": "e0", "timestamp": 1, "translation": [1, 2, 3], "rotation": [1, 0, 0, 0]}, 5]',
         "record 1: Expected `object`, got `int`"),
        ('[{"token": "e0", "timestamp": 1, "translation": [1, 2, 3], "rotation": [1, 0, 0, 0]},]',
         "not valid JSON"),
        ('[{"token": "e0", "timestamp": 1, "translation": ' + "[" * 100_000 + "]" * 100_000 + "}]",
         "nested too deeply"),
    ],
)
def test_refusals_name_the_record_and_the_field(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "ego_pose.json"
    path.write_text(text)
    with pytest.raises(DataError) as err:
        read_table(path, SCHEMAS["ego_pose"])
    assert str(err.value).startswith(f"{path}: ") and message in str(err.value)


def test_deep_nesting_is_a_one_line_error_of_build_gt(tmp_path: Path) -> None:
    """(It crashed pyarrow's JSON reader with SIGSEGV once: that reader is no longer used.)"""
    from click.testing import CliRunner

    from cli.main import main

    tables = tiny_tables()
    tables["sample_annotation"][0]["junk"] = []
    dataroot = write_tiny_dataroot(tmp_path / "d", tables=tables)
    path = dataroot / VERSION / "sample_annotation.json"
    path.write_text(path.read_text().replace('"junk": []', '"junk": ' + "[" * 100_000 + "]" * 100_000, 1))
    result = CliRunner().invoke(main, ["build-gt", "--dataroot", str(dataroot), "--version", VERSION,
                                       "--split", "mini_val", "--work", str(tmp_path / "w")])
    assert result.exit_code == 1 and "nested too deeply" in result.output and not (tmp_path / "w" / "gt").exists()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_edited_tables_are_refused_or_read_as_json_reads_them(root: Path, tmp_path: Path, data: st.DataObject) -> None:
    original = (root / VERSION / "sample_annotation.json").read_bytes()
    edits = data.draw(st.lists(st.tuples(st.integers(0, len(original) - 1), st.sampled_from(["replace", "insert", "delete"]),
                                         st.sampled_from(list(b'0123456789 ,.:[]{}"-+eE\nnulltrfaseN\\x'))),
                               min_size=1, max_size=3))
    edited = bytearray(original)
    for pos, kind, byte in edits:
        pos = min(pos, len(edited) - 1)
        if kind == "replace":
            edited[pos] = byte
        elif kind == "insert":
            edited.insert(pos, byte)
        else:
            del edited[pos]
    path = tmp_path / "sample_annotation.json"
    path.write_bytes(bytes(edited))
    try:
        got = read_table(path, SCHEMAS["sample_annotation"])
    except DataError as exc:
        assert str(exc).startswith(f"{path}: ")
        return
    records = json.loads(bytes(edited))  # what was read must be valid JSON, and read as json reads it
    assert as_lists(got) == expected_columns(records, "sample_annotation")
