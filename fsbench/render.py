"""``fsbench render``: bird's-eye pictures of what a run saw and forecast.

Each selected sample (``--sample TOKEN``; every sample of ``--scene NAME`` in time order; the
``--worst N`` samples of the run's per-sample scores) becomes one PNG in the sample's ego frame
(the LIDAR_TOP key frame's ego pose of WORK/gt/samples.parquet: x forward, y left, metres): the
lanes of the HD map (WORK/gt/map), the ego, the ground-truth boxes (WORK/gt/boxes.parquet) with
their futures, the run's boxes above the profile's score gate with their forecast modes, and the
matched / missed / false-positive marks of the run's scores under the profile
(WORK/scores/PROFILE/NAME/matches.parquet, at the profile's TP threshold). ``--scene`` adds an
animated GIF of the scene. One figure (:class:`fsbench.plots.BevPlot`) serves every frame: only
the data of its collections change.

Everything is read and checked before anything is drawn, and drawn before anything is written;
each file is then written atomically into OUT (default WORK/renders/NAME/), where renders of
earlier commands stay (the same sample drawn again replaces its file).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any, Final

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from fsbench import plots
from fsbench.errors import ConfigError, DataError
from fsbench.eval.detection.evaluate import gt_keep
from fsbench.eval.ground_truth import EvalGroundTruth, load_ground_truth
from fsbench.eval.profiles import Agents, Profile
from fsbench.geometry import box_corners_2d, quaternion_to_yaw, rotate_2d
from fsbench.io.atomic import atomic_write_bytes
from fsbench.io.parquet import read_table
from fsbench.map.graph import LaneGraph
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.predict.runner import lane_maps
from fsbench.runs import Predictions, Workspace, current_scores, read_run
from fsbench.runs.workspace import make_dirs, workspace
from fsbench.timing import stopwatch
from fsbench.typing import BoolArray, FloatArray, IntArray

log = logging.getLogger(__name__)

DEFAULT_RANGE_M: Final[float] = 50.0
"""Half the side of the square window around the ego (metres)."""
FRAME_S: Final[float] = 0.5
"""Seconds per frame of a scene's GIF: the 2 Hz key frames in real time."""
NAMES_LISTED: Final[int] = 5
"""Scene names an error message lists."""


# ---------------------------------------------------------------------------- geometry (pure)
def to_ego(xy: FloatArray, ego_xy: FloatArray, ego_yaw: float) -> FloatArray:
    """Global points (..., 2) in the ego frame of a pose at ``ego_xy`` (2,) heading ``ego_yaw``:
    p_ego = R(-yaw) (p - t), x forward, y left (a bird's-eye projection: pitch and roll ignored)."""
    return rotate_2d(np.asarray(xy, dtype=np.float64) - ego_xy, -ego_yaw)


def box_polygons(xy: FloatArray, length: FloatArray, width: FloatArray, yaw: FloatArray, ego_xy: FloatArray,
                 ego_yaw: float) -> FloatArray:
    """Ego-frame corners (N, 4, 2) (front-left, front-right, rear-right, rear-left) of boxes with
    global centres ``xy`` (N, 2), lengths and widths (N,) and global headings ``yaw`` (N,)."""
    return box_corners_2d(to_ego(xy, ego_xy, ego_yaw), length, width, np.asarray(yaw) - ego_yaw)


def polylines(start: FloatArray, steps: FloatArray, valid: BoolArray | None = None) -> FloatArray:
    """(N, T + 1, 2): each start (N, 2) followed by its steps (N, T, 2). A step that is not
    ``valid`` (N, T) repeats the last valid point before it (the start when there is none), so
    the line ends at the last valid step: point_t = p_(max {u <= t : valid_u}), valid_0 = True."""
    pts = np.concatenate([start[:, None, :], steps], axis=1)
    if valid is None:
        return pts
    ok = np.concatenate([np.ones((len(start), 1), dtype=bool), np.asarray(valid, dtype=bool)], axis=1)
    last = np.maximum.accumulate(np.where(ok, np.arange(ok.shape[1]), 0), axis=1)
    return np.take_along_axis(pts, last[:, :, None], axis=1)


