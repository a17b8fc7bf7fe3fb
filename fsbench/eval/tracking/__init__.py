"""nuScenes tracking metrics (AMOTA, AMOTP, MOTA, ... of ``TrackingEval``), identical to
nuscenes-devkit 1.2.0 with motmetrics 1.4.0.

- :mod:`~fsbench.eval.tracking.config`: the evaluation settings (``tracking_nips_2019``);
- :mod:`~fsbench.eval.tracking.algo`: the pure array functions (track scores, interpolation,
  recall thresholds, the metric formulas, the averages);
- :mod:`~fsbench.eval.tracking.mot`: the CLEAR-MOT events of many (class, threshold) lanes at once;
- :mod:`~fsbench.eval.tracking.evaluate`: filters, tracks, the threshold sweep, output tables.
"""
