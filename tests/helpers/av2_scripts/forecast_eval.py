"""Oracle script: Argoverse 2's forecasting evaluation (av2 0.3.6) on given labels and forecasts.

Usage: forecast_eval.py IN.json OUT.json

IN.json: {"labels": {seq: [frame, ...]}, "predictions": {seq: {timestamp: [agent, ...]}}} with
lists for the arrays (frames: translation_m, track_id, name, size, yaw, velocity_m_per_s, label,
ego_translation_m, timestamp_ns; agents: current_translation_m, detection_score, prediction_m
(K, 6, 2), score (K,), name). Writes av2's results (mAP_F, ADE, FDE per motion profile and
category) without its 3-decimal rounding, for comparisons to 1e-12.
"""

import json
import sys

import numpy as np
from av2.evaluation.forecasting import eval as forecasting_eval

forecasting_eval.round = lambda value, ndigits=None: float(value)  # keep full precision

data = json.loads(open(sys.argv[1]).read())
labels = {}
for seq, frames in data["labels"].items():
    labels[seq] = []
    for f in frames:
        frame = {k: np.array(v) for k, v in f.items() if k != "timestamp_ns"}
        frame["timestamp_ns"] = int(f["timestamp_ns"])
        labels[seq].append(frame)
predictions = {}
for seq, frames in data["predictions"].items():
    predictions[seq] = {}
    for ts, agents in frames.items():
        predictions[seq][int(ts)] = [{"current_translation_m": np.array(a["current_translation_m"]),
                                      "detection_score": float(a["detection_score"]),
                                      "prediction_m": np.array(a["prediction_m"]), "score": np.array(a["score"]),
                                      "name": a["name"]} for a in agents]
results = forecasting_eval.evaluate(predictions, labels, top_k=5, max_range_m=50, dataset_dir=None)
with open(sys.argv[2], "w") as out:
    json.dump(results, out, default=float)
