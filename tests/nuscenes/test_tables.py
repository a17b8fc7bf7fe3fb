"""Table layer on the hand-made tiny world: joins, and every bad-input case with its message."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.errors import DataError
from fsbench.nuscenes.tables import NuScenesTables
from tests.helpers.tiny_world import BASE_US, tiny_tables, write_tiny_dataroot

VERSION = "v1.0-mini"


@pytest.fixture()
def tiny(tmp_path: Path) -> Path:
    return write_tiny_dataroot(tmp_path / "data")


def run_check(root: Path, *extra: str) -> tuple[int, str]:
    result = CliRunner().invoke(main, ["check", "--dataroot", str(root), "--version", VERSION, *extra])
    return result.exit_code, result.output


def test_annotations_join_category_attribute_visibility_and_sample(tiny: Path) -> None:
    ann = NuScenesTables(tiny, VERSION).annotations().set_index("token")
    assert ann.loc["ann-car-0", "category_name"] == "vehicle.car"
    assert ann.loc["ann-car-0", "detection_class"] == "car"
    assert ann.loc["ann-ped-0", "detection_class"] == "pedestrian"
    assert ann.loc["ann-animal-0", "detection_class"] is None or np.isnan(ann.loc["ann-animal-0", "detection_class"])
    assert ann.loc["ann-car-0", "attribute_name"] == "vehicle.moving"
    assert ann.loc["ann-ped-1", "attribute_name"] == ""
    assert ann.loc["ann-ped-1", "num_attributes"] == 0
    assert ann.loc["ann-car-2", "num_attributes"] == 2
    assert ann.loc["ann-car-1", "visibility_level"] == "v60-80"
    assert ann.loc["ann-ped-1", "visibility_level"] == ""
    assert ann.loc["ann-car-2", "timestamp"] == BASE_US + 1_000_000
    assert ann.loc["ann-car-2", "scene_token"] == "scene-a"
    assert ann.loc["ann-car-1", "translation_x"] == 115.0
    assert ann.loc["ann-car-1", "size_l"] == 4.5
    assert ann.loc["ann-car-1", "rotation_w"] == 1.0


def test_keyframes_give_the_lidar_ego_pose_of_every_sample(tiny: Path) -> None:
    kf = NuScenesTables(tiny, VERSION).keyframes("LIDAR_TOP").set_index("sample_token")
    assert list(kf["sample_data_token"]) == ["sd-0", "sd-1", "sd-2"]
    np.testing.assert_array_equal(kf["ego_translation_x"].to_numpy(), [100.0, 102.0, 104.0])
    assert kf.loc["sample-1", "sensor_translation_z"] == 1.84
    assert kf.loc["sample-1", "sensor_rotation_z"] == -0.7071


def test_samples_know_their_scene_and_order(tiny: Path) -> None:
    s = NuScenesTables(tiny, VERSION).samples().set_index("token")
    assert list(s["index_in_scene"]) == [0, 1, 2]
    assert set(s["scene_name"]) == {"scene-0103"}


def test_checksums_cover_the_tables_read(tiny: Path) -> None:
    tables = NuScenesTables(tiny, VERSION)
    tables.table("scene")
    sums = tables.checksums
    assert list(sums) == ["scene"] and len(sums["scene"]) == 64


def test_check_command_reads_everything(tiny: Path) -> None:
    code, out = run_check(tiny, "--split", "mini_val")
    assert code == 0, out
    assert "sample_annotation          6 records" in out
    assert "split mini_val: 1 scenes, 3 samples" in out


# ------------------------------------------------------------------------- bad input
def test_missing_version_folder_lists_what_is_there(tiny: Path) -> None:
    with pytest.raises(DataError, match=r"v1.0-trainval does not exist \(found: v1.0-mini\)"):
        NuScenesTables(tiny, "v1.0-trainval")
    result = CliRunner().invoke(main, ["check", "--dataroot", str(tiny), "--version", "v1.0-trainval"])
    assert result.exit_code == 1
    assert "found: v1.0-mini" in result.output


def test_missing_dataroot(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist or is not a directory"):
        NuScenesTables(tmp_path / "nowhere", VERSION)


def test_missing_table(tiny: Path) -> None:
    (tiny / VERSION / "sample.json").unlink()
    with pytest.raises(DataError, match=r"sample.json: table 'sample' is missing"):
        NuScenesTables(tiny, VERSION).samples()
    code, out = run_check(tiny)
    assert code == 1 and "table 'sample' is missing" in out


def test_truncated_table(tiny: Path) -> None:
    path = tiny / VERSION / "sample_annotation.json"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"sample_annotation.json: not valid JSON \(truncated or corrupt"):
        NuScenesTables(tiny, VERSION).annotations()
    code, out = run_check(tiny)
    assert code == 1 and "not valid JSON" in out


def write_with(tmp_path: Path, table: str, index: int, **changes: object) -> Path:
    tables = tiny_tables()
    tables[table][index].update(changes)
    return write_tiny_dataroot(tmp_path / "bad", tables=tables)


@pytest.mark.parametrize(
    ("table", "index", "field", "value", "message"),
    [
        ("sample_annotation", 0, "instance_token", "nope",
         "sample_annotation.json: record 0 (token ann-car-0) field 'instance_token' = 'nope' matches no record of instance.json"),
        ("sample_annotation", 3, "sample_token", "sample-9",
         "sample_annotation.json: record 3 (token ann-ped-0) field 'sample_token' = 'sample-9' matches no record of sample.json"),
        ("instance", 1, "category_token", "cat-x",
         "instance.json: record 1 (token inst-ped) field 'category_token' = 'cat-x' matches no record of category.json"),
        ("sample_annotation", 1, "next", "ann-gone",
         "sample_annotation.json: record 1 (token ann-car-1) field 'next' = 'ann-gone' matches no record of sample_annotation.json"),
        ("sample_data", 2, "ego_pose_token", "ego-x",
         "sample_data.json: record 2 (token sd-2) field 'ego_pose_token' = 'ego-x' matches no record of ego_pose.json"),
        ("sample_annotation", 4, "attribute_tokens", ["attr-x"],
         "sample_annotation.json: record 4 (token ann-ped-1) field 'attribute_tokens' holds 'attr-x', which matches no record of attribute.json"),
    ],
)
def test_token_that_points_at_nothing(tmp_path: Path, table: str, index: int, field: str, value: object,
                                      message: str) -> None:
    root = write_with(tmp_path, table, index, **{field: value})
    tables = NuScenesTables(root, VERSION)
    with pytest.raises(DataError) as err:
        tables.check_references(table)
    assert message in str(err.value)
    code, out = run_check(root)
    assert code == 1 and message.split(": ", 1)[1][:40] in out


def test_dangling_token_found_by_joins_too(tmp_path: Path) -> None:
    root = write_with(tmp_path, "sample_annotation", 0, instance_token="nope")
    with pytest.raises(DataError, match="field 'instance_token' = 'nope' matches no record of instance.json"):
        NuScenesTables(root, VERSION).annotations()


def test_record_without_a_field(tmp_path: Path) -> None:
    tables = tiny_tables()
    del tables["sample_annotation"][2]["translation"]
    root = write_tiny_dataroot(tmp_path / "bad", tables=tables)
    with pytest.raises(DataError, match=r"sample_annotation.json: record 2 \(token ann-car-2\) has no field 'translation'"):
        NuScenesTables(root, VERSION).table("sample_annotation")
    code, out = run_check(root)
    assert code == 1 and "has no field 'translation'" in out


def test_vector_of_the_wrong_length(tmp_path: Path) -> None:
    root = write_with(tmp_path, "sample_annotation", 5, size=[1.0, 2.0])
    with pytest.raises(DataError, match=r"record 5 \(token ann-animal-0\) field 'size' must be a list of 3 numbers, found \[1.0, 2.0\]"):
        NuScenesTables(root, VERSION).table("sample_annotation")


def test_not_an_array(tmp_path: Path) -> None:
    root = write_tiny_dataroot(tmp_path / "bad")
    (root / VERSION / "scene.json").write_text(json.dumps({"token": "x"}))
    with pytest.raises(DataError, match=r"scene.json: expected a JSON array of records \(Expected `array`, got `object`\)"):
        NuScenesTables(root, VERSION).table("scene")


def test_duplicate_tokens(tmp_path: Path) -> None:
    root = write_with(tmp_path, "instance", 1, token="inst-car")
    with pytest.raises(DataError, match="instance.json: token inst-car appears in more than one record"):
        NuScenesTables(root, VERSION).annotations()


def test_sample_without_lidar_keyframe(tmp_path: Path) -> None:
    root = write_with(tmp_path, "sample_data", 1, is_key_frame=False)
    with pytest.raises(DataError, match=r"sample.json: record 1 \(token sample-1\) has no key-frame LIDAR_TOP record"):
        NuScenesTables(root, VERSION).keyframes()


def test_non_integer_timestamp(tmp_path: Path) -> None:
    root = write_with(tmp_path, "sample", 0, timestamp="soon")
    with pytest.raises(DataError, match=r"sample.json: record 0 \(token sample-0\) field 'timestamp': expected `int`, got `str`, found 'soon'"):
        NuScenesTables(root, VERSION).table("sample")


def test_lookups_of_several_fields_equal_lookup(tiny: Path) -> None:
    tables = NuScenesTables(tiny, VERSION)
    nxt, prv = tables.lookups("sample_annotation", ("next", "prev"), "sample_annotation", optional=True)
    np.testing.assert_array_equal(nxt, tables.lookup("sample_annotation", "next", "sample_annotation", optional=True))
    np.testing.assert_array_equal(prv, tables.lookup("sample_annotation", "prev", "sample_annotation", optional=True))
    assert (nxt == -1).any() and (nxt >= 0).any()
    (smp,) = tables.lookups("sample_annotation", ("sample_token",), "sample")
    np.testing.assert_array_equal(smp, tables.lookup("sample_annotation", "sample_token", "sample"))


@pytest.mark.parametrize(
    ("index", "changes", "message"),
    [
        (1, {"prev": "ann-gone"}, "record 1 (token ann-car-1) field 'prev' = 'ann-gone' matches no record"),
        (2, {"next": ""}, None),  # an empty link is a chain end, not an error
        (1, {"token": "ann-car-0"}, "token ann-car-0 appears in more than one record"),
    ],
)
def test_lookups_errors_are_those_of_lookup(tmp_path: Path, index: int, changes: dict, message: str | None) -> None:
    tables = NuScenesTables(write_with(tmp_path, "sample_annotation", index, **changes), VERSION)
    if message is None:
        nxt, _ = tables.lookups("sample_annotation", ("next", "prev"), "sample_annotation", optional=True)
        assert nxt[index] == -1
        return
    with pytest.raises(DataError) as err:
        tables.lookups("sample_annotation", ("next", "prev"), "sample_annotation", optional=True)
    assert message in str(err.value)
    with pytest.raises(DataError, match="matches no record"):  # not optional: '' is no token either
        NuScenesTables(write_with(tmp_path / "2", "sample_annotation", 0, next="x"), VERSION).lookups(
            "sample_annotation", ("next",), "sample_annotation")
