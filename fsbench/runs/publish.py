"""Publishing runs, scores and comparisons together: one rename makes a whole command's outputs visible.

``WORK/runs`` and ``WORK/scores`` are symbolic links into the current *generation*, a directory
that holds one link per run (``runs/NAME``) and per score (``scores/PROFILE/NAME``) to an
immutable version folder, and the comparison files of each profile::

    WORK/runs   -> .published/current/runs            (made once)
    WORK/scores -> .published/current/scores          (made once)
    WORK/.published/current -> g<id>                  (the one pointer: replaced to publish)
    WORK/.published/g<id>/runs/NAME -> ../../v/<version>
    WORK/.published/g<id>/scores/PROFILE/NAME -> ../../../v/<version>
    WORK/.published/g<id>/scores/PROFILE/comparison.parquet, report.md, ...   (hard links between generations)
    WORK/.published/v/<version>/                      (a run's or a score's files, never changed once linked)

A :class:`Publication` copies the current generation into a new one (links and hard links:
milliseconds), stages new versions into it (a run, its scores, a comparison), and
:meth:`Publication.publish` makes it current by renaming one link over ``current``. A reader (and
a ``kill -9`` at any moment) therefore sees the whole old or the whole new state: never a new
run beside the old run's scores. Replacing a run drops its scores under every profile in the same
rename (and the comparison set of each such profile, unless the publication writes a new one),
unless the publication holds new ones, so every published score is of the run beside it (its meta.json records the sha256 of that run's files and of WORK/gt, which :func:`current_scores`
checks for the ground truth, rebuilt independently). Versions and generations that the current
generation does not reference (earlier states, crash leftovers) are removed by the next
publication. A WORK of an older fsbench (plain ``runs/`` and ``scores/`` folders) is moved
into the layout on its first publication.

Publishing requires WORK's lock (:meth:`Workspace.lock`); a :class:`Publication` takes it when
the calling process does not hold it yet.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Final

from fsbench.errors import DataError
from fsbench.nuscenes.jsonio import sha256_of
from fsbench.runs.workspace import COMPARISON_FILES, NAME_PATTERN, Workspace, check_name, read_json_object, workspace
from fsbench.threads import Task

log = logging.getLogger(__name__)

KINDS: Final[tuple[str, ...]] = ("runs", "scores")
RUN_FILES: Final[tuple[str, ...]] = ("predictions.parquet", "meta.json")
"""The files of a run whose sha256 its scores record."""
GT_FILES: Final[tuple[str, ...]] = ("samples.parquet", "boxes.parquet")
"""The files of WORK/gt whose sha256 scores record: those scores are computed from (its meta.json
and map are not read by scoring)."""


def file_digests(folder: Path, names: tuple[str, ...]) -> dict[str, str | None]:
    """{file name: sha256 of folder/name} (None for a missing file), hashed in threads."""
    tasks = {n: Task(f"sha256-{n}", sha256_of, Path(folder) / n) for n in names if (Path(folder) / n).is_file()}
    return {n: tasks[n].result() if n in tasks else None for n in names}


def _target(link: Path) -> Path:
    """Where a relative link points, as a normal path (not resolved further)."""
    return Path(os.path.normpath(link.parent / os.readlink(link)))


def _copy_file(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:  # a file system without hard links
        shutil.copy2(src, dst)


class Publication:
    """New versions of runs, scores and comparisons, staged in a new generation and published
    together by :meth:`publish` (see the module docstring); :meth:`discard` (also on leaving a
    ``with`` block unpublished) removes them. Readers given the publication (``workspace(pub)``:
    :attr:`view`) see the staged state."""

    def __init__(self, work: Path | Workspace) -> None:
        self.ws = dataclasses.replace(workspace(work), published=None)
        self._lock = contextlib.ExitStack()
        self._lock.enter_context(self.ws.lock("fsbench (publishing)", create=True, reentrant=True))  # (usually held)
        root = self.ws.root
        self._fresh = not any((root / k).exists() or (root / k).is_symlink() for k in KINDS) \
            and not self.ws.published_store.exists()  # (a failed first publication leaves no layout behind)
        try:
            _ensure_layout(self.ws)
            collect(self.ws)
            store = self.ws.published_store
            self.gen = store / f"g{uuid.uuid4().hex}"
            _copy_generation(store / "current", self.gen)
        except BaseException:
            self._lock.close()
            raise
        self.view = dataclasses.replace(self.ws, published=self.gen)
        self._runs: set[str] = set()
        self._scores: set[tuple[str, str]] = set()
        self._comparisons: set[str] = set()
        self._tasks: list[Task[Any]] = []
        self.published = False

    # ------------------------------------------------------------------ staging
    def _version(self, kind: str, link: Path) -> Path:
        folder = self.ws.published_store / "v" / f"{kind}-{link.name}-{uuid.uuid4().hex}"
        folder.mkdir(parents=True)
        link.parent.mkdir(parents=True, exist_ok=True)
        tmp = link.parent / f".{link.name}.{uuid.uuid4().hex}.link"
        os.symlink(os.path.relpath(folder, link.parent), tmp)
        os.replace(tmp, link)  # (the generation is not published yet: nobody reads it)
        return folder

    def run(self, name: str) -> Path:
        """An empty folder that becomes WORK/runs/NAME on publishing (replacing the run: its
        scores are dropped unless this publication stages new ones)."""
        self._runs.add(check_name(name))
        return self._version("run", self.view.run(name))

    def scores(self, name: str, profile: str) -> Path:
        """An empty folder that becomes WORK/scores/PROFILE/NAME on publishing."""
        self._scores.add((check_name(name), profile))
        return self._version(f"score-{profile}", self.view.score(name, profile))

    def comparison(self, profile: str) -> Path:
        """WORK/scores/PROFILE/ of the new generation, emptied of the previous comparison's files,
        where the new ones are written (the current generation keeps its own)."""
        self._comparisons.add(profile)
        folder = self.view.scores(profile)
        folder.mkdir(parents=True, exist_ok=True)
        for name in COMPARISON_FILES:
            (folder / name).unlink(missing_ok=True)
        return folder

    def track(self, task: Task[Any]) -> None:
        """A writer of a staged version: joined by :meth:`finished`, :meth:`publish` and :meth:`discard`."""
        self._tasks.append(task)

    def finished(self) -> None:
        """Wait for every tracked writer (re-raising its error)."""
        for task in self._tasks:
            task.result()

    # ------------------------------------------------------------------ publishing
    def publish(self) -> None:
        """Make the staged generation WORK's current one in one rename."""
        self.finished()
        profiles = self.gen / "scores"
        for name in self._runs:  # a replaced run's old scores go with it, and the comparison made of them
            for profile in (p for p in profiles.iterdir() if p.is_dir()) if profiles.is_dir() else ():
                link = profile / name
                if (name, profile.name) not in self._scores and (link.is_symlink() or link.exists()):
                    link.unlink()
                    if profile.name not in self._comparisons:
                        for file in COMPARISON_FILES:
                            (profile / file).unlink(missing_ok=True)
        _point(self.ws.published_store, self.gen.name)
        self.published = True
        try:
            collect(self.ws)
        except OSError as exc:  # published all the same; the next publication removes what is left
            log.warning("%s: could not remove earlier versions (%s)", self.ws.published_store, exc)
        self._lock.close()

    def discard(self) -> None:
        for task in self._tasks:
            task.join()
        if not self.published:
            shutil.rmtree(self.gen, ignore_errors=True)
            with contextlib.suppress(OSError):
                collect(self.ws)
                if self._fresh:
                    for kind in KINDS:
                        (self.ws.root / kind).unlink(missing_ok=True)
                    shutil.rmtree(self.ws.published_store)
        self._lock.close()

    def __enter__(self) -> Publication:
        return self

    def __exit__(self, *exc: object) -> None:
        self.discard()


