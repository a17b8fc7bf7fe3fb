"""Learned joint detection + forecasting models (torch). ``foresight``: the ForeSight model
(docs/foresight.md); ``tf``: the tracking-based baseline TF (docs/forecasters.md)."""
