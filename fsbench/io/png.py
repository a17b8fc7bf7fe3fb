"""Minimal PNG encoding and line drawing (no plotting library needed for the small pictures
fsbench writes)."""

from __future__ import annotations

import struct
import zlib
from typing import Final

import numpy as np

PALETTE: Final[np.ndarray] = np.array(
    [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75],
     [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]], dtype=np.uint8)


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of an 8-bit grey (H, W) or RGB (H, W, 3) image."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    h, w = image.shape[:2]
    colour = 2 if image.ndim == 3 else 0
    rows = image.reshape(h, -1)
    raw = b"".join(b"\x00" + rows[r].tobytes() for r in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def draw_polyline(image: np.ndarray, points_px: np.ndarray, colour: np.ndarray, width: int = 2) -> None:
    """Draw a polyline (K, 2) of (column, row) pixel coordinates into ``image`` (H, W, 3).

    Each segment is sampled at twice its length in pixels (at least 2 samples, both ends
    included), every sample of every segment at once, then stamped with a ``width`` x ``width``
    brush."""
    h, w = image.shape[:2]
    pts = np.asarray(points_px, dtype=np.float64)
    if len(pts) < 2:
        return
    a, b = pts[:-1], pts[1:]
    n = np.maximum(np.abs(b - a).max(axis=1), 1).astype(int) * 2  # samples per segment
    seg = np.repeat(np.arange(len(a)), n)
    start = np.repeat(np.cumsum(n) - n, n)
    t = ((np.arange(n.sum()) - start) / np.repeat(n - 1, n))[:, None]
    p = np.round(a[seg] + (b[seg] - a[seg]) * t).astype(int)
    for dx in range(-(width // 2), width - width // 2):
        for dy in range(-(width // 2), width - width // 2):
            c, r = p[:, 0] + dx, p[:, 1] + dy
            ok = (c >= 0) & (c < w) & (r >= 0) & (r < h)
            image[r[ok], c[ok]] = colour


def plot_anchor_groups(groups: dict[str, np.ndarray], panel_px: int = 320) -> bytes:
    """One panel per group, left to right in the given order: its anchors (M, T, 2) in the agent
    frame (x along the heading drawn to the right, y to the left drawn up, equal scales fitted to
    the panel), the agent at the grey cross, modes coloured in order (blue = most frequent)."""
    names = list(groups)
    image = np.full((panel_px, panel_px * len(names), 3), 255, dtype=np.uint8)
    for k, name in enumerate(names):
        pts_all = np.vstack([np.zeros((1, 2)), groups[name].reshape(-1, 2)])
        lo, hi = pts_all.min(axis=0), pts_all.max(axis=0)
        span = max(float((hi - lo).max()), 2.0)
        scale = panel_px * 0.85 / span
        mid = (lo + hi) / 2
        centre = np.array([k * panel_px + panel_px / 2, panel_px / 2])

        def to_px(p: np.ndarray, centre: np.ndarray = centre, mid: np.ndarray = mid,
                  scale: float = scale) -> np.ndarray:
            return centre + np.stack([(p[:, 0] - mid[0]) * scale, -(p[:, 1] - mid[1]) * scale], 1)

        image[:, k * panel_px] = 0  # panel separator
        cross = to_px(np.zeros((1, 2)))[0].astype(int)
        image[max(cross[1] - 6, 0): cross[1] + 7, cross[0]] = 128
        image[cross[1], max(cross[0] - 6, 0): cross[0] + 7] = 128
        for m, t in enumerate(groups[name]):
            draw_polyline(image, to_px(np.vstack([[0.0, 0.0], t])), PALETTE[m % len(PALETTE)])
    return encode_png(image)
