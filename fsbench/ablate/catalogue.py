"""The paper's ablation tables as data: rows (a model preset plus the flags that make the row), the
paper's numbers beside them, and the orderings the paper claims (docs/foresight.md G).

A table is a JSON file ``fsbench/ablate/presets/table<N>.json``::

    {"table": "3", "label": "tab:val_abl1", "title": "...",
     "rows": [{"id": "det1", "label": "1-frame detector", "model": "foresight", "base": "foresight-small",
               "overrides": {...}, "input": null, "paper": {"mAP": 0.361, "min_ade": null}}, ...],
     "orderings": [{"metric": "min_ade", "better": "df", "worse": "tf", "claim": "DF beats TF on minADE"}, ...]}

``overrides`` are merged into the base preset's JSON key by key (objects recursively, everything else
replaced), then parsed by the model's own config (``ForeSightConfig.from_json`` / ``TFConfig.from_json``),
so a row is exactly a preset plus a flag set. ``input`` names the row whose run a row reads as its
detections (the TF row reads the 1-frame detector's boxes); none: the upstream detector's val detections.

Rows of any table that resolve to the same model share one trained model: it is named after the first
such row over the tables in order (:func:`model_names`), so table 5's 4-frame row reuses table 3's full
model. The first row of a table is its baseline (``score --compare``).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Final

from fsbench import presets
from fsbench.errors import ConfigError
from fsbench.models.foresight.model import ForeSightConfig
from fsbench.models.foresight.model import load_preset as load_foresight_preset
from fsbench.models.tf.config import TFConfig
from fsbench.models.tf.config import load_preset as load_tf_preset

PACKAGE: Final[str] = "fsbench.ablate"
MODELS: Final[tuple[str, ...]] = ("foresight", "tf")
METRICS: Final[dict[str, str]] = {"mAP": "mAP", "NDS": "NDS", "epa": "EPA", "min_ade": "minADE",
                                  "min_fde": "minFDE", "miss_rate": "MR"}
"""The metrics of an ablation table (forecast.parquet / metrics_summary names -> column titles)."""
PAPER_METRICS: Final[tuple[str, ...]] = ("mAP", "min_ade")
"""The metrics the paper's ablation tables report."""


@dataclasses.dataclass(frozen=True)
class Row:
    """One row: ``model`` foresight | tf, its resolved ``config`` (ForeSightConfig / TFConfig, named after
    the model it shares, see :func:`model_names`), ``input`` the row whose run it reads (or None), the
    paper's values {metric: value or None}."""

    id: str
    label: str
    model: str
    config: Any
    input: str | None
    paper: dict[str, float | None]


@dataclasses.dataclass(frozen=True)
class Ordering:
    """The paper's claim that ``better`` beats ``worse`` on ``metric`` (higher mAP, lower minADE)."""

    metric: str
    better: str
    worse: str
    claim: str


@dataclasses.dataclass(frozen=True)
class Table:
    id: str
    label: str
    title: str
    rows: tuple[Row, ...]
    orderings: tuple[Ordering, ...]

    @property
    def baseline(self) -> str:
        return self.rows[0].id

    def row(self, row_id: str) -> Row:
        for r in self.rows:
            if r.id == row_id:
                return r
        raise ConfigError(f"table {self.id} has no row {row_id!r} (rows: {', '.join(r.id for r in self.rows)})")


def table_names() -> list[str]:
    """The shipped tables ("3", "5", "6"), in order."""
    names = [n.removeprefix("table") for n in presets.preset_names(PACKAGE) if n.startswith("table")]
    return sorted(names, key=lambda n: (len(n), n))


def merged(base: Any, overrides: Any) -> Any:
    """``base`` with ``overrides`` merged in: objects key by key (recursively), anything else replaced."""
    if not isinstance(base, dict) or not isinstance(overrides, dict):
        return overrides
    out = dict(base)
    for key, value in overrides.items():
        out[key] = merged(base[key], value) if key in base else value
    return out


