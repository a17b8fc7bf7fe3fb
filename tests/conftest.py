"""Shared pytest configuration: the ``oracle`` and ``slow`` markers, the devkit oracle fixtures and
the cached synthetic worlds (:func:`synth_world`)."""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from fsbench.gt.build import build_gt
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world

try:
    from tests.helpers.devkit_oracle import AV2, TRACKING, OracleUnavailable, oracle_python
except ModuleNotFoundError:  # the repository root is not on sys.path; pytest put tests/ there
    from helpers.devkit_oracle import AV2, TRACKING, OracleUnavailable, oracle_python  # type: ignore[no-redef,import-not-found]


def pytest_configure(config: pytest.Config) -> None:
    """Register the markers used by this test suite."""
    config.addinivalue_line(
        "markers",
        "oracle: needs the nuscenes-devkit oracle venv (built on first use; "
        "skipped when the package registry is unreachable or FSBENCH_NO_ORACLE=1)",
    )


@pytest.fixture(scope="session")
def devkit_python() -> Path:
    """Interpreter of the devkit oracle venv; skips the test where it cannot be built."""
    try:
        return oracle_python()
    except OracleUnavailable as exc:
        pytest.skip(f"devkit oracle unavailable: {exc.reason}")


@pytest.fixture(scope="session")
def av2_python() -> Path:
    """Interpreter of the av2 oracle venv (``av2==0.3.6`` without its CUDA torch); skips the
    test where it cannot be built."""
    try:
        return oracle_python(AV2)
    except OracleUnavailable as exc:
        pytest.skip(f"av2 oracle unavailable: {exc.reason}")


@pytest.fixture(scope="session")
def tracking_python() -> Path:
    """Interpreter of the tracking oracle venv (the devkit with motmetrics 1.4.0); skips the test
    where it cannot be built."""
    try:
        return oracle_python(TRACKING)
    except OracleUnavailable as exc:
        pytest.skip(f"tracking oracle unavailable: {exc.reason}")


@dataclasses.dataclass
class World:
    """A synthetic world written once per session: its dataroot and the ground truth of its splits.

    Both are shared by every test that asks for the same configuration, so they are read-only:
    a test that changes files works on a :meth:`copy` or in a WORK of its own (:meth:`work`).
    """

    config: SynthConfig
    data: Path  # the dataroot (``fsbench synth --out``)
    _root: Path
    _gt: dict[str, Path] = dataclasses.field(default_factory=dict)

    def detections(self, preset: str, split: str = "val") -> Path:
        """The simulated detector's submission of ``split`` (``detections/PRESET_SPLIT.json``)."""
        return self.data / "detections" / f"{preset}_{split}.json"

    def gt(self, split: str = "val") -> Path:
        """A WORK holding only the ground truth of ``split`` (``fsbench build-gt``), built on first
        use; read-only."""
        if split not in self._gt:
            work = self._root / f"work-{split}"
            build_gt(self.data, self.config.version, split, work, progress=False)
            self._gt[split] = work
        return self._gt[split]

    def work(self, split: str, dest: Path) -> Path:
        """``dest`` as a WORK of its own holding a copy of the ground truth of ``split``: a test's
        runs, scores and models go there."""
        shutil.copytree(self.gt(split) / "gt", Path(dest) / "gt")
        return Path(dest)

    def copy(self, dest: Path) -> Path:
        """A copy of the dataroot at ``dest``, for a test that changes its files."""
        shutil.copytree(self.data, dest)
        return Path(dest)


@pytest.fixture(scope="session")
def synth_world(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., World]:
    """``synth_world(config, workers=1) -> World``: the world of ``config`` (written by
    ``fsbench.synth.writer.write_world``; the bytes do not depend on ``workers``), once per
    configuration and session."""
    worlds: dict[str, World] = {}

    def make(config: SynthConfig, *, workers: int = 1) -> World:
        key = repr(config)
        if key not in worlds:
            root = tmp_path_factory.mktemp("world")
            write_world(config, root / "data", progress=False, workers=workers)
            worlds[key] = World(config, root / "data", root)
        return worlds[key]

    return make
