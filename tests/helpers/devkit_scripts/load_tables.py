"""Dump what the official devkit derives from a nuScenes dataroot (devkit oracle script).

Usage::

    python load_tables.py DATAROOT VERSION OUT_JSON

Writes a JSON object::

    {
      "version": VERSION,
      "table_counts": {table_name: number_of_records, ...},
      "sample": {sample_token: {"channels": [sorted key-frame channels], "num_anns": int}},
      "sample_annotation": {
        ann_token: {
          "category_name": str,
          "box_velocity": [vx, vy, vz],   # NaN written as null
          "future_6s": [[x, y], ...],     # PredictHelper.get_future_for_agent, global frame
          "past_2s": [[x, y], ...]        # PredictHelper.get_past_for_agent, global frame
        }
      }
    }

Runs inside the oracle virtual environment only.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from typing import Any

# The devkit imports matplotlib.pyplot at import time; never ask for a display.
os.environ.setdefault("MPLBACKEND", "Agg")

from nuscenes import NuScenes  # noqa: E402
from nuscenes.prediction import PredictHelper  # noqa: E402

FUTURE_SECONDS = 6.0
PAST_SECONDS = 2.0


def _finite_or_none(value: float) -> float | None:
    number = float(value)
    return None if math.isnan(number) else number


def dump(nusc: NuScenes) -> dict[str, Any]:
    """Collect the table counts and the derived per-sample and per-annotation values."""
    helper = PredictHelper(nusc)
    samples = {
        record["token"]: {
            "channels": sorted(record["data"]),
            "num_anns": len(record["anns"]),
        }
        for record in nusc.sample
    }
    annotations: dict[str, dict[str, Any]] = {}
    for record in nusc.sample_annotation:
        instance, sample = record["instance_token"], record["sample_token"]
        future = helper.get_future_for_agent(
            instance, sample, seconds=FUTURE_SECONDS, in_agent_frame=False
        )
        past = helper.get_past_for_agent(
            instance, sample, seconds=PAST_SECONDS, in_agent_frame=False
        )
        annotations[record["token"]] = {
            "category_name": record["category_name"],
            "box_velocity": [_finite_or_none(v) for v in nusc.box_velocity(record["token"])],
            "future_6s": future.tolist(),
            "past_2s": past.tolist(),
        }
    return {
        "version": nusc.version,
        "table_counts": {name: len(getattr(nusc, name)) for name in nusc.table_names},
        "sample": samples,
        "sample_annotation": annotations,
    }


def main() -> None:
    """Parse the command line, load the dataroot and write the dump."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataroot")
    parser.add_argument("version")
    parser.add_argument("out_json")
    args = parser.parse_args()

    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    with open(args.out_json, "w", encoding="utf-8") as handle:
        json.dump(dump(nusc), handle, allow_nan=False)


if __name__ == "__main__":
    main()
