"""fsbench anchors end to end: agent-centric k-means per class group, fallback, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.anchors.build import FewTrajectoriesWarning, agent_centric, run_anchors
from fsbench.anchors.config import AnchorConfig
from fsbench.errors import ConfigError, DataError
from fsbench.gt.build import build_gt
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world
from tests.helpers.tiny_world import write_tiny_dataroot


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("anchors")
    write_world(SynthConfig(scenes=3, seed=2, samples_per_scene=40), base / "world", progress=False)
    build_gt(base / "world", "v1.0-trainval", "val", base / "work")
    return base / "work"


def test_agent_centric_frame() -> None:
    # an agent at (10, 5) heading +y that moves 3 m forward and 1 m to its left
    fut = np.array([[[10.0 - 1.0, 5.0 + 3.0]]])
    local = agent_centric(fut, np.array([[10.0, 5.0]]), np.array([np.pi / 2]))
    np.testing.assert_allclose(local[0, 0], [3.0, 1.0], atol=1e-12)


def test_anchors_per_group_in_config_order(work: Path) -> None:
    result = run_anchors(work, AnchorConfig())
    table = pq.read_table(work / "anchors" / "anchors.parquet").to_pandas()
    assert list(dict.fromkeys(table["group"])) == ["vehicle", "cyclist", "pedestrian"]
    assert table.groupby("group").size().tolist() == [6, 6, 6]
    vehicle = table[table["group"] == "vehicle"]
    assert vehicle["count"].is_monotonic_decreasing
    assert vehicle["count"].sum() == result.meta["groups"]["vehicle"]["trajectories"]
    assert vehicle["frequency"].sum() == pytest.approx(1.0)
    traj = np.stack(vehicle["trajectory"].to_numpy()).reshape(6, 12, 2)
    # vehicles move forward along their heading; one anchor is a turn, one goes straight on
    assert (traj[:, -1, 0] > -1.0).all()
    assert np.abs(traj[:, -1, 1]).max() > 5.0
    assert ((np.abs(traj[:, -1, 1]) < 1.0) & (traj[:, -1, 0] > 10.0)).any()
    meta = json.loads((work / "anchors" / "meta.json").read_text())
    assert meta["config"]["seed"] == 0 and len(meta["gt"]["sha256"]) == 64
    assert meta["groups"]["vehicle"]["inertia"] > 0
    assert (work / "anchors" / "anchors.png").read_bytes()[:4] == b"\x89PNG"


def test_same_seed_same_bytes(work: Path) -> None:
    run_anchors(work, AnchorConfig(seed=4))
    first = [(work / "anchors" / n).read_bytes() for n in ("anchors.parquet", "meta.json", "anchors.png")]
    run_anchors(work, AnchorConfig(seed=4))
    assert [(work / "anchors" / n).read_bytes() for n in ("anchors.parquet", "meta.json", "anchors.png")] == first


def test_small_group_falls_back_without_shifting_later_groups(tmp_path: Path) -> None:
    root = write_tiny_dataroot(tmp_path / "data")  # a car with 2 futures, no bicycle at all
    build_gt(root, "v1.0-mini", "mini_val", tmp_path / "work")
    groups = {"cyclist": ("bicycle",), "vehicle": ("car",)}
    with pytest.warns(FewTrajectoriesWarning, match="group 'cyclist' has 0 trajectories for 1 modes"):
        result = run_anchors(tmp_path / "work", AnchorConfig(modes=1, groups=groups, full_future_only=False))
    table = pq.read_table(tmp_path / "work" / "anchors" / "anchors.parquet").to_pandas()
    assert table["group"].tolist() == ["cyclist", "vehicle"]
    assert table["fallback"].tolist() == [True, False]
    assert table["count"].tolist() == [0, 2]
    assert (np.asarray(table["trajectory"].iloc[0]) == 0).all()
    # the car's two short futures, padded with their last positions, averaged: it moves along +x
    vehicle = np.asarray(table["trajectory"].iloc[1]).reshape(12, 2)
    assert vehicle[-1, 0] > 0 and result.meta["groups"]["vehicle"]["trajectories"] == 2


def test_bad_config() -> None:
    with pytest.raises(ConfigError, match="unknown classes \\['van'\\]"):
        AnchorConfig(groups={"x": ("van",)})
    with pytest.raises(ConfigError, match="modes must be in \\[1, 64\\]"):
        AnchorConfig(modes=0)


def test_work_without_gt(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="gt does not exist or is incomplete: run `fsbench build-gt"):
        run_anchors(tmp_path, AnchorConfig())
    result = CliRunner().invoke(main, ["anchors", "--work", str(tmp_path)])
    assert result.exit_code == 1 and "run `fsbench build-gt" in result.output
    assert not (tmp_path / "anchors").exists()


def test_corrupt_gt_parquet(tmp_path: Path) -> None:
    root = write_tiny_dataroot(tmp_path / "data")
    build_gt(root, "v1.0-mini", "mini_val", tmp_path / "work")
    path = tmp_path / "work" / "gt" / "boxes.parquet"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DataError, match="boxes.parquet is not a readable Parquet file"):
        run_anchors(tmp_path / "work", AnchorConfig())
    assert not (tmp_path / "work" / "anchors").exists()


def test_cli_anchors(work: Path) -> None:
    result = CliRunner().invoke(main, ["anchors", "--work", str(work), "--modes", "6", "--seed", "1"])
    assert result.exit_code == 0, result.output
    assert "vehicle:" in result.output and "wrote" in result.output
    assert "Example:" in CliRunner().invoke(main, ["anchors", "--help"]).output