def lane_pieces(a: FloatArray, b: FloatArray, width: FloatArray, range_m: float) -> tuple[FloatArray, FloatArray]:
    """Lane surface quads (K, 4, 2) and centre-line segments (K, 2, 2) of the centre-line segments
    ``a`` -> ``b`` ((L, 2) each, ego frame; lane widths (L,)) whose bounding box reaches into the
    window |x|, |y| <= range_m + w / 2. quad = (a + n w/2, b + n w/2, b - n w/2, a - n w/2),
    n the unit left normal of b - a."""
    reach = (range_m + 0.5 * width)[:, None]
    keep = ((np.maximum(a, b) >= -reach) & (np.minimum(a, b) <= reach)).all(axis=1)
    a, b, half = a[keep], b[keep], 0.5 * width[keep]
    d = b - a
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.maximum(np.linalg.norm(d, axis=1), 1e-12)[:, None]
    off = normal * half[:, None]
    return np.stack([a + off, b + off, b - off, a - off], axis=1), np.stack([a, b], axis=1)


LANE_WIDTH_M: Final[float] = 3.5
"""Width lanes are drawn with (a map expansion's lanes carry no width)."""


@dataclasses.dataclass(frozen=True)
class LaneSegments:
    """Every centre-line segment of a lane graph (global frame)."""

    a: FloatArray  # (L, 2) start
    b: FloatArray  # (L, 2) end
    width: FloatArray  # (L,) the lane's width (m)


def lane_segments(graph: LaneGraph) -> LaneSegments:
    """The centre-line segments of every lane of ``graph``: consecutive poses of one lane, runs of
    segments of the same direction (within 1e-6 rad) merged into one, zero-length ones dropped."""
    xy, lane = graph.poses[:, :2], graph.lane_tokens[graph.pose_node]
    d = xy[1:] - xy[:-1]
    keep = (lane[1:] == lane[:-1]) & (np.hypot(d[:, 0], d[:, 1]) > 1e-9)
    a, b, seg_lane = xy[:-1][keep], xy[1:][keep], lane[:-1][keep]
    heading = np.arctan2(b[:, 1] - a[:, 1], b[:, 0] - a[:, 0])
    # a segment starts a new run unless it continues the previous one (same lane, end = start, same heading)
    cont = np.zeros(len(a), dtype=bool)
    cont[1:] = ((seg_lane[1:] == seg_lane[:-1]) & (np.abs(np.angle(np.exp(1j * (heading[1:] - heading[:-1])))) < 1e-6)
                & (np.abs(a[1:] - b[:-1]).max(axis=1) < 1e-9))
    starts = np.flatnonzero(~cont)
    ends = np.concatenate([starts[1:], [len(a)]]) - 1
    return LaneSegments(a[starts], b[ends], np.full(len(starts), LANE_WIDTH_M))


# ---------------------------------------------------------------------------- options, result
@dataclasses.dataclass(frozen=True)
class RenderOptions:
    """How to draw: the profile (score gate, TP threshold, evaluated ground truth), the window,
    whether every box is drawn (not only those passing the gate), the PNGs' resolution."""

    profile: Profile
    range_m: float = DEFAULT_RANGE_M
    all_boxes: bool = False
    dpi: int = plots.DPI

    def __post_init__(self) -> None:
        if not (np.isfinite(self.range_m) and 1.0 <= self.range_m <= 1000.0):
            raise ConfigError(f"--range-m must be between 1 and 1000 m, got {self.range_m}")
        if not 10 <= self.dpi <= 600:
            raise ConfigError(f"--dpi must be between 10 and 600, got {self.dpi}")


@dataclasses.dataclass
class RenderResult:
    run: str
    folder: Path
    files: list[Path]  # the PNGs, in drawing order
    gif: Path | None  # --scene: the animation
    sample_tokens: list[str]
    seconds: float  # the whole render
    draw_seconds: float  # drawing and encoding the frames (and the GIF)


