"""What build-gt computes, done the devkit's way (runs in the devkit oracle environment).

Usage: python devkit_build_gt.py DATAROOT VERSION

Loads the tables with ``NuScenes``, then for every annotation calls PredictHelper's
get_future_for_agent (6 s) and get_past_for_agent (2 s) and NuScenes.box_velocity. Prints the
load time, the per-annotation time and the total.
"""

from __future__ import annotations

import os
import sys
import time

os.environ.setdefault("MPLBACKEND", "Agg")

from nuscenes import NuScenes  # noqa: E402
from nuscenes.prediction import PredictHelper  # noqa: E402


def main() -> None:
    dataroot, version = sys.argv[1], sys.argv[2]
    start = time.perf_counter()
    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    helper = PredictHelper(nusc)
    loaded = time.perf_counter()
    for ann in nusc.sample_annotation:
        helper.get_future_for_agent(ann["instance_token"], ann["sample_token"], 6.0, False)
        helper.get_past_for_agent(ann["instance_token"], ann["sample_token"], 2.0, False)
        nusc.box_velocity(ann["token"])
    done = time.perf_counter()
    print(f"devkit: load {loaded - start:.1f} s, {len(nusc.sample_annotation)} annotations "
          f"{done - loaded:.1f} s, total {done - start:.1f} s")


if __name__ == "__main__":
    main()