@contextlib.contextmanager
def publication(work: Path | Workspace | Publication) -> Iterator[Publication]:
    """``work`` itself when it is a :class:`Publication` (the caller publishes it), else a new
    one that is published when the block ends without an error."""
    if isinstance(work, Publication):
        yield work
        return
    with Publication(work) as pub:
        yield pub
        pub.publish()


# ---------------------------------------------------------------------- the layout
def _point(store: Path, generation: str) -> None:
    """Make ``store/current`` point to ``generation`` (one rename)."""
    tmp = store / f".current.{uuid.uuid4().hex}.link"
    os.symlink(generation, tmp)
    os.replace(tmp, store / "current")


def _copy_generation(current: Path, new: Path) -> None:
    """A new generation holding the same links and comparison files as ``current`` (or none)."""
    for kind in KINDS:
        (new / kind).mkdir(parents=True)
    if not current.is_dir():
        return
    for entry in os.scandir(current / "runs"):
        if entry.is_symlink() and NAME_PATTERN.fullmatch(entry.name):
            os.symlink(os.readlink(entry.path), new / "runs" / entry.name)
    for profile in os.scandir(current / "scores"):
        if not (profile.is_dir(follow_symlinks=False) and NAME_PATTERN.fullmatch(profile.name)):
            continue
        dst = new / "scores" / profile.name
        dst.mkdir()
        for entry in os.scandir(profile.path):
            if not NAME_PATTERN.fullmatch(entry.name):
                continue
            if entry.is_symlink():
                os.symlink(os.readlink(entry.path), dst / entry.name)
            elif entry.is_file(follow_symlinks=False):
                _copy_file(Path(entry.path), dst / entry.name)


