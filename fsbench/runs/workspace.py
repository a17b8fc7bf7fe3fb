"""``Workspace(work)``: every path of a WORK directory, its lock, and the run names.

```
WORK/.fsbench.lock               held by the command that uses WORK (flock; freed when it exits)
WORK/.published/                 the generations and versions of runs/ and scores/ (fsbench.runs.publish)
WORK/gt/                         build-gt: samples.parquet, boxes.parquet, meta.json
WORK/gt/map/LOCATION/            build-gt: the HD map's lane graph (lane_nodes, lane_poses, lane_edges, map_meta)
                                 and its drivable area (drivable_area.parquet)
WORK/anchors/                    anchors: anchors.parquet, meta.json
WORK/runs/NAME/                  predict, score --pred: predictions.parquet, meta.json
WORK/scores/PROFILE/NAME/        score: metrics_summary.json, ... (one folder per profile)
WORK/scores/PROFILE/             score --compare: comparison.parquet, sample_deltas.parquet, report.md, horizons.png,
                                 epa_curve.png
WORK/models/NAME/                train: weights and losses
WORK/renders/NAME/               render: bird's-eye pictures of run NAME (PNG per sample, GIF per scene)
WORK/ablations/                  ablate (in --work-val): tableN.md, tableN.parquet, tableN_orderings.parquet
```

gt/, anchors/ and models/NAME/checkpoint are each published atomically (:mod:`fsbench.io.atomic`);
runs/ and scores/ are links into WORK/.published/current, a generation that one rename replaces,
so that a run, its scores and a comparison appear together (:mod:`fsbench.runs.publish`). A name
that starts with a dot is never a run (crash leftovers and versions are hidden that way); nor is
a name of a file written beside runs or scores (:data:`RESERVED_NAMES`). WORK/renders/NAME/ is
the exception: renders accumulate there, each file written atomically.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import functools
import json
import os
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Final

from fsbench.errors import ConfigError, DataError

MAX_NAME_CHARS: Final[int] = 100
NAME_PATTERN: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
"""Run, model and profile names (what an entry of WORK/runs may be called)."""
COMPARISON_FILES: Final[tuple[str, ...]] = ("comparison.parquet", "sample_deltas.parquet", "report.md",
                                            "horizons.png", "epa_curve.png")
"""What ``score --compare`` writes in WORK/scores/PROFILE/, beside the runs' score folders."""
RESERVED_NAMES: Final[frozenset[str]] = frozenset(COMPARISON_FILES)
"""Names no run may take: files fsbench writes beside runs or scores (compared case-insensitively,
as some file systems do)."""
_HELD: dict[str, int] = {}
"""WORK roots whose lock this process holds, and how many holders (the lock is reentrant)."""
_HELD_LOCK = threading.Lock()


MAP_DIR = "map"
"""The folder of WORK/gt holding one lane-graph folder per map location."""
DRIVABLE_AREA_FILE = "drivable_area.parquet"
"""The drivable-area polygons of a map, in its lane-graph folder (fsbench.map.drivable)."""


