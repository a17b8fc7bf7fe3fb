"""``fsbench ablate``: train every row of an ablation table on WORK_TRAIN, predict on WORK_VAL, score
the runs, and write WORK_VAL/ablations/table<N>.md and .parquet: our numbers with 95 % intervals
against the first row, the paper's beside them, and whether each of the paper's orderings holds.

Layout::

    WORK_TRAIN/models/abl-<model>/    one trained model per distinct row config (``catalogue.model_names``),
                                      with ablate.json (training seconds, summed over resumed runs)
    WORK_VAL/runs/abl-<model>/        its run on the val detections (TF: on its input row's run)
    WORK_VAL/scores/foresight/abl-<model>/
    WORK_VAL/ablations/table<N>.md, table<N>.parquet, table<N>_orderings.parquet

Reruns reuse what is unchanged: a model whose checkpoint has the row's config, train config and input
files (sha256) and every epoch is kept; one with fewer epochs resumes (an interrupted ablate goes on
where it stopped); one trained on anything else is trained again. A run is kept when its meta names the
same checkpoint weights, detections and predict config (sha256). Scores are always recomputed.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import json
import logging
import multiprocessing
import shutil
import time
from pathlib import Path
from typing import Any, Final

import numpy as np
import pyarrow as pa
from tqdm import tqdm

from fsbench.ablate.catalogue import (
    METRICS,
    Row,
    Table,
    load_table,
    with_model_names,
)
from fsbench.compare import Resampled, better_direction, comparison_table, resample
from fsbench.errors import ConfigError, DataError
from fsbench.eval import bootstrap as bs
from fsbench.eval.forecast.selection import ALL
from fsbench.io.atomic import atomic_write_bytes
from fsbench.io.parquet import write_table
from fsbench.models.foresight.train import TrainConfig
from fsbench.nuscenes.jsonio import sha256_of
from fsbench.runs.predictions import split_positions
from fsbench.runs.workspace import Workspace, read_json_object

log = logging.getLogger(__name__)

PREFIX: Final[str] = "abl-"
"""Model and run names of ablate's outputs: ``abl-<model id>``."""
PROFILE: Final[str] = "foresight"
DEFAULT_TRAIN: Final[dict[str, Any]] = {"epochs": 5, "warmup_steps": 100}
"""ForeSight rows' train config unless ``train_config`` says otherwise: 5 epochs of the 16-frame batches, so that
table 3 on a 100-train-scene world trains on a CPU in hours (times in docs/benchmarks.md)."""
DEFAULT_PREDICT: Final[dict[str, Any]] = {"nms_radius_m": 2.0}
"""ForeSight rows' predict config (the anchors are WORK_TRAIN's); TF rows predict with the anchors alone."""
TIMING_FILE: Final[str] = "ablate.json"
DETECTION_METRICS: Final[frozenset[str]] = frozenset({"mAP", "NDS"})


@dataclasses.dataclass(frozen=True)
class AblateOptions:
    """Inputs of one ``fsbench ablate``. ``rows``: a subset of the table's rows (with the rows they read);
    ``train_config``: ForeSight rows' ``TrainConfig`` JSON (over :data:`DEFAULT_TRAIN`), ``epochs`` over it;
    TF rows train as their row config's train section says; ``jobs`` trainings at once (separate processes of one
    torch thread each)."""

    work_train: Path
    work_val: Path
    detections_train: Path
    detections_val: Path
    table: str = "3"
    rows: tuple[str, ...] = ()
    train_config: dict[str, Any] = dataclasses.field(default_factory=dict)
    epochs: int | None = None
    anchors: Path | None = None
    jobs: int = 1
    resamples: int = bs.DEFAULT_RESAMPLES
    seed: int = bs.DEFAULT_SEED
    progress: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.jobs, bool) or not isinstance(self.jobs, int) or self.jobs < 1:
            raise ConfigError(f"jobs must be an integer >= 1 (trainings at once; 2 on a 2-core machine), got {self.jobs!r}")
        if self.epochs is not None and (isinstance(self.epochs, bool) or not isinstance(self.epochs, int)
                                        or self.epochs < 1):
            raise ConfigError(f"epochs must be an integer >= 1, got {self.epochs!r}")


