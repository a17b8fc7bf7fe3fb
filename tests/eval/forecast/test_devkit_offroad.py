"""OffRoadRate of the ``nuscenes-prediction`` profile against nuscenes-devkit 1.2.0 on a synthetic
world: the devkit's drivable-area masks (``get_map_mask(None, 0, ['drivable_area'], None)``)
pixel for pixel against fsbench's windowed raster, its ``OffRoadRate`` per prediction
(``tests/helpers/devkit_scripts/prediction_offroad.py``) and its ``compute_metrics`` with the
full challenge config (``prediction_challenge.py --off-road``) against ``fsbench score``; every
value equal (1e-12; it is a mean of fractions).

The devkit's OffRoadRate loads the map of all four nuScenes locations (``load_all_maps``); a
synthetic world writes those of its scenes' locations only, so the test writes the other three
(``fsbench.synth.writer.map_bytes``, the maps the world would have there). The forecasts
straddle the drivable-area edge: random walks of growing scale from the ground-truth future
(some modes stay on the road, some leave it), stationary modes (one unique point), modes of
three unique points, and modes thrown off the canvas (negative coordinates and beyond its
far edge).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.gt.build import build_gt
from fsbench.map.drivable import DrivableMask, read_drivable_area
from fsbench.runs.workspace import Workspace
from fsbench.synth.config import LOCATIONS, SynthConfig
from fsbench.synth.writer import map_bytes, map_file
from tests.helpers.devkit_oracle import run_oracle

pytestmark = pytest.mark.slow

pytestmark = pytest.mark.oracle

WORLD = SynthConfig(scenes=3, seed=7, samples_per_scene=30)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, devkit_python: Path, synth_world) -> tuple[Path, Path]:
    pytest.importorskip("cv2")
    base = tmp_path_factory.mktemp("offroad-oracle")
    root, work = synth_world(WORLD).copy(base / "world"), base / "work"
    for i in range(len(LOCATIONS)):  # load_all_maps needs every location
        if not (root / map_file(i)).exists():
            (root / map_file(i)).write_bytes(map_bytes(WORLD.seed, i))
    build_gt(root, WORLD.version, "val", work)
    return root, work


def _submission(work: Path, seed: int) -> list[dict]:
    t = pq.read_table(work / "gt" / "boxes.parquet").to_pandas()
    valid = np.stack(t["future_valid"].to_numpy())[:, :12]
    t = t[t["detection_class"].notna() & valid.all(axis=1)]
    rng = np.random.default_rng(seed)
    t = t.iloc[np.sort(rng.permutation(len(t))[:300])]
    future = np.stack(t["future_xy"].to_numpy()).reshape(len(t), -1, 2)[:, :12]
    modes = 8
    walk = rng.normal(0, 1.0, (len(t), modes, 12, 2)).cumsum(axis=2) * rng.uniform(0.02, 2.5, (len(t), modes, 1, 1))
    pred = future[:, None] + walk
    pred[:, 0] = future[:, :1]  # stationary: one unique point
    pred[:, 1] = future[:, [0, 0, 0, 0, 5, 5, 5, 5, 11, 11, 11, 11]]  # three unique points
    pred[:10, 2] -= future[:10, :1] + 0.5  # towards and below the canvas origin
    pred[10:20, 2] += 2000.0  # beyond the canvas
    prob = rng.dirichlet(np.ones(modes), len(t))
    return [{"instance": i, "sample": s, "prediction": p.tolist(), "probabilities": q.tolist()}
            for i, s, p, q in zip(t["instance_token"], t["sample_token"], pred, prob)]


def test_off_road_rate_equals_the_devkit(world, tmp_path: Path) -> None:
    root, work = world
    recs = _submission(work, seed=11)
    sub = tmp_path / "sub.json"
    sub.write_text(json.dumps(recs))
    run_oracle("prediction_offroad.py", root, WORLD.version, sub, tmp_path / "offroad.json", tmp_path / "masks.npz")
    ref = json.loads((tmp_path / "offroad.json").read_text())
    crops = np.load(tmp_path / "masks.npz")

    # the masks, pixel for pixel, where the world has a map
    ws = Workspace(work)
    locations = sorted(p.name for p in ws.gt_maps.iterdir())
    assert locations
    for loc in locations:
        m = DrivableMask.of(read_drivable_area(ws.gt_drivable_area(loc), loc), loc)
        assert list(m.canvas) == ref["mask_shapes"][loc]
        win, raster = m.raster(np.r_[m.boxes[:, :2].min(axis=0), m.boxes[:, 2:].max(axis=0)])  # every polygon
        r0, c0 = (int(v) for v in crops[f"{loc}_origin"])
        dev = crops[loc]
        assert r0 >= win[0] and c0 >= win[1]
        mine = raster[r0 - win[0]:r0 - win[0] + dev.shape[0], c0 - win[1]:c0 - win[1] + dev.shape[1]]
        assert mine.sum() == raster.sum() == dev.sum() > 0
        assert np.array_equal(mine, dev), loc

    # per prediction and the compute_metrics JSON
    run_oracle("prediction_challenge.py", root, WORLD.version, sub, tmp_path / "devkit.json", "--off-road")
    metrics = json.loads((tmp_path / "devkit.json").read_text())
    res = CliRunner().invoke(main, ["score", "--work", str(work), "--pred", str(sub), "--format", "nuscenes-prediction",
                                    "--name", "offroad", "--profile", "nuscenes-prediction"])
    assert res.exit_code == 0, res.output
    assert "OffRoadRate: " in res.output
    folder = work / "scores" / "nuscenes-prediction" / "offroad"
    pairs = pq.read_table(folder / "forecast_pairs.parquet").to_pandas()
    values = np.array(ref["values"])
    assert 0.05 < values.mean() < 0.95 and (values == 0).any() and (values == 1).any()
    assert ((values > 0) & (values < 1)).mean() > 0.3  # agents with modes on and off the road
    np.testing.assert_array_equal(pairs["off_road_rate"].to_numpy(), values)
    got = json.loads((folder / "prediction_metrics.json").read_text())
    assert list(got) == list(metrics) == ["MinFDEK", "MinADEK", "MissRateTopK_2", "OffRoadRate"]
    for metric, agg in metrics.items():
        np.testing.assert_allclose(got[metric]["RowMean"], agg["RowMean"], rtol=1e-12, atol=1e-12, err_msg=metric)
    assert got["OffRoadRate"]["RowMean"] == [pytest.approx(values.mean(), abs=1e-15)]
    rows = pq.read_table(folder / "forecast.parquet").to_pandas()
    row = rows[(rows.metric == "off_road_rate") & (rows["class"] == "all")]
    assert row.value.item() == pytest.approx(metrics["OffRoadRate"]["RowMean"][0], abs=1e-12)
    assert row["count"].item() == len(recs)
