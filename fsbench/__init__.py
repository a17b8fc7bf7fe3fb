"""fsbench: dataset and benchmark toolkit for joint 3-D detection and trajectory forecasting.

The public Python API (:mod:`fsbench.api`, documented with examples in docs/api.md): build the
ground truth, read and write runs, score them as ``fsbench score`` does, or in memory. Importing
the package loads none of the heavy modules (torch, the scorers): each function imports what it
uses when called.
"""

from __future__ import annotations

from fsbench.api import Run, Scores, build_gt, evaluate, read_run, score, write_run
from fsbench.version import __version__

__all__ = ["Run", "Scores", "__version__", "build_gt", "evaluate", "read_run", "score", "write_run"]
