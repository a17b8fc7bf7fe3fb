"""Workspace: every WORK path in one place, run names without leftovers, the lock."""

from __future__ import annotations

from pathlib import Path

import pytest

from fsbench.errors import ConfigError, DataError
from fsbench.runs import Workspace


def test_paths(tmp_path: Path) -> None:
    ws = Workspace(tmp_path)
    assert ws.gt_samples == tmp_path / "gt" / "samples.parquet" and ws.gt_boxes == tmp_path / "gt" / "boxes.parquet"
    assert ws.anchors_file == tmp_path / "anchors" / "anchors.parquet"
    assert ws.run("a") == tmp_path / "runs" / "a"
    assert ws.score("a", "uniad") == tmp_path / "scores" / "uniad" / "a"
    assert ws.model("m") == tmp_path / "models" / "m"
    with pytest.raises(ConfigError, match="run name '../x'"):
        ws.run("../x")
    with pytest.raises(ConfigError, match="profile name"):
        ws.scores("a/b")


def test_run_names_skip_leftovers_and_incomplete(tmp_path: Path) -> None:
    ws = Workspace(tmp_path)
    assert ws.run_names() == []
    for name in ("b", "a", ".a.v" + "0" * 32, "half"):
        (ws.runs / name).mkdir(parents=True)
        if name != "half":
            (ws.runs / name / "meta.json").write_text("{}")
    assert ws.run_names() == ["a", "b"]


def test_gt_meta_is_read_once_and_checked(tmp_path: Path) -> None:
    ws = Workspace(tmp_path)
    with pytest.raises(DataError, match="run `fsbench build-gt"):
        ws.require_gt()
    ws.gt.mkdir()
    (ws.gt / "meta.json").write_text('{"split": "val"}')
    ws.gt_samples.write_bytes(b"")
    ws.require_gt()
    (ws.gt / "meta.json").write_text("not json")
    assert ws.gt_meta == {"split": "val"}  # read once
    with pytest.raises(DataError, match="not readable as JSON"):
        _ = Workspace(tmp_path).gt_meta


def test_lock_is_exclusive_and_freed(tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "w")
    with pytest.raises(DataError, match="does not exist"):
        with ws.lock("x"):
            pass
    with ws.lock("first", create=True):
        with pytest.raises(DataError, match=r"is in use by pid \d+ \(first, since"):
            with Workspace(tmp_path / "w").lock("second"):
                pass
    with ws.lock("again"):
        pass
