"""Random byte edits of a JSON file, and what Python's ``json`` makes of the result: the property
tests of the strict readers (a submission, every JSON import format) share them."""

from __future__ import annotations

import json
from typing import Any

from hypothesis import strategies as st


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        raise ValueError("duplicate key")
    return out


def python_reading(buf: bytes) -> Any:
    """What Python's json makes of the bytes (None where it refuses them or a key repeats)."""
    try:
        return json.loads(buf.decode("utf-8"), object_pairs_hook=_no_duplicates)
    except (ValueError, RecursionError):
        return None


def edited(buf: bytes, data: st.DataObject, pieces: list[bytes]) -> bytes:
    """``buf`` after 1 to 3 edits drawn from ``data``: a piece inserted or written over, or 1-4 bytes deleted."""
    out = bytearray(buf)
    for _ in range(data.draw(st.integers(1, 3), label="edits")):
        at = data.draw(st.integers(0, len(out)), label="at")
        kind = data.draw(st.sampled_from(["insert", "replace", "delete"]), label="kind")
        piece = data.draw(st.sampled_from(pieces), label="piece")
        if kind == "insert":
            out[at:at] = piece
        elif kind == "replace":
            out[at:at + len(piece)] = piece
        else:
            del out[at:at + data.draw(st.integers(1, 4), label="width")]
    return bytes(out)
