"""A small synthetic world shared by the synth tests (generated once per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from fsbench.synth.config import SynthConfig

SMALL = SynthConfig(scenes=3, seed=7, samples_per_scene=20)


@pytest.fixture(scope="session")
def small_world(synth_world) -> Path:
    return synth_world(SMALL).data
