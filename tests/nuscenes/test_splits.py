"""Official and custom splits."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.errors import DataError
from fsbench.nuscenes.splits import (
    known_splits,
    official_splits,
    select_split,
    split_scene_names,
)
from fsbench.nuscenes.tables import NuScenesTables
from tests.helpers.tiny_world import write_tiny_dataroot


def test_official_lists_have_the_public_sizes() -> None:
    splits = official_splits()
    sizes = {name: len(scenes) for name, scenes in splits.items()}
    assert sizes == {"train": 700, "val": 150, "test": 150, "mini_train": 8, "mini_val": 2,
                     "train_detect": 350, "train_track": 350}
    assert not set(splits["train"]) & set(splits["val"])
    assert splits["mini_val"] == ("scene-0103", "scene-0916")
    assert splits["val"][0] == "scene-0003"


def test_version_restricts_official_splits(tmp_path: Path) -> None:
    assert list(known_splits("v1.0-mini", tmp_path)) == ["mini_train", "mini_val"]
    with pytest.raises(DataError, match=r"split 'val' is not available for v1.0-mini \(it belongs to v1.0-trainval\); known splits: mini_train, mini_val"):
        split_scene_names("v1.0-mini", tmp_path, "val")


def test_custom_split_file(tmp_path: Path) -> None:
    root = write_tiny_dataroot(tmp_path / "data")
    (root / "v1.0-mini" / "splits.json").write_text(json.dumps({"my_val": ["scene-0103"]}))
    tables = NuScenesTables(root, "v1.0-mini")
    chosen = select_split(tables.scenes(), "v1.0-mini", tables.table_root, "my_val")
    assert list(chosen["name"]) == ["scene-0103"]
    assert "my_val" in known_splits("v1.0-mini", tables.table_root)


def test_custom_split_may_not_shadow_an_official_one(tmp_path: Path) -> None:
    (tmp_path / "splits.json").write_text(json.dumps({"val": ["scene-0001"]}))
    with pytest.raises(DataError, match="custom split 'val' has the name of an official split"):
        known_splits("v1.0-trainval", tmp_path)


def test_custom_split_must_list_names(tmp_path: Path) -> None:
    (tmp_path / "splits.json").write_text(json.dumps({"mine": "scene-0001"}))
    with pytest.raises(DataError, match="split 'mine' must be a list of scene names"):
        known_splits("v1.0-trainval", tmp_path)


def test_split_that_selects_no_scene(tmp_path: Path) -> None:
    root = write_tiny_dataroot(tmp_path / "data")
    tables = NuScenesTables(root, "v1.0-mini")
    with pytest.raises(DataError, match=r"split 'mini_train' selects none of the 1 scenes .* \(they are named scene-0103"):
        select_split(tables.scenes(), "v1.0-mini", tables.table_root, "mini_train")
    result = CliRunner().invoke(main, ["check", "--dataroot", str(root), "--version", "v1.0-mini",
                                       "--split", "mini_train"])
    assert result.exit_code == 1 and "selects none of the 1 scenes" in result.output
