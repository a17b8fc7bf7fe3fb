"""``fsbench score --profile nuscenes-tracking``: one run's tracks scored, and the files of
WORK/scores/PROFILE/NAME/ (what :mod:`fsbench.eval.score` calls for a profile with a tracking
part; it stages the folder in the run's publication and writes meta.json, with the sha256 of the
run and of WORK/gt, as for every profile): metrics_summary.json and metrics_details.json in the
devkit's layout, tracking.parquet, tracking_thresholds.parquet, tracking_scenes.parquet and
tracking_curves.png."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import pyarrow as pa

from fsbench.version import __version__
from fsbench.eval.ground_truth import EvalGroundTruth
from fsbench.eval.profiles import Profile
from fsbench.eval.tracking import outputs
from fsbench.eval.tracking.evaluate import TrackingResult, evaluate_tracking, load_scene_frames
from fsbench.io.atomic import atomic_write_bytes
from fsbench.io.parquet import write_table
from fsbench.runs import Predictions, Workspace
from fsbench.runs.publish import GT_FILES, file_digests
from fsbench.runs.workspace import workspace
from fsbench.threads import Task
from fsbench.timing import stopwatch

log = logging.getLogger(__name__)

SKIPPED: str = ("not scored: profile nuscenes-tracking scores the run's tracks only (the detection and forecast "
                "metrics are other profiles')")


def compute_tracking_scores(work: Path | Workspace, name: str, pred: Predictions, run_meta: dict[str, Any],
                            profile: Profile, gt: EvalGroundTruth, *, missing_samples_empty: bool = False
                            ) -> tuple[TrackingResult, dict[str, Any]]:
    """The tracking scores of run NAME under ``profile`` (a profile with a tracking part) and the
    meta.json of its scores (nothing written)."""
    ws = workspace(work)
    config = profile.tracking
    if config is None:
        raise ValueError(f"profile {profile.name} has no tracking part")
    with Task("gt-sha256", file_digests, ws.gt.resolve(), GT_FILES) as gt_sha256:  # while scoring (no GIL)
        source = str(run_meta.get("source", {}).get("path", name))
        frames = load_scene_frames(ws, gt)
        with stopwatch(log, "tracking metrics"):
            result = evaluate_tracking(pred, gt, frames, config, source=source,
                                       allow_missing=missing_samples_empty)
        gt_meta = ws.gt_meta
        meta = {"fsbench_version": __version__, "run": name, "profile": profile.name,
                "profile_version": profile.version, "resolved_profile": profile.to_json(),
                "tracking_config": config.to_json(), "missing_samples_empty": missing_samples_empty,
                "tracking_scored": True, "detection_scored": False, "forecast_scored": False,
                "detection": SKIPPED,
                "inputs": {"run": run_meta.get("source", {"path": str(ws.run(name))}),
                           "gt_sha256": gt_sha256.result(), "gt_boxes_sha256": gt_sha256.result()["boxes.parquet"],
                           "gt_split": gt_meta.get("split"), "gt_version": gt_meta.get("version")},
                "evaluated_boxes": {"ground_truth": result.n_boxes[0], "tracks": result.n_boxes[1],
                                    "note": "after the filters, interpolated boxes included"},
                "frames": {"translation": "global (distances in the xy plane; ego distances to the LIDAR_TOP ego "
                                          "pose)"}}
    return result, meta


def write_tracking_files(tmp: Path, result: TrackingResult, submission_meta: dict[str, Any], name: str,
                         profile: str) -> None:
    """Write the tracking score files of run ``name`` into ``tmp`` (the staged folder of
    WORK/scores/PROFILE/NAME/; meta.json is the caller's)."""
    import fsbench.plots as plots

    with stopwatch(log, "writing tracking scores"):
        atomic_write_bytes(tmp / "metrics_summary.json",
                           json.dumps(outputs.summary(result, submission_meta), indent=2).encode())
        atomic_write_bytes(tmp / "metrics_details.json", json.dumps(outputs.details(result), indent=2).encode())
        for stem, table in (("tracking", outputs.metric_rows(result)), ("tracking_thresholds",
                                                                        outputs.threshold_rows(result)),
                            ("tracking_scenes", outputs.scene_rows(result))):
            write_table(_with_run(table, name, profile), tmp / f"{stem}.parquet",
                        dictionary=["run", "profile", "class", *(["metric"] if "metric" in table.column_names
                                                                 else ["scene_token"])])
        fig = plots.tracking_curves_figure(
            {c: (md["recall_hypo"], md["motar"], md["motp"]) for c, md in result.metric_data.items()},
            {c: result.label_metrics["amota"][c] for c in result.config.class_names},
            f"Tracking: MOTAR and MOTP over the recall thresholds (run {name}, profile {profile})")
        atomic_write_bytes(tmp / "tracking_curves.png", plots.png_bytes(fig))


def _with_run(table: pa.Table, run: str, profile: str) -> pa.Table:
    n = table.num_rows
    return table.add_column(0, "profile", pa.array([profile] * n, pa.string())).add_column(
        0, "run", pa.array([run] * n, pa.string()))

