"""The decoded-image cache: decodes once, keys on path, mtime, size and target size, stays bounded."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from fsbench.errors import DataError
from fsbench.models.foresight.image_cache import ImageCache, decode_image


def _jpeg(path: Path, value: int, size: tuple[int, int] = (64, 36)) -> Path:
    Image.fromarray(np.full((size[1], size[0], 3), value, np.uint8)).save(path, quality=95)
    return path


def test_decodes_once_and_resizes(tmp_path: Path) -> None:
    path = _jpeg(tmp_path / "a.jpg", 120)
    cache = ImageCache(max_bytes=1 << 20)
    a = cache.get(path, 32, 18)
    b = cache.get(path, 32, 18)
    assert a is b and a.shape == (18, 32, 3) and a.dtype == np.uint8 and not a.flags.writeable
    assert abs(int(a.mean()) - 120) <= 2
    assert (cache.hits, cache.misses, len(cache)) == (1, 1, 1)
    full = cache.get(path, 64, 36)  # another target size: another entry
    assert full.shape == (36, 64, 3) and len(cache) == 2 and cache.bytes == a.nbytes + full.nbytes


def test_a_rewritten_file_is_decoded_again(tmp_path: Path) -> None:
    path = _jpeg(tmp_path / "a.jpg", 50)
    cache = ImageCache(max_bytes=1 << 20)
    assert abs(int(cache.get(path, 64, 36).mean()) - 50) <= 2
    _jpeg(path, 200)
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert abs(int(cache.get(path, 64, 36).mean()) - 200) <= 2 and cache.misses == 2


def test_bounded_least_recently_used_first(tmp_path: Path) -> None:
    paths = [_jpeg(tmp_path / f"{i}.jpg", 40 * i) for i in range(4)]
    one = 18 * 32 * 3
    cache = ImageCache(max_bytes=2 * one)
    cache.get(paths[0], 32, 18)
    cache.get(paths[1], 32, 18)
    cache.get(paths[0], 32, 18)  # 0 is now the most recent
    cache.get(paths[2], 32, 18)  # evicts 1
    assert len(cache) == 2 and cache.bytes == 2 * one
    misses = cache.misses
    cache.get(paths[0], 32, 18)
    assert cache.misses == misses
    cache.get(paths[1], 32, 18)
    assert cache.misses == misses + 1
    off = ImageCache(max_bytes=0)
    off.get(paths[3], 32, 18)
    assert len(off) == 0 and off.bytes == 0


def test_bad_files_are_refused(tmp_path: Path) -> None:
    cache = ImageCache(max_bytes=1 << 20)
    with pytest.raises(DataError, match="camera image missing"):
        cache.get(tmp_path / "nope.jpg", 10, 10)
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not a jpeg")
    with pytest.raises(DataError, match="not a readable image"):
        decode_image(bad, 10, 10)
    with pytest.raises(ValueError, match="max_bytes"):
        ImageCache(max_bytes=-1)
