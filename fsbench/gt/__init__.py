"""Forecasting ground truth from nuScenes track identities (``fsbench build-gt``)."""
