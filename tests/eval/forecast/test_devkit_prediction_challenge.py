"""The ``nuscenes-prediction`` profile against nuscenes-devkit 1.2.0's ``compute_metrics`` on the
same prediction challenge submission (``tests/helpers/devkit_scripts/prediction_challenge.py``):
a synthetic world's tables loaded by the devkit's NuScenes / PredictHelper, the challenge config
``predict_2020_icra.json`` (MinFDEK, MinADEK, MissRateTopK_2 at k 1, 5, 10) without OffRoadRate,
and ``fsbench score --pred SUB --format nuscenes-prediction --profile nuscenes-prediction``; every
value equal to 1e-12.

The submission's agents have full 6 s futures (the devkit fails on shorter ones) and distinct
mode probabilities (its order of equal probabilities is not defined). OffRoadRate is left out of
the devkit's config here: its constructor loads the map of every nuScenes location
(``load_all_maps``), and a synthetic world writes the maps of its scenes' locations only; fsbench
reports it all the same (the world has its agents' maps), and ``test_devkit_offroad.py`` checks it
against the devkit on a world given the other maps.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.synth.config import SynthConfig
from tests.helpers.devkit_oracle import run_oracle

pytestmark = pytest.mark.oracle

WORLD = SynthConfig(scenes=3, seed=7, samples_per_scene=30)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, devkit_python: Path, synth_world) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("prediction-oracle")
    w = synth_world(WORLD)
    return w.data, w.work("val", base / "work")


def _submission(work: Path, modes: int, seed: int) -> list[dict]:
    """Forecasts of every ground-truth agent with a full 6 s future (at most 400, one repeated):
    the future plus a random walk scaled per mode, Dirichlet probabilities."""
    t = pq.read_table(work / "gt" / "boxes.parquet").to_pandas()
    valid = np.stack(t["future_valid"].to_numpy())[:, :12]
    t = t[t["detection_class"].notna() & valid.all(axis=1)]
    rng = np.random.default_rng(seed)
    t = t.iloc[np.sort(rng.permutation(len(t))[:400])]
    future = np.stack(t["future_xy"].to_numpy()).reshape(len(t), -1, 2)[:, :12]
    walk = rng.normal(0, 1.0, (len(t), modes, 12, 2)).cumsum(axis=2) * rng.uniform(0.05, 1.5, (len(t), modes, 1, 1))
    pred = future[:, None] + walk
    prob = rng.dirichlet(np.ones(modes), len(t))
    recs = [{"instance": i, "sample": s, "prediction": p.tolist(), "probabilities": q.tolist()}
            for i, s, p, q in zip(t["instance_token"], t["sample_token"], pred, prob)]
    return recs + recs[:1]


@pytest.mark.parametrize("modes", [12, 3])  # 3: k 5 and 10 take every mode (desired_number_of_modes)
def test_compute_metrics_equals_the_devkit(world, tmp_path: Path, modes: int) -> None:
    root, work = world
    recs = _submission(work, modes, seed=modes)
    assert len(recs) > 100 and len({len(r["prediction"]) for r in recs}) == 1
    classes = pq.read_table(work / "gt" / "boxes.parquet", columns=["instance_token", "detection_class"]).to_pandas()
    assert classes.set_index("instance_token").loc[[r["instance"] for r in recs], "detection_class"].nunique() > 1
    sub = tmp_path / "sub.json"
    sub.write_text(json.dumps(recs))
    run_oracle("prediction_challenge.py", root, WORLD.version, sub, tmp_path / "devkit.json")
    ref = json.loads((tmp_path / "devkit.json").read_text())

    name = f"challenge{modes}"
    res = CliRunner().invoke(main, ["score", "--work", str(work), "--pred", str(sub), "--format", "nuscenes-prediction",
                                    "--name", name, "--profile", "nuscenes-prediction"])
    assert res.exit_code == 0, res.output
    assert "detection not scored" in res.output
    got = json.loads((work / "scores" / "nuscenes-prediction" / name / "prediction_metrics.json").read_text())
    assert list(ref) == ["MinFDEK", "MinADEK", "MissRateTopK_2"]
    assert list(got) == [*ref, "OffRoadRate"]
    for metric, agg in ref.items():
        assert list(got[metric]) == ["RowMean"]
        np.testing.assert_allclose(got[metric]["RowMean"], agg["RowMean"], rtol=1e-12, atol=1e-12, err_msg=metric)
    assert 0 < ref["MissRateTopK_2"]["RowMean"][2] < ref["MissRateTopK_2"]["RowMean"][0] < 1  # k matters
