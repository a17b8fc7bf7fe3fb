"""Oracle script: the nuScenes devkit's ``compute_metrics`` on a prediction challenge submission.

Usage: prediction_challenge.py DATAROOT VERSION SUBMISSION.json OUT.json [--off-road]

Loads ``NuScenes(VERSION, DATAROOT)``, a ``PredictHelper`` over it and the challenge's config
``load_prediction_config(helper, 'predict_2020_icra.json')`` (MinFDEK, MinADEK, MissRateTopK
with k in {1, 5, 10} and tolerance 2, OffRoadRate; RowMean), and writes
``compute_metrics(predictions, helper, config)`` as JSON. Without ``--off-road`` the config's
OffRoadRate is dropped before its maps are loaded. Runs inside the oracle virtual environment only.
"""

import json
import os
import sys

os.environ.setdefault("MPLBACKEND", "Agg")

import nuscenes.eval.prediction.config as cfg_module
from nuscenes import NuScenes
from nuscenes.eval.prediction.compute_metrics import compute_metrics
from nuscenes.eval.prediction.config import PredictionConfig, load_prediction_config
from nuscenes.eval.prediction.metrics import deserialize_metric
from nuscenes.prediction import PredictHelper


def main() -> None:
    dataroot, version, submission, out = sys.argv[1:5]
    off_road = "--off-road" in sys.argv[5:]
    helper = PredictHelper(NuScenes(version=version, dataroot=dataroot, verbose=False))
    if off_road:
        config = load_prediction_config(helper, "predict_2020_icra.json")
    else:  # the same file, OffRoadRate left out (its constructor loads every map's drivable area)
        with open(os.path.join(os.path.dirname(cfg_module.__file__), "configs", "predict_2020_icra.json")) as f:
            content = json.load(f)
        metrics = [deserialize_metric(m, helper) for m in content["metrics"] if m["name"] != "OffRoadRate"]
        config = PredictionConfig(metrics, seconds=content["seconds"])
    with open(submission) as f:
        predictions = json.load(f)
    with open(out, "w") as f:
        json.dump(compute_metrics(predictions, helper, config), f)


if __name__ == "__main__":
    main()
