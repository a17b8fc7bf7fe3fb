"""nuScenes detection metrics (mAP, TP errors, NDS), identical to nuscenes-devkit 1.2.0.

- :mod:`~fsbench.eval.detection.config`: the evaluation settings (``detection_cvpr_2019``);
- :mod:`~fsbench.eval.detection.submission`: reading and validating predictions;
- :mod:`~fsbench.eval.detection.algo`: the pure array functions (filters, matching,
  accumulation, AP, TP errors, NDS);
- :mod:`~fsbench.eval.detection.evaluate`: orchestration and output tables;
- :mod:`~fsbench.eval.detection.render`: PR-curve pictures.
"""
