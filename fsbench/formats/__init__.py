"""Importers and exporters for the result files of the field (docs/formats.md, "Importers").

One module per format, each a :class:`~fsbench.formats.base.Format` (recognise, read, write):
``uniad`` (results_nusc.json), ``uniad-pkl`` (the test pickle), ``sparsedrive`` (the test
pickle), ``vip3d`` (results_nusc.json), ``mfeval`` (its input JSON), ``nuscenes-prediction`` (the
prediction challenge's submission), ``nuscenes-tracking`` (the tracking submission: tracks, no
forecasts). Reading turns a file into a run's predictions with global
forecasts (M x T x 2 absolute positions, M probabilities); writing is the inverse, so
``read(write(run)) == run``.

- :func:`read_formatted`: a file as Predictions and its run meta, nothing written;
- :func:`import_file`: that, written as WORK/runs/NAME/ (validated first, published in one rename);
- :func:`export_run`: WORK/runs/NAME/ written as a file of a format (atomically).

Pickles are unpickled only with ``allow_pickle`` (unpickling runs code from the file), after a
logged warning.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import pickle
from pathlib import Path
from typing import Any, Final

from fsbench.errors import DataError
from fsbench.formats import (
    mfeval,
    nuscenes_prediction,
    nuscenes_tracking,
    sparsedrive,
    uniad,
    uniad_pkl,
    vip3d,
)
from fsbench.formats.base import Context, Format, fields_of
from fsbench.io import strictjson
from fsbench.runs.predictions import Predictions
from fsbench.runs.workspace import Workspace, workspace

log = logging.getLogger(__name__)

FORMATS: Final[dict[str, Format]] = {f.name: f for f in (
    uniad.FORMAT, uniad_pkl.FORMAT, sparsedrive.FORMAT, vip3d.FORMAT, mfeval.FORMAT, nuscenes_prediction.FORMAT,
    nuscenes_tracking.FORMAT)}
"""Every format by name."""
FORMAT_NAMES: Final[tuple[str, ...]] = tuple(FORMATS)
_PICKLE_SUFFIXES: Final[tuple[str, ...]] = (".pkl", ".pickle")


def is_pickle(path: Path, head: bytes) -> bool:
    """A pickle by its name or its first byte (protocol 2+ starts with 0x80)."""
    return path.suffix.lower() in _PICKLE_SUFFIXES or head[:1] == b"\x80"


def load_file(path: Path, allow_pickle: bool = False) -> tuple[Any, strictjson.Document | None]:
    """The decoded file and, for JSON, its :class:`~fsbench.io.strictjson.Document`: JSON is read
    strictly (:func:`fsbench.io.strictjson.loads`: no key twice, no infinity or number beyond
    float64 / 64-bit integers, no lone surrogate; NaN only where a format allows it), a pickle only
    when ``allow_pickle``; DataError otherwise."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path} does not exist")
    try:
        buf = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    if is_pickle(path, buf):
        if not allow_pickle:
            raise DataError(f"{path} is a pickle: unpickling runs code from the file; pass --allow-pickle if you "
                            "trust it")
        log.warning("%s: unpickling it (--allow-pickle): this runs any code the file holds", path)
        try:
            return pickle.loads(buf), None
        except ModuleNotFoundError as exc:
            raise DataError(f"{path}: the pickle needs module {exc.name!r} (e.g. mmdet3d boxes or torch tensors): "
                            "install it, or save the arrays as numpy arrays") from None
        except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
            raise DataError(f"{path}: cannot unpickle it: {type(exc).__name__}: {str(exc)[:200]}") from None
    doc = strictjson.loads(buf, path)
    return doc.value, doc


_SNIFF_BYTES: Final[int] = 1 << 20
_FORECAST_FIELDS: Final[tuple[tuple[bytes, str], ...]] = ((b'"predict_traj"', "uniad"), (b'"pred_outputs"', "vip3d"),
                                                           (b'"traj_prob"', "mfeval"))


def forecast_fields_format(path: Path) -> str | None:
    """The format whose forecast field the first MiB of a JSON file names (``predict_traj``:
    uniad, ``pred_outputs``: vip3d, ``traj_prob``: mfeval), else None: a submission whose
    forecasts the submission reader would ignore."""
    try:
        with open(path, "rb") as f:
            head = f.read(_SNIFF_BYTES)
    except OSError:
        return None
    return next((name for field, name in _FORECAST_FIELDS if field in head), None)


def formats_that_fit(data: Any) -> list[str]:
    return [name for name, f in FORMATS.items() if _fits(f, data)]


def _fits(fmt: Format, data: Any) -> bool:
    try:
        return bool(fmt.looks_like(data))
    except Exception:  # noqa: BLE001 - a detector never fails on a strange file
        return False


