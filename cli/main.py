"""``fsbench`` click group. Commands parse options, build configs and call into ``fsbench``."""

from __future__ import annotations

import contextlib
import functools
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click
from click.core import ParameterSource

import fsbench
from fsbench.errors import ConfigError, FsbenchError

log = logging.getLogger("fsbench.cli")

F = TypeVar("F", bound=Callable[..., Any])


def reports_errors(func: F) -> F:
    """Every error as a one-line message and exit status 1: fsbench's input errors as they are,
    system errors (permissions, a file in the way) with the path, and anything unexpected as a
    short message with a hint (``-v`` shows its traceback instead)."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except click.ClickException:
            raise
        except (FsbenchError, FileExistsError) as exc:
            raise click.ClickException(str(exc)) from exc
        except OSError as exc:
            where = f": {exc.filename}" if exc.filename else ""
            raise click.ClickException(f"{exc.strerror or exc}{where}") from exc
        except Exception as exc:
            if logging.getLogger().isEnabledFor(logging.INFO):
                raise
            raise click.ClickException(f"unexpected {type(exc).__name__}: {str(exc)[:300]} (a bug? rerun with -v "
                                       "for the traceback)") from exc

    return wrapper  # type: ignore[return-value]


def locked(command: str, work: Path, create: bool = False, reentrant: bool = False) -> Any:
    """WORK's lock for one command (see Workspace.lock)."""
    from fsbench.runs import Workspace

    return Workspace(work).lock(command, create=create, reentrant=reentrant)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(fsbench.__version__, prog_name="fsbench")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def main(verbose: int) -> None:
    """fsbench: dataset and benchmark toolkit for joint 3-D detection and trajectory forecasting."""
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


@main.command(epilog="""\b
Example:
  fsbench synth --out data/synth --scenes 150 --seed 0
  fsbench synth --out data/mini --version v1.0-mini --scenes 10
  fsbench synth --out data/big --scenes 850 --dense-sensors
  fsbench synth --out data/tv --train-scenes 100 --val-scenes 30
  fsbench synth --out data/cams --train-scenes 100 --val-scenes 30 --cameras
""")
@click.option("--out", "out", type=click.Path(path_type=Path, file_okay=False), required=True,
              help="DATAROOT to write (the version folder, maps/, detections/).")
@click.option("--scenes", type=click.IntRange(min=1), default=20, show_default=True,
              help="Number of scenes; they take official val scene names first, then train.")
@click.option("--train-scenes", type=click.IntRange(min=0), default=None,
              help="Scenes named after the official train split (mini_train for v1.0-mini), "
                   "instead of --scenes [default with --val-scenes: 0].")
@click.option("--val-scenes", type=click.IntRange(min=0), default=None,
              help="Scenes named after the official val split (mini_val for v1.0-mini), "
                   "instead of --scenes [default with --train-scenes: 0].")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--version", type=click.Choice(["v1.0-trainval", "v1.0-mini", "v1.0-test"]),
              default="v1.0-trainval", show_default=True)
@click.option("--samples-per-scene", type=click.IntRange(min=2), default=40, show_default=True)
@click.option("--dense-sensors/--no-dense-sensors", default=False, show_default=True,
              help="Write sample_data and ego_pose at the real density (6 cameras, 5 radars and the "
                   "lidar, key frames and sweeps) instead of LIDAR_TOP key frames only.")
@click.option("--cameras/--no-cameras", default=False, show_default=True,
              help="Also render the six key-frame camera images of every sample (samples/CAM_*/*.jpg, "
                   "as a real dataroot holds them); the visibility tokens then come from the images.")
@click.option("--camera-scale", type=float, default=None,
              help="Image size as a fraction of nuScenes' 1600 x 900, the intrinsics scaled with it "
                   "[default: 0.22, 352 x 198].")
@click.option("--camera-masks/--no-camera-masks", default=False, show_default=True,
              help="With --cameras, also write an instance mask per image (masks/CAM_*/*.png, 16-bit).")
@click.option("--detector", "detectors", multiple=True, default=("weak", "strong"), show_default=True,
              help="Simulated detector preset(s) whose submissions are written under detections/.")
@click.option("--overwrite/--no-overwrite", default=False, show_default=True,
              help="Replace an existing version folder.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Processes that simulate scenes [default: one per CPU, at most 4]. The output "
                   "does not depend on it.")
