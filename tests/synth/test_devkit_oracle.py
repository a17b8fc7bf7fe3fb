"""The official nuscenes-devkit 1.2.0 loads a synth world and evaluates its detector presets.

Runs the devkit in its own virtual environment (tests/helpers/devkit_oracle.py); skipped only
where that environment cannot be built because the package registry is out of reach.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from fsbench.nuscenes.tables import NuScenesTables
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world
from tests.helpers.devkit_oracle import run_oracle

pytestmark = pytest.mark.slow

pytestmark = pytest.mark.oracle

WORLD = SynthConfig(scenes=6, seed=3, samples_per_scene=40)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, devkit_python: Path) -> Path:
    root = tmp_path_factory.mktemp("oracle") / "world"
    write_world(WORLD, root, progress=False, workers=2)
    return root


def test_devkit_loads_the_world_and_agrees_on_every_record(world: Path, tmp_path: Path) -> None:
    out = tmp_path / "devkit.json"
    run_oracle("load_tables.py", world, WORLD.version, out)
    dump = json.loads(out.read_text())
    tables = NuScenesTables(world, WORLD.version)
    for name, count in dump["table_counts"].items():
        assert count == len(tables.table(name)), name
    ann = tables.annotations().set_index("token")
    devkit_ann = dump["sample_annotation"]
    assert set(devkit_ann) == set(ann.index)
    assert all(devkit_ann[t]["category_name"] == ann.at[t, "category_name"] for t in ann.index)
    # velocity is NaN exactly where the chain has no neighbour or too long a gap (rule 2)
    ts = ann["timestamp"]
    has_prev, has_next = ann["prev"] != "", ann["next"] != ""
    t_first = np.where(has_prev, ts.reindex(ann["prev"]).to_numpy(), ts.to_numpy())
    t_last = np.where(has_next, ts.reindex(ann["next"]).to_numpy(), ts.to_numpy())
    limit = np.where(has_prev & has_next, 3.0, 1.5)
    expect_nan = (~has_prev & ~has_next) | ((t_last - t_first) * 1e-6 > limit)
    nan_velocity = {t for t, rec in devkit_ann.items() if rec["box_velocity"][0] is None}
    assert nan_velocity == set(ann.index[expect_nan])
    assert 0 < len(nan_velocity) < 0.2 * len(ann)
    for rec in dump["sample"].values():
        assert "LIDAR_TOP" in rec["channels"]


def devkit_metrics(world: Path, preset: str, out: Path) -> dict:
    run_oracle("detection_eval.py", world, WORLD.version, "val",
               world / "detections" / f"{preset}_val.json", out)
    return json.loads((out / "metrics_summary.json").read_text())


def test_devkit_detection_eval_orders_the_presets(world: Path, tmp_path: Path) -> None:
    weak = devkit_metrics(world, "weak", tmp_path / "weak")
    strong = devkit_metrics(world, "strong", tmp_path / "strong")
    for m in (weak, strong):
        assert 0.0 < m["mean_ap"] < 1.0 and 0.0 < m["nd_score"] < 1.0
        assert all(not math.isnan(v) for v in m["mean_dist_aps"].values())
    assert strong["mean_ap"] > weak["mean_ap"] + 0.15
    assert strong["nd_score"] > weak["nd_score"] + 0.1
    assert strong["tp_errors"]["trans_err"] < weak["tp_errors"]["trans_err"]
    assert strong["tp_errors"]["vel_err"] < weak["tp_errors"]["vel_err"]
    # most classes are ordered the same way too
    better = sum(strong["mean_dist_aps"][c] > weak["mean_dist_aps"][c] for c in weak["mean_dist_aps"])
    assert better >= 8
