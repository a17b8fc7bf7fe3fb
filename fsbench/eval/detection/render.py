"""PR-curve pictures of a detection evaluation (PNG, drawn without a plotting library)."""

from __future__ import annotations

import numpy as np

from fsbench.eval.detection.algo import MetricData
from fsbench.io.png import PALETTE, draw_polyline, encode_png


def pr_curves_png(metric_data: dict[tuple[str, float], MetricData], classes: tuple[str, ...],
                  thresholds: tuple[float, ...], panel_px: int = 200, columns: int = 5) -> bytes:
    """One panel per class (row-major, ``columns`` per row): precision (up) against recall (right)
    on [0, 1] x [0, 1], one curve per distance threshold coloured in order (blue = 0.5 m)."""
    rows = -(-len(classes) // columns)
    image = np.full((rows * panel_px, columns * panel_px, 3), 255, dtype=np.uint8)
    margin = panel_px // 10
    inner = panel_px - 2 * margin
    grey = np.array([160, 160, 160], dtype=np.uint8)
    for k, name in enumerate(classes):
        ox, oy = (k % columns) * panel_px + margin, (k // columns) * panel_px + margin
        frame = np.array([[ox, oy], [ox + inner, oy], [ox + inner, oy + inner], [ox, oy + inner], [ox, oy]], float)
        draw_polyline(image, frame, grey, width=1)
        for t, th in enumerate(thresholds):
            md = metric_data[(name, th)]
            pts = np.stack([ox + md.recall * inner, oy + (1 - md.precision) * inner], axis=1)
            draw_polyline(image, pts, PALETTE[t % len(PALETTE)], width=2)
    return encode_png(image)
