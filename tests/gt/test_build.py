"""build-gt on the hand-made tiny world: every column, the frames, the filters, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.errors import DataError
from fsbench.gt.build import build_gt
from tests.helpers.tiny_world import BASE_US, tiny_tables, write_tiny_dataroot

VERSION = "v1.0-mini"


def with_rack(tmp_path: Path) -> Path:
    """The tiny world plus a bicycle inside a rack and one outside it, in sample 0."""
    t = tiny_tables()
    t["category"] += [{"token": "cat-rack", "name": "static_object.bicycle_rack", "description": ""},
                      {"token": "cat-bike", "name": "vehicle.bicycle", "description": ""}]
    for name, cat, xyz, size in (("rack", "cat-rack", (100.0, 210.0, 0.6), (1.6, 5.0, 1.2)),
                                 ("bike-in", "cat-bike", (100.0, 212.4, 0.55), (0.6, 1.7, 1.1)),
                                 ("bike-out", "cat-bike", (100.0, 213.0, 0.55), (0.6, 1.7, 1.1))):
        t["instance"].append({"token": f"inst-{name}", "category_token": cat, "nbr_annotations": 1,
                              "first_annotation_token": f"ann-{name}", "last_annotation_token": f"ann-{name}"})
        # a rack along y: yaw 90 degrees, length 5 m along y
        t["sample_annotation"].append({
            "token": f"ann-{name}", "sample_token": "sample-0", "instance_token": f"inst-{name}",
            "visibility_token": "4", "attribute_tokens": [], "translation": list(xyz), "size": list(size),
            "rotation": [0.7071067811865476, 0.0, 0.0, 0.7071067811865476], "prev": "", "next": "",
            "num_lidar_pts": 3, "num_radar_pts": 0})
    return write_tiny_dataroot(tmp_path / "data", tables=t)


@pytest.fixture()
def built(tmp_path: Path):
    root = with_rack(tmp_path)
    gt = build_gt(root, VERSION, "mini_val", tmp_path / "work")
    return gt, tmp_path / "work"


def test_writes_the_three_files(built) -> None:
    _, work = built
    assert sorted(p.name for p in (work / "gt").iterdir()) == ["boxes.parquet", "meta.json", "samples.parquet"]
    meta = json.loads((work / "gt" / "meta.json").read_text())
    assert meta["config"]["future_steps"] == 12 and meta["config"]["buffer_s"] == 0.15
    assert meta["split"] == "mini_val" and meta["version"] == VERSION
    assert set(meta["table_checksums_sha256"]) >= {"sample_annotation", "sample", "ego_pose"}
    assert "LIDAR_TOP" in meta["frames"]["future_local_xy"]


def test_car_future_past_velocity_and_distance(built) -> None:
    gt, work = built
    boxes = pq.read_table(work / "gt" / "boxes.parquet").to_pandas().set_index("annotation_token")
    car0 = boxes.loc["ann-car-0"]
    fut = np.asarray(car0["future_xy"]).reshape(12, 2)
    valid = np.asarray(car0["future_valid"])
    assert valid.tolist() == [True, True] + [False] * 10
    np.testing.assert_array_equal(fut[:2], [[115.0, 201.0], [120.0, 201.0]])
    assert np.isnan(fut[2:]).all()
    np.testing.assert_allclose(np.asarray(car0["future_time_s"])[:2], [0.5, 1.0])
    assert np.asarray(car0["future_num_pts"])[:3].tolist() == [91, 1, -1]
    assert np.asarray(car0["future_sample_offset"])[:3].tolist() == [1, 2, -1]
    assert car0["num_future"] == 2 and car0["num_past"] == 0
    assert car0["velocity_x"] == pytest.approx(10.0) and car0["velocity_y"] == 0.0  # 5 m / 0.5 s
    car1 = boxes.loc["ann-car-1"]
    assert car1["velocity_x"] == pytest.approx(10.0)  # centred: 10 m / 1 s
    np.testing.assert_array_equal(np.asarray(car1["past_xy"]).reshape(4, 2)[0], [110.0, 201.0])
    assert car0["ego_dist"] == pytest.approx(np.hypot(10.0, 1.0))
    assert car0["detection_class"] == "car" and car0["attribute_name"] == "vehicle.moving"
    assert pd.isna(boxes.loc["ann-animal-0", "detection_class"])
    assert boxes.loc["ann-car-2", "num_attributes"] == 2


def test_future_in_the_lidar_frame_of_its_own_sample(built) -> None:
    _, work = built
    boxes = pq.read_table(work / "gt" / "boxes.parquet").to_pandas().set_index("annotation_token")
    local = np.asarray(boxes.loc["ann-car-0", "future_local_xy"]).reshape(12, 2)
    # step 1 is in sample-1: ego at (102, 200), identity rotation; the lidar sits 0.94 m ahead
    # and is rotated by -90 degrees about z (w=0.7071, z=-0.7071): x_lidar = -y_ego, y_lidar = x_ego
    rel = np.array([115.0 - 102.0 - 0.94, 201.0 - 200.0])
    np.testing.assert_allclose(local[0], [-rel[1], rel[0]], atol=1e-3)


def test_motion_labels_and_bike_rack(built) -> None:
    _, work = built
    boxes = pq.read_table(work / "gt" / "boxes.parquet").to_pandas().set_index("annotation_token")
    assert boxes.loc["ann-car-0", "motion_label"] == "linear"  # 10 m/s x 1 s = 10 m, exactly
    assert boxes.loc["ann-ped-0", "motion_label"] == "static"  # 0.5 m < max(w, l)
    assert pd.isna(boxes.loc["ann-car-2", "motion_label"])  # no future
    assert bool(boxes.loc["ann-bike-in", "in_bike_rack"]) is True
    assert bool(boxes.loc["ann-bike-out", "in_bike_rack"]) is False
    assert bool(boxes.loc["ann-car-0", "in_bike_rack"]) is False


def test_samples_table(built) -> None:
    _, work = built
    samples = pq.read_table(work / "gt" / "samples.parquet").to_pandas()
    assert samples["index_in_scene"].tolist() == [0, 1, 2]
    assert samples["timestamp"].tolist() == [BASE_US, BASE_US + 500_000, BASE_US + 1_000_000]
    assert samples["ego_translation_x"].tolist() == [100.0, 102.0, 104.0]
    assert samples["sensor_translation_x"].tolist() == [0.94] * 3
    assert samples["scene_name"].tolist() == ["scene-0103"] * 3


def test_same_input_same_bytes(tmp_path: Path) -> None:
    root = with_rack(tmp_path)
    build_gt(root, VERSION, "mini_val", tmp_path / "a")
    build_gt(root, VERSION, "mini_val", tmp_path / "b")
    for name in ("boxes.parquet", "samples.parquet"):
        assert (tmp_path / "a" / "gt" / name).read_bytes() == (tmp_path / "b" / "gt" / name).read_bytes()


def test_split_that_selects_no_scene_writes_nothing(tmp_path: Path) -> None:
    root = write_tiny_dataroot(tmp_path / "data")
    with pytest.raises(DataError, match="split 'mini_train' selects none of the 1 scenes"):
        build_gt(root, VERSION, "mini_train", tmp_path / "work")
    assert not (tmp_path / "work" / "gt").exists()
    result = CliRunner().invoke(main, ["build-gt", "--dataroot", str(root), "--version", VERSION,
                                       "--split", "mini_train", "--work", str(tmp_path / "work")])
    assert result.exit_code == 1 and "selects none" in result.output
    assert not (tmp_path / "work" / "gt").exists()


def test_failed_rebuild_keeps_the_previous_ground_truth(tmp_path: Path) -> None:
    root = write_tiny_dataroot(tmp_path / "data")
    build_gt(root, VERSION, "mini_val", tmp_path / "work")
    before = (tmp_path / "work" / "gt" / "boxes.parquet").read_bytes()
    (root / VERSION / "sample_annotation.json").write_text("[{")
    with pytest.raises(DataError, match="not valid JSON"):
        build_gt(root, VERSION, "mini_val", tmp_path / "work")
    assert (tmp_path / "work" / "gt" / "boxes.parquet").read_bytes() == before


def test_cli_build_gt(tmp_path: Path) -> None:
    root = write_tiny_dataroot(tmp_path / "data")
    result = CliRunner().invoke(main, ["build-gt", "--dataroot", str(root), "--version", VERSION,
                                       "--split", "mini_val", "--work", str(tmp_path / "w")])
    assert result.exit_code == 0, result.output
    assert "wrote" in result.output and "6 boxes of 3 samples" in result.output
    assert "Example:" in CliRunner().invoke(main, ["build-gt", "--help"]).output


def test_meta_checksums(tmp_path: Path) -> None:
    """meta.json carries the sha256 of every table read (hashed in threads while the ground truth
    is built), the same in memory and on disk."""
    from fsbench.nuscenes.jsonio import sha256_of

    root = with_rack(tmp_path)
    written = build_gt(root, VERSION, "mini_val", tmp_path / "work").meta["table_checksums_sha256"]
    assert written["sample_annotation"] == sha256_of(root / VERSION / "sample_annotation.json")
    assert json.loads((tmp_path / "work" / "gt" / "meta.json").read_text())["table_checksums_sha256"] == written
