"""Shared pytest configuration: the ``oracle`` marker and the devkit oracle fixture."""

from __future__ import annotations

from pathlib import Path

import pytest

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
