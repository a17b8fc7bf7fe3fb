"""``fsbench score --profile nuscenes-tracking`` against the devkit's ``TrackingEval``
(nuscenes-devkit 1.2.0 + motmetrics 1.4.0, its own venv): every value of metrics_summary.json
(label_metrics, the means and sums, cfg, meta) and of metrics_details.json within 1e-9, on a
synthetic world and tracking submissions made to hit the rules: identity switches, fragments
(track boxes dropped inside a track: interpolated), false positives, missed objects, tied scores,
a class without ground truth, a class without any match, a class below the minimum recall, a
track changing class, integer ids, an id reused in another scene, num_pts 0, empty samples."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.formats import nuscenes_tracking
from fsbench.formats.base import Context
from fsbench.gt.build import build_gt
from fsbench.runs import Workspace
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world
from tests.helpers.devkit_oracle import TRACKING, run_oracle
from tests.helpers.tracks import tracked_detections

pytestmark = pytest.mark.oracle

WORLD = SynthConfig(scenes=3, seed=5, samples_per_scene=40)
TOL = 1e-9


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, tracking_python: Path) -> Path:
    root = tmp_path_factory.mktemp("trk-oracle") / "world"
    write_world(WORLD, root, progress=False, workers=1)
    return root


def tracked(root: Path, work: Path, detector: str, min_score: float) -> dict:
    """The detector's boxes scoring >= min_score, tracked by fsbench's tracker, as a tracking submission."""
    pred = dataclasses.replace(tracked_detections(root / "detections" / f"{detector}_val.json", work, min_score),
                               meta={"use_camera": True, "use_lidar": False})
    return nuscenes_tracking.write(pred, Context(work / "x.json", Workspace(work)))


def score_both(root: Path, work: Path, sub: dict, tmp: Path) -> tuple[tuple[dict, dict], tuple[dict, dict]]:
    path = tmp / "tracks.json"
    path.write_text(json.dumps(sub))  # Python's json writes NaN as the devkit's json.load reads it
    out = tmp / "devkit"
    run_oracle("tracking_eval.py", root, WORLD.version, "val", path, out, spec=TRACKING)
    devkit = (json.loads((out / "metrics_summary.json").read_text()),
              json.loads((out / "metrics_details.json").read_text()))
    res = CliRunner().invoke(main, ["score", "--work", str(work), "--pred", str(path), "--name", "t", "--profile",
                                    "nuscenes-tracking", "--no-progress"])
    assert res.exit_code == 0, res.output
    folder = work / "scores" / "nuscenes-tracking" / "t"
    ours = (json.loads((folder / "metrics_summary.json").read_text()),
            json.loads((folder / "metrics_details.json").read_text()))
    return devkit, ours


def close(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or abs(a - b) <= TOL


def assert_identical(devkit: tuple[dict, dict], ours: tuple[dict, dict]) -> float:
    """Every value equal to 1e-9 (NaN where the devkit has NaN); returns the largest difference."""
    (ds, dd), (os_, od) = devkit, ours
    assert set(ds) == set(os_) and ds["cfg"] == os_["cfg"] and ds["meta"] == os_["meta"]
    worst = 0.0
    pairs = [(f"{m}/{c}", v, os_["label_metrics"][m][c]) for m, d in ds["label_metrics"].items() for c, v in d.items()]
    pairs += [(m, ds[m], os_[m]) for m in ds if m not in ("label_metrics", "cfg", "meta", "eval_time")]
    assert set(dd) == set(od)
    for c, md in dd.items():
        assert set(md) == set(od[c]), c
        for k, values in md.items():
            assert len(values) == len(od[c][k]) == 40
            pairs += [(f"{c}/{k}/{i}", a, b) for i, (a, b) in enumerate(zip(values, od[c][k]))]
    assert len(pairs) == 17 * 7 + 17 + 7 * 17 * 40
    for key, a, b in pairs:
        assert close(float(a), float(b)), (key, a, b)
        if not math.isnan(float(a)):
            worst = max(worst, abs(float(a) - float(b)))
    return worst


def test_tracker_submission_with_tied_scores(world: Path, tmp_path: Path, record_property: Any) -> None:
    work = tmp_path / "work"
    build_gt(world, WORLD.version, "val", work)
    sub = tracked(world, work, "strong", 0.05)
    for boxes in sub["results"].values():
        for b in boxes:
            b["tracking_score"] = round(b["tracking_score"], 2)
    devkit, ours = score_both(world, work, sub, tmp_path)
    record_property("largest_difference", assert_identical(devkit, ours))
    assert devkit[0]["ids"] > 0 and devkit[0]["frag"] > 0 and devkit[0]["fp"] > 0
    # the devkit's own deserialisers read fsbench's files, and its plots draw them
    proc = run_oracle("tracking_read.py", work / "scores" / "nuscenes-tracking" / "t", tmp_path / "plots",
                      spec=TRACKING)
    read = json.loads(proc.stdout.strip().splitlines()[-1])
    assert read["amota"] == pytest.approx(ours[0]["amota"], abs=1e-12) and read["ids"] == ours[0]["ids"]
    assert {p.name for p in (tmp_path / "plots").iterdir()} >= {"summary.pdf", "mota.pdf", "lgd.pdf"}


def test_switches_fragments_false_positives_missed_objects(world: Path, tmp_path: Path, record_property: Any) -> None:
    work = tmp_path / "work"
    build_gt(world, WORLD.version, "val", work)
    sub = tracked(world, work, "weak", 0.1)
    samples = pq.read_table(work / "gt" / "samples.parquet").to_pandas()
    frame = dict(zip(samples["sample_token"], samples["index_in_scene"]))
    scene = dict(zip(samples["sample_token"], samples["scene_token"]))
    rng = np.random.default_rng(7)
    tokens = list(sub["results"])
    by_track: dict[str, list[dict]] = {}
    for token in tokens:
        for b in sub["results"][token]:
            by_track.setdefault(b["tracking_id"], []).append(b)
    ids = list(by_track)
    for tid in rng.choice(ids, len(ids) // 10, replace=False).tolist():  # missed objects
        for b in by_track[tid]:
            b["drop"] = True
    for tid in rng.choice(ids, len(ids) // 5, replace=False).tolist():  # fragments: holes inside tracks
        for b in by_track[tid][1:-1:3]:
            b["drop"] = True
    for a, b in zip(ids[::7], ids[3::7]):  # identity switches: two tracks of a scene swap ids from a frame on
        if scene[by_track[a][0]["sample_token"]] != scene[by_track[b][0]["sample_token"]]:
            continue
        at = frame[by_track[a][len(by_track[a]) // 2]["sample_token"]]
        for tid, other in ((a, b), (b, a)):
            for box in by_track[tid]:
                if frame[box["sample_token"]] >= at:
                    box["tracking_id"] = other
    for tid in ids[1::11]:  # a track changes class half-way
        for box in by_track[tid][len(by_track[tid]) // 2:]:
            box["tracking_name"] = "truck" if box["tracking_name"] != "truck" else "car"
    results = {}
    for k, token in enumerate(tokens):
        boxes = [b for b in sub["results"][token] if not b.pop("drop", False)]
        if k % 17 == 5:
            boxes = []  # an empty sample
        for b in boxes:
            b["tracking_score"] = round(b["tracking_score"], 1)  # many ties
            if rng.random() < 0.03:
                b["num_pts"] = 0  # removed by the filter
        centre = np.array(sub["results"][token][0]["translation"]) if sub["results"][token] else np.zeros(3)
        for j in range(3):  # false positives; the id "fp-j" in every sample of every scene
            boxes.append({"sample_token": token, "translation": (centre + [*rng.uniform(-30, 30, 2), 0]).tolist(),
                          "size": [1.8, 4.2, 1.5], "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [0.0, 0.0],
                          "tracking_id": f"fp-{j}", "tracking_name": ["car", "pedestrian", "bus"][j],
                          "tracking_score": round(float(rng.uniform(0, 1)), 1)})
        results[token] = boxes
    devkit, ours = score_both(world, work, {"meta": sub["meta"], "results": results}, tmp_path)
    record_property("largest_difference", assert_identical(devkit, ours))


def test_classes_without_ground_truth_matches_or_minimum_recall(world: Path, tmp_path: Path, record_property: Any) -> None:
    root = tmp_path / "world"
    shutil.copytree(world, root)
    table = root / WORLD.version
    categories = json.loads((table / "category.json").read_text())
    token = {c["name"]: c["token"] for c in categories}
    instances = json.loads((table / "instance.json").read_text())
    for inst in instances:
        if inst["category_token"] == token["vehicle.trailer"]:
            inst["category_token"] = token["animal"]  # no trailer in the ground truth
    (table / "instance.json").write_text(json.dumps(instances))
    work = tmp_path / "work"
    build_gt(root, WORLD.version, "val", work)
    sub = tracked(root, work, "strong", 0.1)
    kept = 0
    for boxes in sub["results"].values():
        for b in list(boxes):
            b["tracking_id"] = int(b["tracking_id"]) * 3 + 1  # integer ids
            if b["tracking_name"] == "bus":
                b["translation"][0] += 10.0  # buses never match
            if b["tracking_name"] == "pedestrian":
                kept += 1
                if kept > 8:
                    boxes.remove(b)  # too few pedestrians to reach a recall of 0.1
    devkit, ours = score_both(root, work, sub, tmp_path)
    record_property("largest_difference", assert_identical(devkit, ours))
    lm = ours[0]["label_metrics"]
    assert math.isnan(lm["amota"]["trailer"]) and lm["amota"]["bus"] == 0.0 and lm["amotp"]["pedestrian"] == 2.0
    assert math.isnan(ours[1]["pedestrian"]["confidence"][-1]) and math.isnan(lm["fp"]["bus"])
