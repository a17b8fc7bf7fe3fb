"""nuScenes detection metrics (mAP, TP errors, NDS), identical to nuscenes-devkit 1.2.0.

- :mod:`~fsbench.eval.detection.config`: the evaluation settings (``detection_cvpr_2019``);
- :mod:`~fsbench.eval.detection.algo`: the pure array functions (filters, matching,
  accumulation, AP, TP errors, NDS);
- :mod:`~fsbench.eval.detection.evaluate`: orchestration and output tables.

Predictions are read by :mod:`fsbench.runs`; the PR-curve figures are drawn by :mod:`fsbench.plots`.
"""