@click.option("--progress/--no-progress", default=True, show_default=True)
@reports_errors
def synth(out: Path, scenes: int, train_scenes: int | None, val_scenes: int | None, seed: int, version: str,
          samples_per_scene: int, dense_sensors: bool, cameras: bool, camera_scale: float | None, camera_masks: bool,
          detectors: tuple[str, ...], overwrite: bool, workers: int | None, progress: bool) -> None:
    """Write a synthetic world in the nuScenes table format, with a simulated camera detector.

    The scenes are --scenes N (official val names first, then train) or --train-scenes N and
    --val-scenes M (N official train names and M val names, so that build-gt --split train and
    --split val select exactly them).
    """
    from fsbench.cameras.config import CameraConfig
    from fsbench.synth.config import SynthConfig
    from fsbench.synth.writer import default_workers, write_world

    if not cameras and (camera_masks or camera_scale is not None):
        raise click.UsageError("--camera-scale and --camera-masks need --cameras")
    camera = CameraConfig(**({} if camera_scale is None else {"scale": camera_scale}), masks=camera_masks) \
        if cameras else None
    by_split = train_scenes is not None or val_scenes is not None
    if by_split and click.get_current_context().get_parameter_source("scenes") != ParameterSource.DEFAULT:
        raise click.UsageError("--scenes cannot be combined with --train-scenes/--val-scenes; give one or the other")
    chosen = {"train_scenes": train_scenes or 0, "val_scenes": val_scenes or 0} if by_split else {"scenes": scenes}
    config = SynthConfig(**chosen, seed=seed, version=version, samples_per_scene=samples_per_scene,
                         dense_sensors=dense_sensors, detector_presets=tuple(detectors), cameras=camera)
    meta = write_world(config, out, overwrite=overwrite, progress=progress,
                       workers=workers or default_workers())
    counts = meta["table_counts"]
    split_note = " (" + ", ".join(f"{n} {s}" for s, n in meta["scenes_per_split"].items()) + ")" if by_split else ""
    click.echo(
        f"wrote {config.scenes} scenes{split_note} ({counts['sample']} samples, {counts['sample_annotation']} "
        f"annotations{', ' + str(meta['cameras']['images']) + ' camera images' if camera else ''}) to "
        f"{out}/{version}; detections: "
        + ", ".join(f for f in meta["files"] if f.startswith("detections/"))
    )


@main.command(epilog="""\b
Example:
  fsbench check --dataroot data/nuscenes --version v1.0-mini --split mini_val
""")
@click.option("--dataroot", type=click.Path(path_type=Path, file_okay=False), required=True)
@click.option("--version", default="v1.0-trainval", show_default=True)
@click.option("--split", default=None, help="Also report what this split selects.")
@reports_errors
def check(dataroot: Path, version: str, split: str | None) -> None:
    """Read every nuScenes table of DATAROOT/VERSION and check every token reference."""
    from fsbench.nuscenes.schema import TABLE_NAMES
    from fsbench.nuscenes.splits import select_split
    from fsbench.nuscenes.tables import NuScenesTables

    tables = NuScenesTables(dataroot, version)
    for name in TABLE_NAMES:
        tables.check_references(name)
        click.echo(f"{name:18s} {len(tables.table(name)):>9d} records")
    if split is not None:
        scenes = select_split(tables.scenes(), version, tables.table_root, split)
        samples = tables.table("sample")
        n_samples = int(samples["scene_token"].isin(scenes["token"]).sum())
        click.echo(f"split {split}: {len(scenes)} scenes, {n_samples} samples")
    click.echo(f"{tables.table_root}: all tables read and all references resolved")


DEFAULT_WORK = Path("fsbench-work")
_FORMAT_NAMES = ("uniad", "uniad-pkl", "sparsedrive", "vip3d", "mfeval", "nuscenes-prediction", "nuscenes-tracking")
"""fsbench.formats.FORMAT_NAMES, spelled here so that --help does not import the readers."""


@main.command("build-gt", epilog="""\b
Example:
  fsbench build-gt --dataroot data/synth --split val --work fsbench-work
  fsbench build-gt --dataroot /data/nuscenes --split mini_val   # --version v1.0-mini, inferred
""")
@click.option("--dataroot", type=click.Path(path_type=Path, file_okay=False), required=True)
@click.option("--version", default=None, help="nuScenes version; default: the one whose official splits include "
                                             "--split (mini_val: v1.0-mini, test: v1.0-test), else v1.0-trainval.")
@click.option("--split", default="val", show_default=True,
              help="Official or custom split, or 'all' for every scene of the version.")
@click.option("--work", type=click.Path(path_type=Path, file_okay=False), default=DEFAULT_WORK,
              show_default=True, help="Working directory; writes WORK/gt/.")
@click.option("--future-steps", type=int, default=12, show_default=True, help="Future steps at 2 Hz.")
@click.option("--past-steps", type=int, default=4, show_default=True, help="Past steps at 2 Hz.")
@click.option("--maps/--no-maps", default=True, show_default=True,
              help="Import DATAROOT/maps/expansion/<location>.json of the split's locations into WORK/gt/map/.")
@click.option("--progress/--no-progress", default=True, show_default=True, help="A progress bar over the phases.")
@reports_errors
def build_gt_command(dataroot: Path, version: str | None, split: str, work: Path, future_steps: int,
                     past_steps: int, maps: bool, progress: bool) -> None:
    """Build forecasting ground truth (futures, pasts, masks, filters) from track identities."""
    meta = fsbench.build_gt(dataroot, work, split, version, future_steps=future_steps, past_steps=past_steps,
                            maps=maps, progress=progress).gt_meta
    counts, locations = meta["counts"], list((meta.get("map") or {}).get("locations", {}))
    click.echo(f"wrote {work}/gt: {counts['boxes']} boxes of {counts['samples']} samples "
               f"({meta['scenes']} scenes, split {split}); {counts['with_full_future']} with a full "
               f"{meta['config']['future_horizon_s']:g} s future"
               + (f"; lane graphs of {', '.join(locations)} in {work}/gt/map" if locations else "; no HD map"))