@dataclasses.dataclass(frozen=True)
class AblateResult:
    table: Table
    rows: tuple[Row, ...]
    metrics: pa.Table
    orderings: pa.Table
    markdown: str
    folder: Path
    seconds: dict[str, float]


# ----------------------------------------------------------------------------------------------
# Plan


@dataclasses.dataclass(frozen=True)
class _Model:
    """One model to have trained: ``name`` (abl-<id>), ``kind``, config, ForeSight train config (None for TF)."""

    name: str
    kind: str
    config: Any
    train: TrainConfig | None
    rows: tuple[str, ...]


def select_rows(table: Table, wanted: tuple[str, ...]) -> tuple[Row, ...]:
    """The rows ``wanted`` (all when empty) plus every row they read, in table order."""
    if not wanted:
        return table.rows
    keep: set[str] = set()
    for rid in wanted:
        row = table.row(rid)
        keep.add(row.id)
        while row.input is not None:
            row = table.row(row.input)
            keep.add(row.id)
    return tuple(r for r in table.rows if r.id in keep)


def _split(ws: Workspace) -> str:
    return str(ws.gt_meta.get("split", "?"))


@dataclasses.dataclass(frozen=True)
class _Inputs:
    """The checked input files and their sha256 (each file hashed once)."""

    anchors: Path
    sha256: dict[str, str]  # gt_boxes, gt_samples (WORK_TRAIN's), anchors, detections_train, detections_val


def check_inputs(options: AblateOptions, wt: Workspace, wv: Workspace) -> _Inputs:
    """Validate WORK_TRAIN / WORK_VAL and the detections before anything is written."""
    wt.require_gt()
    wv.require_gt()
    if wt.root.resolve() == wv.root.resolve():
        raise ConfigError(f"--work-train and --work-val are the same directory ({wt.root}): build-gt the training "
                          "and the validation split into two")
    digests = {"gt_boxes": sha256_of(wt.gt_boxes), "gt_samples": sha256_of(wt.gt_samples)}
    if wt.gt_samples.resolve() == wv.gt_samples.resolve() or digests["gt_samples"] == sha256_of(wv.gt_samples):
        raise ConfigError(f"{wt.gt} and {wv.gt} hold the same samples (split {_split(wt)}): the models would be "
                          "scored on the scenes they were trained on; build-gt the validation split into --work-val")
    anchors = Path(options.anchors) if options.anchors is not None else wt.anchors_file
    if not anchors.is_file():
        raise DataError(f"{anchors} does not exist: run `fsbench anchors --work {wt.root}` first or pass --anchors")
    from fsbench.runs import read_predictions

    digests["anchors"] = sha256_of(anchors)
    for path, ws, option in ((options.detections_train, wt, "--detections-train"),
                             (options.detections_val, wv, "--detections-val")):
        pred, digests[option.removeprefix("--").replace("-", "_")] = read_predictions(Path(path))
        tokens = read_sample_tokens(ws)
        try:
            split_positions(pred, tokens, f"{option} {path}", _split(ws), ws.gt)
        except DataError as exc:
            raise DataError(f"{exc} (the ablation trains on {wt.root} split {_split(wt)} and scores on {wv.root} "
                            f"split {_split(wv)})") from None
    return _Inputs(anchors, digests)


def read_sample_tokens(ws: Workspace) -> list[str]:
    from fsbench.io.parquet import read_table

    return read_table(ws.gt_samples, columns=["sample_token"]).column("sample_token").to_pylist()


def plan_models(rows: tuple[Row, ...], train: TrainConfig) -> list[_Model]:
    """The distinct models of ``rows`` (rows that share a config share a model), in row order."""
    models: dict[str, _Model] = {}
    for r in rows:
        name = PREFIX + r.config.name
        if name in models:
            models[name] = dataclasses.replace(models[name], rows=models[name].rows + (r.id,))
            continue
        models[name] = _Model(name, r.model, r.config, train if r.model == "foresight" else None, (r.id,))
    return list(models.values())


