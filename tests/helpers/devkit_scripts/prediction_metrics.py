"""Oracle script: the nuScenes devkit's prediction metrics on given forecasts.

Usage: prediction_metrics.py IN.npz OUT.json

IN.npz holds ``pred`` (N, M, T, 2), ``prob`` (N, M) and ``gt`` (N, T, 2). Writes, for MinADEK,
MinFDEK and MissRateTopK(tolerance=2) with k_to_report [1, 5, 10], the per-agent values and the
devkit's RowMean aggregate.
"""

import json
import sys

import numpy as np
from nuscenes.eval.prediction.data_classes import Prediction
from nuscenes.eval.prediction.metrics import MinADEK, MinFDEK, MissRateTopK, RowMean

data = np.load(sys.argv[1])
ks = [1, 5, 10]
metrics = {"min_ade": MinADEK(ks, [RowMean()]), "min_fde": MinFDEK(ks, [RowMean()]),
           "miss_rate": MissRateTopK(ks, [RowMean()], tolerance=2.0)}
out = {}
for name, metric in metrics.items():
    rows = []
    for i in range(len(data["gt"])):
        p = Prediction(f"i{i}", f"s{i}", data["pred"][i], data["prob"][i])
        rows.append(np.asarray(metric(data["gt"][i], p)).reshape(-1).tolist())
    out[name] = {"per_agent": rows, "row_mean": [float(v) for v in metric.aggregators[0](np.array(rows))]}
with open(sys.argv[2], "w") as f:
    json.dump(out, f)