@dataclasses.dataclass(frozen=True)
class Selection:
    """Which samples to draw: exactly one of a token, a scene name, or the N worst."""

    sample: str | None = None
    scene: str | None = None
    worst: int | None = None

    def __post_init__(self) -> None:
        given = [o for o, v in (("--sample", self.sample), ("--scene", self.scene), ("--worst", self.worst))
                 if v is not None]
        if len(given) != 1:
            raise ConfigError("pass exactly one of --sample TOKEN, --scene NAME, --worst N"
                              + (f" (got {', '.join(given)})" if given else ""))
        if self.worst is not None and self.worst < 1:
            raise ConfigError(f"--worst must be >= 1, got {self.worst}")


# ---------------------------------------------------------------------------- inputs
def _listing(names: list[str]) -> str:
    shown = ", ".join(names[:NAMES_LISTED])
    return f"{shown}, ... ({len(names)} in all)" if len(names) > NAMES_LISTED else shown


def _select(ws: Workspace, samples: pd.DataFrame, sel: Selection, run: str, profile: str) -> tuple[IntArray, str]:
    """Rows of ``samples`` to draw (in drawing order) and what they are ('sample', 'scene', 'worst')."""
    tokens = samples["sample_token"].to_numpy(dtype=object)
    scenes = list(dict.fromkeys(samples["scene_name"].tolist()))
    split = ws.gt_meta.get("split", "?")
    if sel.scene is not None:
        rows = np.flatnonzero(samples["scene_name"].to_numpy(dtype=object) == sel.scene)
        if not len(rows):
            raise DataError(f"--scene {sel.scene!r} is not a scene of {ws.gt_samples} (split {split}); its scenes: "
                            f"{_listing(scenes)} (the scene_name column)")
        order = np.lexsort((samples["timestamp"].to_numpy()[rows], samples["index_in_scene"].to_numpy()[rows]))
        return rows[order], "scene"
    wanted = [sel.sample] if sel.sample is not None else _worst_tokens(ws, run, profile, int(sel.worst or 0))
    pos = pa.compute.index_in(pa.array(wanted, pa.string()), value_set=pa.array(tokens.tolist(), pa.string()))
    if pos.null_count:
        bad = next(t for t, p in zip(wanted, pos.to_pylist()) if p is None)
        if sel.sample is not None:
            raise DataError(f"--sample {bad!r} is not a sample of {ws.gt_samples} (split {split}, {len(tokens)} "
                            f"samples: its sample_token column); or draw a whole scene with --scene NAME, scenes: "
                            f"{_listing(scenes)}")
        raise DataError(f"{ws.score(run, profile) / 'samples.parquet'} ranks sample {bad!r}, which is not in "
                        f"{ws.gt_samples}; rescore: `fsbench score --work {ws.root} --runs {run} --profile {profile}`")
    return pos.to_numpy(zero_copy_only=False).astype(np.int64), "sample" if sel.sample is not None else "worst"


def _worst_tokens(ws: Workspace, run: str, profile: str, n: int) -> list[str]:
    """The ``n`` worst samples of WORK/scores/PROFILE/NAME/samples.parquet (``fsbench.eval.samples.worst_samples``)."""
    path = ws.score(run, profile) / "samples.parquet"
    hint = f"run `fsbench score --work {ws.root} --runs {run} --profile {profile}`"
    if not path.is_file():
        raise DataError(f"{path} does not exist: --worst ranks the samples by the run's per-sample scores; {hint} "
                        "first")
    folder, _ = current_scores(ws, run, profile)
    path = folder / "samples.parquet"
    try:
        from fsbench.eval.samples import worst_samples
    except ImportError:
        raise ConfigError("--worst needs the per-sample scores (fsbench.eval.samples), which this fsbench lacks; "
                          "use --sample TOKEN or --scene NAME") from None
    return [str(t) for t in worst_samples(read_table(path, hint=hint), n)]


