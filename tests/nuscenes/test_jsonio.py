"""The fast table-reading paths (pyarrow stream, key-frame scan, token scan) give exactly what
the exact orjson path gives, and fall back to it on anything unusual."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fsbench.errors import DataError
from fsbench.nuscenes import jsonio
from fsbench.nuscenes.jsonio import Selection, TableReader
from fsbench.nuscenes.schema import SCHEMAS
from fsbench.nuscenes.tables import NuScenesTables
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world
from tests.helpers.tiny_world import tiny_tables, write_tiny_dataroot


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("jsonio") / "world"
    write_world(SynthConfig(scenes=2, samples_per_scene=8, dense_sensors=True), root, progress=False)
    return root


def frames_equal(a: pd.DataFrame, b: pd.DataFrame) -> None:
    assert list(a.columns) == list(b.columns)
    for col in a.columns:
        x, y = a[col].to_numpy(), b[col].to_numpy()
        if x.dtype.kind == "f":
            np.testing.assert_array_equal(x, y)
        else:
            assert [str(v) for v in x] == [str(v) for v in y], col


def test_fast_paths_equal_the_exact_path(world: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    exact = NuScenesTables(world, "v1.0-trainval")
    ann_exact, kf_exact = exact.annotations(), exact.keyframes()
    monkeypatch.setattr(jsonio, "ARROW_MIN_BYTES", 0)
    fast = NuScenesTables(world, "v1.0-trainval")
    frames_equal(fast.annotations().drop(columns=["attribute_tokens"]),
                 ann_exact.drop(columns=["attribute_tokens"]))
    assert fast.annotations()["attribute_tokens"].map(list).tolist() == ann_exact["attribute_tokens"].map(list).tolist()
    frames_equal(fast.keyframes(), kf_exact)
    assert fast.checksums == exact.checksums


def test_arrow_stream_falls_back_when_a_string_holds_a_brace(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    t = tiny_tables()
    t["sample_data"][0]["filename"] = "samples/odd},name.pcd"
    root = write_tiny_dataroot(tmp_path / "d", tables=t)
    monkeypatch.setattr(jsonio, "ARROW_MIN_BYTES", 0)
    cols, _ = TableReader().read(root / "v1.0-mini" / "sample_data.json", SCHEMAS["sample_data"])
    assert cols["filename"][0] == "samples/odd},name.pcd"
    sel = Selection(fields=("token", "is_key_frame"), flag="is_key_frame")
    cols, _ = TableReader().read(root / "v1.0-mini" / "sample_data.json", SCHEMAS["sample_data"], sel)
    assert list(cols["token"]) == ["sd-0", "sd-1", "sd-2"]


def test_fast_path_errors_are_the_exact_ones(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    t = tiny_tables()
    del t["sample_annotation"][4]["size"]
    root = write_tiny_dataroot(tmp_path / "d", tables=t)
    monkeypatch.setattr(jsonio, "ARROW_MIN_BYTES", 0)
    with pytest.raises(DataError, match=r"record 4 \(token ann-ped-1\) has no field 'size'"):
        NuScenesTables(root, "v1.0-mini").table("sample_annotation")
    (root / "v1.0-mini" / "ego_pose.json").write_text(json.dumps(t["ego_pose"])[:-5])
    with pytest.raises(DataError, match="ego_pose.json: not valid JSON"):
        NuScenesTables(root, "v1.0-mini").keyframes()


def _write_raw(path: Path, records: list[dict], layouts: dict[int, str]) -> None:
    """A JSON array written with indent 0, except records given a raw text in ``layouts``."""
    parts = [layouts.get(i, json.dumps(r, indent=0)) for i, r in enumerate(records)]
    path.write_text("[\n" + ",\n".join(parts) + "\n]")


def test_token_scan_reads_records_laid_out_differently(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    t = tiny_tables()
    root = write_tiny_dataroot(tmp_path / "d", tables=t)
    poses = t["ego_pose"]
    # token last, odd spacing, and an escaped token: the template, RE2 and the exact path all meet
    def reordered(rec: dict) -> str:
        return json.dumps({k: rec[k] for k in reversed(list(rec))}, separators=(" ,", " : "))

    escaped = json.dumps(poses[2]).replace(poses[2]["token"], poses[2]["token"].replace("-", "\\u002d"))
    _write_raw(root / "v1.0-mini" / "ego_pose.json", poses, {1: reordered(poses[1]), 2: escaped})
    exact = NuScenesTables(root, "v1.0-mini").keyframes()
    monkeypatch.setattr(jsonio, "ARROW_MIN_BYTES", 0)
    frames_equal(NuScenesTables(root, "v1.0-mini").keyframes(), exact)
    # the second record is the template: the gather reads it, RE2 reads the moved third one
    _write_raw(root / "v1.0-mini" / "ego_pose.json", poses, {2: reordered(poses[2])})
    buf = (root / "v1.0-mini" / "ego_pose.json").read_bytes()
    tokens, known = jsonio._leading_tokens(jsonio._locate_records(buf))
    assert known.tolist() == [False, True, False] and tokens[1].as_py() == poses[1]["token"].encode()
    text = jsonio._records_with_tokens(buf, frozenset(p["token"] for p in poses))
    assert jsonio._parse_stream(text).column("token").to_pylist() == [p["token"] for p in poses]


def test_flag_scan_odd_spacing_and_no_match(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    t = tiny_tables()
    root = write_tiny_dataroot(tmp_path / "d", tables=t)
    sd = t["sample_data"]
    odd = json.dumps(sd[1], separators=(",", " :  ")).replace("true", "true ")
    _write_raw(root / "v1.0-mini" / "sample_data.json", sd, {1: odd})
    monkeypatch.setattr(jsonio, "ARROW_MIN_BYTES", 0)
    sel = Selection(fields=("token", "is_key_frame"), flag="is_key_frame")
    cols, _ = TableReader().read(root / "v1.0-mini" / "sample_data.json", SCHEMAS["sample_data"], sel)
    assert list(cols["token"]) == [r["token"] for r in sd if r["is_key_frame"]]
    for r in sd:
        r["is_key_frame"] = False
    _write_raw(root / "v1.0-mini" / "sample_data.json", sd, {})
    cols, _ = TableReader().read(root / "v1.0-mini" / "sample_data.json", SCHEMAS["sample_data"], sel)
    assert len(cols["token"]) == 0
    with pytest.raises(DataError, match="has no key-frame LIDAR_TOP record"):
        NuScenesTables(root, "v1.0-mini").keyframes()


def test_deferred_checksums_start_when_asked(tmp_path: Path) -> None:
    root = write_tiny_dataroot(tmp_path / "d")
    with TableReader(defer_checksums=True) as reader:
        tables = NuScenesTables(root, "v1.0-mini", reader=reader)
        tables.table("scene")
        assert set(tables.checksums) == {"scene"}  # starts them instead of waiting forever


def test_template_flags_and_values_equal_re2(tmp_path: Path) -> None:
    """The key-frame flag and the calibrated sensor read at the template's offset agree with the
    RE2 searches, records laid out differently (moved, spaced, longer values) included."""
    base = tiny_tables()["sample_data"][1]
    sd = [dict(base, token=f"sd-{i}", is_key_frame=i % 3 != 1) for i in range(8)]
    sd[3]["calibrated_sensor_token"] += "-longer"
    moved = {k: sd[2][k] for k in reversed(list(sd[2]))}
    odd = json.dumps(sd[4], separators=(",", " :  ")).replace("true", "true ").replace("false", "false ")
    layouts = {2: json.dumps(moved), 4: odd, 7: json.dumps(sd[7], indent=0).replace("false", "falsey")}
    path = tmp_path / "sample_data.json"
    _write_raw(path, sd, layouts)
    records = jsonio._locate_records(path.read_bytes())
    pattern = r'"is_key_frame"\s*:\s*true\b'
    expected = jsonio.pc.match_substring_regex(records.array, pattern).to_numpy(zero_copy_only=False)
    flags = jsonio._flags(records, "is_key_frame")
    np.testing.assert_array_equal(flags, expected)
    assert flags.tolist() == [bool(r["is_key_frame"]) for r in sd]
    _, known = jsonio._template_values(records, np.arange(len(sd)), "is_key_frame", 6)
    # record 0 follows '[', record 2 is moved, record 3 has a longer value before the flag, record
    # 4 is spaced; record 7 has the key in place but neither true nor false after it (RE2 reads it)
    assert known.tolist() == [False, True, False, False, False, True, True, True]
    assert not flags[1] and not flags[7] and flags[6]
    rows = np.arange(len(sd))
    values = jsonio._string_values(records, rows, "calibrated_sensor_token")
    assert values.to_pylist() == [r["calibrated_sensor_token"].encode() for r in sd]
    assert values.equals(jsonio._string_value(records.array, "calibrated_sensor_token"))
    assert jsonio._string_values(records, rows[:0], "calibrated_sensor_token").to_pylist() == []


def test_typed_parse_falls_back_on_another_json_type(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Fields parsed with their known Arrow types (arrow_types): a value of another JSON type makes
    pyarrow refuse the file and the exact path read it, with the same columns as ever."""
    t = tiny_tables()
    t["sample_annotation"][2]["num_lidar_pts"] = 7.0  # a float count: the exact path makes it 7
    t["sample_annotation"][3]["translation"] = [1, 2, 3]  # integers in a vector: float64 all the same
    root = write_tiny_dataroot(tmp_path / "d", tables=t)
    path = root / "v1.0-mini" / "sample_annotation.json"
    assert "num_lidar_pts" in jsonio.arrow_types(SCHEMAS["sample_annotation"]).names
    exact = NuScenesTables(root, "v1.0-mini").table("sample_annotation")
    monkeypatch.setattr(jsonio, "ARROW_MIN_BYTES", 0)
    buf = jsonio._read_into_memory(path)
    assert jsonio._as_object_stream(buf)
    assert jsonio._parse_stream(buf, jsonio.arrow_types(SCHEMAS["sample_annotation"])) is None
    fast = NuScenesTables(root, "v1.0-mini").table("sample_annotation")
    frames_equal(fast.drop(columns=["attribute_tokens"]), exact.drop(columns=["attribute_tokens"]))
    assert fast["num_lidar_pts"].iloc[2] == 7 and fast["translation_x"].iloc[3] == 1.0
    del t["sample_annotation"][2]["num_lidar_pts"]
    t["sample_annotation"][2]["num_lidar_pts"] = 7
    root = write_tiny_dataroot(tmp_path / "e", tables=t)
    buf = jsonio._read_into_memory(root / "v1.0-mini" / "sample_annotation.json")
    assert jsonio._as_object_stream(buf)
    table = jsonio._parse_stream(buf, jsonio.arrow_types(SCHEMAS["sample_annotation"]))
    assert table is not None and table.schema.field("translation").type.value_type == jsonio.pa.float64()


@pytest.mark.parametrize("values", [(ord("{"),), (ord("{"), ord("}")), (0, 255, ord("a"))])
@pytest.mark.parametrize("size", [0, 1, jsonio._POSITION_CHUNK - 1, jsonio._POSITION_CHUNK, 2 * jsonio._POSITION_CHUNK + 7])
def test_byte_positions_equal_a_full_search(values: tuple[int, ...], size: int) -> None:
    rng = np.random.default_rng(size)
    arr = rng.integers(0, 256, size=size).astype(np.uint8)
    arr[-1:] = values[0]  # a hit in the last byte of the last chunk
    got = jsonio.byte_positions(arr, *values)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, np.flatnonzero(np.isin(arr, values)))
