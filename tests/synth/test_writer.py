"""What ``fsbench synth`` writes: nuScenes tables that our table layer reads, chains, detections,
determinism, and the command line."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.nuscenes.schema import TABLE_NAMES
from fsbench.nuscenes.splits import official_splits
from fsbench.nuscenes.tables import NuScenesTables
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world
from tests.synth.conftest import SMALL


def tree_digest(root: Path) -> dict[str, str]:
    """sha256 of every file by its visible path (published folders are links to hidden versions)."""
    out = {}
    for folder, dirs, files in os.walk(root, followlinks=True):
        dirs[:] = [d for d in dirs if not d.startswith(".")]
        for f in files:
            p = Path(folder) / f
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return dict(sorted(out.items()))


def test_all_tables_and_references(small_world: Path) -> None:
    tables = NuScenesTables(small_world, SMALL.version)
    for name in TABLE_NAMES:
        tables.check_references(name)
    assert len(tables.table("scene")) == 3
    assert len(tables.table("sample")) == 3 * SMALL.samples_per_scene
    assert set(tables.table("scene")["name"]) <= set(official_splits()["val"])


def test_chains_and_instance_counts(small_world: Path) -> None:
    tables = NuScenesTables(small_world, SMALL.version)
    ann = tables.annotations()
    by_token = ann.set_index("token")
    has_next = ann[ann["next"] != ""]
    nxt = by_token.loc[has_next["next"]]
    assert (nxt["instance_token"].to_numpy() == has_next["instance_token"].to_numpy()).all()
    assert (nxt["prev"].to_numpy() == has_next["token"].to_numpy()).all()
    assert (nxt["timestamp"].to_numpy() > has_next["timestamp"].to_numpy()).all()
    inst = tables.table("instance").set_index("token")
    counts = ann.groupby("instance_token").size()
    assert (inst.loc[counts.index, "nbr_annotations"] == counts).all()
    firsts = by_token.loc[inst["first_annotation_token"]]
    assert (firsts["prev"] == "").all()


def test_scenes_chain_their_samples(small_world: Path) -> None:
    tables = NuScenesTables(small_world, SMALL.version)
    samples = tables.samples()
    scene = tables.table("scene").iloc[0]
    chain = samples[samples["scene_token"] == scene["token"]].sort_values("timestamp")
    assert chain["token"].iloc[0] == scene["first_sample_token"]
    assert chain["token"].iloc[-1] == scene["last_sample_token"]
    assert list(chain["next"].iloc[:-1]) == list(chain["token"].iloc[1:])


def test_every_sample_has_a_lidar_keyframe_at_its_time(small_world: Path) -> None:
    tables = NuScenesTables(small_world, SMALL.version)
    kf = tables.keyframes()
    sd = tables.table("sample_data").set_index("token")
    assert (sd.loc[kf["sample_data_token"], "timestamp"].to_numpy() == kf["timestamp"].to_numpy()).all()


def test_map_files_exist(small_world: Path) -> None:
    tables = NuScenesTables(small_world, SMALL.version)
    for filename in tables.table("map")["filename"]:
        assert (small_world / filename).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    maps = sorted((small_world / "maps" / "expansion").glob("*.json"))
    locations = set(tables.table("log")["location"])
    assert [m.stem for m in maps] == sorted(locations)
    assert all(json.loads(m.read_text())["version"] == "1.3" for m in maps)
    assert not (small_world / "maps" / "fsbench").exists()  # the retired lane file


def test_detection_submissions(small_world: Path) -> None:
    tables = NuScenesTables(small_world, SMALL.version)
    samples = set(tables.table("sample")["token"])
    for preset in SMALL.detector_presets:
        sub = json.loads((small_world / "detections" / f"{preset}_val.json").read_text())
        assert sub["meta"]["use_camera"] is True
        assert set(sub["results"]) == samples
        sizes = [len(boxes) for boxes in sub["results"].values()]
        assert max(sizes) <= 500 and min(sizes) > 0
        box = next(iter(sub["results"].values()))[0]
        assert set(box) == {"sample_token", "translation", "size", "rotation", "velocity",
                            "detection_name", "detection_score", "attribute_name"}
        assert len(box["translation"]) == 3 and len(box["rotation"]) == 4 and len(box["velocity"]) == 2


def test_same_seed_same_bytes_whatever_the_workers(tmp_path: Path, small_world: Path) -> None:
    again = tmp_path / "again"
    write_world(SMALL, again, progress=False, workers=2)
    assert tree_digest(again) == tree_digest(small_world)


def test_other_seed_other_world(tmp_path: Path, small_world: Path) -> None:
    other = tmp_path / "other"
    write_world(SynthConfig(scenes=3, seed=8, samples_per_scene=20), other, progress=False)
    a, b = tree_digest(other), tree_digest(small_world)
    assert a["v1.0-trainval/sample_annotation.json"] != b["v1.0-trainval/sample_annotation.json"]


def test_mini_version_uses_mini_split_names(tmp_path: Path) -> None:
    root = tmp_path / "mini"
    write_world(SynthConfig(scenes=3, version="v1.0-mini", samples_per_scene=4), root, progress=False)
    names = list(NuScenesTables(root, "v1.0-mini").table("scene")["name"])
    assert names[:2] == list(official_splits()["mini_val"])
    assert names[2] in official_splits()["mini_train"]
    assert sorted(p.name for p in (root / "detections").iterdir()) == [
        "strong_mini_train.json", "strong_mini_val.json", "weak_mini_train.json", "weak_mini_val.json"]


def test_dense_sensors_write_sweeps_of_every_channel(tmp_path: Path) -> None:
    root = tmp_path / "dense"
    write_world(SynthConfig(scenes=1, samples_per_scene=6, dense_sensors=True), root, progress=False)
    tables = NuScenesTables(root, "v1.0-trainval")
    sd = tables.table("sample_data")
    assert len(sd) == len(tables.table("ego_pose"))
    per_channel = sd.merge(tables.table("calibrated_sensor"), left_on="calibrated_sensor_token",
                           right_on="token").merge(tables.table("sensor"), left_on="sensor_token",
                                                   right_on="token")
    counts = per_channel.groupby("channel").size()
    assert len(counts) == 12
    assert counts["LIDAR_TOP"] == 1 + 5 * 10  # 20 Hz over 2.5 s
    assert counts["CAM_FRONT"] == 1 + 5 * 6
    keys = per_channel[per_channel["is_key_frame"]].groupby("channel").size()
    assert (keys == 6).all()
    tables.keyframes("CAM_FRONT")  # every sample has a key frame of every channel


def test_cli_help_shows_an_example() -> None:
    result = CliRunner().invoke(main, ["synth", "--help"])
    assert result.exit_code == 0
    assert "Example:" in result.output and "fsbench synth --out data/synth" in result.output


def test_cli_writes_a_world_and_refuses_to_overwrite(tmp_path: Path) -> None:
    runner = CliRunner()
    args = ["synth", "--out", str(tmp_path / "w"), "--scenes", "1", "--samples-per-scene", "3",
            "--no-progress", "--workers", "1"]
    first = runner.invoke(main, args)
    assert first.exit_code == 0, first.output
    assert "wrote 1 scenes (3 samples" in first.output
    second = runner.invoke(main, args)
    assert second.exit_code == 1
    assert "already exists; pass --overwrite" in second.output
    third = runner.invoke(main, args + ["--overwrite"])
    assert third.exit_code == 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--scenes", "900"], "scenes must be between 1 and 850"),
        (["--detector", "perfect"], "unknown detector preset 'perfect'"),
        (["--version", "v1.0-mini", "--scenes", "11"], "between 1 and 10 for v1.0-mini"),
    ],
)
def test_cli_rejects_bad_options(tmp_path: Path, args: list[str], message: str) -> None:
    result = CliRunner().invoke(main, ["synth", "--out", str(tmp_path / "w"), *args])
    assert result.exit_code != 0
    assert message in result.output
    assert not (tmp_path / "w").exists()