@main.command(epilog="""\b
Example:
  fsbench anchors --work fsbench-work --modes 6 --seed 0
""")
@click.option("--work", type=click.Path(path_type=Path, file_okay=False), default=DEFAULT_WORK,
              show_default=True, help="Working directory with gt/ from build-gt; writes WORK/anchors/.")
@click.option("--modes", type=int, default=6, show_default=True, help="Anchors per class group.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--full-future/--any-future", default=True, show_default=True,
              help="Cluster only trajectories with a full future (default), or every trajectory "
                   "with at least one future step, padded with its last position.")
@click.option("--progress/--no-progress", default=True, show_default=True, help="A progress bar over the groups.")
@reports_errors
def anchors(work: Path, modes: int, seed: int, full_future: bool, progress: bool) -> None:
    """k-means forecast anchors per class group (agent-centric), seeded and reproducible."""
    from fsbench.anchors.build import run_anchors
    from fsbench.anchors.config import AnchorConfig

    config = AnchorConfig(modes=modes, seed=seed, full_future_only=full_future)
    with locked("fsbench anchors", work):
        result = run_anchors(work, config, progress=progress)
    for group, meta in result.meta["groups"].items():
        note = " (fallback: fewer trajectories than modes)" if meta["fallback"] else ""
        click.echo(f"{group}: {meta['trajectories']} trajectories, mean squared error "
                   f"{meta['mean_squared_error_m2']:.3f} m^2{note}")
    click.echo(f"wrote {work}/anchors")


@main.command(epilog="""\b
Example:
  fsbench score --work fsbench-work --pred data/synth/detections/weak_val.json --name weak
  fsbench score --work fsbench-work --runs weak strong --profile uniad
  fsbench score --work fsbench-work --compare baseline
""")
@click.option("--work", type=click.Path(path_type=Path, file_okay=False), default=DEFAULT_WORK,
              show_default=True, help="Working directory with gt/ (and runs/); writes WORK/scores/NAME/.")
@click.option("--pred", "pred_file", type=click.Path(path_type=Path, dir_okay=False),
              help="A results file to import as run --name, then score: a nuScenes detection submission JSON "
                   "(boxes may carry trajs / trajs_prob forecasts) or a .parquet predictions table.")
@click.option("--name", help="Run name for --pred.")
@click.option("--format", "pred_format", type=click.Choice(list(_FORMAT_NAMES)), default=None,
              help="--pred is a result file of this tool's layout (see `fsbench import`), not a submission.")
@click.option("--allow-pickle", is_flag=True, help="Let --pred --format read a pickle (unpickling runs code).")
@click.option("--runs", "runs", multiple=True, help="Score these runs under WORK/runs (`--runs a b` or "
                                                    "`--runs a --runs b`; with --compare, default: every run).")
@click.argument("more_runs", nargs=-1, metavar="[NAME]...")
@click.option("--profile", default="foresight", show_default=True,
              help="Scoring profile: foresight, uniad, sparsedrive, vip3d, av2, mfeval, nuscenes-detection, "
                   "nuscenes-prediction, nuscenes-tracking (tracks), or a profile .json.")
@click.option("--compare", "baseline", metavar="BASELINE",
              help="Compare the scored runs with run BASELINE: WORK/scores/PROFILE/comparison.parquet, "
                   "sample_deltas.parquet, report.md, horizons.png, epa_curve.png.")
@click.option("--bootstrap", "resamples", type=click.IntRange(min=0), default=1000, show_default=True,
              help="Scene resamples for the comparison's confidence intervals (0: none).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Seed of the resampling.")
@click.option("--missing-samples-empty/--no-missing-samples-empty", default=False, show_default=True,
              help="Treat samples of the split that the submission lacks as empty (the devkit rejects them).")
@click.option("--breakdowns/--no-breakdowns", default=True, show_default=True,
              help="Also write breakdown.parquet and forecast_breakdown.parquet (distance, visibility, motion).")
@click.option("--strict/--no-strict", default=False, show_default=True,
              help="Forecasts that look like the wrong frame (first step a median > 10 m from the box) are an "
                   "error instead of a warning.")
@click.option("--progress/--no-progress", default=True, show_default=True,
              help="A progress bar over the runs' scoring, writing and the comparison.")