def check_name(name: str, what: str = "run name") -> str:
    """``name`` when it is a valid run (or profile, model) name, else ConfigError saying what is
    allowed; a run name may not be one of :data:`RESERVED_NAMES`."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name) or len(name) > MAX_NAME_CHARS:
        raise ConfigError(f"{what} {name!r}: use at most {MAX_NAME_CHARS} letters, digits, '_', '-' and '.', "
                          "starting with a letter or digit")
    if what == "run name" and name.casefold() in RESERVED_NAMES:
        raise ConfigError(f"run name {name!r}: fsbench writes a file of that name beside the runs' scores "
                          f"(WORK/scores/PROFILE/{name.casefold()}); choose another name (reserved: "
                          f"{', '.join(sorted(RESERVED_NAMES))})")
    return name


@dataclasses.dataclass(frozen=True)
class Workspace:
    """The paths of one WORK directory (nothing is created until a command writes)."""

    root: Path
    published: Path | None = None
    """Where runs/ and scores/ are read: WORK itself (None), or an unpublished generation of
    :class:`fsbench.runs.publish.Publication` (its view of the staged state)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))
        try:
            str(self.root).encode("utf-8")
        except UnicodeEncodeError:  # (bytes the file system gave that are not UTF-8: recorded paths could not be)
            shown = str(self.root).encode("utf-8", "surrogateescape").decode("utf-8", "replace")
            raise ConfigError(f"--work {shown}: the path is not valid UTF-8; fsbench records WORK's paths in JSON, "
                              "so choose a path of UTF-8 characters") from None

    # ---------------------------------------------------------------- paths
    @property
    def gt(self) -> Path:
        return self.root / "gt"

    @property
    def gt_samples(self) -> Path:
        return self.gt / "samples.parquet"

    @property
    def gt_boxes(self) -> Path:
        return self.gt / "boxes.parquet"

    @property
    def gt_maps(self) -> Path:
        return self.gt / MAP_DIR

    def gt_map(self, location: str) -> Path:
        """WORK/gt/map/LOCATION/: the lane-graph tables of one map (fsbench.map.graph)."""
        return self.gt_maps / location

    def gt_drivable_area(self, location: str) -> Path:
        """WORK/gt/map/LOCATION/drivable_area.parquet: the map's drivable-area polygons."""
        return self.gt_map(location) / DRIVABLE_AREA_FILE

    @property
    def anchors(self) -> Path:
        return self.root / "anchors"

    @property
    def anchors_file(self) -> Path:
        return self.anchors / "anchors.parquet"

    @property
    def published_store(self) -> Path:
        """WORK/.published/: the generations and versions of runs/ and scores/."""
        return self.root / ".published"

    @property
    def runs(self) -> Path:
        return (self.published or self.root) / "runs"

    def run(self, name: str) -> Path:
        return self.runs / check_name(name)

    def scores(self, profile: str) -> Path:
        """WORK/scores/PROFILE/: the scores of every run under one profile, and its comparison."""
        return (self.published or self.root) / "scores" / check_name(profile, "profile name")

    def score(self, name: str, profile: str) -> Path:
        return self.scores(profile) / check_name(name)

    def renders(self, name: str) -> Path:
        """WORK/renders/NAME/: ``fsbench render``'s pictures of run NAME (the default --out)."""
        return self.root / "renders" / check_name(name)

    @property
    def ablations(self) -> Path:
        """WORK/ablations/: ``fsbench ablate``'s tables (tableN.md, tableN.parquet, tableN_orderings.parquet)."""
        return self.root / "ablations"

    def model(self, name: str) -> Path:
        """WORK/models/NAME/: a trained model (weights, resolved config, losses)."""
        return self.root / "models" / check_name(name, "model name")

    # ---------------------------------------------------------------- contents
    @functools.cached_property
    def gt_meta(self) -> dict[str, Any]:
        """WORK/gt/meta.json, read once; DataError when it is missing or not a JSON object."""
        return read_json_object(self.gt / "meta.json", f"run `fsbench build-gt --work {self.root}` first")

    def require_gt(self) -> None:
        """DataError unless WORK/gt is there (checked before anything is written)."""
        if not (self.gt / "meta.json").is_file() or not self.gt_samples.is_file():
            raise DataError(f"{self.gt} does not exist or is incomplete: run `fsbench build-gt --work {self.root}` "
                            "first")
        _ = self.gt_meta  # read and checked once

    def run_names(self) -> list[str]:
        """The complete runs under WORK/runs (sorted; hidden leftovers and incomplete folders skipped)."""
        if not self.runs.is_dir():
            return []
        return sorted(p.name for p in self.runs.iterdir()
                      if NAME_PATTERN.fullmatch(p.name) and (p / "meta.json").is_file())  # (leftovers start with a dot)

    def run_meta(self, name: str) -> tuple[Path, dict[str, Any]]:
        """The run's folder (resolved once: its files are read from one version) and meta.json."""
        link = self.run(name)
        if not link.is_dir():
            known = self.run_names()
            raise DataError(f"{link} does not exist; runs under {self.runs}: {', '.join(known) if known else 'none'} "
                            "(import one with --pred FILE --name NAME)")
        folder = link.resolve()
        return folder, read_json_object(folder / "meta.json", "re-import or re-run it")

    # ---------------------------------------------------------------- lock
    @contextlib.contextmanager
    def lock(self, command: str, *, create: bool = False, reentrant: bool = False) -> Iterator[None]:
        """Hold WORK's lock for one command: a second command on the same WORK fails at once with
        a message naming the holder. ``create`` makes WORK when it does not exist (build-gt, demo).
        ``reentrant``: when this process holds the lock already, go on under it (a publication
        inside a command, ``ablate`` given one WORK for both splits)."""
        if create:
            make_dirs(self.root, "--work")
        elif not self.root.is_dir():
            raise DataError(f"{self.root} does not exist: run `fsbench build-gt --work {self.root}` first")
        key = os.path.realpath(self.root)
        with _HELD_LOCK:
            held = reentrant and key in _HELD
            if held:
                _HELD[key] += 1
        if held:
            try:
                yield
            finally:
                with _HELD_LOCK:
                    _HELD[key] -= 1
            return
        with self._flock(command):
            with _HELD_LOCK:
                _HELD[key] = 1
            try:
                yield
            finally:
                with _HELD_LOCK:
                    del _HELD[key]

    @contextlib.contextmanager
    def _flock(self, command: str) -> Iterator[None]:
        path = self.root / ".fsbench.lock"
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise DataError(f"{self.root}: cannot write there ({exc.strerror}); choose a --work you can write to") \
                from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                    raise
                holder = os.pread(fd, 512, 0).decode("utf-8", "replace").strip() or "another fsbench command"
                raise DataError(f"{self.root} is in use by {holder}; wait for it to finish or use another --work") \
                    from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid {os.getpid()} ({command}, since {time.strftime('%H:%M:%S')})".encode(), 0)
            yield
        finally:
            os.close(fd)  # releases the lock


def read_json_object(path: Path, hint: str) -> dict[str, Any]:
    """A JSON file that must hold an object; DataError naming the file otherwise."""
    try:
        data = json.loads(Path(path).read_bytes())
    except FileNotFoundError:
        raise DataError(f"{path} does not exist; {hint}") from None
    except (OSError, ValueError, RecursionError) as exc:
        raise DataError(f"{path}: not readable as JSON ({exc}); {hint}") from None
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected a JSON object, found a {type(data).__name__}; {hint}")
    return data


def make_dirs(path: Path, option: str) -> None:
    """``mkdir -p`` with a one-line DataError (a file in the way, no permission)."""
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise DataError(f"{option} {path}: a file is in the way of that directory") from None
    except OSError as exc:
        raise DataError(f"{option} {path}: cannot create it ({exc.strerror})") from None


def workspace(work: Any) -> Workspace:
    """``work`` as a :class:`Workspace` (library functions accept a path, a Workspace, or a
    :class:`fsbench.runs.publish.Publication`, whose staged state they then read)."""
    if isinstance(work, Workspace):
        return work
    view = getattr(work, "view", None)
    return view if isinstance(view, Workspace) else Workspace(Path(work))
