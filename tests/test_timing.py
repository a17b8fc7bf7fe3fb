"""The phase progress bar: shown on a terminal, erased when it closes, off otherwise."""

from __future__ import annotations

import io
import logging

import pytest

from fsbench.timing import Phases

log = logging.getLogger("test")


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize(("stream", "enabled", "shown"), [(_Terminal, True, True), (_Terminal, False, False),
                                                          (io.StringIO, True, False)])
def test_phases(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, stream: type, enabled: bool,
                shown: bool) -> None:
    err = stream()
    monkeypatch.setattr("sys.stderr", err)
    caplog.set_level(logging.DEBUG, "test")
    with Phases(log, "build-gt", 2, enabled=enabled) as phases:
        with phases.phase("annotations"):
            pass
        with phases.phase("writing"):
            pass
    text = err.getvalue()
    assert ("build-gt:" in text and "1/2" in text and "writing" in text) is shown
    assert text.endswith("\r") or not shown  # erased at the end (leave=False)
    assert [r.getMessage().split(":")[0] for r in caplog.records] == ["annotations", "writing"]
