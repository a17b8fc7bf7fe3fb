"""One helper for every concurrent step: :class:`Task`, a function run in a named thread.

fsbench overlaps work that releases the GIL (Parquet encoding, hashing, pyarrow reads) with
other work. Every such step is a :class:`Task`; its owner calls :meth:`Task.result` (which
joins the thread and re-raises its exception) before returning, or uses it as a context manager,
which joins it on the way out whatever happens, so no thread outlives the command that made it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, Generic, TypeVar

T = TypeVar("T")


class Task(Generic[T]):
    """``fn(*args, **kwargs)`` in a thread named ``fsbench-<name>``, started at once."""

    def __init__(self, name: str, fn: Callable[..., T], *args: Any, **kwargs: Any) -> None:
        self._result: T | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(fn, args, kwargs), name=f"fsbench-{name}")
        self._thread.start()

    def _run(self, fn: Callable[..., T], args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
        try:
            self._result = fn(*args, **kwargs)
        except BaseException as exc:  # noqa: BLE001 - re-raised by result()
            self._error = exc

    def result(self) -> T:
        """Wait for the thread; its return value, or its exception raised here."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._result  # type: ignore[return-value]

    def join(self) -> None:
        """Wait for the thread without raising (cleanup after another error)."""
        self._thread.join()

    def __enter__(self) -> Task[T]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.join()
