"""Run the official nuScenes tracking evaluation (tracking oracle script).

Usage::

    python tracking_eval.py DATAROOT VERSION EVAL_SET RESULT_JSON OUT_DIR

Runs ``TrackingEval`` with the ``tracking_nips_2019`` config and no rendering, so ``OUT_DIR``
receives the devkit's ``metrics_summary.json`` and ``metrics_details.json`` (and an empty
``plots/`` folder). Prints the evaluation's wall time in seconds as the last line of stdout.
Runs inside the tracking oracle environment (the devkit with motmetrics 1.4.0) only.
"""

from __future__ import annotations

import os
import time

# The devkit imports matplotlib.pyplot at import time; never ask for a display.
os.environ.setdefault("MPLBACKEND", "Agg")

from eval_args import eval_arguments  # noqa: E402
from nuscenes.eval.common.config import config_factory  # noqa: E402
from nuscenes.eval.tracking.evaluate import TrackingEval  # noqa: E402


def main() -> None:
    """Parse the command line and run the evaluation."""
    args = eval_arguments(__doc__)

    start = time.perf_counter()
    evaluator = TrackingEval(config=config_factory("tracking_nips_2019"), result_path=args.result_json,
                             eval_set=args.eval_set, output_dir=args.out_dir, nusc_version=args.version,
                             nusc_dataroot=args.dataroot, verbose=False)
    evaluator.main(render_curves=False)
    print(f"{time.perf_counter() - start:.3f}")


if __name__ == "__main__":
    main()
