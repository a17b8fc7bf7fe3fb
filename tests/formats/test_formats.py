"""Importers and exporters of the field's result files (fsbench.formats).

Each format gets a file written here by hand in its tool's layout and frame (the LIDAR_TOP
transform computed in this test from the poses, not by fsbench), whose import must equal the
same forecasts given as a global-frame submission (1e-9); every format's export must import
back to the run (1e-9); bad inputs fail with one-line errors and leave no run behind.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.errors import DataError
from fsbench.formats import FORMAT_NAMES, export_run, import_file, read_formatted
from fsbench.gt.build import build_gt
from fsbench.runs import import_run, read_predictions, read_run
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world

WORLD = SynthConfig(scenes=2, seed=11, samples_per_scene=8)
MODES, STEPS, BOXES_PER_SAMPLE = 3, 12, 4
MMDET3D = ["car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle", "pedestrian",
           "traffic_cone"]
PICKLES = {"uniad-pkl", "sparsedrive"}


def _matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z), written out here (not fsbench's)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


class Poses:
    """Per sample token: lidar -> global as (R, o) from the ego pose and the LIDAR_TOP calibration."""

    def __init__(self, work: Path) -> None:
        s = pq.read_table(work / "gt" / "samples.parquet").to_pylist()
        self.pose = {}
        for r in s:
            re, rs = _matrix(np.array([r[f"ego_rotation_{c}"] for c in "wxyz"])), _matrix(
                np.array([r[f"sensor_rotation_{c}"] for c in "wxyz"]))
            te, ts = np.array([r[f"ego_translation_{c}"] for c in "xyz"]), np.array(
                [r[f"sensor_translation_{c}"] for c in "xyz"])
            self.pose[r["sample_token"]] = (re @ rs, te + re @ ts)

    def to_lidar(self, token: str, xyz: np.ndarray) -> np.ndarray:
        rot, origin = self.pose[token]
        return (xyz - origin) @ rot  # R^T (p - o), row vectors

    def yaw(self, token: str) -> float:
        rot, _ = self.pose[token]
        return float(np.arctan2(rot[1, 0], rot[0, 0]))


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory):
    """A synthetic world, its GT, and a small submission (4 boxes per sample) with global
    forecasts (3 modes, random walks from the box, random normalised probabilities)."""
    base = tmp_path_factory.mktemp("formats")
    root, work = base / "world", base / "work"
    write_world(WORLD, root, progress=False, workers=1)
    build_gt(root, WORLD.version, "val", work)
    sub = json.loads((root / "detections" / "strong_val.json").read_text())
    rng = np.random.default_rng(17)
    results = {}
    for token, boxes in sub["results"].items():
        out = []
        for b in boxes[:BOXES_PER_SAMPLE]:
            steps = rng.normal(0.0, 0.8, (MODES, STEPS, 2)).cumsum(axis=1)
            prob = rng.dirichlet(np.ones(MODES))
            out.append(dict(b, trajs=(np.array(b["translation"][:2]) + steps).tolist(), trajs_prob=prob.tolist()))
        results[token] = out
    submission = {"meta": dict(sub["meta"], forecast_frame="global"), "results": results}
    path = base / "global.json"
    path.write_text(json.dumps(submission))
    return work, submission, path, Poses(work)


def _boxes(submission: dict):
    for token, boxes in submission["results"].items():
        for b in boxes:
            yield token, b


def hand_written(fmt: str, submission: dict, poses: Poses) -> object:
    """The submission written in ``fmt``'s layout, each tool's frame and score convention."""
    res = submission["results"]
    if fmt in ("uniad", "vip3d"):
        out = {}
        for token, boxes in res.items():
            recs = []
            for b in boxes:
                trajs, logp = np.array(b["trajs"]), np.log(b["trajs_prob"]).tolist()
                common = {k: b[k] for k in ("sample_token", "translation", "size", "rotation", "velocity")}
                if fmt == "uniad":  # at the box's height (the synthetic sensors are level: xy do not depend on it)
                    pts = np.concatenate([trajs, np.full(trajs.shape[:2] + (1,), b["translation"][2])], axis=2)
                    local = poses.to_lidar(token, pts.reshape(-1, 3))[:, :2].reshape(trajs.shape)
                    recs.append(dict(common, detection_name=b["detection_name"], detection_score=b["detection_score"],
                                     attribute_name=b["attribute_name"], tracking_id="7",
                                     predict_traj=local.tolist(), predict_traj_score=logp))
                else:
                    recs.append(dict(common, tracking_name=b["detection_name"], tracking_score=b["detection_score"],
                                     tracking_id="7", pred_outputs=trajs.tolist(), pred_probs=logp))
            out[token] = recs
        return {"meta": {"use_camera": True}, "results": out}
    if fmt == "mfeval":
        return {token: [{"sample_token": token, "class_name": b["detection_name"], "translation": b["translation"][:2],
                         "detection_score": b["detection_score"], "traj": b["trajs"], "traj_prob": b["trajs_prob"]}
                        for b in boxes] for token, boxes in res.items()}
    if fmt in PICKLES:
        entries = []
        for token, boxes in res.items():
            rows, trajs, scores = [], [], []
            for b in boxes:
                c = poses.to_lidar(token, np.array(b["translation"]))
                w, length, h = b["size"]
                q = b["rotation"]
                yaw = 2 * np.arctan2(q[3], q[0]) - poses.yaw(token)
                vel = poses.pose[token][0].T @ np.array([*b["velocity"], 0.0])
                z = c[2] - h / 2 if fmt == "uniad-pkl" else c[2]
                rows.append([c[0], c[1], z, length, w, h, yaw, vel[0], vel[1]])
                t = np.array(b["trajs"])
                pts = np.concatenate([t, np.full(t.shape[:2] + (1,), b["translation"][2])], axis=2)
                local = poses.to_lidar(token, pts.reshape(-1, 3))[:, :2].reshape(t.shape)
                trajs.append(local - c[:2] if fmt == "uniad-pkl" else local)
                scores.append(np.log(b["trajs_prob"]) if fmt == "uniad-pkl" else 0.7 * np.array(b["trajs_prob"]))
            labels = np.array([MMDET3D.index(b["detection_name"]) for b in boxes])
            score = np.array([b["detection_score"] for b in boxes])
            trajs_a = np.array(trajs).reshape(len(boxes), MODES, STEPS, 2)
            if fmt == "uniad-pkl":
                traj = np.zeros((len(boxes) + 1, MODES, STEPS, 5))
                traj[:-1, ..., :2] = trajs_a
                traj[:-1, ..., 2:4] = 1.0
                sc = np.concatenate([np.array(scores).reshape(len(boxes), MODES), np.zeros((1, MODES))])
                entries.append({"token": token, "boxes_3d": np.array(rows).reshape(-1, 9), "scores_3d": score,
                                "labels_3d": labels, "track_ids": np.arange(len(boxes)), "traj": traj,
                                "traj_scores": sc, "traj_0": traj})
            else:
                entries.append({"token": token, "img_bbox": {
                    "boxes_3d": np.array(rows).reshape(-1, 9), "scores_3d": score, "labels_3d": labels,
                    "cls_scores": score, "instance_ids": np.arange(len(boxes)), "trajs_3d": trajs_a,
                    "trajs_score": np.array(scores).reshape(len(boxes), MODES), "anchor_queue": None}})
        return {"bbox_results": entries} if fmt == "uniad-pkl" else entries
    raise AssertionError(fmt)


def _write(path: Path, fmt: str, obj: object) -> Path:
    path.write_bytes(pickle.dumps(obj) if fmt in PICKLES else json.dumps(obj).encode())
    return path


def _same(a, b, *, boxes: bool = True, rotation_sign: bool = False, attributes: bool = True) -> None:
    assert a.sample_tokens == b.sample_tokens and (a.sample == b.sample).all()
    np.testing.assert_array_equal(a.detection_class, b.detection_class)
    np.testing.assert_allclose(a.score, b.score, atol=1e-12)
    np.testing.assert_allclose(a.translation[:, :2], b.translation[:, :2], atol=1e-9)
    np.testing.assert_allclose(a.trajs, b.trajs, atol=1e-9)
    np.testing.assert_allclose(a.trajs_prob, b.trajs_prob, atol=1e-12)
    if boxes:
        np.testing.assert_allclose(a.translation, b.translation, atol=1e-9)
        np.testing.assert_allclose(a.size, b.size, atol=1e-12)
        sign = np.sign(np.einsum("ij,ij->i", a.rotation, b.rotation))[:, None] if rotation_sign else 1.0
        np.testing.assert_allclose(a.rotation, sign * b.rotation, atol=1e-9)  # q and -q: one rotation
        np.testing.assert_allclose(a.velocity, b.velocity, atol=1e-9)
    if attributes:
        np.testing.assert_array_equal(a.attribute, b.attribute)


@pytest.mark.parametrize("fmt", [f for f in FORMAT_NAMES if f not in ("nuscenes-prediction", "nuscenes-tracking")])
def test_hand_written_file_equals_the_global_forecasts(world, tmp_path: Path, fmt: str) -> None:
    work, submission, global_path, poses = world
    expected, _ = read_predictions(global_path)
    path = _write(tmp_path / f"in.{'pkl' if fmt in PICKLES else 'json'}", fmt, hand_written(fmt, submission, poses))
    pred, meta = read_formatted(work, "x", path, fmt, allow_pickle=True)
    assert meta["forecast_frame"] == "global" and meta["import"]["format"] == fmt
    _same(pred, expected, boxes=fmt != "mfeval", rotation_sign=fmt in PICKLES, attributes=fmt in ("uniad",))


def test_nuscenes_prediction_file_takes_the_ground_truth_boxes(world, tmp_path: Path) -> None:
    work, _, _, _ = world
    gt = pq.read_table(work / "gt" / "boxes.parquet").to_pandas()
    gt = gt[gt["detection_class"].notna()].head(5)
    rng = np.random.default_rng(3)
    recs = [{"instance": r.instance_token, "sample": r.sample_token,
             "prediction": (np.array([r.translation_x, r.translation_y]) + rng.normal(0, 1, (2, STEPS, 2))).tolist(),
             "probabilities": [0.25, 0.75]} for r in gt.itertuples()]
    path = _write(tmp_path / "pred.json", "nuscenes-prediction", recs)
    pred, _ = read_formatted(work, "x", path, "nuscenes-prediction")
    np.testing.assert_allclose(pred.trajs, np.array([r["prediction"] for r in recs]), atol=0)
    np.testing.assert_allclose(pred.translation, gt[[f"translation_{c}" for c in "xyz"]].to_numpy(), atol=0)
    assert pred.score.tolist() == [1.0] * 5 and pred.trajs_prob.tolist() == [[0.25, 0.75]] * 5
    assert [pred.sample_tokens[s] for s in pred.sample] == gt["sample_token"].tolist()
    # the export pairs each box with its ground truth again: an exact round trip
    import_file(work, "gtagents", path, "nuscenes-prediction")
    export_run(work, "gtagents", "nuscenes-prediction", tmp_path / "back.json")
    assert json.loads((tmp_path / "back.json").read_text()) == recs


@pytest.mark.parametrize("fmt", [f for f in FORMAT_NAMES if f not in ("nuscenes-prediction", "nuscenes-tracking")])
def test_export_round_trip(world, tmp_path: Path, fmt: str) -> None:
    work, _, global_path, _ = world
    import_run(work, "src", global_path)
    run, _ = read_run(work, "src")
    out = tmp_path / f"out.{'pkl' if fmt in PICKLES else 'json'}"
    code = CliRunner().invoke(main, ["export", "--format", fmt, "--work", str(work), "--run", "src", "--out", str(out)])
    assert code.exit_code == 0, code.output
    args = ["import", str(out), "--format", fmt, "--work", str(work), "--name", f"back-{fmt}"]
    res = CliRunner().invoke(main, args + (["--allow-pickle"] if fmt in PICKLES else []))
    assert res.exit_code == 0, res.output
    back, meta = read_run(work, f"back-{fmt}")
    assert meta["import"]["format"] == fmt
    _same(back, run, rotation_sign=fmt in PICKLES)
    assert CliRunner().invoke(main, ["import", str(out), "--work", str(work), "--name", "auto"] + (
        ["--allow-pickle"] if fmt in PICKLES else [])).exit_code == 0  # the format found from the fields


def _import(work: Path, path: Path, *extra: str) -> tuple[int, str]:
    res = CliRunner().invoke(main, ["import", str(path), "--work", str(work), "--name", "bad", *extra])
    return res.exit_code, res.output


def test_pickle_needs_allow_pickle(world, tmp_path: Path) -> None:
    work, submission, _, poses = world
    path = _write(tmp_path / "u.pkl", "uniad-pkl", hand_written("uniad-pkl", submission, poses))
    code, out = _import(work, path, "--format", "uniad-pkl")
    assert code == 1 and "is a pickle: unpickling runs code from the file; pass --allow-pickle" in out
    assert not (work / "runs" / "bad").exists()


def test_another_format_than_declared(world, tmp_path: Path) -> None:
    work, submission, _, poses = world
    path = _write(tmp_path / "u.json", "uniad", hand_written("uniad", submission, poses))
    code, out = _import(work, path, "--format", "vip3d")
    assert code == 1 and "is not a vip3d file" in out and "results.predict_traj" in out
    assert "formats that fit: uniad" in out and len(out.strip().splitlines()) == 1
    path.write_text(json.dumps({"results": {"t": [{"boxes": 1}]}}))
    code, out = _import(work, path)
    assert code == 1 and "has an unknown layout; fields found: results, results.boxes; formats that fit: none" in out
    assert not (work / "runs" / "bad").exists()


def test_uniad_tokens_not_in_the_split(world, tmp_path: Path) -> None:
    work, submission, _, poses = world
    data = hand_written("uniad", submission, poses)
    first = next(iter(data["results"]))
    data["results"] = {"not-a-sample": json.loads(json.dumps(data["results"][first])), **data["results"]}
    for b in data["results"]["not-a-sample"]:
        b["sample_token"] = "not-a-sample"
    path = _write(tmp_path / "u.json", "uniad", data)
    code, out = _import(work, path, "--format", "uniad")
    assert code == 1 and f"{path}: 1 sample tokens are not samples of the ground truth's split" in out
    assert "first: 'not-a-sample'" in out and not (work / "runs" / "bad").exists()
    res = CliRunner().invoke(main, ["score", "--work", str(work), "--pred", str(path), "--format", "uniad",
                                    "--name", "bad", "--profile", "uniad"])
    assert res.exit_code == 1 and "first: 'not-a-sample'" in res.output
    assert not (work / "runs" / "bad").exists() and not (work / "scores" / "uniad" / "bad").exists()


def test_a_tool_file_without_format_is_not_scored_as_detection_only(world, tmp_path: Path) -> None:
    work, submission, _, poses = world
    path = _write(tmp_path / "u.json", "uniad", hand_written("uniad", submission, poses))
    res = CliRunner().invoke(main, ["score", "--work", str(work), "--pred", str(path), "--name", "bad", "--profile",
                                    "uniad"])
    assert res.exit_code == 1 and "forecasts in the uniad layout" in res.output and "--format uniad" in res.output
    assert not (work / "runs" / "bad").exists()


def test_bad_fields_name_the_box(world, tmp_path: Path) -> None:
    work, submission, _, poses = world
    data = hand_written("vip3d", submission, poses)
    token = next(iter(data["results"]))
    data["results"][token][1]["pred_probs"] = [0.0]
    path = _write(tmp_path / "v.json", "vip3d", data)
    with pytest.raises(DataError, match=rf'\$\.results\["{token}"\]\[1\]\.pred_probs must be 3 numbers'):
        read_formatted(work, "x", path, "vip3d")


@pytest.mark.parametrize(("fmt", "profile"), [("uniad", "uniad"), ("vip3d", "vip3d")])
def test_tool_file_scores_like_the_global_submission(world, tmp_path: Path, fmt: str, profile: str) -> None:
    """A UniAD (ViP3D) layout file under --profile uniad (vip3d) scores exactly as the same
    forecasts given as a global submission: every forecast and detection value."""
    work, submission, global_path, poses = world
    path = _write(tmp_path / "tool.json", fmt, hand_written(fmt, submission, poses))
    runner = CliRunner()
    a = runner.invoke(main, ["score", "--work", str(work), "--pred", str(global_path), "--name", "g", "--profile",
                             profile, "--no-breakdowns", "--no-progress"])
    b = runner.invoke(main, ["score", "--work", str(work), "--pred", str(path), "--format", fmt, "--name", "t",
                             "--profile", profile, "--no-breakdowns", "--no-progress"])
    assert a.exit_code == 0 and b.exit_code == 0, a.output + b.output
    assert f"forecast ({profile}) all: EPA" in b.output
    for table in ("forecast.parquet", "detection.parquet"):
        ta = pq.read_table(work / "scores" / profile / "g" / table).to_pandas()
        tb = pq.read_table(work / "scores" / profile / "t" / table).to_pandas()
        assert len(ta) == len(tb) > 0 and (ta["metric"] == tb["metric"]).all()
        if fmt == "vip3d":  # ViP3D writes tracking boxes: no attribute, so the attribute error differs (and NDS)
            keep = ~ta["metric"].isin(["attr_err", "mAAE", "NDS"]).to_numpy()
            ta, tb = ta[keep], tb[keep]
        np.testing.assert_allclose(tb["value"].to_numpy(float), ta["value"].to_numpy(float), atol=1e-12,
                                   equal_nan=True)


def test_cli_lists_every_format() -> None:
    from cli.main import _FORMAT_NAMES

    assert _FORMAT_NAMES == FORMAT_NAMES
