"""Runs and their formats: the one home of predictions inputs, run tables and WORK paths.

- :mod:`fsbench.runs.predictions`: :class:`Predictions` (boxes as columns) and the value checks
  every input shares;
- :mod:`fsbench.runs.submission`: the nuScenes submission JSON reader;
- :mod:`fsbench.runs.tables`: the run table (Parquet) and Parquet predictions inputs;
- :mod:`fsbench.runs.store`: reading inputs, staging and reading runs;
- :mod:`fsbench.runs.publish`: :class:`Publication`, runs, scores and comparisons published in
  one rename; :func:`current_scores`, the scores of a run checked against the run and WORK/gt;
- :mod:`fsbench.runs.workspace`: :class:`Workspace`, every path of WORK, its lock, run names.

predict, eval, compare and demo import these; none of them spells a WORK path.
"""

from fsbench.runs.predictions import NO_ATTRIBUTE, Predictions
from fsbench.runs.publish import Publication, current_scores, publication
from fsbench.runs.store import (
           StagedRun,
           import_run,
           imported_meta,
           read_predictions,
           read_run,
)
from fsbench.runs.workspace import Workspace, check_name

__all__ = ["NO_ATTRIBUTE", "Predictions", "Publication", "StagedRun", "Workspace", "check_name", "current_scores",
           "import_run", "imported_meta", "publication", "read_predictions", "read_run"]