@reports_errors
def score(work: Path, pred_file: Path | None, name: str | None, pred_format: str | None, allow_pickle: bool,
          runs: tuple[str, ...], more_runs: tuple[str, ...], profile: str, baseline: str | None, resamples: int,
          seed: int, missing_samples_empty: bool,
          breakdowns: bool, strict: bool, progress: bool) -> None:
    """Score runs under a protocol profile: nuScenes mAP / TP errors / NDS identical to the official
    devkit, and the profile's forecast metrics (EPA, minADE, minFDE, MR, ...).

    Everything is read and scored before anything is written: a failed command leaves every
    earlier run and score as it was."""
    from fsbench.eval.profiles import load_profile
    from fsbench.eval.score import comparable, compare_refused

    if pred_file is not None and not name:
        raise click.UsageError("--pred needs --name NAME (the run to import it as)")
    if name and pred_file is None:
        raise click.UsageError("--name goes with --pred FILE")
    if (pred_format or allow_pickle) and pred_file is None:
        raise click.UsageError("--format and --allow-pickle go with --pred FILE")
    resolved = load_profile(profile)
    if baseline and not comparable(resolved):
        raise click.UsageError(compare_refused(resolved))
    result = fsbench.score(work, runs + more_runs, resolved, baseline, resamples, seed=seed,
                           missing_samples_empty=missing_samples_empty, breakdowns=breakdowns, strict=strict,
                           pred=pred_file, name=name, pred_format=pred_format, allow_pickle=allow_pickle,
                           progress=progress)
    for run_scores in result.runs.values():
        _echo_scores(run_scores, resolved, detail=not baseline)
        click.echo(f"  wrote {result.folder / run_scores.name}")
    if baseline:
        import pyarrow as pa

        from fsbench.compare import terminal_table

        click.echo("")
        click.echo(terminal_table(pa.Table.from_pandas(result.comparison, preserve_index=False), resolved))
        click.echo(f"wrote {result.folder}/comparison.parquet, sample_deltas.parquet, report.md, horizons.png, "
                   "epa_curve.png")


