"""A small synthetic world shared by the synth tests (generated once per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world

SMALL = SynthConfig(scenes=3, seed=7, samples_per_scene=20)


@pytest.fixture(scope="session")
def small_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth") / "world"
    write_world(SMALL, root, progress=False, workers=1)
    return root