def _require(raw: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in raw:
        raise ConfigError(f"{where}: missing key {key!r}")
    if not isinstance(raw[key], kind):
        raise ConfigError(f"{where}: {key} must be {getattr(kind, '__name__', 'of another type')}, got "
                          f"{type(raw[key]).__name__}")
    return raw[key]


def _resolve(model: str, base: str, overrides: dict[str, Any], name: str, where: str) -> Any:
    if model == "foresight":
        raw = merged(load_foresight_preset(base).to_json(), overrides) | {"name": name}
        return ForeSightConfig.from_json(raw, where)
    raw = merged(load_tf_preset(base).to_json(), overrides) | {"name": name}
    return TFConfig.from_json(raw, where)


def _parse(raw: Any, source: str) -> Table:
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: expected a JSON object")
    known = {"table", "label", "title", "rows", "orderings"}
    if unknown := sorted(set(raw) - known):
        raise ConfigError(f"{source}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
    rows: list[Row] = []
    for i, r in enumerate(_require(raw, "rows", list, source)):
        where = f"{source}: rows[{i}]"
        if not isinstance(r, dict):
            raise ConfigError(f"{where}: expected an object")
        row_keys = {"id", "label", "model", "base", "overrides", "input", "paper"}
        if unknown := sorted(set(r) - row_keys):
            raise ConfigError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(row_keys))})")
        row_id = _require(r, "id", str, where)
        model = _require(r, "model", str, where)
        if model not in MODELS:
            raise ConfigError(f"{where}: model must be one of {', '.join(MODELS)}, got {model!r}")
        config = _resolve(model, _require(r, "base", str, where), r.get("overrides", {}), row_id, f"{where} ({row_id})")
        paper = r.get("paper", {})
        if not isinstance(paper, dict) or any(k not in METRICS for k in paper):
            raise ConfigError(f"{where}: paper must map metrics ({', '.join(METRICS)}) to numbers or null")
        inp = r.get("input")
        if inp is not None and inp not in [x.id for x in rows]:
            raise ConfigError(f"{where}: input {inp!r} must be an earlier row of the table")
        if row_id in [x.id for x in rows]:
            raise ConfigError(f"{where}: row id {row_id!r} appears twice")
        rows.append(Row(row_id, _require(r, "label", str, where), model, config, inp, dict(paper)))
    if not rows:
        raise ConfigError(f"{source}: a table needs at least one row")
    orderings = []
    for i, o in enumerate(raw.get("orderings", [])):
        where = f"{source}: orderings[{i}]"
        ordering = Ordering(**{k: _require(o, k, str, where) for k in ("metric", "better", "worse", "claim")})
        if ordering.metric not in METRICS:
            raise ConfigError(f"{where}: metric must be one of {', '.join(METRICS)}, got {ordering.metric!r}")
        for rid in (ordering.better, ordering.worse):
            if rid not in [r.id for r in rows]:
                raise ConfigError(f"{where}: no row {rid!r} in the table")
        orderings.append(ordering)
    return Table(str(_require(raw, "table", str, source)), str(raw.get("label", "")), str(raw.get("title", "")),
                 tuple(rows), tuple(orderings))


def load_table(name: str) -> Table:
    """A shipped table by name ("3", "5", "6"; also "table3") or a table JSON by path."""
    key = name.removeprefix("table") if not name.endswith(".json") else name
    if not key.endswith(".json") and key not in table_names():
        raise ConfigError(f"unknown ablation table {name!r} (known: {', '.join(table_names())}; or a .json path)")
    raw, source = presets.read_preset(PACKAGE, key if key.endswith(".json") else f"table{key}", "ablation table")
    return _parse(raw, source)


def _identity(row: Row) -> str:
    body = dataclasses.replace(row.config, name="").to_json()
    return json.dumps({"model": row.model, "config": body}, sort_keys=True)


def model_names(tables: list[Table]) -> dict[tuple[str, str], str]:
    """{(table id, row id): model id}: rows that resolve to the same model (config without its name) share the
    id of the first such row, over every shipped table in order and then ``tables``."""
    first: dict[str, str] = {}
    names: dict[tuple[str, str], str] = {}
    for t in [*(load_table(n) for n in table_names()), *tables]:
        for r in t.rows:
            names[(t.id, r.id)] = first.setdefault(_identity(r), r.id)
    return names


def with_model_names(table: Table) -> Table:
    """``table`` with each row's config named after its shared model (:func:`model_names`)."""
    names = model_names([table])
    rows = tuple(dataclasses.replace(r, config=dataclasses.replace(r.config, name=names[(table.id, r.id)]))
                 for r in table.rows)
    return dataclasses.replace(table, rows=rows)


__all__ = [
    "METRICS",
    "MODELS",
    "PAPER_METRICS",
    "Ordering",
    "Row",
    "Table",
    "load_table",
    "merged",
    "model_names",
    "table_names",
    "with_model_names",
]
