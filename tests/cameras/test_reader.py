"""read_cameras on a rendered world: arrays, lidar2img, and every refusal."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from fsbench.cameras.config import CameraConfig
from fsbench.cameras.reader import CAMERA_CHANNELS, read_cameras
from fsbench.errors import DataError
from fsbench.synth.config import SynthConfig
from fsbench.synth.rig import camera_intrinsic
from fsbench.synth.writer import write_world

WORLD = SynthConfig(scenes=1, seed=4, samples_per_scene=3, cameras=CameraConfig(scale=0.1))
VERSION = WORLD.version


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("reader") / "world"
    write_world(WORLD, root, progress=False)
    return root


@pytest.fixture()
def copy(world: Path, tmp_path: Path) -> Path:
    """A plain copy of the world to break."""
    out = tmp_path / "copy"
    shutil.copytree(world, out, ignore=shutil.ignore_patterns(".*"))
    return out


def _edit(root: Path, table: str, change) -> None:
    path = root / VERSION / f"{table}.json"
    records = json.loads(path.read_text())
    path.write_text(json.dumps(change(records)))


def test_the_arrays_of_every_sample(world: Path) -> None:
    frames = read_cameras(world, VERSION)
    s, c = 3, 6
    assert frames.channels == CAMERA_CHANNELS
    assert frames.filename.shape == frames.timestamp.shape == (s, c)
    assert frames.lidar2img.shape == frames.ego2global.shape == frames.sensor2ego.shape == (s, c, 4, 4)
    assert frames.intrinsic.shape == (s, c, 3, 3) and frames.lidar2ego.shape == (s, 4, 4)
    assert (frames.width == 160).all() and (frames.height == 90).all()
    back = CAMERA_CHANNELS.index("CAM_BACK")
    assert np.array_equal(frames.intrinsic[0, back], camera_intrinsic("CAM_BACK", 0.1))
    assert all(Path(p).is_file() for p in frames.image_paths().ravel())
    assert all(f.startswith(f"samples/{ch}/") for f, ch in zip(frames.filename[0], CAMERA_CHANNELS))
    # every image has its own timestamp and ego pose
    assert len(np.unique(frames.timestamp[0])) == 6
    assert not np.allclose(frames.ego2global[0, 0], frames.ego2global[0, 1])
    # lidar2img, composed independently with general matrix inverses
    pad = np.tile(np.eye(4), (s, c, 1, 1))
    pad[..., :3, :3] = frames.intrinsic
    lidar2camera = (np.linalg.inv(frames.sensor2ego) @ np.linalg.inv(frames.ego2global)
                    @ (frames.lidar_ego2global @ frames.lidar2ego)[:, None])
    assert np.abs(frames.lidar2img - pad @ lidar2camera).max() < 1e-9
    assert np.abs(frames.lidar2camera - lidar2camera).max() < 1e-9


def test_a_subset_of_samples_and_channels_in_the_order_asked(world: Path) -> None:
    full = read_cameras(world, VERSION)
    tokens = [full.sample_token[2], full.sample_token[0]]
    part = read_cameras(world, VERSION, sample_tokens=tokens, channels=("CAM_BACK", "CAM_FRONT"))
    assert list(part.sample_token) == tokens
    assert np.array_equal(part.lidar2img[0, 1], full.lidar2img[2, 0])
    assert np.array_equal(part.filename[1, 0], full.filename[0, CAMERA_CHANNELS.index("CAM_BACK")])
    with pytest.raises(DataError, match="no sample has token 'nope'"):
        read_cameras(world, VERSION, sample_tokens=["nope"])


def test_a_world_without_cameras_is_refused_naming_the_sample(tmp_path: Path) -> None:
    root = tmp_path / "plain"
    write_world(SynthConfig(scenes=1, samples_per_scene=2), root, progress=False)
    with pytest.raises(DataError, match=r"sample.json: record 0 \(token \w+\) has no key-frame CAM_FRONT record"):
        read_cameras(root, VERSION)


def _camera_rows(records: list, channel: str, root: Path) -> list[int]:
    cs = {r["token"]: r["sensor_token"] for r in json.loads((root / VERSION / "calibrated_sensor.json").read_text())}
    sensor = {r["token"]: r["channel"] for r in json.loads((root / VERSION / "sensor.json").read_text())}
    return [i for i, r in enumerate(records) if sensor[cs[r["calibrated_sensor_token"]]] == channel]


def test_a_missing_camera_row(copy: Path) -> None:
    _edit(copy, "sample_data", lambda rs: [r for i, r in enumerate(rs) if i != _camera_rows(rs, "CAM_BACK", copy)[1]])
    with pytest.raises(DataError, match=r"record 1 \(token \w+\) has no key-frame CAM_BACK record in sample_data.json"):
        read_cameras(copy, VERSION)


def test_a_second_key_frame_of_a_channel(copy: Path) -> None:
    def twice(rs: list) -> list:
        extra = dict(rs[_camera_rows(rs, "CAM_FRONT", copy)[0]], token="f" * 32)
        return rs + [extra]
    _edit(copy, "sample_data", twice)
    with pytest.raises(DataError, match="has more than one key-frame CAM_FRONT record"):
        read_cameras(copy, VERSION)


@pytest.mark.parametrize(("field", "value", "message"), [
    ("fileformat", "png", "field 'fileformat' must be 'jpg' for a camera image, found 'png'"),
    ("width", 0, "field 'width' must be a positive number of pixels, found 0"),
    ("filename", 7, "field 'filename' must be a non-empty path, found 7"),
])
def test_a_bad_camera_row(copy: Path, field: str, value: object, message: str) -> None:
    def bad(rs: list) -> list:
        rs[_camera_rows(rs, "CAM_FRONT_LEFT", copy)[2]][field] = value
        return rs
    _edit(copy, "sample_data", bad)
    with pytest.raises(DataError, match=r"sample_data.json: record with token \w+ \(CAM_FRONT_LEFT key frame\) "
                       + message):
        read_cameras(copy, VERSION)


@pytest.mark.parametrize("intrinsic", [[[1.0, 0, 0], [0, 1.0, 0]], [[100.0, 0, 5], [0, 100, 5], [0, 1, 1]],
                                       [[0.0, 0, 5], [0, 100, 5], [0, 0, 1]], [[True, 0, 5], [0, 100, 5], [0, 0, 1]],
                                       "K"])
def test_a_bad_intrinsic(copy: Path, intrinsic: object) -> None:
    sensors = {r["token"]: r["channel"] for r in json.loads((copy / VERSION / "sensor.json").read_text())}

    def bad(rs: list) -> list:
        next(r for r in rs if sensors[r["sensor_token"]] == "CAM_BACK")["camera_intrinsic"] = intrinsic
        return rs
    _edit(copy, "calibrated_sensor", bad)
    with pytest.raises(DataError, match=r"calibrated_sensor.json: record with token \w+ field 'camera_intrinsic' must "
                       r"be a 3 x 3 matrix"):
        read_cameras(copy, VERSION)


def test_a_missing_image(copy: Path, world: Path) -> None:
    frames = read_cameras(world, VERSION)
    (copy / frames.filename[1, 3]).unlink()
    with pytest.raises(DataError, match=rf"{frames.filename[1, 3]}: the image of sample_data \w+ \(CAM_BACK, sample "
                       rf"{frames.sample_token[1]}\) is missing"):
        read_cameras(copy, VERSION)
    assert read_cameras(copy, VERSION, check_files=False).filename[1, 3] == frames.filename[1, 3]


def test_channels_that_are_not_cameras(world: Path) -> None:
    with pytest.raises(DataError, match="no sensor record has channel 'CAM_TOP'"):
        read_cameras(world, VERSION, channels=("CAM_TOP",))
    with pytest.raises(DataError, match="channel 'RADAR_FRONT' has modality 'radar', not 'camera'"):
        read_cameras(world, VERSION, channels=("CAM_FRONT", "RADAR_FRONT"))
    with pytest.raises(DataError, match="distinct"):
        read_cameras(world, VERSION, channels=("CAM_FRONT", "CAM_FRONT"))
