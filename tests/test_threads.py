"""fsbench.threads.Task: runs in a named thread, result() joins and re-raises, a with block joins."""

from __future__ import annotations

import threading
import time

import pytest

from fsbench.threads import Task


def test_result_and_name() -> None:
    names = []
    task = Task("adder", lambda a, b=0: names.append(threading.current_thread().name) or a + b, 2, b=3)
    assert task.result() == 5 and names == ["fsbench-adder"]


def test_exception_is_raised_by_result() -> None:
    def boom() -> None:
        raise ValueError("from the thread")

    task = Task("boom", boom)
    with pytest.raises(ValueError, match="from the thread"):
        task.result()
    task.join()  # joining again is harmless


def test_with_block_joins_even_on_error() -> None:
    done = []

    def slow() -> None:
        time.sleep(0.05)
        done.append(True)

    with pytest.raises(RuntimeError), Task("slow", slow):
        raise RuntimeError("the caller failed")
    assert done == [True]
    assert not [t for t in threading.enumerate() if t.name == "fsbench-slow"]
