"""The README's two fresh-machine commands stay true, and CI runs the test one verbatim."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```bash\n(.+?)\n```", text)[:2]


def test_readme_starts_with_the_two_commands() -> None:
    text = (ROOT / "README.md").read_text()
    first_block = text.split("\n", 1)[1].lstrip()
    assert first_block.startswith("```bash")
    demo, tests = readme_commands()
    for cmd in (demo, tests):
        assert "pip install torch==2.13.0 && pip install -e " in cmd
    assert "fsbench " in demo
    assert cmd.endswith("python -m pytest")


def test_ci_runs_the_readme_test_command() -> None:
    _, tests = readme_commands()
    ci = (ROOT / ".ci" / "run").read_text()
    assert tests in ci.splitlines()
