"""Array aliases used across fsbench, so that shapes can be stated once in docstrings.

Shapes are written in docstrings as ``(N, 3)`` etc.; these aliases fix only the dtype.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
"""float64 array; positions and box parameters are always float64."""
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
StrArray = npt.NDArray[np.object_]
"""object array of Python ``str`` (tokens, names)."""

__all__ = ["FloatArray", "IntArray", "BoolArray", "StrArray"]
