"""TF, the tracking-based forecasting baseline of the ForeSight paper's Table 3 (docs/foresight.md G):
a greedy centre-distance tracker (``fsbench.tracking``) gives T_h-step track histories, a GRU history
encoder (:mod:`fsbench.models.tf.model`) encodes them, and ForeSight's forecast decoder without temporal
cross-attention or temporal anchor forecasts. Trained on ground-truth histories
(:mod:`fsbench.models.tf.train`), run on the tracker's tracks (:mod:`fsbench.models.tf.forecaster`,
``fsbench predict --model tf``). See docs/forecasters.md."""
