"""A world with chosen numbers of train and val scenes (``--train-scenes`` / ``--val-scenes``):
build-gt selects exactly them per split, one submission per split, determinism, the usage error."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.errors import ConfigError
from fsbench.nuscenes.splits import official_splits
from fsbench.nuscenes.tables import NuScenesTables
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world
from tests.synth.test_writer import tree_digest

SPLIT_WORLD = SynthConfig(train_scenes=3, val_scenes=2, seed=4, samples_per_scene=8, detector_presets=("strong",))


@pytest.fixture(scope="module")
def split_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("split") / "world"
    write_world(SPLIT_WORLD, root, progress=False, workers=1)
    return root


def test_config_counts_and_scene_indices() -> None:
    assert (SPLIT_WORLD.scenes, SPLIT_WORLD.train_scenes, SPLIT_WORLD.val_scenes) == (5, 3, 2)
    # val names are pool indices 0.., train names start after the 150 val names
    assert SPLIT_WORLD.scene_indices() == (0, 1, 150, 151, 152)
    assert SynthConfig(val_scenes=2, version="v1.0-mini").scene_indices() == (0, 1)
    assert SynthConfig(train_scenes=1, version="v1.0-mini").scene_indices() == (2,)
    assert SynthConfig(scenes=3).scene_indices() == (0, 1, 2)
    assert SynthConfig(val_scenes=4).train_scenes == 0
    assert "train_scenes" not in SynthConfig(scenes=3).to_json()
    assert SPLIT_WORLD.to_json()["train_scenes"] == 3


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"train_scenes": 0, "val_scenes": 0}, "train_scenes and val_scenes are both 0"),
        ({"train_scenes": 701}, r"train_scenes must be between 0 and 700 for v1.0-trainval"),
        ({"val_scenes": 3, "version": "v1.0-mini"}, r"val_scenes must be between 0 and 2 for v1.0-mini"),
        ({"val_scenes": -1}, r"val_scenes must be between 0 and 150"),
        ({"train_scenes": 1, "version": "v1.0-test"}, "need a version with a training split"),
        ({"scenes": 4, "train_scenes": 2, "val_scenes": 1}, r"scenes \(4\) contradicts train_scenes"),
    ],
)
def test_invalid_split_counts_say_how_to_fix_them(kwargs: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        SynthConfig(**kwargs)


def test_scenes_carry_official_names_of_their_split(split_world: Path) -> None:
    names = list(NuScenesTables(split_world, "v1.0-trainval").table("scene")["name"])
    splits = official_splits()
    assert names == list(splits["val"][:2]) + list(splits["train"][:3])
    meta = json.loads((split_world / "synth_meta.json").read_text())
    assert meta["scenes_per_split"] == {"train": 3, "val": 2}
    assert (meta["config"]["train_scenes"], meta["config"]["val_scenes"], meta["config"]["scenes"]) == (3, 2, 5)


@pytest.mark.parametrize(("split", "n_scenes"), [("train", 3), ("val", 2)])
def test_build_gt_and_detections_per_split(split_world: Path, tmp_path: Path, split: str, n_scenes: int) -> None:
    work = tmp_path / f"work_{split}"
    res = CliRunner().invoke(main, ["build-gt", "--dataroot", str(split_world), "--split", split,
                                    "--work", str(work), "--no-progress"])
    assert res.exit_code == 0, res.output
    samples = pq.read_table(work / "gt" / "samples.parquet").to_pandas()
    expected = official_splits()[split][:n_scenes]
    assert sorted(samples["scene_name"].unique()) == sorted(expected)
    assert len(samples) == n_scenes * SPLIT_WORLD.samples_per_scene
    sub = json.loads((split_world / "detections" / f"strong_{split}.json").read_text())
    assert set(sub["results"]) == set(samples["sample_token"])


def test_only_the_splits_present_get_submissions(split_world: Path) -> None:
    assert sorted(p.name for p in (split_world / "detections").iterdir()) == ["strong_train.json", "strong_val.json"]


def test_deterministic_whatever_the_workers(split_world: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    write_world(SPLIT_WORLD, again, progress=False, workers=2)
    assert tree_digest(again) == tree_digest(split_world)


def test_a_scene_is_the_same_in_every_world_of_a_seed(split_world: Path, tmp_path: Path) -> None:
    # the val scenes of (train 3, val 2) are the scenes of --scenes 2: same detections, byte for byte
    plain = tmp_path / "plain"
    write_world(SynthConfig(scenes=2, seed=4, samples_per_scene=8, detector_presets=("strong",)), plain,
                progress=False)
    a, b = tree_digest(plain), tree_digest(split_world)
    assert a["detections/strong_val.json"] == b["detections/strong_val.json"]
    assert a["v1.0-trainval/sample.json"] != b["v1.0-trainval/sample.json"]  # the train scenes add samples


def test_train_only_world_has_train_submissions(tmp_path: Path) -> None:
    root = tmp_path / "train_only"
    res = CliRunner().invoke(main, ["synth", "--out", str(root), "--train-scenes", "1", "--samples-per-scene", "3",
                                    "--detector", "strong", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "1 scenes (1 train)" in res.output
    assert sorted(p.name for p in (root / "detections").iterdir()) == ["strong_train.json"]
    tables = NuScenesTables(root, "v1.0-trainval")
    assert list(tables.table("scene")["name"]) == [official_splits()["train"][0]]
    # the one log holding the scene, the map of its location
    assert len(tables.table("log")) == 1 and len(tables.table("map")) == 1


@pytest.mark.parametrize("scenes", [["--scenes", "3"], ["--scenes", "20"]])
def test_scenes_and_split_counts_are_a_usage_error(tmp_path: Path, scenes: list[str]) -> None:
    res = CliRunner().invoke(main, ["synth", "--out", str(tmp_path / "w"), *scenes, "--val-scenes", "2"])
    assert res.exit_code == 2
    assert "--scenes cannot be combined with --train-scenes/--val-scenes" in res.output
    assert not (tmp_path / "w").exists()