def _echo_scores(scores: Any, profile: Any, detail: bool) -> None:
    from fsbench.eval.detection.config import TP_METRIC_NAMES, TP_METRICS

    result = scores.detection
    if scores.tracking is not None:  # a tracking profile: the run's tracks only
        return click.echo("\n".join(scores.tracking.summary_lines(scores.name)))
    if result is None:  # given ground-truth agents: the devkit's prediction metrics
        from fsbench.eval.score import prediction_metrics

        click.echo(f"{scores.name}: detection not scored (profile {profile.name} scores forecasts of given "
                   "ground-truth agents)")
        if scores.forecast is not None:
            cfg = profile.forecast
            ks = sorted({1, cfg.modes, *cfg.extra_modes})
            for metric, agg in prediction_metrics(scores.forecast, cfg).items():
                vals = ("  ".join(f"k={k} {v:.4f}" for k, v in zip(ks, agg["RowMean"])) if metric != "OffRoadRate"
                        else f"{agg['RowMean'][0]:.4f}")  # every mode: no k
                click.echo(f"  {metric}: {vals}  ({int(scores.forecast.pairs.num_rows)} agents)")
        return
    errors = "  ".join(f"{TP_METRIC_NAMES[m]} {result.tp_errors[m]:.4f}" for m in TP_METRICS)
    click.echo(f"{scores.name}: mAP {result.mean_ap:.4f}  NDS {result.nd_score:.4f}  {errors}")
    if detail:
        click.echo(f"  {'class':<22}{'AP':>7}{'ATE':>7}{'ASE':>7}{'AOE':>7}{'AVE':>7}{'AAE':>7}")
        for c in profile.detection.class_names:
            tp = result.label_tp_errors[c]
            click.echo(f"  {c:<22}{result.mean_dist_aps[c]:>7.3f}" + "".join(
                f"{tp[m]:>7.3f}" for m in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")))
    if scores.forecast is not None:
        s = scores.forecast.summary
        for u in ["all"] + list(profile.forecast.groups):
            vals = "  ".join(f"{label} {s[f'{m}/{u}']:.4f}" for m, label in (
                ("epa", "EPA"), ("min_ade", "minADE"), ("min_fde", "minFDE"), ("miss_rate", "MR"))
                if f"{m}/{u}" in s)
            best = scores.forecast.gate if u == "all" else {}
            if best.get("best_gate") is not None:
                g = best["best_gate"]
                vals += f"  (best EPA {best['best_epa']:.4f} at gate {g:.{_gate_digits(g)}f})"
            click.echo(f"  forecast ({profile.name}) {u}: {vals}")
        for key, title, metrics in (("av2", "Argoverse 2", (("map_f", "mAP_F"), ("ade", "ADE"), ("fde", "FDE"))),
                                    ("mfeval", "MFEval", (("map_f", "mAPf"), ("min_ade", "minADE"),
                                                          ("min_fde", "minFDE"), ("mr", "MR")))):
            if f"{key}_map_f/all" in s:
                vals = "  ".join(f"{label} {s[f'{key}_{m}/all']:.4f}" for m, label in metrics)
                click.echo(f"  {title} ({profile.name}) all: {vals}")
    elif profile.forecast is not None:
        click.echo(f"  no forecasts in run {scores.name}: profile {profile.name} scored its detection part only")


def _gate_digits(gate: float) -> int:
    """Decimals that print a score gate exactly enough: 2 for the grid's gates, up to 6 otherwise."""
    return next((d for d in range(2, 7) if abs(round(gate, d) - gate) < 1e-12), 6)


@main.command("import", epilog="""\b
Example:
  fsbench import --format uniad results_nusc.json --work fsbench-work --name uniad
  fsbench import --format uniad-pkl results.pkl --allow-pickle --name uniad-raw
  fsbench import predictions.json --name mine      (the format found from the file's fields)
""")
@click.argument("file", type=click.Path(path_type=Path, dir_okay=False))
@click.option("--format", "fmt", type=click.Choice(list(_FORMAT_NAMES)), default=None,
              help="The tool whose layout FILE has [default: the one format its fields fit].")
@click.option("--work", type=click.Path(path_type=Path, file_okay=False), default=DEFAULT_WORK,
              show_default=True, help="Working directory with gt/ (the sample frames); writes WORK/runs/NAME/.")
@click.option("--name", required=True, help="Run name (WORK/runs/NAME; replaced if it exists).")
@click.option("--allow-pickle", is_flag=True, help="Read a pickle (uniad-pkl, sparsedrive): unpickling runs code "
                                                   "from the file, so only for files you trust.")
@reports_errors
def import_command(file: Path, fmt: str | None, work: Path, name: str, allow_pickle: bool) -> None:
    """Import a result file of another tool (UniAD, SparseDrive, ViP3D, MFEval, the nuScenes
    prediction challenge) as run NAME: boxes and forecasts moved to the global frame, mode
    probabilities from the tool's scores (docs/formats.md, "Importers")."""
    from fsbench.formats import import_file
    from fsbench.runs import Workspace

    ws = Workspace(work)
    ws.require_gt()
    with ws.lock("fsbench import"):
        pred, folder = import_file(ws, name, file, fmt, allow_pickle)
    m, t = pred.trajs.shape[1:3] if pred.trajs is not None else (0, 0)
    click.echo(f"{name}: {len(pred)} boxes of {len(pred.sample_tokens)} samples, {m} modes x {t} steps (global)")
    click.echo(f"wrote {folder}")


@main.command(epilog="""\b
Example:
  fsbench export --format uniad --work fsbench-work --run baseline --out baseline_uniad.json
  fsbench export --format nuscenes-prediction --run baseline --out baseline_prediction.json
""")
@click.option("--format", "fmt", type=click.Choice(list(_FORMAT_NAMES)), required=True,
              help="The tool layout to write.")
@click.option("--work", type=click.Path(path_type=Path, file_okay=False), default=DEFAULT_WORK,
              show_default=True, help="Working directory with gt/ and runs/NAME.")
@click.option("--run", "run", required=True, help="The run to write (WORK/runs/NAME).")
@click.option("--out", "out", type=click.Path(path_type=Path, dir_okay=False), required=True,
              help="The file to write (replaced atomically).")
@reports_errors
def export(fmt: str, work: Path, run: str, out: Path) -> None:
    """Write a run in another tool's result layout, so that its evaluation can score it; `fsbench
    import` reads the file back to the same run."""
    from fsbench.formats import export_run
    from fsbench.runs import Workspace

    ws = Workspace(work)
    ws.require_gt()
    with ws.lock("fsbench export"):
        pred, path = export_run(ws, run, fmt, out)
    click.echo(f"{run}: {len(pred)} boxes of {len(pred.sample_tokens)} samples as {fmt}; wrote {path}")


@main.command(epilog="""\b
Example:
  fsbench predict --work fsbench-work --detections data/synth/detections/strong_val.json --model cv --name baseline
  fsbench predict --detections dets.parquet --model anchors --name anchors --config '{"speed_scale": true}'
  fsbench predict --detections dets.json --model mypkg.forecaster:factory --name mine --config cfg.json
  fsbench predict --detections data/synth/detections/strong_val.json --model foresight --name fs \\
      --checkpoint fsbench-work/models/small
""")
@click.option("--work", type=click.Path(path_type=Path, file_okay=False), default=DEFAULT_WORK,
              show_default=True, help="Working directory with gt/ (and anchors/); writes WORK/runs/NAME/.")
@click.option("--detections", type=click.Path(path_type=Path, dir_okay=False), required=True,
              help="Detector results: a nuScenes detection submission JSON or a .parquet predictions table.")
@click.option("--model", "model", required=True,
              help="cv, stationary, anchors, foresight (a trained ForeSight: its own boxes), tf (the trained "
                   "tracking baseline: the boxes kept, a track_id column added), or a plug-in "
                   "pkg.module:factory (factory(config) -> Forecaster).")
@click.option("--name", required=True, help="Run name (WORK/runs/NAME; replaced if it exists).")
@click.option("--config", "config", metavar="JSON",
              help="Model configuration: a JSON object, or the path of a .json file holding one.")
@click.option("--checkpoint", "checkpoint", type=click.Path(path_type=Path),
              help='foresight, tf: the model directory WORK/models/NAME (shorthand for --config '
                   '\'{"checkpoint": DIR}\').')
@click.option("--progress/--no-progress", default=True, show_default=True)
@reports_errors
def predict(work: Path, detections: Path, model: str, name: str, config: str | None, checkpoint: Path | None,
            progress: bool) -> None:
    """Run a streaming forecaster over detector results, scene by scene in time order."""
    from fsbench.predict import parse_config, run_predict

    options = parse_config(config)
    if checkpoint is not None:
        given = options.get("checkpoint")
        if given is not None and Path(str(given)) != checkpoint:
            raise ConfigError(f"--checkpoint {checkpoint} and --config checkpoint {given} differ: give one")
        options["checkpoint"] = str(checkpoint)
    with locked("fsbench predict", work):
        result = run_predict(work, detections, model, name, options, progress=progress)
    fc = result.meta["forecast"]
    click.echo(f"{name}: {model} forecasts ({fc['modes']} modes x {fc['steps']} steps) for {result.boxes} boxes of "
               f"{result.samples} samples in {result.seconds:.1f} s ({result.samples_per_s:.0f} samples/s)")
    click.echo(f"wrote {result.folder}")


@main.command(epilog="""\b
Example:
  fsbench train --work fsbench-work --detections data/synth/detections/strong_train.json --preset foresight-small \\
      --name small --epochs 4
  fsbench train --work fsbench-work --detections dets.json --name small --resume
  torchrun --nproc_per_node 2 -m cli.main train --work fsbench-work --detections dets.json --name small
  fsbench train --model tf --work fsbench-work --preset tf-small --name tf --epochs 10
  fsbench train --work fsbench-work --dataroot data/synth --preset foresight-cam-small --name cam
""")
@click.option("--model", "model_kind", type=click.Choice(["foresight", "tf"]), default="foresight", show_default=True,
              help="foresight (detections -> boxes + forecasts) or tf (the tracking baseline, trained on "
                   "ground-truth histories; no --detections).")
@click.option("--work", type=click.Path(path_type=Path, file_okay=False), default=DEFAULT_WORK,
              show_default=True, help="Working directory with gt/ and anchors/; writes WORK/models/NAME/.")
@click.option("--detections", type=click.Path(path_type=Path, dir_okay=False),
              help="foresight on boxes (required): detector results of the gt split, a submission JSON or a .parquet "
                   "predictions table. Not used by tf or an image preset.")
@click.option("--dataroot", type=click.Path(path_type=Path, file_okay=False),
              help="foresight on images (required with an image preset such as foresight-cam-small): the nuScenes "
                   "dataroot whose camera images the split's samples read.")
@click.option("--preset", default=None,
              help="Model config: a preset name or a .json path [default: foresight-small; tf-small for --model tf]; "
                   "foresight presets: foresight-small, foresight-paper, foresight-cam-small (images); tf: tf-small.")
@click.option("--anchors", "anchors_file", type=click.Path(path_type=Path, dir_okay=False),
              help="k-means anchors file (default WORK/anchors/anchors.parquet from `fsbench anchors`).")
@click.option("--name", required=True, help="Model name (WORK/models/NAME).")
@click.option("--config", "config", metavar="JSON",
              help="Train config (foresight: epochs, batch, seq_split, lr, weight_decay, warmup_steps, warmup_ratio, "
                   "min_lr_ratio, grad_clip, seed, max_boxes, device, amp; batch is the global batch of all torchrun "
                   "processes. tf: the preset's train section, epochs, batch (samples per step), lr, weight_decay, "
                   "warmup_steps, warmup_ratio, min_lr_ratio, grad_clip, seed, device, threads): a JSON object or a "
                   ".json file.")
@click.option("--epochs", type=int, help="Overrides the config's epochs.")
@click.option("--seed", type=int, help="Overrides the config's seed.")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), help="Overrides the config's device.")
@click.option("--resume", is_flag=True, help="Continue WORK/models/NAME/checkpoint (same configs and inputs).")
@click.option("--progress/--no-progress", default=True, show_default=True)
@reports_errors
def train(model_kind: str, work: Path, detections: Path | None, dataroot: Path | None, preset: str | None,
          anchors_file: Path | None, name: str, config: str | None, epochs: int | None, seed: int | None,
          device: str | None, resume: bool, progress: bool) -> None:
    """Train ForeSight (default) or the tracking baseline TF (--model tf) on WORK's split (safetensors
    checkpoints per epoch)."""
    from fsbench.predict import parse_config
    from fsbench.runs import Workspace

    ws = Workspace(work)
    raw = parse_config(config) | {k: v for k, v in (("epochs", epochs), ("seed", seed), ("device", device))
                                  if v is not None}
    if model_kind == "tf":
        if dataroot is not None:
            raise click.UsageError("--dataroot does not apply to --model tf (it trains on ground-truth histories)")
        _train_tf(ws, detections, preset, anchors_file, name, raw, resume, progress)
        return
    from fsbench.models.foresight.model import load_preset
    from fsbench.models.foresight.train import TrainConfig
    from fsbench.models.foresight.train import train as run_train

    model_config = load_preset(preset or "foresight-small")
    images = model_config.scene_encoder == "images"
    if images and (dataroot is None or detections is not None):
        raise click.UsageError(f"preset {model_config.name} reads camera images: pass --dataroot (the nuScenes "
                               "dataroot of the split), not --detections")
    if not images and (detections is None or dataroot is not None):
        raise click.UsageError("--detections is required for --model foresight on boxes (the detector results of "
                               "the gt split, its perception input); --dataroot needs an image preset such as "
                               "foresight-cam-small")
    tc = TrainConfig.from_json(raw, "--config")
    rank = int(os.environ.get("RANK", "0"))  # under torchrun: rank 0 holds WORK's lock and reports
    with locked("fsbench train", work) if rank == 0 else contextlib.nullcontext():
        result = run_train(work, detections, anchors_file or ws.anchors_file, model_config, tc, ws.model(name),
                           progress=progress, resume=resume, dataroot=dataroot)
    if rank != 0:
        return
    last = result.losses.column("total")[-1].as_py() if result.losses.num_rows else float("nan")
    click.echo(f"{name}: {result.epochs} epochs, {result.steps} steps, last loss {last:.4f}; {result.samples} samples "
               f"in {result.seconds:.1f} s ({result.samples_per_s:.1f} samples/s)")
    click.echo(f"wrote {result.out_dir}")


