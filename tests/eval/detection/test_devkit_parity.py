"""fsbench's detection scores against the official devkit's DetectionEval: all 97 values (40 AP,
50 per-class TP errors, 5 mean TP errors, mAP, NDS) within 1e-12, on synth worlds and
submissions built to hit the rules that are easy to get wrong."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from fsbench.eval.detection.config import TP_METRICS, DetectionConfig
from fsbench.eval.detection.evaluate import evaluate
from fsbench.eval.ground_truth import load_ground_truth
from fsbench.gt.build import build_gt
from fsbench.runs.submission import read_submission
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world
from tests.helpers.devkit_oracle import run_oracle

pytestmark = pytest.mark.slow

pytestmark = pytest.mark.oracle

WORLD = SynthConfig(scenes=4, seed=11, samples_per_scene=40)


def all_values(summary: dict) -> dict[str, float]:
    out = {}
    for c, aps in summary["label_aps"].items():
        for t, v in aps.items():
            out[f"ap/{c}/{float(t)}"] = v
        for m in TP_METRICS:
            out[f"tp/{c}/{m}"] = summary["label_tp_errors"][c][m]
    for m in TP_METRICS:
        out[f"mean/{m}"] = summary["tp_errors"][m]
    out["mAP"], out["NDS"] = summary["mean_ap"], summary["nd_score"]
    return out


def assert_identical(devkit: dict, ours: dict) -> None:
    a, b = all_values(devkit), all_values(json.loads(json.dumps(ours)))
    assert len(a) == 97 and set(a) == set(b)
    for key, va in a.items():
        vb = b[key]
        if math.isnan(va):
            assert math.isnan(vb), key
        else:
            assert abs(va - vb) <= 1e-12, (key, va, vb)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("det-oracle") / "world"
    write_world(WORLD, root, progress=False, workers=2)
    return root


def score_both(root: Path, work: Path, submission: dict, tmp: Path) -> tuple[dict, dict]:
    result_path = tmp / "results.json"
    result_path.write_text(json.dumps(submission))  # Python's json writes NaN as the devkit does
    out = tmp / "devkit"
    run_oracle("detection_eval.py", root, WORLD.version, "val", result_path, out)
    devkit = json.loads((out / "metrics_summary.json").read_text())
    ours = evaluate(read_submission(result_path), load_ground_truth(work), DetectionConfig(), source="test")
    return devkit, ours.summary({})


def test_weak_submission_as_written(world: Path, tmp_path: Path) -> None:
    build_gt(world, WORLD.version, "val", tmp_path / "work")
    sub = json.loads((world / "detections" / "weak_val.json").read_text())
    devkit, ours = score_both(world, tmp_path / "work", sub, tmp_path)
    assert_identical(devkit, ours)
    gt = load_ground_truth(tmp_path / "work")
    assert gt.in_bike_rack.any(), "the world must have cycles in bike racks"
    assert (gt.attribute[gt.detection_class >= 0] < 0).any(), "and ground truth without attributes"


def test_ties_shuffles_nan_velocities_empty_samples_and_a_class_without_tp(world: Path, tmp_path: Path) -> None:
    build_gt(world, WORLD.version, "val", tmp_path / "work")
    sub = json.loads((world / "detections" / "weak_val.json").read_text())
    rng = np.random.default_rng(3)
    tokens = list(sub["results"])
    rng.shuffle(tokens)
    results = {}
    for k, token in enumerate(tokens):
        boxes = list(sub["results"][token])
        rng.shuffle(boxes)
        if k % 7 == 0:
            boxes = []  # empty samples
        for b in boxes:
            b["detection_score"] = round(b["detection_score"], 2)  # many ties
            if rng.random() < 0.1:
                b["velocity"] = [float("nan"), float("nan")]
            if b["detection_name"] == "barrier":
                b["translation"][0] += 10.0  # no barrier is ever a TP
        results[token] = boxes
    devkit, ours = score_both(world, tmp_path / "work", {"meta": sub["meta"], "results": results}, tmp_path)
    assert_identical(devkit, ours)
    assert ours["label_aps"]["barrier"][2.0] == 0 and ours["label_tp_errors"]["barrier"]["trans_err"] == 1.0


def test_a_class_without_ground_truth(world: Path, tmp_path: Path) -> None:
    root = tmp_path / "world"
    shutil.copytree(world, root)
    table = root / WORLD.version
    categories = json.loads((table / "category.json").read_text())
    trailer = next(c["token"] for c in categories if c["name"] == "vehicle.trailer")
    animal = next(c["token"] for c in categories if c["name"] == "animal")
    instances = json.loads((table / "instance.json").read_text())
    for inst in instances:
        if inst["category_token"] == trailer:
            inst["category_token"] = animal
    (table / "instance.json").write_text(json.dumps(instances))
    build_gt(root, WORLD.version, "val", tmp_path / "work")
    sub = json.loads((root / "detections" / "weak_val.json").read_text())
    devkit, ours = score_both(root, tmp_path / "work", sub, tmp_path)
    assert_identical(devkit, ours)
    assert ours["label_aps"]["trailer"][4.0] == 0
