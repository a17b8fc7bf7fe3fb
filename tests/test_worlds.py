"""The cached synthetic worlds of tests/conftest.py: one per configuration and session, read-only,
with copies for the tests that change files."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from fsbench.synth.config import SynthConfig

TINY = SynthConfig(scenes=1, seed=21, samples_per_scene=4)


def test_one_world_per_configuration(synth_world, tmp_path: Path) -> None:
    world = synth_world(TINY)
    assert synth_world(TINY) is world
    assert (world.data / TINY.version / "sample.json").is_file()
    assert world.detections("weak").is_file()
    other = synth_world(dataclasses.replace(TINY, seed=22))
    assert other is not world and other.data != world.data
    sample = Path(TINY.version) / "sample.json"
    assert (other.data / sample).read_bytes() != (world.data / sample).read_bytes()


def test_ground_truth_built_once_and_copied(synth_world, tmp_path: Path) -> None:
    world = synth_world(TINY)
    gt = world.gt("val")
    assert world.gt("val") == gt and (gt / "gt" / "boxes.parquet").is_file()
    work = world.work("val", tmp_path / "work")
    assert work == tmp_path / "work"
    assert (work / "gt" / "boxes.parquet").read_bytes() == (gt / "gt" / "boxes.parquet").read_bytes()
    copy = world.copy(tmp_path / "data")
    sample = Path(TINY.version) / "sample.json"
    assert (copy / sample).read_bytes() == (world.data / sample).read_bytes()