def _train_tf(ws: Any, detections: Path | None, preset: str | None, anchors_file: Path | None, name: str,
              overrides: dict[str, Any], resume: bool, progress: bool) -> None:
    """``fsbench train --model tf``: the preset's TFConfig with ``overrides`` in its train section."""
    from fsbench.models.tf.config import load_preset
    from fsbench.models.tf.train import train as run_train

    if detections is not None:
        raise click.UsageError("--detections does not apply to --model tf: it trains on ground-truth histories "
                               "(the tracker runs on detections only in `fsbench predict --model tf`)")
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise click.UsageError("--model tf trains in one process; run it without torchrun")
    tf_config = load_preset(preset or "tf-small").with_train(overrides)
    with locked("fsbench train", ws.root):
        result = run_train(ws.root, anchors_file or ws.anchors_file, tf_config, ws.model(name), progress=progress,
                           resume=resume)
    last = result.losses.column("total")[-1].as_py() if result.losses.num_rows else float("nan")
    click.echo(f"{name}: tf, {result.epochs} epochs, {result.steps} steps, last loss {last:.4f}; {result.samples} "
               f"samples in {result.seconds:.1f} s ({result.samples_per_s:.1f} samples/s)")
    click.echo(f"wrote {result.out_dir}")


@main.command(epilog="""\b
Example:
  fsbench ablate --work-train wt --work-val wv --detections-train data/detections/weak_train.json \\
      --detections-val data/detections/weak_val.json --table 3 --jobs 2
  fsbench ablate ... --table 5 --epochs 8
  fsbench ablate ... --table 3 --rows tf --rows df
""")
@click.option("--work-train", "work_train", type=click.Path(path_type=Path, file_okay=False), required=True,
              help="WORK of the training split (gt/, anchors/); the models go to WORK_TRAIN/models/abl-*.")