def _ensure_layout(ws: Workspace) -> None:
    """WORK/runs and WORK/scores as links into the current generation, moving the plain folders
    of an older fsbench in (each step leaves a state that readers, and the next call, accept)."""
    store, root = ws.published_store, ws.root
    store.mkdir(exist_ok=True)
    plain = [k for k in KINDS if (root / k).is_dir() and not (root / k).is_symlink()]
    if plain or not (store / "current").is_symlink():
        legacy = store / "legacy" / uuid.uuid4().hex
        gen = store / f"g{uuid.uuid4().hex}"
        _copy_generation(store / "current", gen)
        for kind in plain:
            _adopt(root / kind, legacy / kind, gen / kind, kind)
        _point(store, gen.name)
        for kind in plain:
            legacy.mkdir(parents=True, exist_ok=True)
            os.rename(root / kind, legacy / kind)  # (until the link below, a reader finds no WORK/<kind>)
    for kind in KINDS:
        link = root / kind
        if not link.is_symlink():
            tmp = root / f".{kind}.{uuid.uuid4().hex}.link"
            os.symlink(os.path.join(store.name, "current", kind), tmp)
            os.replace(tmp, link)


def _adopt(folder: Path, moved: Path, gen: Path, kind: str) -> None:
    """Links in ``gen`` to the entries of an older fsbench's plain ``folder`` (WORK/runs or
    WORK/scores) as they will be found once it is moved to ``moved``."""
    def link(entry: os.DirEntry[str], dst_dir: Path, src_dir: Path) -> None:
        (dst_dir / entry.name).unlink(missing_ok=True)
        os.symlink(os.path.relpath(src_dir / entry.name, dst_dir), dst_dir / entry.name)

    if kind == "runs":
        for entry in os.scandir(folder):
            if NAME_PATTERN.fullmatch(entry.name) and entry.is_dir():
                link(entry, gen, moved)
        return
    for profile in os.scandir(folder):
        if not (NAME_PATTERN.fullmatch(profile.name) and profile.is_dir()):
            continue
        dst = gen / profile.name
        dst.mkdir(exist_ok=True)
        for entry in os.scandir(profile.path):
            if not NAME_PATTERN.fullmatch(entry.name):
                continue
            if entry.is_dir():
                link(entry, dst, moved / profile.name)
            elif entry.is_file():
                (dst / entry.name).unlink(missing_ok=True)
                _copy_file(Path(entry.path), dst / entry.name)


