"""fsbench: dataset and benchmark toolkit for joint 3-D detection and trajectory forecasting."""

from __future__ import annotations

__version__: str = "0.1.0"
"""The package version (pyproject.toml reads it from here; a constant, so that no command pays for
an ``importlib.metadata`` lookup at start-up)."""

__all__ = ["__version__"]