def _epochs(model: _Model) -> int:
    return model.train.epochs if model.train is not None else model.config.train.epochs


def _inputs(model: _Model, digests: dict[str, str]) -> dict[str, str]:
    """The sha256 a model's checkpoint meta must name: ForeSight's inputs, or TF's (no detections)."""
    own = ({"detections": digests["detections_train"]} if model.kind == "foresight"
           else {"gt_samples": digests["gt_samples"]})
    return {"gt_boxes": digests["gt_boxes"], "anchors": digests["anchors"]} | own


def model_state(model: _Model, folder: Path, inputs: dict[str, str]) -> tuple[str, int]:
    """("done" | "resume" | "stale" | "new", epochs trained) of the checkpoint under ``folder``."""
    ckpt = folder / "checkpoint"
    if not ckpt.is_dir():
        return ("stale" if folder.exists() else "new"), 0
    try:
        config = json.loads((ckpt / "config.json").read_text())
        meta = json.loads((ckpt / "meta.json").read_text())
    except (OSError, ValueError):
        return "stale", 0
    if config != model.config.to_json():
        return "stale", 0
    if any(meta.get("inputs", {}).get(k, {}).get("sha256") != v for k, v in inputs.items()):
        return "stale", 0
    if model.train is not None and model.train.resumable(meta.get("train", {})) is not None:
        return "stale", 0
    epoch = int(meta.get("epoch", 0))
    return ("done" if epoch >= _epochs(model) else "resume"), epoch


# ----------------------------------------------------------------------------------------------
# Train


def _train_job(kind: str, work: str, detections: str, anchors: str, config: dict[str, Any],
               train: dict[str, Any] | None, out_dir: str, resume: bool, progress: bool) -> float:
    """Train one model (in this process or a worker's); returns its wall seconds."""
    started = time.perf_counter()
    if kind == "foresight":
        from fsbench.models.foresight.model import ForeSightConfig
        from fsbench.models.foresight.train import train as train_foresight

        train_foresight(Path(work), Path(detections), Path(anchors), ForeSightConfig.from_json(config, out_dir),
                        TrainConfig.from_json(train, out_dir), Path(out_dir), progress=progress, resume=resume)
    else:
        from fsbench.models.tf.config import TFConfig
        from fsbench.models.tf.train import train as train_tf

        train_tf(Path(work), Path(anchors), TFConfig.from_json(config, out_dir), Path(out_dir), progress=progress,
                 resume=resume)
    return time.perf_counter() - started


def _add_seconds(folder: Path, seconds: float, epochs: int) -> None:
    path = folder / TIMING_FILE
    was = 0.0
    if path.is_file():
        try:
            was = float(json.loads(path.read_text()).get("train_seconds", 0.0))
        except (OSError, ValueError, TypeError, AttributeError):
            was = 0.0
    atomic_write_bytes(path, json.dumps({"train_seconds": was + seconds, "epochs": epochs}, indent=2).encode())


