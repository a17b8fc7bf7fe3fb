"""The official nuscenes-devkit 1.2.0 loads every synthetic map (``NuScenesMap``), and our
discretised lanes and connectivity equal its ``discretize_lanes`` / ``get_outgoing_lane_ids`` /
``get_incoming_lane_ids`` (runs in the oracle venv, tests/helpers/devkit_oracle.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fsbench.map.arcline import wrap_angle
from fsbench.map.expansion import read_expansion
from fsbench.map.graph import GraphConfig, build_lane_graph
from fsbench.map.query import lane_incoming, lane_outgoing
from fsbench.synth.config import LOCATIONS
from fsbench.synth.writer import map_bytes, map_file
from tests.helpers.devkit_oracle import run_oracle

pytestmark = pytest.mark.slow

pytestmark = pytest.mark.oracle

RESOLUTIONS = ("0.5", "1.0")


@pytest.fixture(scope="module")
def dump(tmp_path_factory: pytest.TempPathFactory, devkit_python: Path) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("devkit-maps")
    for m in range(len(LOCATIONS)):
        (root / map_file(m)).parent.mkdir(parents=True, exist_ok=True)
        (root / map_file(m)).write_bytes(map_bytes(11, m))
    out = root / "dump.json"
    run_oracle("map_lanes.py", root, out, *RESOLUTIONS)
    return root, json.loads(out.read_text())


def test_devkit_loads_every_synthetic_map(dump: tuple[Path, dict]) -> None:
    root, d = dump
    assert sorted(d) == sorted(loc for loc, _ in LOCATIONS)
    for loc, rec in d.items():
        exp = read_expansion(root / "maps" / "expansion" / f"{loc}.json")
        assert rec["version"] == exp.version == "1.3"
        assert rec["lanes"] == exp.lane_tokens
        assert (rec["n_lane"], rec["n_lane_connector"]) == (exp.n_lanes, exp.n_connectors)
        assert rec["layer_counts"]["walkway"] > 0 and rec["layer_counts"]["drivable_area"] == 1


@pytest.mark.parametrize("resolution", RESOLUTIONS)
def test_discretised_lanes_equal_the_devkit(dump: tuple[Path, dict], resolution: str) -> None:
    root, d = dump
    for loc, rec in d.items():
        g = build_lane_graph(read_expansion(root / "maps" / "expansion" / f"{loc}.json"),
                             GraphConfig(resolution_m=float(resolution)))
        for token in rec["lanes"]:
            want = np.array(rec["poses"][resolution][token])
            got = g.lane_poses(token)
            assert got.shape == want.shape, (loc, token)
            np.testing.assert_allclose(got[:, :2], want[:, :2], rtol=0, atol=1e-9)
            assert np.abs(wrap_angle(got[:, 2] - want[:, 2])).max() <= 1e-9, (loc, token)


def test_connectivity_equals_the_devkit(dump: tuple[Path, dict]) -> None:
    root, d = dump
    for loc, rec in d.items():
        g = build_lane_graph(read_expansion(root / "maps" / "expansion" / f"{loc}.json"))
        for token in rec["lanes"]:
            assert lane_outgoing(g, token) == sorted(set(rec["outgoing"][token])), (loc, token)
            assert lane_incoming(g, token) == sorted(set(rec["incoming"][token])), (loc, token)
