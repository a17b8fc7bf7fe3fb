"""The package version, in a module of its own: every module that records it imports this, not the
``fsbench`` package, whose ``__init__`` is the public API over all of them."""

from __future__ import annotations

__version__: str = "0.1.0"
"""The package version (pyproject.toml reads it from here; a constant, so that no command pays for
an ``importlib.metadata`` lookup at start-up)."""
