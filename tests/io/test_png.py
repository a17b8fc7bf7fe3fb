"""The PNG writer and the line drawing, by hand."""

from __future__ import annotations

import struct
import zlib

import numpy as np

from fsbench.io.png import draw_polyline, encode_png

RED = np.array([255, 0, 0], dtype=np.uint8)


def test_horizontal_then_vertical_line_by_hand() -> None:
    img = np.zeros((10, 10, 3), dtype=np.uint8)
    draw_polyline(img, np.array([[1, 2], [6, 2], [6, 8]], float), RED, width=1)
    on = img[..., 0] == 255
    expected = np.zeros((10, 10), dtype=bool)
    expected[2, 1:7] = True  # row 2, columns 1..6
    expected[2:9, 6] = True  # column 6, rows 2..8
    np.testing.assert_array_equal(on, expected)


def test_width_two_brush_and_clipping() -> None:
    img = np.zeros((5, 5, 3), dtype=np.uint8)
    draw_polyline(img, np.array([[-3, 0], [3, 0]], float), RED, width=2)  # starts outside, clipped
    on = img[..., 0] == 255
    # a width-2 brush stamps offsets -1 and 0 in x and y: rows -1 (clipped) and 0; columns from
    # -4 (clipped) to 3
    np.testing.assert_array_equal(on[0], [True, True, True, True, False])
    assert not on[1:].any()


def test_encode_png_round_trip() -> None:
    img = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    data = encode_png(img)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    assert (width, height) == (3, 2)
    idat = data.index(b"IDAT")
    length = struct.unpack(">I", data[idat - 4:idat])[0]
    raw = zlib.decompress(data[idat + 4:idat + 4 + length])
    rows = [raw[i * 10 + 1:(i + 1) * 10] for i in range(2)]  # filter byte + 9 bytes per row
    assert b"".join(rows) == img.tobytes()