@dataclasses.dataclass(frozen=True)
class Marks:
    """The detection matching of the run's scores at the profile's TP threshold."""

    tp: BoolArray  # (P,) a true positive
    fp: BoolArray  # (P,) an evaluated prediction that is not a true positive
    gt_row: IntArray  # (P,) the matched row of gt/boxes.parquet, -1
    gt_matched: BoolArray  # (N,) ground truth matched by some prediction
    threshold_m: float


def read_marks(ws: Workspace, run: str, profile: Profile, pred: Predictions, pred_gt_sample: IntArray,
               gt: EvalGroundTruth) -> Marks | None:
    """The run's matches under ``profile`` (WORK/scores/PROFILE/NAME/matches.parquet) at the TP
    threshold of its detection config; None (and a warning) when the run was not scored there, None
    under a profile of given ground-truth agents (nothing matched).
    ``pred_gt_sample`` (P,): each prediction's row of WORK/gt/samples.parquet (-1: none)."""
    if profile.forecast is not None and profile.forecast.agents is Agents.GT_AGENTS:
        return None  # given ground-truth agents: nothing is matched, no marks
    folder = ws.score(run, profile.name)
    path = folder / "matches.parquet"
    rescore = f"`fsbench score --work {ws.root} --runs {run} --profile {profile.name}`"
    if not path.is_file():
        log.warning("run %s was not scored under profile %s (no %s): drawing without matched / missed / false-positive "
                    "marks; %s adds them", run, profile.name, path, rescore)
        return None
    folder, meta = current_scores(ws, run, profile.name)  # of the run and WORK/gt as they are (else: rescore)
    path = folder / "matches.parquet"
    ths, tp_th = meta.get("matches_thresholds_m"), profile.detection.dist_th_tp_m
    if not isinstance(ths, list) or tp_th not in ths:
        raise DataError(f"{folder / 'meta.json'}: matches_thresholds_m {ths!r} lacks the TP threshold {tp_th:g} m of "
                        f"profile {profile.name}; rescore: {rescore}")
    t = read_table(path, hint=f"rescore: {rescore}", columns=["pred_index", "sample_token", "is_tp", "gt_row"])
    k, width = ths.index(tp_th), len(ths)

    def fixed(name: str) -> np.ndarray:
        values = t.column(name).combine_chunks().flatten().to_numpy(zero_copy_only=False)
        return values.reshape(-1, width)[:, k] if len(values) == t.num_rows * width else np.zeros(0)

    idx = t.column("pred_index").to_numpy().astype(np.int64)
    is_tp, row = fixed("is_tp").astype(bool), fixed("gt_row").astype(np.int64)
    stale = DataError(f"{path} does not fit run {run} and WORK/gt (scored before one of them changed); rescore: "
                      f"{rescore}")
    if len(is_tp) != len(idx) or (len(idx) and (idx.min() < 0 or idx.max() >= len(pred))):
        raise stale
    tokens = np.asarray(pred.sample_tokens, dtype=object)[pred.sample[idx]]
    if not np.array_equal(tokens, t.column("sample_token").to_numpy(zero_copy_only=False).astype(object)):
        raise stale
    hit = is_tp & (row >= 0)
    if (row[hit] >= len(gt.sample)).any() or (gt.sample[row[hit]] != pred_gt_sample[idx[hit]]).any():
        raise stale
    tp, fp = np.zeros(len(pred), dtype=bool), np.zeros(len(pred), dtype=bool)
    tp[idx[hit]] = True
    fp[idx[~hit]] = True
    gt_row = np.full(len(pred), -1, dtype=np.int64)
    gt_row[idx[hit]] = row[hit]
    matched = np.zeros(len(gt.sample), dtype=bool)
    matched[row[hit]] = True
    return Marks(tp, fp, gt_row, matched, float(tp_th))


