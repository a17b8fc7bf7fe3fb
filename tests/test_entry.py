"""The ``fsbench`` console script (``cli.main:entry``): exit codes and messages as click gives
them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import fsbench

ROOT = Path(__file__).resolve().parents[1]


def _entry(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    code = "import sys; sys.argv = ['fsbench', *sys.argv[1:]]; from cli.main import entry; entry()"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=cwd,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, timeout=120)


def test_success_prints_and_exits_zero(tmp_path: Path) -> None:
    out = _entry("--version", cwd=tmp_path)
    assert out.returncode == 0 and out.stdout.strip() == f"fsbench, version {fsbench.__version__}"


@pytest.mark.parametrize(("args", "code", "message"), [
    (["score", "--work", "nowhere", "--runs", "x"], 1, "Error: nowhere/gt does not exist or is incomplete"),
    (["no-such-command"], 2, "No such command 'no-such-command'"),
    (["score", "--pred", "x.json"], 2, "--pred needs --name NAME"),
])
def test_errors_keep_their_exit_code_and_message(tmp_path: Path, args: list[str], code: int, message: str) -> None:
    out = _entry(*args, cwd=tmp_path)
    assert out.returncode == code
    assert message in out.stderr