@click.option("--work-val", "work_val", type=click.Path(path_type=Path, file_okay=False), required=True,
              help="WORK of the validation split (gt/); runs, scores and ablations/tableN.* go there.")
@click.option("--detections-train", "detections_train", type=click.Path(path_type=Path, dir_okay=False),
              required=True, help="Detector results of the training split (the ForeSight rows' input).")
@click.option("--detections-val", "detections_val", type=click.Path(path_type=Path, dir_okay=False), required=True,
              help="Detector results of the validation split.")
@click.option("--table", "table", default="3", show_default=True,
              help="3 (tab:val_abl1: TF / DF / DP / FP / map), 5 (history length), 6 (propagation), or a table .json.")
@click.option("--rows", "rows", multiple=True, help="Only these rows (and the rows they read), e.g. --rows df.")
@click.option("--epochs", type=click.IntRange(min=1), default=None,
              help="ForeSight rows' epochs [default: 5]; TF rows train as their row config says (table 3: 5 epochs).")
@click.option("--train-config", "train_config", metavar="JSON",
              help="ForeSight rows' train config over {\"epochs\": 5, \"warmup_steps\": 100}: a JSON object or a .json file.")
@click.option("--anchors", "anchors_file", type=click.Path(path_type=Path, dir_okay=False),
              help="k-means anchors (default WORK_TRAIN/anchors/anchors.parquet).")
@click.option("--jobs", type=click.IntRange(min=1), default=1, show_default=True,
              help="Trainings at once, each its own process with one torch thread.")
@click.option("--bootstrap", "resamples", type=click.IntRange(min=0), default=1000, show_default=True,
              help="Scene resamples for the intervals (0: none).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Seed of the resampling.")
@click.option("--progress/--no-progress", default=True, show_default=True)
@reports_errors
def ablate(work_train: Path, work_val: Path, detections_train: Path, detections_val: Path, table: str,
           rows: tuple[str, ...], epochs: int | None, train_config: str | None, anchors_file: Path | None, jobs: int,
           resamples: int, seed: int, progress: bool) -> None:
    """Reproduce one of the paper's ablation tables: train every row on WORK_TRAIN, predict and score on
    WORK_VAL, compare against the first row, and write WORK_VAL/ablations/tableN.md and .parquet with the
    paper's numbers and whether each of its orderings holds. Reruns keep unchanged models and runs and
    resume interrupted trainings."""
    from fsbench.ablate.run import AblateOptions
    from fsbench.ablate.run import ablate as run_ablate
    from fsbench.predict import parse_config

    options = AblateOptions(work_train, work_val, detections_train, detections_val, table=table, rows=rows,
                            train_config=parse_config(train_config), epochs=epochs, anchors=anchors_file, jobs=jobs,
                            resamples=resamples, seed=seed, progress=progress)
    with locked("fsbench ablate", work_train), locked("fsbench ablate", work_val, reentrant=True):  # (may be one WORK)
        result = run_ablate(options)
    click.echo(result.markdown)
    click.echo(f"wrote {result.folder}/table{result.table.id}.md, table{result.table.id}.parquet, "
               f"table{result.table.id}_orderings.parquet")