# ---------------------------------------------------------------------------- the job
class RenderJob:
    """Everything needed to draw the selected samples, read and checked: :meth:`frame` builds a
    sample's :class:`fsbench.plots.BevFrame`, :meth:`figure` draws it on the one shared figure."""

    def __init__(self, work: Path | Workspace, run: str, selection: Selection, options: RenderOptions) -> None:
        ws = self.ws = workspace(work)
        self.run, self.options, profile = run, options, options.profile
        ws.require_gt()
        folder, _ = ws.run_meta(run)  # a run that does not exist: the error lists the runs there
        samples = read_table(ws.gt_samples, hint=f"run `fsbench build-gt --work {ws.root}` first").to_pandas()
        self.samples = samples
        self.rows, self.kind = _select(ws, samples, selection, run, profile.name)
        with stopwatch(log, "render: reading the ground truth and the run"):
            self.gt = gt = load_ground_truth(ws)
            from fsbench.eval.forecast.selection import load_forecast_ground_truth

            fgt = load_forecast_ground_truth(ws, gt)
            self.pred, run_meta = read_run(ws, run)
        pred = self.pred
        self.evaluated = gt_keep(gt, profile.detection)
        self.gt_future, self.gt_future_valid = fgt.future_xy, fgt.future_valid
        self.gt_yaw = quaternion_to_yaw(gt.rotation)
        self.gt_order = np.argsort(gt.sample, kind="stable")
        self.gt_bounds = np.searchsorted(gt.sample[self.gt_order], np.arange(len(samples) + 1))

        pos = pc.index_in(pa.array(pred.sample_tokens, pa.string()), value_set=gt.sample_tokens)
        self.pred_gt_sample = pos.fill_null(-1).to_numpy(zero_copy_only=False).astype(np.int64)[pred.sample]
        self.marks = read_marks(ws, run, profile, pred, self.pred_gt_sample, gt)
        cfg = profile.forecast
        if options.all_boxes or cfg is None:
            shown = np.ones(len(pred), dtype=bool)
        else:
            from fsbench.eval.filters import passes_gate

            shown = passes_gate(pred.score, cfg)
        wanted = np.zeros(len(samples) + 1, dtype=bool)
        wanted[self.rows] = True
        rows = np.flatnonzero(shown & wanted[self.pred_gt_sample])  # (a sample of -1 hits the spare last slot)
        self.p_rows = p_rows = rows[np.argsort(self.pred_gt_sample[rows], kind="stable")]
        self.p_bounds = np.searchsorted(self.pred_gt_sample[p_rows], np.arange(len(samples) + 1))
        self.pred_yaw = quaternion_to_yaw(pred.rotation[p_rows])
        self.trajs: FloatArray | None = None
        self.mode_prob: FloatArray | None = None
        if pred.trajs is None or pred.trajs_prob is None:
            log.warning("run %s has no forecasts (trajs, trajs_prob): drawing its boxes only", run)
        else:
            from fsbench.eval.forecast.frames import to_global
            from fsbench.eval.forecast.frames import forecast_frame

            frame = forecast_frame(run_meta, str(folder / "meta.json"))
            self.trajs = to_global(pred.trajs[p_rows], frame, self.pred_gt_sample[p_rows], pred.translation[p_rows],
                                   fgt.to_sensor, fgt.sensor_origin)
            self.mode_prob = pred.trajs_prob[p_rows]
        self.ego_xy = samples[["ego_translation_x", "ego_translation_y"]].to_numpy(dtype=np.float64)
        self.ego_yaw = quaternion_to_yaw(samples[[f"ego_rotation_{c}" for c in "wxyz"]].to_numpy(dtype=np.float64))
        self.scene_t0 = samples.groupby("scene_token")["timestamp"].transform("min").to_numpy()
        self.scene_len = samples.groupby("scene_token")["timestamp"].transform("size").to_numpy()
        self.lanes = self._lanes()
        classes = np.unique(pred.detection_class[p_rows]).tolist()
        self.plot = plots.BevPlot(DETECTION_CLASSES, classes, options.range_m,
                                  lanes=any(v is not None for v in self.lanes.values()),
                                  marks=self.marks is not None, modes=self.trajs is not None, dpi=options.dpi)

    def _lanes(self) -> dict[str, LaneSegments | None]:
        """The lane segments of each selected sample's scene (None: no lane graph; said once)."""
        maps = lane_maps(self.ws)
        out: dict[str, LaneSegments | None] = {}
        segments: dict[str, LaneSegments] = {}  # per location
        missing = []
        for scene in dict.fromkeys(self.samples["scene_token"].to_numpy(dtype=object)[self.rows].tolist()):
            graph = maps.for_scene(scene)
            if graph is None:
                out[scene] = None
                missing.append(scene)
                continue
            if graph.map_name not in segments:
                segments[graph.map_name] = lane_segments(graph)
            out[scene] = segments[graph.map_name]
        if missing:
            log.warning("no lane graph in %s for %d scene(s), e.g. %s (build-gt found no DATAROOT/maps/expansion "
                        "file): drawing no lanes there", self.ws.gt_maps, len(missing), missing[0])
        return out

    @property
    def tokens(self) -> list[str]:
        return [str(t) for t in self.samples["sample_token"].to_numpy(dtype=object)[self.rows]]

    def file_names(self) -> list[str]:
        """One PNG name per selected sample: SCENE_INDEX_TOKEN.png (--worst: worstRANK_ first)."""
        s = self.samples
        names = [f"{scene}_{int(i):03d}_{tok}.png" for scene, i, tok in zip(
            s["scene_name"].to_numpy(dtype=object)[self.rows], s["index_in_scene"].to_numpy()[self.rows], self.tokens)]
        return [f"worst{r + 1:03d}_{n}" for r, n in enumerate(names)] if self.kind == "worst" else names

    def frame(self, s: int) -> plots.BevFrame:
        """The :class:`fsbench.plots.BevFrame` of the sample in row ``s`` of samples.parquet."""
        gt, pred, marks = self.gt, self.pred, self.marks
        ego_xy, ego_yaw = self.ego_xy[s], float(self.ego_yaw[s])
        g = self.gt_order[self.gt_bounds[s]:self.gt_bounds[s + 1]]
        gxy = gt.translation[g, :2]
        gt_corners = box_polygons(gxy, gt.size[g, 1], gt.size[g, 0], self.gt_yaw[g], ego_xy, ego_yaw)
        gt_future = polylines(to_ego(gxy, ego_xy, ego_yaw), to_ego(self.gt_future[g], ego_xy, ego_yaw),
                              self.gt_future_valid[g])
        k = np.arange(self.p_bounds[s], self.p_bounds[s + 1])
        p = self.p_rows[k]
        pxy = pred.translation[p, :2]
        pred_corners = box_polygons(pxy, pred.size[p, 1], pred.size[p, 0], self.pred_yaw[k], ego_xy, ego_yaw)
        modes = None
        if self.trajs is not None:
            m = self.trajs.shape[1]
            start = np.repeat(to_ego(pxy, ego_xy, ego_yaw), m, axis=0)
            modes = polylines(start, to_ego(self.trajs[k], ego_xy, ego_yaw).reshape(len(k) * m, -1, 2)).reshape(
                len(k), m, -1, 2)
        lanes = self.lanes.get(str(self.samples["scene_token"].iat[s]))
        quads = lines = None
        if lanes is not None:
            quads, lines = lane_pieces(to_ego(lanes.a, ego_xy, ego_yaw), to_ego(lanes.b, ego_xy, ego_yaw), lanes.width,
                                       self.options.range_m)
        evaluated = self.evaluated[g]
        tp = fp = missed = links = None
        if marks is not None:
            tp, fp, missed = marks.tp[p], marks.fp[p], evaluated & ~marks.gt_matched[g]
            links = np.stack([to_ego(pxy[tp], ego_xy, ego_yaw),
                              to_ego(gt.translation[marks.gt_row[p[tp]], :2], ego_xy, ego_yaw)], axis=1)
        return plots.BevFrame(
            title=self._title(s, len(p), int(np.sum(self.pred_gt_sample == s)), len(g), int(evaluated.sum()),
                              None if marks is None else (int(missed.sum()), int(tp.sum()), int(fp.sum()))),
            gt_corners=gt_corners, gt_evaluated=evaluated, gt_future=gt_future, pred_corners=pred_corners,
            pred_class=pred.detection_class[p], pred_score=pred.score[p], modes=modes,
            mode_prob=None if self.mode_prob is None else self.mode_prob[k], lane_quads=quads, lane_lines=lines,
            matched=tp, false_positive=fp, missed=missed, links=links)

    def _title(self, s: int, shown: int, total: int, n_gt: int, n_eval: int, marks: tuple[int, int, int] | None) -> str:
        """Three lines: run, scene, sample and time; the boxes drawn and the gate; the ground truth and the marks."""
        row = self.samples.iloc[s]
        profile, cfg = self.options.profile, self.options.profile.forecast
        t = (int(row["timestamp"]) - int(self.scene_t0[s])) / 1e6
        if self.options.all_boxes or cfg is None:
            gate = "every score"
        else:
            gate = f"score {'>=' if cfg.score_gate_inclusive else '>'} {cfg.score_gate:g}"
        i = int(row["index_in_scene"])
        head = (f"run {self.run}, {row['scene_name']}, sample {i + 1} of {int(self.scene_len[s])} (index_in_scene "
                f"{i}): t = {t:.1f} s, timestamp {int(row['timestamp'])} µs")
        lines = [head,
                 f"profile {profile.name}: {shown} of the sample's {total} run boxes drawn ({gate})",
                 f"ground truth: {n_gt} boxes, {n_eval} evaluated"]
        if marks is not None and self.marks is not None:
            lines[2] += (f"; {marks[0]} missed; drawn boxes: {marks[1]} matched, {marks[2]} false positives "
                         f"(TP threshold {self.marks.threshold_m:g} m)")
        else:
            lines[2] += f" (run not scored under {profile.name}: no marks)"
        return "\n".join(lines)

    def figure(self, s: int) -> Any:
        """The shared figure with the sample in row ``s`` drawn (the next call redraws it)."""
        return self.plot.draw(self.frame(s))

    def png(self, s: int) -> bytes:
        """The sample in row ``s`` drawn, as PNG bytes."""
        return self.plot.png(self.frame(s))


