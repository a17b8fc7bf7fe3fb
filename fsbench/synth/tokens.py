"""Deterministic nuScenes-style tokens (32 lower-case hex digits).

Each (seed, stream) pair is an independent random stream, so that tokens of one scene do not
depend on how many scenes come before it.
"""

from __future__ import annotations

import zlib

import numpy as np


def stream_seed(seed: int, *keys: int | str) -> np.random.SeedSequence:
    """A SeedSequence from ``seed`` and a path of integer or string keys."""
    ints = [int(seed)] + [k if isinstance(k, int) else zlib.crc32(k.encode()) for k in keys]
    return np.random.SeedSequence(ints)


def make_tokens(n: int, seed: int, *keys: int | str) -> list[str]:
    """``n`` distinct 128-bit hex tokens for the stream ``(seed, *keys)``."""
    if n == 0:
        return []
    rng = np.random.default_rng(stream_seed(seed, "token", *keys))
    hexed = rng.bytes(16 * n).hex()
    return [hexed[i : i + 32] for i in range(0, 32 * n, 32)]
