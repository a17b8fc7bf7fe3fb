"""Read tracking score files with the devkit's own deserialisers and draw its plots (tracking
oracle script).

Usage::

    python tracking_read.py SCORE_DIR PLOT_DIR

Loads ``SCORE_DIR/metrics_summary.json`` with ``TrackingMetrics.deserialize`` and
``SCORE_DIR/metrics_details.json`` with ``TrackingMetricDataList.deserialize``, draws the
devkit's ``summary_plot`` and every ``recall_metric_curve`` into ``PLOT_DIR`` (PDF, as
``TrackingEval.render`` does), and prints ``{"amota": ..., "ids": ..., "max_recall": {class: ...}}``
as JSON from the deserialised objects. Runs inside the tracking oracle environment only.
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("MPLBACKEND", "Agg")

from nuscenes.eval.tracking.constants import LEGACY_METRICS  # noqa: E402
from nuscenes.eval.tracking.data_classes import (  # noqa: E402
    TrackingMetricData,
    TrackingMetricDataList,
    TrackingMetrics,
)
from nuscenes.eval.tracking.render import recall_metric_curve, summary_plot  # noqa: E402


def main() -> None:
    """Parse the command line, read, draw, print."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("score_dir")
    parser.add_argument("plot_dir")
    args = parser.parse_args()
    with open(os.path.join(args.score_dir, "metrics_summary.json")) as f:
        metrics = TrackingMetrics.deserialize(json.load(f))
    with open(os.path.join(args.score_dir, "metrics_details.json")) as f:
        md_list = TrackingMetricDataList.deserialize(json.load(f), TrackingMetricData)
    os.makedirs(args.plot_dir, exist_ok=True)
    summary_plot(metrics.cfg, md_list, savepath=os.path.join(args.plot_dir, "summary.pdf"))
    for name in LEGACY_METRICS:
        recall_metric_curve(metrics.cfg, md_list, name, savepath=os.path.join(args.plot_dir, f"{name}.pdf"))
    print(json.dumps({"amota": metrics.compute_metric("amota"), "ids": metrics.compute_metric("ids"),
                      "max_recall": {c: float(md_list[c].max_recall) for c in metrics.class_names}}))


if __name__ == "__main__":
    main()
