"""The repository stands alone: its code and docs cite papers and public code by name, and the
documents they point a reader to are files of the repository."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("README.md", "docs", "fsbench", "cli", "benchmarks")
OUTSIDE = re.compile(r"shared/(docs|seed)|/work/|\.tex\b|(?<![\w/.-])(model|result_formats|design|camera|map)\.md\b")
"""Files outside the repository: a specification folder and its documents, a paper's source, a checkout."""
DOC_PATH = re.compile(r"\bdocs/([\w-]+\.md)\b")


def text_files() -> list[Path]:
    out: list[Path] = []
    for name in SOURCES:
        path = ROOT / name
        files = [path] if path.is_file() else sorted(path.rglob("*"))
        out += [f for f in files if f.suffix in {".md", ".py", ".json"} and "__pycache__" not in f.parts]
    return out


def test_no_path_outside_the_repository() -> None:
    bad = [f"{f.relative_to(ROOT)}:{i}: {line.strip()[:100]}" for f in text_files()
           for i, line in enumerate(f.read_text().splitlines(), 1) if OUTSIDE.search(line)]
    assert not bad, "references to files outside the repository:\n" + "\n".join(bad)


def test_every_cited_document_exists() -> None:
    """A ``docs/NAME.md`` named in the code or the docs is a file of docs/."""
    known = {p.name for p in (ROOT / "docs").glob("*.md")}
    bad = [f"{f.relative_to(ROOT)}:{i}: {m.group(1)}" for f in text_files()
           for i, line in enumerate(f.read_text().splitlines(), 1)
           for m in DOC_PATH.finditer(line) if m.group(1) not in known]
    assert not bad, "documents that are not in docs/:\n" + "\n".join(bad)