# ---------------------------------------------------------------------------- the command
def render(work: Path | Workspace, run: str, selection: Selection, options: RenderOptions,
           out: Path | None = None) -> RenderResult:
    """Draw the selected samples of run ``run`` and write them into ``out`` (default
    WORK/renders/NAME/): one PNG per sample, and for a scene an animated GIF (SCENE.gif)."""
    started = time.perf_counter()
    ws = workspace(work)
    folder = Path(out) if out is not None else ws.renders(run)
    if folder.exists() and not folder.is_dir():
        raise DataError(f"--out {folder}: a file is in the way; give a directory (default {ws.renders(run)})")
    job = RenderJob(ws, run, selection, options)
    t0 = time.perf_counter()
    pngs = [job.png(int(s)) for s in job.rows]
    gif = plots.gif_bytes(pngs, FRAME_S) if job.kind == "scene" else None
    draw_s = time.perf_counter() - t0
    log.info("render: %d frames drawn in %.2f s", len(pngs), draw_s)
    make_dirs(folder, "--out")
    files = [folder / name for name in job.file_names()]
    for path, png in zip(files, pngs):
        atomic_write_bytes(path, png)
    gif_path = None
    if gif is not None:
        gif_path = folder / f"{selection.scene}.gif"
        atomic_write_bytes(gif_path, gif)
    return RenderResult(run, folder, files, gif_path, job.tokens, time.perf_counter() - started, draw_s)
