"""valeoai/MFEval's input JSON (README; ``PredAgent.deserialize``).

``{token: [{sample_token, class_name, translation [x, y], detection_score, traj (k, T, 2),
traj_prob (k,)}]}``, optionally wrapped in ``"results"``; everything global. Read: identity.
MFEval has no box size, rotation or velocity: the importer reads ``size``, ``rotation``,
``velocity``, ``attribute_name`` and ``translation_z`` (or a third ``translation`` value) when a box has them (fsbench's
exporter writes them) and otherwise fills size (1, 1, 1), the identity rotation, a NaN velocity and
z = 0, so only the centres, classes and scores of such a run are meaningful to the detection part.
"""

from __future__ import annotations

import json
from typing import Any

import msgspec
import numpy as np

import fsbench.formats.base as base
from fsbench.errors import DataError
from fsbench.runs.predictions import Predictions

_Unset = msgspec.UnsetType


class _Box(msgspec.Struct, gc=False):
    """One MFEval prediction; fsbench's own extras (size, rotation, velocity, attribute_name,
    translation_z) optional, other fields ignored."""

    sample_token: str
    class_name: str
    translation: list[float]  # [x, y] or [x, y, z]
    detection_score: float
    traj: list[list[tuple[float, float]]]
    traj_prob: list[float]
    size: tuple[float, float, float] | _Unset = msgspec.UNSET
    rotation: tuple[float, float, float, float] | _Unset = msgspec.UNSET
    velocity: tuple[float, float] | _Unset = msgspec.UNSET
    attribute_name: str = ""
    translation_z: float | _Unset = msgspec.UNSET


def _results(data: Any) -> Any:
    return data.get("results") if isinstance(data, dict) and "results" in data else data


def looks_like(data: Any) -> bool:
    box = base.first_box(_results(data), None)
    return box is not None and {"traj", "traj_prob", "class_name"} <= set(box)


def read(data: Any, ctx: base.Context) -> Predictions:
    results = _results(data)
    wrapped = results is not data
    bl = base.typed_boxes(ctx, results, _Box, "$.results" if wrapped else "$",
                          base.token_path if wrapped else (lambda t: f"$[{json.dumps(t)}]"))
    ctx.frames.positions(bl.tokens, ctx.path)
    tokens = bl.values("sample_token")
    bad = [i for i, t in enumerate(tokens) if t != bl.tokens[bl.sample[i]]]
    if bad:
        raise DataError(f"{bl.where(bad[0], 'sample_token')} is {tokens[bad[0]]!r}, not the sample it is listed under")
    xy = bl.values("translation")
    if xy and (len(xy[0]) not in (2, 3) or any(len(v) != len(xy[0]) for v in xy)):
        row = next(i for i, v in enumerate(xy) if len(v) not in (2, 3) or len(v) != len(xy[0]))
        raise DataError(f"{bl.where(row, 'translation')} must be [x, y] (or [x, y, z] in every box), found {xy[row]}")
    translation = bl.array("translation", (len(xy[0]) if xy else 2,))
    if translation.shape[1] == 2:
        z = bl.array("translation_z", (), 0.0)
        translation = np.concatenate([translation, z[:, None]], axis=1)
    velocity = bl.array("velocity", (2,), (np.nan, np.nan))
    ctx.check_nans(velocity[bl.present("velocity")])
    trajs = bl.array("traj", (-1, -1, 2))
    return base.predictions(
        ctx.path, bl.tokens, bl.sample, translation=translation, size=bl.array("size", (3,), (1.0, 1.0, 1.0)),
        rotation=bl.array("rotation", (4,), (1.0, 0.0, 0.0, 0.0)), velocity=velocity,
        detection_class=base.class_indices(bl.values("class_name"), lambda r: bl.where(r, "class_name")),
        score=bl.array("detection_score", ()), trajs=trajs, trajs_prob=bl.array("traj_prob", (trajs.shape[1],)),
        attribute=base.attribute_indices(bl.values("attribute_name"), lambda r: bl.where(r, "attribute_name")),
        where=bl.where)


def write(pred: Predictions, ctx: base.Context) -> Any:
    trajs, prob = base.global_trajs(pred)
    results: dict[str, Any] = {}
    names, attrs = base.class_names(pred.detection_class), base.attribute_names(pred.attribute)
    t, s, q, v = pred.translation.tolist(), pred.size.tolist(), pred.rotation.tolist(), pred.velocity.tolist()
    tl, pl, sc = trajs.tolist(), prob.tolist(), pred.score.tolist()
    for token, rows in zip(pred.sample_tokens, base.by_sample(pred)):
        results[token] = [{"sample_token": token, "class_name": names[r], "translation": t[r][:2],
                           "detection_score": sc[r],
                           "traj": tl[r], "traj_prob": pl[r], "size": s[r], "rotation": q[r], "velocity": v[r],
                           "attribute_name": attrs[r], "translation_z": t[r][2]} for r in rows.tolist()]
    return {"results": results}


FORMAT = base.Format("mfeval", "valeoai MFEval input JSON",
                     "[results.]<token>[]: sample_token, class_name, translation [x, y], detection_score, "
                     "traj (k x T x 2, global), traj_prob (k)", False, looks_like, read, write)