def _referenced(gen: Path) -> set[str]:
    """The real paths of every version the generation links to."""
    out: set[str] = set()
    for link in [*(gen / "runs").glob("*"), *(gen / "scores").glob("*/*")]:
        if link.is_symlink():
            out.add(os.path.realpath(link))
    return out


def collect(ws: Workspace) -> None:
    """Remove generations other than the current one, and versions (and moved folders of an
    older fsbench) that it does not reference: earlier states and crash leftovers."""
    store = ws.published_store
    current = store / "current"
    if not current.is_symlink():
        return
    live = os.readlink(current)
    keep = _referenced(store / live)
    for entry in os.scandir(store):
        if entry.name.startswith("g") and entry.name != live and entry.is_dir(follow_symlinks=False):
            shutil.rmtree(entry.path, ignore_errors=True)
        elif entry.name.startswith(".current.") and entry.name.endswith(".link"):
            os.unlink(entry.path)
    versions = store / "v"
    if versions.is_dir():
        for entry in os.scandir(versions):
            if os.path.realpath(entry.path) not in keep:
                shutil.rmtree(entry.path, ignore_errors=True)
    legacy = store / "legacy"
    if legacy.is_dir():
        for moved in os.scandir(legacy):
            used = any(k.startswith(os.path.realpath(moved.path) + os.sep) for k in keep)
            if not used:
                shutil.rmtree(moved.path, ignore_errors=True)


# ---------------------------------------------------------------------- stale scores
def rescore_hint(ws: Workspace, name: str, profile: str) -> str:
    return f"rescore: `fsbench score --work {ws.root} --runs {name} --profile {profile}`"


def gt_digests(work: Path | Workspace | Publication) -> dict[str, str | None]:
    """The sha256 of WORK/gt's files that scores record (:data:`GT_FILES`)."""
    return file_digests(workspace(work).gt.resolve(), GT_FILES)


def current_scores(work: Path | Workspace | Publication, name: str, profile: str,
                   gt_sha256: dict[str, str | None] | None = None) -> tuple[Path, dict[str, Any]]:
    """The folder (resolved: one version) and meta.json of WORK/scores/PROFILE/NAME, checked to be
    the scores of run NAME and WORK/gt as they are now (the sha256 its meta records of their
    files; ``gt_sha256``: WORK/gt's, when the caller hashed them already); DataError saying to
    rescore otherwise."""
    ws = workspace(work)
    link = ws.score(name, profile)
    hint = rescore_hint(ws, name, profile)
    if not link.is_dir():
        raise DataError(f"{link} does not exist: score run {name} under profile {profile} first ({hint[0].upper()}"
                        f"{hint[1:]})")
    folder = link.resolve()
    meta = read_json_object(folder / "meta.json", hint)
    inputs = meta.get("inputs") if isinstance(meta.get("inputs"), dict) else {}
    recorded_run, recorded_gt = inputs.get("run_sha256"), inputs.get("gt_sha256")
    if not isinstance(recorded_run, dict) or not isinstance(recorded_gt, dict):
        raise DataError(f"{link}: scored by an older fsbench that did not record the sha256 of run {name} and "
                        f"WORK/gt; {hint}")
    run_link = ws.run(name)
    if not run_link.is_dir():
        raise DataError(f"{link}: run {name} does not exist (its scores are of a removed run); {hint}")
    run_now = file_digests(run_link.resolve(), RUN_FILES)
    gt_now = gt_sha256 if gt_sha256 is not None else gt_digests(ws)
    if run_now != recorded_run:
        raise DataError(f"{link} is stale: it scores another version of run {name} (the sha256 of its "
                        f"{', '.join(n for n in RUN_FILES if run_now.get(n) != recorded_run.get(n))} differs); {hint}")
    if gt_now != recorded_gt:
        raise DataError(f"{link} is stale: WORK/gt changed since it was scored (the sha256 of "
                        f"{', '.join(n for n in GT_FILES if gt_now.get(n) != recorded_gt.get(n))} differs); {hint}")
    return folder, meta
