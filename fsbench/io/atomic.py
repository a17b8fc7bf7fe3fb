"""Atomic files and directories: a reader sees the complete old or the complete new version.

- Files: written to a temporary sibling, flushed, then renamed over the target.
- Directories: filled under a temporary sibling, renamed to a version ``.NAME.v<id>``, and
  published by renaming a fresh symbolic link ``NAME -> .NAME.v<id>`` over the old one (one
  ``rename``, atomic on POSIX); the old version is removed afterwards. A ``kill -9`` at any
  moment leaves ``NAME`` pointing at a complete version; what a crash leaves behind
  (``.NAME.*.tmp``, unpublished versions, links) is removed by the next write of ``NAME``
  (:func:`clean_leftovers`) and ignored by readers, which list only names without a dot.

Outputs get the permissions the process umask gives (not the 0600 / 0700 of ``tempfile``).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import IO

_UMASK = os.umask(0)
os.umask(_UMASK)
_LEFTOVER = re.compile(r"^\.(?P<name>.+)\.(?:v[0-9a-f]{32}|[A-Za-z0-9_]{8}\.tmp|[0-9a-f]{32}\.link|old)$")
"""Hidden siblings this module makes for NAME: versions, temporary files and directories, links."""


def _mode(directory: bool) -> int:
    return (0o777 if directory else 0o666) & ~_UMASK


@contextlib.contextmanager
def atomic_open(path: Path) -> Iterator[IO[bytes]]:
    """Open ``path`` for writing (binary) through a temporary sibling that replaces it on success.

    On any exception the temporary file is removed and ``path`` keeps its previous content.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, _mode(False))
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, FileExistsError) and exc.filename is None:
            # a write error (disk full, quota, I/O) carries no path: name the file being written
            raise OSError(exc.errno, f"{exc.strerror or exc} (writing)", str(path)) from exc
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path) as fh:
        fh.write(data)


class StagedDirectory:
    """A directory filled under a temporary name (:attr:`tmp`) and published as ``path`` by
    :meth:`publish`, or removed by :meth:`discard` (also on leaving a ``with`` block unpublished)."""

    def __init__(self, path: Path, *, overwrite: bool = False) -> None:
        self.path = Path(path)
        if not overwrite and (self.path.exists() or self.path.is_symlink()):
            raise FileExistsError(f"{self.path} already exists; pass overwrite to replace it")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        clean_leftovers(self.path)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent))
        os.chmod(self.tmp, _mode(True))
        self.published = False

    def publish(self) -> Path:
        """Make the filled directory ``path`` in one rename; returns ``path``."""
        parent, name = self.path.parent, self.path.name
        version = parent / f".{name}.v{uuid.uuid4().hex}"
        os.rename(self.tmp, version)
        link = parent / f".{name}.{uuid.uuid4().hex}.link"
        os.symlink(version.name, link)
        old = None
        if self.path.is_symlink():
            old = parent / os.readlink(self.path)
        elif self.path.exists():  # a plain directory (older fsbench): moved aside, then replaced
            old = parent / f".{name}.v{uuid.uuid4().hex}"
            os.rename(self.path, old)
        os.replace(link, self.path)
        self.published = True
        if old is not None and old.parent == parent and _LEFTOVER.match(old.name):
            shutil.rmtree(old, ignore_errors=True)
        return self.path

    def discard(self) -> None:
        if not self.published:
            shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> StagedDirectory:
        return self

    def __exit__(self, *exc: object) -> None:
        self.discard()


@contextlib.contextmanager
def atomic_directory(path: Path, *, overwrite: bool = False) -> Iterator[Path]:
    """Build a directory under a temporary name and publish it as ``path`` on success (see the
    module docstring). Yields the temporary directory to fill. With ``overwrite`` an existing
    ``path`` is replaced only once the new one is complete; otherwise it is an error."""
    with StagedDirectory(path, overwrite=overwrite) as staged:
        yield staged.tmp
        staged.publish()


def clean_leftovers(path: Path) -> None:
    """Remove what crashed writes of ``path`` left beside it (never the version it points to)."""
    path = Path(path)
    parent = path.parent
    current = os.readlink(path) if path.is_symlink() else None
    for entry in os.scandir(parent):
        m = _LEFTOVER.match(entry.name)
        if m is None or m.group("name") != path.name or entry.name == current:
            continue
        if entry.is_dir(follow_symlinks=False):
            shutil.rmtree(entry.path, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(entry.path)
