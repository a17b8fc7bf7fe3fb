"""The ``mfeval`` profile against valeoai/MFEval's own ``eval.py`` (9c41e1f) on the same result
file (``tests/helpers/devkit_scripts/mfeval_eval.py``, in the devkit oracle venv).

MFEval's source is not part of fsbench: set ``$FSBENCH_MFEVAL_EVAL`` to the path of its
``eval.py`` (e.g. ``git --git-dir=MFEval.git show 9c41e1f:eval.py > eval.py``); the test is
skipped without it. A synthetic world's tables stand in for nuScenes (``NuScenes`` /
``PredictHelper`` of the devkit over them) and the evaluated agents (its cars, trucks and buses
with a full 6 s future) for the prediction challenge's val split.

The result file: detections near most vehicles (cars, trucks, buses, construction vehicles, police
cars: the pre-filter drops those paired with a box that is not evaluated) up to ~2.5 m off, their
12 modes the true future plus an error reaching 0-10 m at the end, the best 0-8 m (the 4 m rule
straddled), scores in 0.2-1 and Dirichlet probabilities; false positives in between scoring
0-0.6 (the best-F1 score cuts some of them). Scored by
``fsbench score --pred FILE --format mfeval --profile mfeval`` (K = 10) and a profile file with
K = 6; every value of MFEval's summary (per class and ``all``) equal to 1e-12.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.eval.profiles import load_profile
from fsbench.gt.build import build_gt
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world
from tests.helpers.devkit_oracle import run_oracle

pytestmark = pytest.mark.oracle
WORLD = SynthConfig(scenes=3, seed=11, samples_per_scene=30)
MFEVAL_ENV = "FSBENCH_MFEVAL_EVAL"
VEHICLES = {"vehicle.car": "car", "vehicle.truck": "truck", "vehicle.bus.rigid": "bus", "vehicle.bus.bendy": "bus",
            "vehicle.construction": "construction_vehicle", "vehicle.emergency.police": "car"}


@pytest.fixture(scope="module")
def mfeval_py() -> Path:
    path = os.environ.get(MFEVAL_ENV)
    if not path or not Path(path).is_file():
        pytest.skip(f"${MFEVAL_ENV} does not name MFEval's eval.py (valeoai/MFEval 9c41e1f)")
    return Path(path)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, devkit_python: Path, mfeval_py: Path) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("mfeval-oracle")
    root, work = base / "world", base / "work"
    write_world(WORLD, root, progress=False, workers=1)
    build_gt(root, WORLD.version, "val", work)
    return root, work


def _inputs(work: Path, seed: int, n_modes: int = 12) -> tuple[dict, list[str]]:
    t = pq.read_table(work / "gt" / "boxes.parquet").to_pandas()
    samples = pq.read_table(work / "gt" / "samples.parquet", columns=["sample_token"]).column(0).to_pylist()
    valid = np.stack(t["future_valid"].to_numpy())[:, :12]
    fut = np.stack(t["future_xy"].to_numpy()).reshape(len(t), -1, 2)[:, :12]
    xy = t[["translation_x", "translation_y"]].to_numpy()
    agents = [f"{i}_{s}" for i, s, c, v in zip(t["instance_token"], t["sample_token"], t["detection_class"],
                                                 valid.all(axis=1)) if c in ("car", "truck", "bus") and v]
    rng = np.random.default_rng(seed)
    results: dict[str, list] = {s: [] for s in samples}
    for r in np.flatnonzero(t["category_name"].isin(list(VEHICLES)).to_numpy()):
        if rng.random() < 0.2:
            continue
        ang, d = rng.uniform(0, 2 * np.pi), rng.uniform(0, 2.5)
        c = xy[r] + d * np.array([np.cos(ang), np.sin(ang)])
        true = fut[r].copy()
        n = int(valid[r].sum())
        true[n:] = true[n - 1] if n else xy[r]
        end = rng.uniform(0, 8) + rng.uniform(0, 2, n_modes)  # the best mode ends 0-8 m off
        drift = rng.normal(0, 1, (n_modes, 2))
        drift *= (end / np.linalg.norm(drift, axis=1))[:, None]
        modes = true[None] + drift[:, None, :] * np.linspace(0.1, 1, 12)[None, :, None]
        results[t["sample_token"].iloc[r]].append({
            "sample_token": t["sample_token"].iloc[r], "class_name": VEHICLES[t["category_name"].iloc[r]],
            "translation": c.tolist(), "detection_score": float(rng.uniform(0.2, 1.0)), "traj": modes.tolist(),
            "traj_prob": rng.dirichlet(np.ones(n_modes)).tolist()})
    for s in samples:  # false positives
        for _ in range(int(rng.integers(0, 3))):
            c = rng.uniform(-60, 60, 2) + xy[rng.integers(len(xy))]
            vel = rng.normal(0, 2, 2)
            modes = c[None, None] + vel * 0.5 * np.arange(1, 13)[None, :, None] * rng.uniform(0.5, 1.5, (n_modes, 1, 1))
            results[s].append({"sample_token": s, "class_name": str(rng.choice(["car", "truck", "bus"])),
                               "translation": c.tolist(), "detection_score": float(rng.uniform(0.0, 0.6)),
                               "traj": modes.tolist(), "traj_prob": rng.dirichlet(np.ones(n_modes)).tolist()})
    return {"results": results}, agents


@pytest.mark.parametrize(("seed", "modes"), [(0, 10), (1, 6)])
def test_mfeval_profile_matches_mfeval(world, mfeval_py, tmp_path: Path, seed: int, modes: int) -> None:
    root, work = world
    data, agents = _inputs(work, seed)
    assert len(agents) > 50
    res_path, agents_path = tmp_path / "res.json", tmp_path / "agents.json"
    res_path.write_text(json.dumps(data))
    agents_path.write_text(json.dumps(agents))
    run_oracle("mfeval_eval.py", mfeval_py, root, WORLD.version, res_path, agents_path, str(modes), tmp_path / "ref.json")
    ref = json.loads((tmp_path / "ref.json").read_text())
    profile = "mfeval"
    if modes != 10:  # MFEval's --modes: a profile file with another K
        p = load_profile("mfeval").to_json()
        p["name"], p["forecast"]["modes"] = f"mfeval-k{modes}", modes
        (tmp_path / "mfeval_k.json").write_text(json.dumps(p))
        profile = str(tmp_path / "mfeval_k.json")
    name = f"mf{seed}"
    out = CliRunner().invoke(main, ["score", "--work", str(work), "--pred", str(res_path), "--format", "mfeval",
                                    "--name", name, "--profile", profile])
    assert out.exit_code == 0, out.output
    folder = next((work / "scores").glob(f"*/{name}"))
    got = pq.read_table(folder / "forecast.parquet").to_pandas().set_index(["class", "metric"])["value"]
    keys = {"mAPf": "map_f", "minADE": "min_ade", "minFDE": "min_fde", "MR_matched": "mr", "best_score": "best_score",
            "Total_GT": "total_gt"}
    for unit in ("car", "bus", "truck", "all"):
        for key, metric in keys.items():
            if unit == "all" and key == "best_score":
                continue
            want = ref[unit][key]
            value = got[(unit, f"mfeval_{metric}")]
            if want is None:
                assert np.isnan(value), (unit, key)
            else:
                assert value == pytest.approx(want, abs=1e-12), (unit, key)
    assert 0 < ref["all"]["mAPf"] < 1 and 0.2 < ref["all"]["MR_matched"] < 0.8
    assert ref["car"]["best_score"] > 0.1  # the best-F1 score cuts the low-score pairs