def _layout_error(path: Path, data: Any, wanted: str | None) -> DataError:
    found = fields_of(data)
    fits = formats_that_fit(data)
    shown = ", ".join(found[:20]) + (", ..." if len(found) > 20 else "") if found else f"a {type(data).__name__}"
    fit = (", ".join(fits) if fits else
           "none of " + ", ".join(FORMAT_NAMES) + " (or a nuScenes submission: drop --format)")
    head = f"is not a {wanted} file ({FORMATS[wanted].layout})" if wanted else "has an unknown layout"
    return DataError(f"{path} {head}; fields found: {shown}; formats that fit: {fit}")


def resolve(path: Path, data: Any, fmt: str | None) -> Format:
    """The format ``fmt`` (checked against the file), or the one format the file fits."""
    if fmt is not None:
        if fmt not in FORMATS:
            raise DataError(f"unknown format {fmt!r}; known: {', '.join(FORMAT_NAMES)}")
        if not _fits(FORMATS[fmt], data):
            raise _layout_error(path, data, fmt)
        return FORMATS[fmt]
    fits = formats_that_fit(data)
    if len(fits) != 1:
        raise _layout_error(path, data, None)
    return FORMATS[fits[0]]


def read_file(ctx: Context, fmt: str | None, allow_pickle: bool = False) -> tuple[Predictions, Format]:
    """The file ``ctx.path`` decoded (:func:`load_file`) and read by its format (``fmt``, or the one
    its fields fit); ``ctx`` may carry the sample frames already loaded."""
    data, doc = load_file(ctx.path, allow_pickle)
    form = resolve(ctx.path, data, fmt)
    return form.read(data, dataclasses.replace(ctx, document=doc)), form


def read_formatted(work: Path | Workspace, name: str, path: Path, fmt: str | None,
                   allow_pickle: bool = False) -> tuple[Predictions, dict[str, Any]]:
    """A result file of a format as a run: its predictions (forecasts global) and meta.json."""
    from fsbench.nuscenes.jsonio import sha256_of
    from fsbench.runs import imported_meta

    ws = workspace(work)
    ws.require_gt()
    path = Path(path)
    pred, form = read_file(Context(path, ws), fmt, allow_pickle)
    meta = imported_meta(name, path, sha256_of(path), pred)
    meta["forecast_frame"] = "global"
    meta["import"] = {"format": form.name, "tool": form.tool, "layout": form.layout}
    return pred, meta


def import_file(work: Path | Workspace, name: str, path: Path, fmt: str | None,
                allow_pickle: bool = False) -> tuple[Predictions, Path]:
    """Read a result file of a format and write it as WORK/runs/NAME/ (validated first,
    published in one rename: a failed import leaves no run)."""
    from fsbench.runs import StagedRun, check_name, publication

    ws = workspace(work)
    check_name(name)
    pred, meta = read_formatted(ws, name, path, fmt, allow_pickle)
    with publication(ws) as pub:
        StagedRun(pub, name, pred, meta)
    return pred, ws.run(name)


def export_run(work: Path | Workspace, name: str, fmt: str, out: Path) -> tuple[Predictions, Path]:
    """Write run NAME as a file of format ``fmt`` at ``out`` (atomically); JSON formats as
    Python's ``json`` writes them (NaN for unknown velocities), pickles with protocol 4 and
    only numpy arrays, lists, dicts and strings inside."""
    from fsbench.eval.forecast.frames import forecast_frame
    from fsbench.formats.base import load_frames
    from fsbench.io.atomic import atomic_write_bytes
    from fsbench.runs import read_run

    if fmt not in FORMATS:
        raise DataError(f"unknown format {fmt!r}; known: {', '.join(FORMAT_NAMES)}")
    ws = workspace(work)
    ws.require_gt()
    pred, meta = read_run(ws, name)
    form = FORMATS[fmt]
    if form.forecasts and (pred.trajs is None or pred.trajs_prob is None):
        raise DataError(f"run {name} has no forecasts (trajs, trajs_prob); format {fmt} carries them for every box")
    ctx = Context(Path(out), ws)
    frame = forecast_frame(meta, str(ws.run(name))) if form.forecasts else None
    if frame is not None and frame.value != "global":
        from fsbench.eval.forecast.frames import to_global

        frames = load_frames(ws)
        rows = frames.positions(pred.sample_tokens, ws.run(name))[pred.sample]
        pred = dataclasses.replace(pred, trajs=to_global(pred.trajs, frame, rows, pred.translation, frames.to_sensor,
                                                         frames.origin))
    obj = form.write(pred, ctx)
    data = pickle.dumps(obj, protocol=4) if form.pickle else json.dumps(obj).encode()
    atomic_write_bytes(Path(out), data)
    return pred, Path(out)


__all__ = ["FORMATS", "FORMAT_NAMES", "export_run", "formats_that_fit", "import_file", "load_file", "read_file",
           "read_formatted", "resolve"]
