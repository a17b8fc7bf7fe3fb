"""``fsbench render`` on a hand-made world: the tiny dataroot of tests/helpers/tiny_world.py (one
scene, 3 samples) with the ego turned to face global +y, a two-lane HD map, and a hand-written
submission (global forecasts, 3 modes) imported and scored as run ``tiny`` (foresight), plus the
same boxes without forecasts as run ``boxes`` (not scored).

What a sample shows, derived by hand. Ego at (100 + 2 i, 200), heading +y (90 deg), so a global
point p is at (p_y - 200, -(p_x - 100 - 2 i)) in the ego frame (x forward, y left). Sample 0: the
GT car at (110, 201) is at (1, -10), heading -y (its global heading is +x); its future (115, 201),
(120, 201) is at (1, -15), (1, -20). Predictions of sample 0: a car at (110.3, 201.1), score 0.9
(matched), a truck at (120, 230), 0.6 (false positive), a barrier at (104, 210), 0.2 (under the
0.35 gate: hidden by default, a false positive); the pedestrian at (105, 195) is missed.

The image comparison draws sample 1 at 40 dpi against tests/data/render/tiny_sample1.png;
regenerate it (after a deliberate change of the drawing) with
``FSBENCH_REGENERATE_RENDER=1 python -m pytest -q tests/test_render.py -k reference`` and look at it.
"""

from __future__ import annotations

import copy
import io
import json
import logging
import math
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from matplotlib.testing.compare import compare_images
from PIL import Image

from cli.main import main
from fsbench import plots, render
from fsbench.errors import DataError
from fsbench.eval.profiles import load_profile
from fsbench.gt.build import build_gt
from fsbench.runs import Workspace, import_run
from tests.helpers.hand_map import expansion_doc, straight
from tests.helpers.tiny_world import tiny_tables, write_tiny_dataroot

REFERENCE = Path(__file__).parent / "data" / "render" / "tiny_sample1.png"
SAMPLES = ["sample-0", "sample-1", "sample-2"]
YAW = math.pi / 2
STEPS, MODES = 12, 3
PROBS = [0.6, 0.3, 0.1]
FORESIGHT = load_profile("foresight")


def _tables() -> dict:
    tables = tiny_tables()
    q = [math.cos(YAW / 2), 0.0, 0.0, math.sin(YAW / 2)]
    for pose in tables["ego_pose"]:
        pose["rotation"] = q
    for ann in tables["sample_annotation"]:
        ann["attribute_tokens"] = ann["attribute_tokens"][:1]  # the devkit evaluation allows one attribute
    return tables


# two lanes, as a map expansion v1.3 file: lane 0 the polyline (90, 201) -> (125, 201) -> (140, 215) (two
# straight arcline paths), lane 1 the line (98, 170) -> (98, 240); drawn 3.5 m wide
LANES = expansion_doc({"lane-0": [straight(90.0, 201.0, 0.0, 35.0),
                                  straight(125.0, 201.0, math.atan2(14.0, 15.0), math.hypot(15.0, 14.0))],
                       "lane-1": [straight(98.0, 170.0, math.pi / 2, 70.0)]})


def _box(sample: str, name: str, xy: tuple[float, float], score: float, yaw: float = 0.0,
         speed: tuple[float, float] = (0.0, 0.0)) -> dict:
    size = {"car": [1.9, 4.5, 1.7], "truck": [2.5, 8.0, 3.0], "barrier": [2.0, 0.5, 1.0],
            "pedestrian": [0.7, 0.7, 1.8]}[name]
    trajs = [[[xy[0] + speed[0] * (m + 1) * (s + 1) / 2, xy[1] + speed[1] * (s + 1) / 2 + m * 0.5 * (s + 1) / 2]
              for s in range(STEPS)] for m in range(MODES)]
    return {"sample_token": sample, "translation": [xy[0], xy[1], 0.9], "size": size,
            "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], "velocity": list(speed),
            "detection_name": name, "detection_score": score, "attribute_name": "", "trajs": trajs,
            "trajs_prob": PROBS}


BOXES = {
    "sample-0": [_box("sample-0", "car", (110.3, 201.1), 0.9, speed=(10.0, 0.0)),
                 _box("sample-0", "truck", (120.0, 230.0), 0.6, yaw=YAW, speed=(0.0, 5.0)),
                 _box("sample-0", "barrier", (104.0, 210.0), 0.2)],
    "sample-1": [_box("sample-1", "car", (115.2, 201.0), 0.85, speed=(10.0, 0.0)),
                 _box("sample-1", "pedestrian", (105.6, 195.1), 0.7, speed=(1.0, 0.0))],
    "sample-2": [_box("sample-2", "car", (120.1, 201.0), 0.8, speed=(10.0, 0.0))],
}


