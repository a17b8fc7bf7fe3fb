"""build-gt against the official devkit: PredictHelper futures and pasts and box_velocity of
every annotation of a synth world (global frame)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fsbench.gt.build import build_gt
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world
from tests.helpers.devkit_oracle import run_oracle

pytestmark = pytest.mark.slow

pytestmark = pytest.mark.oracle

WORLD = SynthConfig(scenes=4, seed=5, samples_per_scene=40)


@pytest.fixture(scope="module")
def world_and_dump(tmp_path_factory: pytest.TempPathFactory, devkit_python: Path) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("gt-oracle") / "world"
    write_world(WORLD, root, progress=False, workers=2)
    out = root.parent / "devkit.json"
    run_oracle("load_tables.py", root, WORLD.version, out)
    return root, json.loads(out.read_text())


def test_futures_pasts_and_velocities_equal_the_devkit(world_and_dump, tmp_path: Path) -> None:
    root, dump = world_and_dump
    gt = build_gt(root, WORLD.version, "val", tmp_path / "work")
    boxes = gt.boxes.to_pandas()
    devkit = dump["sample_annotation"]
    assert set(boxes["annotation_token"]) == set(devkit)
    fut = np.stack(boxes["future_xy"].to_numpy()).reshape(len(boxes), 12, 2)
    fut_valid = np.stack(boxes["future_valid"].to_numpy())
    past = np.stack(boxes["past_xy"].to_numpy()).reshape(len(boxes), 4, 2)
    past_valid = np.stack(boxes["past_valid"].to_numpy())
    n_checked_future = 0
    for i, token in enumerate(boxes["annotation_token"]):
        ref = devkit[token]
        ref_future = np.array(ref["future_6s"], dtype=float).reshape(-1, 2)
        assert fut_valid[i].sum() == len(ref_future), token
        assert not fut_valid[i, len(ref_future):].any()
        np.testing.assert_allclose(fut[i, : len(ref_future)], ref_future, rtol=0, atol=1e-9)
        ref_past = np.array(ref["past_2s"], dtype=float).reshape(-1, 2)
        assert past_valid[i].sum() == len(ref_past), token
        np.testing.assert_allclose(past[i, : len(ref_past)], ref_past, rtol=0, atol=1e-9)
        v = [np.nan if x is None else x for x in ref["box_velocity"][:2]]
        np.testing.assert_array_equal([boxes.at[i, "velocity_x"], boxes.at[i, "velocity_y"]], v)
        n_checked_future += len(ref_future)
    assert n_checked_future > 10_000
    # the world exercises the rules: short futures, gaps that make the velocity NaN
    assert (fut_valid.sum(axis=1) < 12).mean() > 0.2
    assert boxes["velocity_x"].isna().any()