def train_seconds(folder: Path) -> float | None:
    """Training seconds ablate recorded for a model (summed over resumed runs), or None."""
    path = folder / TIMING_FILE
    if not path.is_file():
        return None
    try:
        return float(json.loads(path.read_text())["train_seconds"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _trained_epochs(folder: Path) -> int:
    try:
        return int(json.loads((folder / "checkpoint" / "meta.json").read_text()).get("epoch", 0))
    except (OSError, ValueError):
        return 0


def train_models(models: list[_Model], wt: Workspace, inputs: _Inputs, detections: Path, jobs: int,
                 progress: bool) -> dict[str, str]:
    """Train (or resume, or keep) every model; returns {model name: "trained" | "resumed" | "kept"}."""
    todo: list[tuple[_Model, bool, int]] = []
    status: dict[str, str] = {}
    anchors = inputs.anchors
    for m in models:
        folder = wt.model(m.name)
        state, epoch = model_state(m, folder, _inputs(m, inputs.sha256))
        if state == "done":
            log.info("%s (rows %s): trained already (%d epochs), kept", m.name, ", ".join(m.rows), epoch)
            status[m.name] = "kept"
            continue
        if state == "stale":
            log.warning("%s: trained on another config or other inputs; training it again", folder)
            shutil.rmtree(folder)
        todo.append((m, state == "resume", epoch))
        status[m.name] = "resumed" if state == "resume" else "trained"
    if not todo:
        return status
    total = sum(_epochs(m) for m, _, _ in todo)
    bar = tqdm(total=total, initial=sum(e for _, _, e in todo), desc="ablate: train", unit="epoch",
               disable=not progress)

    def args(m: _Model, resume: bool) -> tuple[Any, ...]:  # no trainer bar: ablate's bar counts the epochs
        return (m.kind, str(wt.root), str(detections), str(anchors), m.config.to_json(),
                None if m.train is None else m.train.to_json(), str(wt.model(m.name)), resume, False)

    def finished(m: _Model, seconds: float) -> None:
        _add_seconds(wt.model(m.name), seconds, _epochs(m))
        log.info("%s: trained in %.0f s", m.name, seconds)

    try:
        if jobs == 1:
            for m, resume, epoch in todo:
                bar.set_postfix_str(f"{m.name} ({', '.join(m.rows)})")
                finished(m, _train_job(*args(m, resume)))
                bar.update(_epochs(m) - epoch)
            return status
        ctx = multiprocessing.get_context("spawn")
        with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            futures = {pool.submit(_train_job, *args(m, resume)): m for m, resume, _ in todo}
            shown = {m.name: epoch for m, _, epoch in todo}
            pending = set(futures)
            try:
                while pending:
                    done, pending = cf.wait(pending, timeout=5.0, return_when=cf.FIRST_COMPLETED)
                    for f in done:
                        finished(futures[f], f.result())  # a failed training raises here; finished models stay
                    for m in futures.values():
                        now = _trained_epochs(wt.model(m.name))
                        bar.update(max(now - shown[m.name], 0))
                        shown[m.name] = max(now, shown[m.name])
                    bar.set_postfix_str(", ".join(futures[f].name for f in pending))
            except BaseException:
                for f in pending:
                    f.cancel()
                raise
        return status
    finally:
        bar.close()


# ----------------------------------------------------------------------------------------------
# Predict and score


def _predict_config(row: Row, anchors: Path, checkpoint: Path) -> dict[str, Any]:
    base = DEFAULT_PREDICT if row.model == "foresight" else {}
    return {"checkpoint": str(checkpoint), "anchors": str(anchors)} | base


def _run_current(wv: Workspace, name: str, checkpoint: Path, source_sha256: str, config: dict[str, Any]) -> bool:
    folder = wv.run(name)
    if not (folder / "meta.json").is_file() or not (folder / "predictions.parquet").is_file():
        return False
    try:
        meta = read_json_object(folder / "meta.json", "")
    except (DataError, ConfigError):
        return False
    weights = checkpoint / "checkpoint" / "model.safetensors"
    given = meta.get("model", {}).get("config", {})
    same_config = all(given.get(k) == v for k, v in config.items() if k != "checkpoint")
    return (same_config and meta.get("source", {}).get("sha256") == source_sha256
            and meta.get("inputs", {}).get("checkpoint", {}).get("sha256") == sha256_of(weights))


def predict_rows(rows: tuple[Row, ...], wt: Workspace, wv: Workspace, inputs: _Inputs, detections: Path,
                 progress: bool) -> dict[str, float | None]:
    """Predict every row's run on WORK_VAL (rows sharing a model share a run); {run name: seconds, None if kept}."""
    from fsbench.predict import run_predict

    seconds: dict[str, float | None] = {}
    for row in rows:
        name = run_name(row, rows)
        if name in seconds:
            continue
        source = detections if row.input is None else wv.run(run_name(_row(rows, row.input), rows)) / \
            "predictions.parquet"
        digest = inputs.sha256["detections_val"] if row.input is None else sha256_of(source)
        checkpoint = wt.model(PREFIX + row.config.name)
        config = _predict_config(row, inputs.anchors, checkpoint)
        if _run_current(wv, name, checkpoint, digest, config):
            log.info("%s: run unchanged, kept", wv.run(name))
            seconds[name] = None
            continue
        result = run_predict(wv.root, source, row.model, name, config, progress=progress)
        seconds[name] = result.seconds
    return seconds


def _row(rows: tuple[Row, ...], row_id: str) -> Row:
    return next(r for r in rows if r.id == row_id)


def run_name(row: Row, rows: tuple[Row, ...]) -> str:
    """The run of a row: ``abl-<model>`` on the val detections, ``abl-<model>-on-<input's run without abl->``
    on another row's run (rows with the same model and input share a run)."""
    if row.input is None:
        return PREFIX + row.config.name
    return f"{PREFIX}{row.config.name}-on-{run_name(_row(rows, row.input), rows).removeprefix(PREFIX)}"


def score_rows(names: list[str], wv: Workspace, progress: bool) -> float:
    """Score the runs under the foresight profile (WORK_VAL/scores/foresight/NAME); returns seconds."""
    from fsbench.eval.profiles import load_profile
    from fsbench.eval.score import (
        ScoreOptions,
        compute_scores,
        load_ground_truth,
        write_scores,
    )
    from fsbench.runs import read_run

    started = time.perf_counter()
    options = ScoreOptions(profile=load_profile(PROFILE))
    gt = load_ground_truth(wv)
    from fsbench.runs import publication

    with publication(wv) as pub:  # every row's scores published together
        for name in tqdm(names, desc="ablate: score", unit="run", disable=not progress):
            pred, meta = read_run(wv, name)
            write_scores(pub, compute_scores(wv, name, pred, meta, options, gt=gt), options, gt)
    return time.perf_counter() - started


# ----------------------------------------------------------------------------------------------
# Tables


def _value(res: Resampled, run: str, metric: str) -> float:
    return float(res.points[run].get((metric, ALL), (float("nan"), 0))[0])


def metrics_table(table: Table, rows: tuple[Row, ...], res: Resampled) -> pa.Table:
    """Long form: one line per (row, metric): our value, its delta to the first row with the 95 % interval
    (NaN for a forecast metric when either row is detection only), the paper's value and the paper's delta
    to its first row."""
    base_row = rows[0]
    base = run_name(base_row, rows)
    comp = {(r["run"], r["metric"]): r for r in comparison_table(res, base).to_pylist() if r["class"] == ALL}
    out: list[dict[str, Any]] = []
    for row in rows:
        run = run_name(row, rows)
        for metric in METRICS:
            rec = comp.get((run, metric))
            measured = metric in DETECTION_METRICS or forecasts(row)
            if not measured:
                rec = None  # a detection-only row: its run's constant-velocity modes are not the row's forecasts
            relative = rec is not None and (metric in DETECTION_METRICS or forecasts(base_row))
            paper = row.paper.get(metric)
            paper_base = base_row.paper.get(metric)
            out.append({"table": table.id, "row": row.id, "label": row.label, "run": run, "metric": metric,
                        "value": np.nan if rec is None else rec["value"], "baseline_row": base_row.id,
                        "delta": rec["delta"] if relative else np.nan,
                        "ci_low": rec["ci_low"] if relative else np.nan,
                        "ci_high": rec["ci_high"] if relative else np.nan,
                        "better": better_direction(metric),
                        "paper": np.nan if paper is None else float(paper),
                        "paper_delta": np.nan if paper is None or paper_base is None else float(paper) - paper_base,
                        "resamples": res.n_resamples, "seed": res.seed})
    return pa.Table.from_pylist(out)


def forecasts(row: Row) -> bool:
    """Whether a row forecasts (TF, or ForeSight with ``forecast.enabled``); a detection-only row's table cells
    for the forecast metrics are '-' (its run carries constant-velocity modes only so that it can be scored)."""
    return row.model == "tf" or bool(row.config.forecast_enabled)


def verdict(delta: float, lo: float, hi: float, higher: bool) -> str:
    """'holds' (better, the interval excludes 0), 'holds, interval includes 0', 'does not hold' (worse or level),
    'reversed' (worse, the interval excludes 0), 'holds, no interval' / 'does not hold, no interval' (no
    resamples), or 'not measured' (NaN delta: a row without the metric)."""
    if np.isnan(delta):
        return "not measured"
    if np.isnan(lo) or np.isnan(hi):
        return ("holds" if (delta > 0) == higher and delta != 0 else "does not hold") + ", no interval"
    sign = 1.0 if higher else -1.0
    d, a, b = sign * delta, sign * lo, sign * hi
    lo_s, hi_s = min(a, b), max(a, b)
    if d > 0:
        return "holds" if lo_s > 0 else "holds, interval includes 0"
    return "reversed" if hi_s < 0 else "does not hold"


def orderings_table(table: Table, rows: tuple[Row, ...], res: Resampled) -> pa.Table:
    """One line per ordering of the paper among ``rows``: better minus worse, its interval, the verdict."""
    present = {r.id for r in rows}
    out: list[dict[str, Any]] = []
    for o in table.orderings:
        if o.better not in present or o.worse not in present:
            continue
        a, b = run_name(_row(rows, o.better), rows), run_name(_row(rows, o.worse), rows)
        delta = _value(res, a, o.metric) - _value(res, b, o.metric)
        lo, hi = res.interval(a, b, (o.metric, ALL)) if res.n_resamples else (float("nan"), float("nan"))
        pa_b, pa_w = _row(rows, o.better).paper.get(o.metric), _row(rows, o.worse).paper.get(o.metric)
        out.append({"table": table.id, "claim": o.claim, "metric": o.metric, "better": o.better, "worse": o.worse,
                    "delta": delta, "ci_low": lo, "ci_high": hi,
                    "verdict": verdict(delta, lo, hi, better_direction(o.metric) == "higher"),
                    "paper_delta": np.nan if pa_b is None or pa_w is None else float(pa_b) - float(pa_w)})
    schema = pa.schema([("table", pa.string()), ("claim", pa.string()), ("metric", pa.string()),
                        ("better", pa.string()), ("worse", pa.string()), ("delta", pa.float64()),
                        ("ci_low", pa.float64()), ("ci_high", pa.float64()), ("verdict", pa.string()),
                        ("paper_delta", pa.float64())])
    return pa.Table.from_pylist(out, schema=schema)


def _fmt(value: float, digits: int = 3) -> str:
    return "-" if value is None or np.isnan(value) else f"{value:.{digits}f}"


def markdown(table: Table, rows: tuple[Row, ...], metrics: pa.Table, orderings: pa.Table, seconds: dict[str, Any],
             options: AblateOptions, train: TrainConfig) -> str:
    """table<N>.md: the rows with our values (delta to the first row [95 %]) and the paper's, the orderings."""
    recs = {(r["row"], r["metric"]): r for r in metrics.to_pylist()}
    lines = [f"# Table {table.id} ({table.label}): {table.title}", "",
             (f"Trained on {options.work_train} ({options.detections_train}), scored on {options.work_val} "
             f"({options.detections_val}) under the foresight profile; intervals: 95 % over {metrics['resamples'][0]} "
             f"scene resamples (seed {options.seed}) of the difference to the first row. ForeSight rows: "
             f"{train.epochs} epochs, train config {json.dumps(train.to_json(), sort_keys=True)}. Paper: ResNet-50 "
             "on nuScenes val (its numbers are not comparable in level, only in ordering)."), ""]
    head = ["row", "run"] + [f"{t} {'↑' if better_direction(m) == 'higher' else '↓'}" for m, t in METRICS.items()]
    head += [f"paper {METRICS[m]}" for m in ("mAP", "min_ade")]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, row in enumerate(rows):
        cells = [f"{row.id}: {row.label}", run_name(row, rows)]
        for m in METRICS:
            r = recs[(row.id, m)]
            text = _fmt(r["value"])
            if i and not np.isnan(r["value"]) and not np.isnan(r["delta"]):
                ci = "" if np.isnan(r["ci_low"]) else f" [{r['ci_low']:+.3f}, {r['ci_high']:+.3f}]"
                text += f" ({r['delta']:+.3f}{ci})"
            cells.append(text)
        cells += [_fmt(recs[(row.id, m)]["paper"]) for m in ("mAP", "min_ade")]
        lines.append("| " + " | ".join(cells) + " |")
    if orderings.num_rows:
        lines += ["", "## The paper's orderings", "",
                  "| claim | metric | better - worse [95 %] | verdict | paper |", "|---|---|---|---|---|"]
        for o in orderings.to_pylist():
            ci = "" if np.isnan(o["ci_low"]) else f" [{o['ci_low']:+.3f}, {o['ci_high']:+.3f}]"
            delta = "-" if np.isnan(o["delta"]) else f"{o['delta']:+.3f}{ci}"
            lines.append(f"| {o['claim']} ({o['better']} vs {o['worse']}) | {METRICS[o['metric']]} | "
                         f"{delta} | {o['verdict']} | "
                         f"{'-' if np.isnan(o['paper_delta']) else format(o['paper_delta'], '+.3f')} |")
    lines += ["", "## Time", "", "| part | seconds |", "|---|---|"]
    for key, value in seconds.items():
        lines.append(f"| {key} | {'kept' if value is None else format(value, '.0f')} |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# The command


def train_config_of(options: AblateOptions) -> TrainConfig:
    raw = DEFAULT_TRAIN | dict(options.train_config)
    if options.epochs is not None:
        raw["epochs"] = options.epochs
    return TrainConfig.from_json(raw, "--train-config")


def ablate(options: AblateOptions) -> AblateResult:
    """The whole command (see the module docstring); validates every input before it trains."""
    started = time.perf_counter()
    table = with_model_names(load_table(options.table))
    rows = select_rows(table, tuple(options.rows))
    train = train_config_of(options)
    wt, wv = Workspace(options.work_train), Workspace(options.work_val)
    inputs = check_inputs(options, wt, wv)
    models = plan_models(rows, train)
    seconds: dict[str, Any] = {}
    status = train_models(models, wt, inputs, Path(options.detections_train), options.jobs, options.progress)
    for m in models:
        recorded = train_seconds(wt.model(m.name))
        seconds[f"train {m.name} ({', '.join(m.rows)}; {status[m.name]})"] = recorded
    predicted = predict_rows(rows, wt, wv, inputs, Path(options.detections_val), options.progress)
    seconds |= {f"predict {k}": v for k, v in predicted.items()}
    names = list(predicted)
    seconds["score"] = score_rows(names, wv, options.progress)
    res = resample(wv, names, PROFILE, options.resamples, options.seed)
    metrics = metrics_table(table, rows, res)
    orderings = orderings_table(table, rows, res)
    seconds["this ablate (wall)"] = time.perf_counter() - started
    text = markdown(table, rows, metrics, orderings, seconds, options, train)
    folder = wv.ablations
    write_table(metrics, folder / f"table{table.id}.parquet", dictionary=["table", "row", "run", "metric"])
    write_table(orderings, folder / f"table{table.id}_orderings.parquet")
    atomic_write_bytes(folder / f"table{table.id}.md", text.encode())
    return AblateResult(table, rows, metrics, orderings, text, folder, seconds)


__all__ = [
    "DEFAULT_TRAIN",
    "PREFIX",
    "AblateOptions",
    "AblateResult",
    "ablate",
    "metrics_table",
    "model_state",
    "orderings_table",
    "plan_models",
    "select_rows",
    "verdict",
]
