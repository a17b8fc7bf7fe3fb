"""What a reader of WORK sees, as sha256 per path: the tests of failed commands compare it before
and after (runs, scores, gt, anchors and the comparison set must be byte for byte as they were)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def outputs_sha256(work: Path) -> dict[str, str]:
    """{path relative to WORK: sha256} of every file a reader reaches from WORK's visible entries
    (links followed, as ``WORK/runs/NAME/...`` resolves them); hidden entries (the lock, the
    publication store reached only through the links) are not listed themselves."""
    out: dict[str, str] = {}
    work = Path(work)
    if not work.is_dir():
        return out
    for top in sorted(p for p in work.iterdir() if not p.name.startswith(".")):
        paths = [top] if top.is_file() else sorted(p for p in _walk(top) if p.is_file())
        for p in paths:
            out[str(p.relative_to(work))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _walk(folder: Path) -> list[Path]:
    found = []
    for root, dirs, files in os.walk(folder, followlinks=True):
        dirs[:] = [d for d in dirs if not d.startswith(".")]
        found += [Path(root) / f for f in files if not f.startswith(".")]
    return found
