"""``fsbench score --profile nuscenes-tracking`` end to end (CliRunner): a tracking submission,
the same tracks as an imported run and as a Parquet table, the output files and how they agree,
export / import round trips, and bad inputs: a clear line, nothing written."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.formats import formats_that_fit, nuscenes_tracking
from fsbench.formats.base import Context
from fsbench.gt.build import build_gt
from fsbench.runs import Workspace
from fsbench.runs.tables import predictions_table
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import write_world
from tests.helpers.tracks import tracked_detections

WORLD = SynthConfig(scenes=2, seed=4, samples_per_scene=10)
PROFILE = "nuscenes-tracking"


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    base = tmp_path_factory.mktemp("trk-cli")
    root, work = base / "world", base / "work"
    write_world(WORLD, root, progress=False, workers=1)
    build_gt(root, WORLD.version, "val", work)
    pred = tracked_detections(root / "detections" / "strong_val.json", work)
    sub = nuscenes_tracking.write(pred, Context(base / "x.json", Workspace(work)))
    pq.write_table(predictions_table(pred), base / "tracked.parquet")
    return root, work, sub


def run(*args: str) -> tuple[int, str]:
    res = CliRunner().invoke(main, [*args, "--no-progress"] if args[0] == "score" else list(args))
    return res.exit_code, res.output


def write(path: Path, data: dict) -> Path:
    path.write_text(json.dumps(data))
    return path


def test_a_submission_scored_and_its_outputs_agree(world, tmp_path: Path) -> None:
    _, work, sub = world
    code, out = run("score", "--work", str(work), "--pred", str(write(tmp_path / "t.json", sub)), "--name", "sub",
                    "--profile", PROFILE)
    assert code == 0, out
    assert out.startswith("sub: AMOTA ") and "pedestrian" in out
    folder = work / "scores" / PROFILE / "sub"
    names = {p.name for p in folder.iterdir()}
    assert names == {"metrics_summary.json", "metrics_details.json", "tracking.parquet", "tracking_thresholds.parquet",
                     "tracking_scenes.parquet", "tracking_curves.png", "meta.json"}
    summary = json.loads((folder / "metrics_summary.json").read_text())
    details = json.loads((folder / "metrics_details.json").read_text())
    assert list(summary)[:3] == ["label_metrics", "eval_time", "cfg"] and list(summary)[-1] == "meta"
    assert summary["cfg"]["num_thresholds"] == 40 and set(details) == set(summary["label_metrics"]["amota"])
    table = pq.read_table(folder / "tracking.parquet").to_pandas()
    assert set(table["run"]) == {"sub"} and set(table["profile"]) == {PROFILE}
    allrow = table[(table["class"] == "all")].set_index("metric")["value"]
    for m in ("amota", "amotp", "mota", "ids", "fp", "frag"):
        assert allrow[m] == pytest.approx(summary[m], nan_ok=True)
    assert summary["ids"] == sum(v for v in summary["label_metrics"]["ids"].values() if not math.isnan(v))
    # the per-scene counts at the reported threshold sum to the reported counts
    scenes = pq.read_table(folder / "tracking_scenes.parquet").to_pandas()
    for c, md in details.items():
        best = table[(table["class"] == c) & (table["metric"] == "tp")]["threshold"].iloc[0]
        if math.isnan(best):
            continue
        at = scenes[(scenes["class"] == c) & (scenes["threshold"] == best)]
        assert at["tp"].sum() == summary["label_metrics"]["tp"][c] and at["ids"].sum() == summary["label_metrics"]["ids"][c]
        assert at["gt"].sum() == summary["label_metrics"]["gt"][c]
    thresholds = pq.read_table(folder / "tracking_thresholds.parquet").to_pandas()
    assert len(thresholds) == 7 * 15 * 40
    car = thresholds[(thresholds["class"] == "car") & (thresholds["metric"] == "motar")]["value"].to_numpy()
    np.testing.assert_array_equal(car, np.array(details["car"]["motar"]))
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["tracking_scored"] and not meta["detection_scored"] and meta["resolved_profile"]["tracking"]
    # published with its run (one generation), recording the sha256 of the run's and WORK/gt's files
    from fsbench.nuscenes.jsonio import sha256_of
    from fsbench.runs.publish import current_scores

    run_dir, gt_dir = (work / "runs" / "sub").resolve(), (work / "gt").resolve()
    assert meta["inputs"]["run_sha256"] == {n: sha256_of(run_dir / n) for n in ("predictions.parquet", "meta.json")}
    assert meta["inputs"]["gt_sha256"] == {n: sha256_of(gt_dir / n) for n in ("samples.parquet", "boxes.parquet")}
    assert folder.is_symlink() and current_scores(Workspace(work), "sub", PROFILE)[0] == folder.resolve()


def test_the_same_tracks_as_a_run_a_table_and_a_round_trip(world, tmp_path: Path) -> None:
    _, work, sub = world
    path = write(tmp_path / "t.json", sub)
    assert run("score", "--work", str(work), "--pred", str(path), "--name", "a", "--profile", PROFILE)[0] == 0
    assert run("import", str(path), "--format", PROFILE, "--work", str(work), "--name", "b")[0] == 0
    assert run("score", "--work", str(work), "--runs", "b", "--profile", PROFILE)[0] == 0
    table = work.parent / "tracked.parquet"  # the same tracks as a Parquet predictions table with track_id
    assert run("score", "--work", str(work), "--pred", str(table), "--name", "c", "--profile", PROFILE)[0] == 0
    code, out = run("export", "--format", PROFILE, "--work", str(work), "--run", "b", "--out", str(tmp_path / "re.json"))
    assert code == 0, out
    assert run("score", "--work", str(work), "--pred", str(tmp_path / "re.json"), "--name", "d", "--profile",
               PROFILE)[0] == 0

    def metrics(name: str) -> dict:
        s = json.loads((work / "scores" / PROFILE / name / "metrics_summary.json").read_text())
        return {k: v for k, v in s.items() if k not in ("eval_time", "meta")}

    a = metrics("a")
    for other in ("b", "c", "d"):
        assert json.dumps(metrics(other)) == json.dumps(a), other
    again = json.loads((tmp_path / "re.json").read_text())
    assert sum(map(len, again["results"].values())) == sum(map(len, sub["results"].values()))


def test_the_format_is_not_taken_for_uniad_or_vip3d(world) -> None:
    _, _, sub = world
    assert formats_that_fit(sub) == [PROFILE]
    uniad = copy.deepcopy(sub)
    for boxes in uniad["results"].values():
        for b in boxes:
            b.update(predict_traj=[[[0.0, 0.0]]], predict_traj_score=[0.0], detection_name=b["tracking_name"],
                     detection_score=b["tracking_score"], attribute_name="")
    assert formats_that_fit(uniad) == ["uniad"]


def _box(sub: dict) -> tuple[str, dict]:
    token = next(t for t, boxes in sub["results"].items() if boxes)
    return token, sub["results"][token][0]


@pytest.mark.parametrize(("change", "message"), [
    (lambda s, t, b: b.pop("tracking_id"), "missing required field `tracking_id`"),
    (lambda s, t, b: b.update(tracking_name="barrier"), "tracking_name = 'barrier' is not a tracking class"),
    (lambda s, t, b: b.update(tracking_score=float("nan")), "tracking_score must be finite and >= 0"),
    (lambda s, t, b: b.update(tracking_id=12345), "give every tracking id as a string, or every one as an integer"),
    (lambda s, t, b: s["results"][t].append(dict(b, translation=[0.0, 0.0, 0.0])),
     "the id of box 0 of the same sample: a track has at most one box per sample"),
    (lambda s, t, b: s["results"].pop(t), "samples of the split have no entry in the submission"),
    (lambda s, t, b: b.update(size=[1.0, 0.0, 1.0]), "size must be > 0 in every dimension"),
    (lambda s, t, b: b.update(tracking_score=float("inf")), ".tracking_score: Infinity is not a number"),
    (lambda s, t, b: s["meta"].update(note=float("nan")), "$.meta.note is NaN; NaN stands only for an unknown value"),
    (lambda s, t, b: b.update(tracking_id="\ud800"), ".tracking_id: '\\ud800' holds a lone surrogate"),
])
def test_bad_submissions_leave_nothing(world, tmp_path: Path, change, message) -> None:
    _, work, sub = world
    bad = copy.deepcopy(sub)
    token, box = _box(bad)
    change(bad, token, box)
    code, out = run("score", "--work", str(work), "--pred", str(write(tmp_path / "bad.json", bad)), "--name", "bad",
                    "--profile", PROFILE)
    assert code == 1 and message in out, out
    assert len(out.strip().splitlines()) == 1
    assert not (work / "scores" / PROFILE / "bad").exists() and not (work / "runs" / "bad").exists()


def test_import_decodes_strictly(world, tmp_path: Path) -> None:
    """``import --format nuscenes-tracking`` reads through the strict JSON reader too: a key given
    twice, a NaN outside a velocity; one line, no run."""
    _, work, sub = world
    token, _ = _box(sub)
    text = json.dumps(sub)
    at = text.index('"tracking_score"', text.index(json.dumps(token)))
    twice = tmp_path / "twice.json"
    twice.write_text(text[:at] + '"tracking_score": 0.5, ' + text[at:])
    nan = copy.deepcopy(sub)
    nan["meta"]["note"] = float("nan")
    for path, message in ((twice, f'$.results["{token}"][0]: the key \'tracking_score\' is given twice'),
                          (write(tmp_path / "nan.json", nan), "$.meta.note is NaN")):
        code, out = run("import", str(path), "--format", PROFILE, "--work", str(work), "--name", "strict")
        assert code == 1 and message in out and len(out.strip().splitlines()) == 1, out
        assert not (work / "runs" / "strict").exists()


def test_a_run_without_tracks_a_detection_submission_and_compare(world, tmp_path: Path) -> None:
    root, work, sub = world
    code, out = run("score", "--work", str(work), "--pred", str(root / "detections" / "weak_val.json"), "--name", "det",
                    "--profile", PROFILE)
    assert code == 1 and "missing required field `tracking_id`" in out and not (work / "runs" / "det").exists()
    assert run("score", "--work", str(work), "--pred", str(root / "detections" / "weak_val.json"), "--name",
               "det", "--profile", "nuscenes-detection")[0] == 0
    code, out = run("score", "--work", str(work), "--runs", "det", "--profile", PROFILE)
    assert code == 1 and "the run has no track ids" in out and not (work / "scores" / PROFILE / "det").exists()
    code, out = run("score", "--work", str(work), "--compare", "det", "--profile", PROFILE)
    assert code == 2 and "profile nuscenes-tracking scores tracks, which the comparison" in out
    code, out = run("export", "--format", PROFILE, "--work", str(work), "--run", "det", "--out", str(tmp_path / "x.json"))
    assert code == 1 and "has no track ids" in out and not (tmp_path / "x.json").exists()
    # missing samples, allowed
    token, _ = _box(sub)
    part = copy.deepcopy(sub)
    part["results"].pop(token)
    code, out = run("score", "--work", str(work), "--pred", str(write(tmp_path / "p.json", part)), "--name", "part",
                    "--profile", PROFILE, "--missing-samples-empty")
    assert code == 0, out


def test_a_table_whose_track_has_two_boxes_in_a_sample(world, tmp_path: Path) -> None:
    _, work, _ = world
    table = pq.read_table(work.parent / "tracked.parquet")
    df = table.to_pandas()
    tracked_rows = df.index[(df["track_id"] >= 0) & df["detection_name"].isin(["car", "pedestrian"])]
    a = tracked_rows[0]
    b = next(r for r in tracked_rows[1:] if df.at[r, "sample_token"] == df.at[a, "sample_token"])
    ids = table.column("track_id").to_numpy().copy()
    ids[b] = ids[a]
    path = tmp_path / "dup.parquet"
    pq.write_table(table.set_column(table.column_names.index("track_id"), "track_id", [ids]), path)
    code, out = run("score", "--work", str(work), "--pred", str(path), "--name", "dup", "--profile", PROFILE)
    assert code == 1 and f"track {ids[a]} has 2 boxes in sample" in out and not (work / "runs" / "dup").exists()


@pytest.mark.parametrize("fmt", ["uniad", "vip3d", "uniad-pkl", "sparsedrive"])
def test_the_tools_track_ids_survive_their_layouts(world, tmp_path: Path, fmt: str) -> None:
    """A run with tracks (and forecasts) exported in a tool's layout and imported back scores the
    same tracks: the tools' tracking_id / track_ids / instance_ids are read as track ids."""
    from fsbench.runs import StagedRun, imported_meta
    from fsbench.runs.publish import publication
    from fsbench.runs.tables import read_predictions_parquet

    _, work, _ = world
    pred = read_predictions_parquet(work.parent / "tracked.parquet")
    xy = pred.translation[:, None, None, :2]
    pred = dataclasses.replace(pred, trajs=np.concatenate([xy, xy + 1.0], axis=2), trajs_prob=np.ones((len(pred), 1)))
    meta = imported_meta("fc", work.parent / "tracked.parquet", "0" * 64, pred) | {"forecast_frame": "global"}
    with publication(Workspace(work)) as pub:
        StagedRun(pub, f"fc-{fmt}", pred, meta)
    out = tmp_path / ("file.pkl" if "pkl" in fmt or fmt == "sparsedrive" else "file.json")
    assert run("export", "--format", fmt, "--work", str(work), "--run", f"fc-{fmt}", "--out", str(out))[0] == 0
    extra = ["--allow-pickle"] if out.suffix == ".pkl" else []
    code, text = run("import", str(out), "--format", fmt, "--work", str(work), "--name", f"back-{fmt}", *extra)
    assert code == 0, text
    for name in (f"fc-{fmt}", f"back-{fmt}"):
        assert run("score", "--work", str(work), "--runs", name, "--profile", PROFILE)[0] == 0

    def summary(name: str) -> dict:
        s = json.loads((work / "scores" / PROFILE / name / "metrics_summary.json").read_text())
        return {k: s[k] for k in ("label_metrics", "amota", "ids", "frag")}

    assert json.dumps(summary(f"back-{fmt}")) == json.dumps(summary(f"fc-{fmt}"))
