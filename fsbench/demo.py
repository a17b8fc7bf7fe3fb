"""``fsbench demo``: the whole chain on a small synthetic world, ending in the ablation table.

synth (8 scenes x 40 samples, the ``strong`` simulated detector) -> build-gt (val) -> anchors
(6 modes) -> predict with ``cv`` (run ``baseline``, the paper's StreamPETR + CV), ``stationary``
and ``anchors`` on the detector's val submission -> score every run under the foresight profile
-> compare with ``baseline``. Everything goes under WORK: ``WORK/data`` (the dataroot),
``WORK/gt``, ``WORK/anchors``, ``WORK/runs``, ``WORK/scores``. WORK must be new, empty or a
previous demo's (marked by ``WORK/.fsbench-demo``): the demo never replaces the ground truth
and runs of a real work directory.

The anchors are clustered from the same val ground truth they are scored on: the demo shows the
mechanics, not a held-out result.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Final

import numpy as np

from fsbench.anchors.build import run_anchors
from fsbench.anchors.config import AnchorConfig
from fsbench.compare import compare, terminal_table
from fsbench.errors import DataError
from fsbench.eval.ground_truth import load_ground_truth
from fsbench.eval.profiles import DEFAULT_PROFILE, load_profile
from fsbench.eval.score import ScoreOptions, score_run
from fsbench.gt.build import build_gt
from fsbench.io.parquet import read_table
from fsbench.predict.runner import run_predict
from fsbench.runs import Workspace, read_run
from fsbench.synth.config import SynthConfig
from fsbench.synth.writer import default_workers, write_world

log = logging.getLogger(__name__)

DEMO_WORLD: Final[SynthConfig] = SynthConfig(scenes=8, seed=0, samples_per_scene=40, detector_presets=("strong",))
DEMO_RUNS: Final[tuple[tuple[str, str], ...]] = (("baseline", "cv"), ("stationary", "stationary"),
                                                 ("anchors", "anchors"))
"""(run name, model) of the demo, the baseline first."""
MOVING: Final[tuple[str, ...]] = ("linear", "non-linear")
MARKER: Final[str] = ".fsbench-demo"
"""The file that marks a WORK as the demo's (it may replace what it wrote there)."""


@dataclasses.dataclass
class DemoResult:
    work: Path
    table: str  # the ablation table, as printed
    moving_vehicles: dict[str, dict[str, tuple[float, int]]]  # run -> motion bin -> (minADE, agents)
    seconds: dict[str, float]  # stage -> wall seconds


def moving_vehicle_min_ade(work: Path, run: str, group: str = "vehicle",
                           profile: str = DEFAULT_PROFILE) -> dict[str, tuple[float, int]]:
    """minADE (K = the profile's modes) and agent count of the matched ``group`` agents per motion
    bin (``linear``, ``non-linear`` and both as ``moving``), from the run's forecast_pairs.parquet."""
    pairs = read_table(Workspace(work).score(run, profile) / "forecast_pairs.parquet", hint=f"score run {run} first",
                       columns=["group", "motion_label", "min_ade"])
    grp = pairs.column("group").to_numpy(zero_copy_only=False).astype(object)
    motion = pairs.column("motion_label").to_numpy(zero_copy_only=False).astype(object)
    ade = pairs.column("min_ade").to_numpy()
    out = {}
    for label, bins in [(m, (m,)) for m in MOVING] + [("moving", MOVING)]:
        sel = (grp == group) & np.isin(motion, bins) & ~np.isnan(ade)
        out[label] = (float(ade[sel].mean()) if sel.any() else float("nan"), int(sel.sum()))
    return out


def moving_table(rows: dict[str, dict[str, tuple[float, int]]]) -> str:
    labels = [*MOVING, "moving"]
    header = f"{'run':<12}" + "".join(f"{lab:>16}" for lab in labels)
    lines = [header, "-" * len(header)]
    for run, bins in rows.items():
        lines.append(f"{run:<12}" + "".join(f"{bins[lab][0]:>9.3f} ({bins[lab][1]:>4d})" for lab in labels))
    return "\n".join(lines)


def run_demo(work: Path, *, world: SynthConfig | None = None, workers: int | None = None, progress: bool = True,
             resamples: int = 1000, echo: Callable[[str], None] = log.info) -> DemoResult:
    """Run the demo chain under ``work`` (replacing a previous demo there) on ``world`` (default
    :data:`DEMO_WORLD`); ``echo`` reports each stage (the CLI passes click.echo)."""
    ws = Workspace(work)
    claim(ws, write=False)  # a real WORK is refused before anything (even the lock file) is written
    with ws.lock("fsbench demo", create=True):
        claim(ws)  # under the lock: no other command writes WORK meanwhile
        return _run_demo(ws, world, workers, progress, resamples, echo)