def _submission(forecasts: bool = True) -> dict:
    results = copy.deepcopy(BOXES)
    if not forecasts:
        for boxes in results.values():
            for b in boxes:
                del b["trajs"], b["trajs_prob"]
    return {"meta": {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
                     "use_external": False, "forecast_frame": "global"}, "results": results}


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("render")
    data, work = write_tiny_dataroot(root / "data", tables=_tables()), root / "work"
    (data / "maps" / "expansion").mkdir(parents=True)
    (data / "maps" / "expansion" / "boston-seaport.json").write_text(json.dumps(LANES))
    build_gt(data, "v1.0-mini", "mini_val", work)
    (root / "tiny.json").write_text(json.dumps(_submission()))
    (root / "boxes.json").write_text(json.dumps(_submission(forecasts=False)))
    res = CliRunner().invoke(main, ["score", "--work", str(work), "--pred", str(root / "tiny.json"), "--name", "tiny",
                                    "--no-breakdowns"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    import_run(work, "boxes", root / "boxes.json")
    return work


def _job(work: Path, run: str = "tiny", **kw: object) -> render.RenderJob:
    options = {k: kw.pop(k) for k in ("all_boxes", "range_m", "dpi") if k in kw}
    return render.RenderJob(work, run, render.Selection(**kw), render.RenderOptions(FORESIGHT, **options))


def _gid(fig, gid: str):
    (found,) = [c for ax in fig.axes for c in ax.get_children() if c.get_gid() == gid]
    return found


def _legend_texts(fig) -> list[str]:
    return [t.get_text() for lg in fig.legends for t in lg.get_texts()]


def _run(args: list[str]):
    return CliRunner().invoke(main, ["render", *args])


# ---------------------------------------------------------------------------- pure functions
def test_to_ego_and_box_polygons() -> None:
    np.testing.assert_allclose(render.to_ego(np.array([[110.0, 201.0]]), np.array([100.0, 200.0]), YAW),
                               [[1.0, -10.0]], atol=1e-12)
    corners = render.box_polygons(np.array([[110.0, 201.0]]), np.array([4.0]), np.array([2.0]), np.array([0.0]),
                                  np.array([100.0, 200.0]), YAW)
    # heading +x global = -y in the ego frame: the front edge is 2 m to the right of the centre
    np.testing.assert_allclose(corners[0], [[2.0, -12.0], [0.0, -12.0], [0.0, -8.0], [2.0, -8.0]], atol=1e-12)
    np.testing.assert_allclose(plots.heading_ticks(corners)[0], [[1.0, -10.0], [1.0, -12.0]], atol=1e-12)


def test_polylines_stop_at_the_last_valid_step() -> None:
    start = np.array([[0.0, 0.0], [5.0, 5.0]])
    steps = np.array([[[1.0, 0.0], [2.0, 0.0], [np.nan, np.nan]], [[np.nan, np.nan], [9.0, 9.0], [7.0, 7.0]]])
    valid = np.array([[True, True, False], [False, False, False]])
    np.testing.assert_array_equal(render.polylines(start, steps, valid),
                                  [[[0, 0], [1, 0], [2, 0], [2, 0]], [[5, 5], [5, 5], [5, 5], [5, 5]]])
    assert render.polylines(start, steps).shape == (2, 4, 2)


def test_lane_pieces_window_and_width() -> None:
    a = np.array([[0.0, 0.0], [100.0, 100.0], [-60.0, 0.0]])
    b = np.array([[10.0, 0.0], [120.0, 100.0], [60.0, 0.0]])  # the second lies outside a 50 m window
    quads, lines = render.lane_pieces(a, b, np.array([4.0, 4.0, 2.0]), 50.0)
    np.testing.assert_allclose(quads[0], [[0, 2], [10, 2], [10, -2], [0, -2]])
    np.testing.assert_allclose(quads[1], [[-60, 1], [60, 1], [60, -1], [-60, -1]])
    np.testing.assert_array_equal(lines, [[[0, 0], [10, 0]], [[-60, 0], [60, 0]]])


def test_visual_encodings() -> None:
    np.testing.assert_allclose(plots.mode_alpha(np.array([[3.0, 1.0], [0.0, 0.0]])),
                               [[0.15 + 0.85 * 0.75, 0.15 + 0.85 * 0.25], [0.575, 0.575]])
    np.testing.assert_allclose(plots.score_alpha(np.array([0.0, 0.5, 2.0])), [0.3, 0.65, 1.0])
    assert [plots.scale_bar_m(r) for r in (50.0, 30.0, 100.0, 7.0)] == [10.0, 5.0, 20.0, 1.0]


# ---------------------------------------------------------------------------- frames and figures
def test_frame_of_sample_0_by_hand(world: Path) -> None:
    job = _job(world, sample="sample-0")
    (row,) = job.rows
    f = job.frame(int(row))
    centres = f.gt_corners.mean(axis=1)
    car = int(np.argmin(np.linalg.norm(centres - [1.0, -10.0], axis=1)))
    np.testing.assert_allclose(centres[car], [1.0, -10.0], atol=1e-9)
    np.testing.assert_allclose(f.gt_future[car, :4], [[1, -10], [1, -15], [1, -20], [1, -20]], atol=1e-9)
    assert len(f.gt_corners) == 2 and f.gt_evaluated.all()  # the car and the pedestrian (the animal is in sample 2)
    assert len(f.pred_corners) == 2  # the barrier (score 0.2) is under the gate
    assert f.pred_class.tolist() == [0, 1]  # car, truck (DETECTION_CLASSES indices: colours 0 and 1)
    np.testing.assert_allclose(f.pred_score, [0.9, 0.6])
    assert f.modes is not None and f.modes.shape == (2, MODES, STEPS + 1, 2)
    np.testing.assert_allclose(f.modes[:, :, 0], np.repeat(f.pred_corners.mean(axis=1)[:, None], MODES, axis=1),
                               atol=1e-9)
    np.testing.assert_allclose(f.modes[0, 0, -1], render.to_ego(np.array([110.3 + 60.0, 201.1]),
                                                                np.array([100.0, 200.0]), YAW), atol=1e-9)
    np.testing.assert_allclose(f.mode_prob, [PROBS, PROBS])
    assert f.matched.tolist() == [True, False] and f.false_positive.tolist() == [False, True]
    assert int(f.missed.sum()) == 1 and centres[f.missed][0] == pytest.approx([-5.0, -5.0])  # the pedestrian
    np.testing.assert_allclose(f.links[0], [f.pred_corners[0].mean(axis=0), [1.0, -10.0]], atol=1e-9)
    assert len(f.lane_quads) == len(f.lane_lines) == 3  # two segments of lane 0, one of lane 1
    everything = _job(world, sample="sample-0", all_boxes=True).frame(int(row))
    assert len(everything.pred_corners) == 3 and everything.false_positive.tolist() == [False, True, True]


def test_figure_before_saving(world: Path) -> None:
    job = _job(world, sample="sample-0")
    fig = job.figure(int(job.rows[0]))
    (ax,) = fig.axes
    title = ax.get_title(loc="left")
    assert title.splitlines() == [
        "run tiny, scene-0103, sample 1 of 3 (index_in_scene 0): t = 0.0 s, timestamp 1533000000000000 µs",
        "profile foresight: 2 of the sample's 3 run boxes drawn (score >= 0.35)",
        "ground truth: 2 boxes, 2 evaluated; 1 missed; drawn boxes: 1 matched, 1 false positives (TP threshold 2 m)"]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x forward (m)", "y left (m)")
    assert ax.get_xlim() == (-50.0, 50.0) and ax.get_ylim() == (-50.0, 50.0) and ax.get_aspect() == 1.0
    assert _legend_texts(fig) == [
        "ego vehicle (origin)", "ground truth, evaluated", "ground truth, not evaluated", "ground-truth future",
        "forecast mode (opacity: probability x score)", "lane", "matched (true positive)", "missed ground truth",
        "false positive", "car", "truck"]
    counts = {gid: len(_gid(fig, gid).get_paths()) for gid in ("pred-boxes", "gt-boxes", "gt-futures", "forecast-modes",
                                                              "lane-surface")}
    assert counts == {"pred-boxes": 2, "gt-boxes": 2, "gt-futures": 2, "forecast-modes": 2 * MODES, "lane-surface": 3}
    assert len(_gid(fig, "matched").get_offsets()) == 1 and len(_gid(fig, "false-positives").get_offsets()) == 1
    assert len(_gid(fig, "missed").get_offsets()) == 1
    alphas = _gid(fig, "forecast-modes").get_colors()[:, 3]
    by_prob = 0.15 + 0.85 * np.array(PROBS)
    np.testing.assert_allclose(alphas, np.concatenate([by_prob * (0.3 + 0.7 * 0.9), by_prob * (0.3 + 0.7 * 0.6)]))
    assert "10 m" in [t.get_text() for t in _texts(ax)]  # the scale bar


def test_blitted_frames_equal_full_draws(world: Path, tmp_path: Path) -> None:
    """Frame after frame only the changing artists are redrawn over a saved background: the
    second frame must equal a full draw of it (a changing artist left in the background shows)."""
    job = _job(world, scene="scene-0103")
    first, second = (job.frame(int(s)) for s in job.rows[:2])
    job.plot.png(first)  # (makes the background)
    blit, full = tmp_path / "blit.png", tmp_path / "full.png"
    blit.write_bytes(job.plot.png(second))
    full.write_bytes(plots.png_bytes(job.plot.draw(second), keep=True))
    assert compare_images(str(full), str(blit), tol=0.05) is None


def _texts(artist) -> list:
    from matplotlib.text import Text

    out = [artist] if isinstance(artist, Text) else []
    for child in artist.get_children():
        out += _texts(child)
    return out


def test_png_bytes_are_deterministic(world: Path) -> None:
    a, b = _job(world, sample="sample-1"), _job(world, sample="sample-1")
    assert a.png(int(a.rows[0])) == b.png(int(b.rows[0]))


def test_reference_image(world: Path, tmp_path: Path) -> None:
    job = _job(world, sample="sample-1", dpi=40)
    png = job.png(int(job.rows[0]))
    if os.environ.get("FSBENCH_REGENERATE_RENDER") == "1":
        REFERENCE.parent.mkdir(parents=True, exist_ok=True)
        REFERENCE.write_bytes(png)
        pytest.skip(f"regenerated {REFERENCE}")
    assert REFERENCE.is_file(), "no reference image: regenerate it (module docstring)"
    actual = tmp_path / "actual.png"
    actual.write_bytes(png)
    assert compare_images(str(REFERENCE), str(actual), tol=2.0) is None


# ---------------------------------------------------------------------------- the command
def test_scene_frames_and_gif(world: Path) -> None:
    res = _run(["--work", str(world), "--run", "tiny", "--scene", "scene-0103"])
    assert res.exit_code == 0, res.output
    folder = Workspace(world).renders("tiny")
    assert f"wrote 3 PNGs and scene-0103.gif to {folder}" in res.output
    pngs = sorted(folder.glob("*.png"))
    assert [p.name for p in pngs] == [f"scene-0103_{i:03d}_sample-{i}.png" for i in range(3)]
    with Image.open(pngs[0]) as im:
        assert im.size == (1020, 740)
    with Image.open(folder / "scene-0103.gif") as gif:
        assert gif.n_frames == 3 and gif.info["duration"] == 500 and gif.info["loop"] == 0
    assert not list(folder.glob(".*"))  # no temporary files left


def test_sample_into_out(world: Path, tmp_path: Path) -> None:
    out = tmp_path / "pictures"
    res = _run(["--work", str(world), "--run", "tiny", "--sample", "sample-2", "--out", str(out), "--range-m", "20",
                "--all-boxes", "--dpi", "30"])
    assert res.exit_code == 0, res.output
    (png,) = out.iterdir()
    assert png.name == "scene-0103_002_sample-2.png"
    with Image.open(png) as im:
        assert im.size == (306, 222)


def test_run_without_forecasts_and_not_scored(world: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        job = _job(world, "boxes", sample="sample-0")
    text = caplog.text
    assert "run boxes has no forecasts (trajs, trajs_prob): drawing its boxes only" in text
    assert ("run boxes was not scored under profile foresight" in text
            and f"`fsbench score --work {world} --runs boxes --profile foresight` adds them" in text)
    f = job.frame(int(job.rows[0]))
    assert f.modes is None and f.matched is None and len(f.pred_corners) == 2
    fig = job.figure(int(job.rows[0]))
    assert "matched (true positive)" not in _legend_texts(fig) and "forecast mode (opacity: probability x score)" not in \
        _legend_texts(fig)
    assert len(_gid(fig, "forecast-modes").get_paths()) == 0


def test_lanes_come_from_the_lane_graph(world: Path) -> None:
    job = _job(world, sample="sample-0")
    lines = job.frame(int(job.rows[0])).lane_lines
    # the three straight pieces of the two lanes, one segment each (runs of one heading merged), ego frame
    assert lines is not None and len(lines) == 3
    np.testing.assert_allclose(sorted(np.round(np.abs(lines[:, 1] - lines[:, 0]).sum(axis=1), 9)),
                               [29.0, 35.0, 70.0], atol=1e-6)


def test_no_lane_graph(world: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    meta_path = world / "gt" / "meta.json"
    original = meta_path.read_bytes()
    meta = json.loads(original)
    meta["map"] = None  # as build-gt writes it for a dataroot without maps/expansion
    meta_path.write_text(json.dumps(meta))
    try:
        with caplog.at_level(logging.WARNING):
            job = _job(world, scene="scene-0103")
        assert caplog.text.count("drawing no lanes") == 1
        assert f"no lane graph in {world / 'gt' / 'map'} for 1 scene(s)" in caplog.text
        assert job.frame(int(job.rows[0])).lane_quads is None
        assert "lane" not in _legend_texts(job.figure(int(job.rows[0])))
    finally:
        meta_path.write_bytes(original)


def test_worst(world: Path, tmp_path: Path) -> None:
    from fsbench.eval.samples import worst_samples

    path = Workspace(world).score("tiny", "foresight") / "samples.parquet"  # written by every score
    ranked = worst_samples(pq.read_table(path), 2)
    scene = {"sample-0": "000", "sample-1": "001", "sample-2": "002"}
    out = tmp_path / "worst"
    res = _run(["--work", str(world), "--run", "tiny", "--worst", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.iterdir()) == [f"worst{k + 1:03d}_scene-0103_{scene[t]}_{t}.png"
                                                     for k, t in enumerate(ranked)]
    real = path.read_bytes()
    path.unlink()
    try:
        res = _run(["--work", str(world), "--run", "tiny", "--worst", "2", "--out", str(out)])
        assert res.exit_code == 1
        assert res.output.strip() == (f"Error: {path} does not exist: --worst ranks the samples by the run's "
                                      f"per-sample scores; run `fsbench score --work {world} --runs tiny --profile "
                                      "foresight` first")
    finally:
        path.write_bytes(real)


@pytest.mark.parametrize(("args", "message"), [
    (["--sample", "nope"], ("Error: --sample 'nope' is not a sample of {gt}/samples.parquet (split mini_val, 3 "
                            "samples: its sample_token column); or draw a whole scene with --scene NAME, scenes: "
                            "scene-0103")),
    (["--scene", "scene-9999"], ("Error: --scene 'scene-9999' is not a scene of {gt}/samples.parquet (split "
                                 "mini_val); its scenes: scene-0103 (the scene_name column)")),
    (["--run", "ghost", "--scene", "scene-0103"], ("Error: {work}/runs/ghost does not exist; runs under {work}/runs: "
                                                   "boxes, tiny (import one with --pred FILE --name NAME)")),
    ([], "Error: pass exactly one of --sample TOKEN, --scene NAME, --worst N"),
    (["--sample", "sample-0", "--scene", "scene-0103"], "Error: pass exactly one of --sample TOKEN, --scene NAME"),
    (["--scene", "scene-0103", "--profile", "nope"], "Error: unknown profile 'nope'"),
])
def test_bad_input(world: Path, args: list[str], message: str) -> None:
    base = ["--work", str(world)] + ([] if "--run" in args else ["--run", "tiny"])
    res = _run(base + args)
    assert res.exit_code != 0
    lines = [line for line in res.output.splitlines() if line.startswith("Error")]
    assert len(lines) == 1 and lines[0].startswith(message.format(gt=world / "gt", work=world)), res.output


def test_out_is_a_file(world: Path, tmp_path: Path) -> None:
    out = tmp_path / "file.png"
    out.write_bytes(b"x")
    res = _run(["--work", str(world), "--run", "tiny", "--sample", "sample-0", "--out", str(out)])
    assert res.exit_code == 1
    assert res.output.strip() == (f"Error: --out {out}: a file is in the way; give a directory (default "
                                  f"{world}/renders/tiny)")
    assert out.read_bytes() == b"x"


def test_stale_scores_are_refused(world: Path) -> None:
    folder = Workspace(world).score("tiny", "foresight")
    path = folder / "matches.parquet"
    original = path.read_bytes()
    table = pq.read_table(io.BytesIO(original))
    bad = table.set_column(table.schema.get_field_index("pred_index"), "pred_index",
                           pa.array(np.full(table.num_rows, 99), pa.int64()))
    pq.write_table(bad, path)
    try:
        with pytest.raises(DataError, match="does not fit run tiny and WORK/gt"):
            _job(world, sample="sample-0")
    finally:
        path.write_bytes(original)
