"""Forecast metrics by class, distance bin, motion label and visibility bin, from the matched
pairs (plain means over the pairs of each bin, whatever the profile's aggregation)."""

from __future__ import annotations

from typing import Any, Final

import numpy as np
import pyarrow as pa

from fsbench.eval.forecast.agent_errors import PAIR_METRICS

BREAKDOWNS: Final[dict[str, str]] = {"class": "class", "distance": "distance_bin", "motion": "motion_label",
                                     "visibility": "visibility_bin"}
"""Breakdown name -> column of forecast_pairs.parquet that holds its bin."""


def forecast_breakdown_rows(pairs: pa.Table) -> list[dict[str, Any]]:
    """Long-form rows (breakdown, bin, class, metric, value, count): for every breakdown and
    bin, per class and over all classes, the mean of each per-agent metric (NaN values left out;
    ``count`` is the number of values)."""
    metrics = [m for m in pairs.column_names if m in PAIR_METRICS or m.startswith(("ade@", "fde@"))]
    cls = pairs.column("class").to_numpy(zero_copy_only=False).astype(object)
    values = {m: pairs.column(m).to_numpy() for m in metrics}
    rows: list[dict[str, Any]] = []
    for breakdown, column in BREAKDOWNS.items():
        labels = pairs.column(column).to_numpy(zero_copy_only=False).astype(object)
        for label in sorted(set(labels.tolist())):
            in_bin = labels == label
            for name in ["all"] + sorted(set(cls[in_bin].tolist())):
                sel = in_bin if name == "all" else in_bin & (cls == name)
                if breakdown == "class" and name == "all":
                    continue
                for m in metrics:
                    x = values[m][sel]
                    ok = ~np.isnan(x)
                    rows.append({"breakdown": breakdown, "bin": label, "class": name, "metric": m,
                                 "value": float(x[ok].mean()) if ok.any() else float("nan"), "count": int(ok.sum())})
    return rows
