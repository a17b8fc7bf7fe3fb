"""Oracle script: the nuScenes devkit's OffRoadRate of every prediction of a challenge submission.

Usage: prediction_offroad.py DATAROOT VERSION SUBMISSION.json OUT.json MASKS.npz

Loads ``NuScenes(VERSION, DATAROOT)``, a ``PredictHelper`` over it and ``OffRoadRate(helper,
[RowMean()])`` (its constructor: ``load_all_maps`` and each map's ``get_map_mask(None, 0,
['drivable_area'], None)``), and writes ``{"values": [its value per prediction, in submission
order], "mask_shapes": {map: [rows, cols]}}`` and, in MASKS.npz, each map's mask cropped to
the bounding box of its drivable pixels (``<map>``, and ``<map>_origin`` [row, col]; none for a
map without any). Runs inside the oracle virtual environment only.
"""

import json
import os
import sys

os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np
from nuscenes import NuScenes
from nuscenes.eval.prediction.data_classes import Prediction
from nuscenes.eval.prediction.metrics import OffRoadRate, RowMean
from nuscenes.prediction import PredictHelper


def main() -> None:
    dataroot, version, submission, out, masks_out = sys.argv[1:6]
    helper = PredictHelper(NuScenes(version=version, dataroot=dataroot, verbose=False))
    metric = OffRoadRate(helper, [RowMean()])
    with open(submission) as f:
        predictions = [Prediction.deserialize(p) for p in json.load(f)]
    values = [float(metric(np.zeros((0, 2)), p)[0]) for p in predictions]
    masks = metric.drivable_area_polygons
    with open(out, "w") as f:
        json.dump({"values": values, "mask_shapes": {k: list(m.shape) for k, m in masks.items()}}, f)
    crops = {}
    for name, mask in masks.items():
        rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
        if len(rows):
            crops[name] = mask[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
            crops[f"{name}_origin"] = np.array([rows[0], cols[0]])
    np.savez_compressed(masks_out, **crops)


if __name__ == "__main__":
    main()
