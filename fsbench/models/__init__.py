"""Learned joint detection + forecasting models (torch). ``foresight``: the ForeSight model, in progress
(docs/foresight.md)."""
