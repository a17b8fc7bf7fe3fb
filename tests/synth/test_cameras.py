"""``fsbench synth --cameras``: the dataroot layout, calibrations, per-camera ego poses, images
and masks, determinism, and worlds without cameras unchanged (but for the calibrations)."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import orjson
import pytest
from click.testing import CliRunner
from PIL import Image

from cli.main import main
from fsbench.cameras.config import CameraConfig
from fsbench.cameras.reader import read_cameras
from fsbench.errors import ConfigError
from fsbench.geometry import yaw_to_quaternion
from fsbench.nuscenes.tables import NuScenesTables
from fsbench.synth.config import SynthConfig
from fsbench.synth.rig import CAMERA_INTRINSIC, SENSORS, camera_intrinsic
from fsbench.synth.writer import write_world
from tests.synth.test_writer import tree_digest

VERSION = "v1.0-trainval"
CAMERAS = SynthConfig(scenes=2, seed=6, samples_per_scene=4, cameras=CameraConfig(scale=0.1, masks=True))


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("cameras") / "world"
    write_world(CAMERAS, root, progress=False, workers=1)
    return root


def _load(root: Path, table: str) -> list[dict]:
    return json.loads((root / VERSION / f"{table}.json").read_text())


def _camera_rows(root: Path) -> list[tuple[str, dict]]:
    cs = {r["token"]: r["sensor_token"] for r in _load(root, "calibrated_sensor")}
    channel = {r["token"]: r["channel"] for r in _load(root, "sensor")}
    return [(channel[cs[r["calibrated_sensor_token"]]], r) for r in _load(root, "sample_data")
            if channel[cs[r["calibrated_sensor_token"]]].startswith("CAM_")]


# ------------------------------------------------------------------ worlds without cameras
# sha256 of every file of SynthConfig(scenes=2, seed=5, samples_per_scene=4 [, dense_sensors=True]) as the
# writer wrote them before cameras were added (fsbench 0.1.0, commit db6d59b); synth_meta.json
# hashed with fsbench_version set to "X" (orjson, indent 2, sorted keys)
BEFORE_CAMERAS = {
    "detections/strong_val.json": "aa4eba686c75aa73c1e734f749f9c02ec310821f60ef02bdccc515e2b6b4993f",
    "detections/weak_val.json": "88f6e33cf8eacba66af27090726500eb22a48032260db8f7208c9ea5a5cef758",
    "maps/914610720c1ffc6c4e9c5b6bcc1289e1.png": "dd7d07fdf389304b4099aa5cc3adbeceab9c108f17d18b3cc397100892a26a1c",
    "maps/expansion/boston-seaport.json": "d871f261c213205e99391a047fec81161317197343a04831c02213f09d2882f7",
    "v1.0-trainval/attribute.json": "b74008f3ada6fcb9dfc5c8689c0725166fce5392b2f67b86c0b2fcc472fa5aed",
    "v1.0-trainval/calibrated_sensor.json": "e02dc617681e9216b8c89c2482200c50a837a7606ba1da9591b67f59cf4e2696",
    "v1.0-trainval/category.json": "d13d0407eef0584d7886a5e7ed162c270249f2cf5ad4e012866b29a510f548d0",
    "v1.0-trainval/instance.json": "10606d1998fdef7757c01666a3664b5972ded561d78f5cb1177067e4fd50b9b0",
    "v1.0-trainval/log.json": "ade04209b4d8e4f378d639ea68e0a139fc255070cbc679a57d88a01942b80d9f",
    "v1.0-trainval/map.json": "5db5faf22c1578215d722705970297c23e122c8227cc02acba334a48a16f7e90",
    "v1.0-trainval/sample.json": "ecad1d22358eea61e6dbeb3e000b57997a265bccb4d910036c8b38e87894b7d5",
    "v1.0-trainval/sample_annotation.json": "96d826dd2f98ec3597175ec53eb4c2925614525e84f698cc6d769033b1d207c4",
    "v1.0-trainval/scene.json": "75bee21f18145952bdf96adfa904a56fdb28e026878e2d571b7d87359c547613",
    "v1.0-trainval/sensor.json": "e9f81b272150ba9f032b91664695bd9ece75b17c9b9dcf16772e457f74211a72",
    "v1.0-trainval/visibility.json": "fe8df5644908d460a85856b240e4a5fcbd26066abcab472f540ab9b43c284f5c",
}
BEFORE_BY_DENSITY = {
    False: {"v1.0-trainval/ego_pose.json": "de5e298ed2d9117744b3742a89b1b7534f233754584b6b11a0a29a798ca2ddf0",
            "v1.0-trainval/sample_data.json": "ca354663c422d4281ea9bdadfafafa24d42b2c341a630f1c73a43b871d1a5edc",
            "synth_meta.json": "1c65f24b0b2cc6fd36613d32f631fb89ffda655fd03fb23b66386513bfd85a5d"},
    True: {"v1.0-trainval/ego_pose.json": "02b51496dfb4a9887ce7fb3f0bb667cdaf747c789aefc00b5439ead64b330853",
           "v1.0-trainval/sample_data.json": "d587b586d0ef981c4599a706ce3aca22ae1eacad8dcda304261a34008959ee3b",
           "synth_meta.json": "cfb36d1b9ad3fb174c0f07bed999e0166c85a6aab8bc6236e14c29e1b8ab491b"},
}


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.mark.parametrize("dense", [False, True])
def test_a_world_without_cameras_is_unchanged_but_for_the_camera_calibrations(tmp_path: Path, dense: bool) -> None:
    root = tmp_path / "w"
    write_world(SynthConfig(scenes=2, seed=5, samples_per_scene=4, dense_sensors=dense), root, progress=False)
    before = BEFORE_CAMERAS | BEFORE_BY_DENSITY[dense]
    now = tree_digest(root)
    assert set(now) == set(before)
    changed = {f for f in now if now[f] != before[f]}
    assert changed == {"v1.0-trainval/calibrated_sensor.json", "synth_meta.json"}
    # calibrated_sensor.json: put back the yaw-only camera rotations and the one intrinsic of
    # before, and it is the old file byte for byte
    records = orjson.loads((root / VERSION / "calibrated_sensor.json").read_bytes())
    channel = {r["token"]: r["channel"] for r in _load(root, "sensor")}
    yaw = {s[0]: s[4] for s in SENSORS}
    for r in records:
        ch = channel[r["sensor_token"]]
        if ch.startswith("CAM_"):
            assert r["camera_intrinsic"] == camera_intrinsic(ch)
            q = r["rotation"]
            assert np.allclose(q, [0.5, -0.5, 0.5, -0.5]) if ch == "CAM_FRONT" else abs(np.linalg.norm(q) - 1) < 1e-7
            r["rotation"] = np.round(yaw_to_quaternion(np.array(yaw[ch])), 8).tolist()
            r["camera_intrinsic"] = CAMERA_INTRINSIC
    assert _sha(orjson.dumps(records, option=orjson.OPT_INDENT_2)) == before["v1.0-trainval/calibrated_sensor.json"]
    meta = orjson.loads((root / "synth_meta.json").read_bytes())
    assert meta["files"]["v1.0-trainval/calibrated_sensor.json"] == now["v1.0-trainval/calibrated_sensor.json"]
    meta["files"]["v1.0-trainval/calibrated_sensor.json"] = before["v1.0-trainval/calibrated_sensor.json"]
    meta["fsbench_version"] = "X"
    assert _sha(orjson.dumps(meta, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS)) == before["synth_meta.json"]
    assert not (root / "samples").exists() and not (root / "masks").exists()


# ------------------------------------------------------------------ worlds with cameras
def test_every_key_frame_camera_row_has_its_image_and_mask(world: Path) -> None:
    rows = _camera_rows(world)
    n_samples = CAMERAS.scenes * CAMERAS.samples_per_scene
    assert len(rows) == 6 * n_samples and all(r["is_key_frame"] and r["fileformat"] == "jpg" for _, r in rows)
    anns_per_sample: dict[str, int] = {}
    for a in _load(world, "sample_annotation"):
        anns_per_sample[a["sample_token"]] = anns_per_sample.get(a["sample_token"], 0) + 1
    for channel, r in rows:
        assert r["filename"].startswith(f"samples/{channel}/") and r["filename"].endswith(f"__{r['timestamp']}.jpg")
        assert (r["width"], r["height"]) == (160, 90)
        image = Image.open(world / r["filename"])
        assert image.format == "JPEG" and image.size == (160, 90) and image.mode == "RGB"
        mask = Image.open(world / "masks" / channel / (Path(r["filename"]).stem + ".png"))
        assert mask.mode == "I;16" and mask.size == (160, 90)
        assert np.asarray(mask).max() <= anns_per_sample.get(r["sample_token"], 0)
    meta = json.loads((world / "synth_meta.json").read_text())
    assert meta["cameras"]["images"] == meta["cameras"]["masks"] == 6 * n_samples
    assert meta["config"]["cameras"] == {"scale": 0.1, "masks": True, "jpeg_quality": 90, "width": 160, "height": 90}


def test_camera_calibrations_are_optical_and_the_intrinsics_scaled_exactly(world: Path) -> None:
    channel = {r["token"]: r["channel"] for r in _load(world, "sensor")}
    for r in _load(world, "calibrated_sensor"):
        ch = channel[r["sensor_token"]]
        if not ch.startswith("CAM_"):
            assert r["camera_intrinsic"] == []
            continue
        full = np.array(camera_intrinsic(ch))
        assert np.array_equal(np.array(r["camera_intrinsic"])[:2], full[:2] * 0.1)
        assert r["camera_intrinsic"][2] == [0.0, 0.0, 1.0]
        if ch == "CAM_FRONT":
            assert r["rotation"] == [0.5, -0.5, 0.5, -0.5]


def test_each_camera_fires_near_the_lidar_with_its_own_ego_pose(world: Path) -> None:
    tables = NuScenesTables(world, VERSION)
    lidar = tables.keyframes().set_index("sample_token")
    frames = read_cameras(world, VERSION)
    sd = {r["token"]: r for r in _load(world, "sample_data")}
    dt = (frames.timestamp - lidar.loc[frames.sample_token, "timestamp"].to_numpy()[:, None]) * 1e-6
    assert (np.abs(dt) <= 0.04).all() and (np.abs(dt) > 0).any()
    per_scene = dt.reshape(CAMERAS.scenes, CAMERAS.samples_per_scene, 6)
    assert np.allclose(per_scene, per_scene[:, :1], atol=2e-6)  # one offset per camera and scene
    # the camera's ego pose is the lidar's moved along the drive by the time between them
    lidar_xy = frames.lidar_ego2global[:, :2, 3]
    speed = np.linalg.norm(np.diff(lidar_xy, axis=0), axis=1) / 0.5
    moved = np.linalg.norm(frames.ego2global[:, :, :2, 3] - lidar_xy[:, None], axis=2)
    same_scene = np.arange(len(speed)) % CAMERAS.samples_per_scene != CAMERAS.samples_per_scene - 1
    assert np.allclose(moved[:-1][same_scene], (speed[:, None] * np.abs(dt[:-1]))[same_scene], atol=0.06)
    assert all(sd[t]["ego_pose_token"] != sd[lidar.loc[s, "sample_data_token"]]["ego_pose_token"]
               for s, t in zip(frames.sample_token, frames.sample_data_token[:, 0]))


def test_cameras_change_only_the_visibility_of_the_annotations(world: Path, tmp_path: Path) -> None:
    plain = tmp_path / "plain"
    write_world(SynthConfig(scenes=2, seed=6, samples_per_scene=4), plain, progress=False)
    with_cams, without = _load(world, "sample_annotation"), _load(plain, "sample_annotation")
    assert [{k: v for k, v in a.items() if k != "visibility_token"} for a in with_cams] == \
        [{k: v for k, v in a.items() if k != "visibility_token"} for a in without]
    assert [a["visibility_token"] for a in with_cams] != [a["visibility_token"] for a in without]
    for table in ("ego_pose", "sample_data"):  # the lidar's rows are the same, the cameras' added
        old = {r["token"]: r for r in _load(plain, table)}
        new = {r["token"]: r for r in _load(world, table)}
        assert all(new[t] == r for t, r in old.items()) and len(new) == len(old) + 6 * 8


def test_same_seed_same_images_whatever_the_workers(world: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    write_world(CAMERAS, again, progress=False, workers=2)
    assert tree_digest(again) == tree_digest(world)


def test_dense_sensors_with_cameras_write_the_key_frames_only(tmp_path: Path) -> None:
    root = tmp_path / "dense"
    write_world(SynthConfig(scenes=1, samples_per_scene=3, dense_sensors=True, cameras=CameraConfig(scale=0.1)), root,
                progress=False)
    rows = _camera_rows(root)
    keys = [r for _, r in rows if r["is_key_frame"]]
    assert len(keys) == 18 and all((root / r["filename"]).is_file() for r in keys)
    assert all(not (root / r["filename"]).exists() for _, r in rows if not r["is_key_frame"])
    assert all((r["width"], r["height"]) == (160, 90) for _, r in rows)
    assert len(list((root / "samples").rglob("*.jpg"))) == 18 and not (root / "masks").exists()


def test_overwriting_replaces_or_removes_the_images(world: Path, tmp_path: Path) -> None:
    root = tmp_path / "w"
    config = SynthConfig(scenes=1, samples_per_scene=2, cameras=CameraConfig(scale=0.1, masks=True))
    write_world(config, root, progress=False)
    with pytest.raises(FileExistsError, match="already exists"):
        write_world(config, root, progress=False)
    write_world(SynthConfig(scenes=1, samples_per_scene=2), root, progress=False, overwrite=True)
    assert not (root / "samples").exists() and not (root / "masks").exists()
    assert not [p for p in os.listdir(root) if p.startswith((".samples", ".masks"))]


def test_camera_config_checks() -> None:
    assert (CameraConfig().width, CameraConfig().height) == (352, 198)
    assert (CameraConfig(scale=1.0).width, CameraConfig(scale=0.2).height) == (1600, 180)
    for scale in (0.0, 1.5, 0.123, 0.005):
        with pytest.raises(ConfigError, match="camera scale"):
            CameraConfig(scale=scale)
    with pytest.raises(ConfigError, match="jpeg_quality"):
        CameraConfig(jpeg_quality=100)
    assert "cameras" not in SynthConfig(scenes=1).to_json()


def test_cli_cameras(tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "cli"
    result = runner.invoke(main, ["synth", "--out", str(out), "--scenes", "1", "--samples-per-scene", "2",
                                  "--cameras", "--camera-scale", "0.1", "--camera-masks", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "12 camera images" in result.output
    assert len(list((out / "masks").rglob("*.png"))) == 12
    bad = runner.invoke(main, ["synth", "--out", str(tmp_path / "x"), "--camera-masks"])
    assert bad.exit_code == 2 and "--camera-scale and --camera-masks need --cameras" in bad.output
    bad = runner.invoke(main, ["synth", "--out", str(tmp_path / "y"), "--cameras", "--camera-scale", "0.123"])
    assert bad.exit_code == 1 and "camera scale 0.123 gives a width of 196.8 px" in bad.output
    assert not (tmp_path / "y").exists()
