"""Run the official nuScenes detection evaluation (devkit oracle script).

Usage::

    python detection_eval.py DATAROOT VERSION EVAL_SET RESULT_JSON OUT_DIR

Runs ``DetectionEval`` with the ``detection_cvpr_2019`` config and no rendering, so
``OUT_DIR`` receives the devkit's ``metrics_summary.json`` and ``metrics_details.json``
(and an empty ``plots/`` folder, which the devkit always creates).  The devkit prints
its metric table to stdout.  Runs inside the oracle virtual environment only.
"""

from __future__ import annotations

import os

# The devkit imports matplotlib.pyplot at import time; never ask for a display.
os.environ.setdefault("MPLBACKEND", "Agg")

from eval_args import eval_arguments  # noqa: E402
from nuscenes import NuScenes  # noqa: E402
from nuscenes.eval.common.config import config_factory  # noqa: E402
from nuscenes.eval.detection.evaluate import DetectionEval  # noqa: E402


def main() -> None:
    """Parse the command line and run the evaluation."""
    args = eval_arguments(__doc__)

    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    evaluator = DetectionEval(
        nusc,
        config=config_factory("detection_cvpr_2019"),
        result_path=args.result_json,
        eval_set=args.eval_set,
        output_dir=args.out_dir,
        verbose=False,
    )
    evaluator.main(plot_examples=0, render_curves=False)


if __name__ == "__main__":
    main()
