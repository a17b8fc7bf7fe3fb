"""Scoring: detection metrics (:mod:`fsbench.eval.detection`) and, built on their matches, the
forecast metrics."""