@main.command(epilog="""\b
Example:
  fsbench render --work fsbench-demo --run anchors --scene scene-0003
  fsbench render --run baseline --sample 9a68d6d107abe3d1e82eee596e35c1e2 --range-m 30 --all-boxes
  fsbench render --run baseline --worst 10 --profile uniad --out /tmp/worst
""")
@click.option("--work", type=click.Path(path_type=Path, file_okay=False), default=DEFAULT_WORK,
              show_default=True, help="Working directory with gt/ and runs/NAME (scores/PROFILE/NAME for the marks).")
@click.option("--run", "run", required=True, help="The run to draw (WORK/runs/NAME).")
@click.option("--sample", "sample", metavar="TOKEN",
              help="Draw this sample (a sample_token of WORK/gt/samples.parquet).")
@click.option("--scene", "scene", metavar="NAME", help="Draw every sample of this scene in time order, and a GIF.")
@click.option("--worst", "worst", type=click.IntRange(min=1), metavar="N",
              help="Draw the run's N worst samples (WORK/scores/PROFILE/NAME/samples.parquet).")
@click.option("--profile", default="foresight", show_default=True,
              help="Profile of the score gate, the evaluated ground truth and the marks (a name or a profile .json).")
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="Directory to write into [default: WORK/renders/NAME].")
@click.option("--range-m", type=click.FloatRange(min=1.0, max=1000.0), default=50.0, show_default=True,
              help="Half the side of the square window around the ego (m).")
@click.option("--all-boxes/--gated-boxes", default=False, show_default=True,
              help="Draw every box of the run, not only those passing the profile's score gate.")
@click.option("--dpi", type=click.IntRange(min=10, max=600), default=100, show_default=True,
              help="Resolution of the PNGs (and the GIF).")
@reports_errors
def render(work: Path, run: str, sample: str | None, scene: str | None, worst: int | None, profile: str,
           out: Path | None, range_m: float, all_boxes: bool, dpi: int) -> None:
    """Bird's-eye pictures of a run: lanes, ego, ground truth with futures, the run's boxes and
    forecast modes, matched / missed / false-positive marks, one PNG per sample in its ego frame."""
    from fsbench.eval.profiles import load_profile
    from fsbench.render import RenderOptions, Selection
    from fsbench.render import render as render_run

    if sum(v is not None for v in (sample, scene, worst)) != 1:
        raise click.UsageError("pass exactly one of --sample TOKEN, --scene NAME, --worst N")
    options = RenderOptions(profile=load_profile(profile), range_m=range_m, all_boxes=all_boxes, dpi=dpi)
    with locked("fsbench render", work):
        result = render_run(work, run, Selection(sample=sample, scene=scene, worst=worst), options, out)
    gif = f" and {result.gif.name}" if result.gif is not None else ""
    click.echo(f"{run}: drew {len(result.files)} samples in {result.seconds:.1f} s (frames {result.draw_seconds:.1f} s)"
               f"; wrote {len(result.files)} PNGs{gif} to {result.folder}")


@main.command(epilog="""\b
Example:
  fsbench demo --work fsbench-demo
""")
@click.option("--work", type=click.Path(path_type=Path, file_okay=False), default=Path("fsbench-demo"),
              show_default=True, help="A new or empty directory, or a previous demo's (which is replaced); the "
                                      "world goes to WORK/data.")
@click.option("--bootstrap", "resamples", type=click.IntRange(min=0), default=1000, show_default=True,
              help="Scene resamples for the comparison's confidence intervals (0: none; most of the demo's time).")
@click.option("--progress/--no-progress", default=True, show_default=True)
@reports_errors
def demo(work: Path, resamples: int, progress: bool) -> None:
    """The whole chain on a small synthetic world: synth, build-gt, anchors, predict (cv as baseline,
    stationary, anchors), score --compare baseline."""
    from fsbench.demo import moving_table, run_demo
    from fsbench.eval.profiles import DEFAULT_PROFILE

    result = run_demo(work, progress=progress, resamples=resamples, echo=click.echo)
    click.echo("")
    click.echo(result.table)
    click.echo("")
    click.echo("minADE (m) of matched moving vehicles by motion label (agents):")
    click.echo(moving_table(result.moving_vehicles))
    click.echo(f"\nwrote {work}/scores/{DEFAULT_PROFILE} (comparison.parquet, sample_deltas.parquet, report.md, "
               f"horizons.png, epa_curve.png) in {result.seconds['total']:.1f} s")


def entry() -> None:  # pragma: no cover - the installed ``fsbench`` script; tests call ``main``
    """The ``fsbench`` console script."""
    main(prog_name="fsbench")


if __name__ == "__main__":  # pragma: no cover
    entry()
