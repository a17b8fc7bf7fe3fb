"""A bounded cache of decoded camera images: each JPEG decoded and resized once, kept as a uint8
array (H, W, 3) keyed by (resolved path, modification time ns, file size, target size), least
recently used evicted first when the arrays exceed ``max_bytes``. A file rewritten in place gets a
new key, so a stale image is never served.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from fsbench.errors import DataError


class ImageCache:
    """``get(path, width_px, height_px)`` -> the image resized to (width, height) (bilinear), RGB
    uint8 (height, width, 3), read-only; thread-safe. ``max_bytes`` 0 disables keeping."""

    def __init__(self, max_bytes: int) -> None:
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 0:
            raise ValueError(f"max_bytes must be an integer >= 0, got {max_bytes!r}")
        self.max_bytes = max_bytes
        self.bytes = 0
        self.hits = 0
        self.misses = 0
        self._items: OrderedDict[tuple[str, int, int, int, int], np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._items)

    def get(self, path: Path, width_px: int, height_px: int) -> np.ndarray:
        path = Path(path)
        try:
            st = path.stat()
        except OSError:
            raise DataError(f"{path}: camera image missing") from None
        key = (str(path.resolve()), st.st_mtime_ns, st.st_size, int(width_px), int(height_px))
        with self._lock:
            hit = self._items.get(key)
            if hit is not None:
                self._items.move_to_end(key)
                self.hits += 1
                return hit
        image = decode_image(path, width_px, height_px)
        with self._lock:
            self.misses += 1
            if image.nbytes <= self.max_bytes and key not in self._items:
                self._items[key] = image
                self.bytes += image.nbytes
                while self.bytes > self.max_bytes:
                    _, old = self._items.popitem(last=False)
                    self.bytes -= old.nbytes
        return image


def decode_image(path: Path, width_px: int, height_px: int) -> np.ndarray:
    """The image file ``path`` as RGB uint8 (height, width, 3), resized bilinearly when its size
    differs (read-only array)."""
    try:
        with Image.open(path) as im:
            im = im.convert("RGB")
            if im.size != (width_px, height_px):
                im = im.resize((width_px, height_px), Image.BILINEAR)
            out = np.asarray(im)
    except (OSError, UnidentifiedImageError) as exc:
        raise DataError(f"{path}: not a readable image ({exc})") from None
    out.setflags(write=False)
    return out


__all__ = ["ImageCache", "decode_image"]
