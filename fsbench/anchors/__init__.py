"""Forecast anchors: seeded k-means over agent-centric ground-truth futures (``fsbench anchors``)."""