DEMO_ENTRIES: Final[frozenset[str]] = frozenset({"data", "gt", "anchors", "runs", "scores"})
"""What the demo writes in WORK besides hidden files (its marker, the lock, staged versions)."""


def is_demo_work(root: Path) -> bool:
    """Whether ``root`` is a previous demo's WORK: marked, holding nothing but what the demo writes,
    its ground truth (when built) made from the demo's own dataroot ``root/data``. A marker alone
    does not make a real WORK the demo's: one with models, ablations or a ground truth of another
    dataroot is not."""
    if not (root / MARKER).is_file() or (root / MARKER).is_symlink():
        return False
    if any(not p.name.startswith(".") and p.name not in DEMO_ENTRIES for p in root.iterdir()):
        return False
    gt_meta = root / "gt" / "meta.json"
    if not gt_meta.exists():
        return True
    try:
        dataroot = json.loads(gt_meta.read_bytes()).get("dataroot")
    except (OSError, ValueError, AttributeError):
        return False
    return isinstance(dataroot, str) and os.path.realpath(dataroot) == os.path.realpath(root / "data")


def claim(ws: Workspace, write: bool = True) -> None:
    """DataError unless WORK is new, empty (but for its lock) or a previous demo's (:func:`is_demo_work`);
    ``write``: mark it as the demo's (the caller holds WORK's lock)."""
    root = ws.root
    if root.exists() and not root.is_dir():
        raise DataError(f"--work {root}: a file is in the way of that directory")
    if root.is_dir() and not is_demo_work(root) and any(p.name != ".fsbench.lock" for p in root.iterdir()):
        raise DataError(f"--work {root} holds files the demo did not make (a real work directory?); the demo "
                        "replaces what it finds, so give it a new or empty directory, e.g. --work fsbench-demo")
    if write:
        (root / MARKER).write_text("made by fsbench demo; it may replace everything in this directory\n")


def _run_demo(ws: Workspace, world: SynthConfig | None, workers: int | None, progress: bool, resamples: int,
              echo: Callable[[str], None]) -> DemoResult:
    work = ws.root
    world = world if world is not None else DEMO_WORLD
    data = work / "data"
    seconds: dict[str, float] = {}
    started = time.perf_counter()

    @contextlib.contextmanager
    def stage(name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        yield
        seconds[name] = time.perf_counter() - t0

    with stage("synth"):
        meta = write_world(world, data, overwrite=True, progress=progress,
                           workers=workers if workers is not None else default_workers())
    echo(f"synth: {world.scenes} scenes x {world.samples_per_scene} samples, "
         f"{meta['table_counts']['sample_annotation']} annotations -> {data} ({seconds['synth']:.1f} s)")
    with stage("build-gt"):
        gt = build_gt(data, world.version, "val", ws)
    echo(f"build-gt: {gt.meta['counts']['boxes']} boxes of {gt.meta['counts']['samples']} samples -> {ws.gt} "
         f"({seconds['build-gt']:.1f} s)")
    with stage("anchors"):
        anchors = run_anchors(ws, AnchorConfig())
    echo("anchors: " + ", ".join(f"{g} {m['trajectories']} trajectories" for g, m in anchors.meta["groups"].items())
         + f" -> {ws.anchors} ({seconds['anchors']:.1f} s)")
    detections = data / "detections" / f"{world.detector_presets[0]}_val.json"
    options = ScoreOptions(profile=load_profile(DEFAULT_PROFILE))
    for name, model in DEMO_RUNS:
        with stage(f"predict {name}"):
            res = run_predict(ws, detections, model, name, progress=progress)
        echo(f"predict {model} -> run {name}: {res.boxes} boxes, {res.samples_per_s:.0f} samples/s")
    eval_gt = load_ground_truth(ws)
    for name, _ in DEMO_RUNS:
        with stage(f"score {name}"):
            pred, run_meta = read_run(ws, name)
            score_run(ws, name, pred, run_meta, options, gt=eval_gt)
    with stage("compare"):
        table = compare(ws, [n for n, _ in DEMO_RUNS], DEMO_RUNS[0][0], options.profile.name, n_resamples=resamples)
        text = terminal_table(table, options.profile)
    moving = {name: moving_vehicle_min_ade(work, name, profile=options.profile.name) for name, _ in DEMO_RUNS}
    seconds["total"] = time.perf_counter() - started
    return DemoResult(work, text, moving, seconds)
