"""The ablation catalogue: the shipped tables resolve to valid model configs, rows that are the same model
share it, the paper's numbers and orderings are where the paper has them, and bad tables are refused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fsbench.ablate.catalogue import (
    load_table,
    merged,
    model_names,
    table_names,
    with_model_names,
)
from fsbench.ablate.run import verdict
from fsbench.errors import ConfigError


def test_merged_by_hand() -> None:
    base = {"a": 1, "b": {"c": 2, "d": [1, 2]}, "e": {"f": 3}}
    over = {"b": {"d": [9]}, "e": 5, "g": {"h": 1}}
    assert merged(base, over) == {"a": 1, "b": {"c": 2, "d": [9]}, "e": 5, "g": {"h": 1}}
    assert base == {"a": 1, "b": {"c": 2, "d": [1, 2]}, "e": {"f": 3}}  # unchanged


def test_shipped_tables_resolve() -> None:
    assert table_names() == ["3", "5", "6"]
    t3 = load_table("3")
    assert [r.id for r in t3.rows] == ["det1", "tf", "df", "dp4", "fp4", "full"]
    rows = {r.id: r for r in t3.rows}
    assert rows["det1"].config.propagation == "none" and not rows["det1"].config.forecast_enabled
    assert rows["det1"].config.detection.queries + rows["det1"].config.detection.temporal_queries == 96
    assert rows["df"].config.forecast_enabled and rows["df"].config.memory.history_frames == 0
    assert rows["dp4"].config.propagation == "direct_velocity" and not rows["dp4"].config.forecast_enabled
    assert rows["fp4"].config.propagation == "forecast" and not rows["fp4"].config.map.enabled
    assert rows["full"].config.map.enabled and rows["tf"].model == "tf" and rows["tf"].input == "det1"
    # the paper's Table 3 (tab:val_abl1)
    assert [rows[r].paper["mAP"] for r in rows] == [0.361, 0.361, 0.361, 0.440, 0.463, 0.466]
    assert [rows[r].paper["min_ade"] for r in rows] == [None, 2.83, 1.05, None, 0.735, 0.709]
    assert [(o.metric, o.better, o.worse) for o in t3.orderings] == [
        ("min_ade", "df", "tf"), ("mAP", "dp4", "det1"), ("mAP", "fp4", "dp4"), ("min_ade", "full", "fp4")]
    t5 = load_table("table5")
    assert [r.config.memory.history_frames for r in t5.rows] == [0, 1, 2, 4, 8]
    assert {r.config.detection.queries + r.config.detection.temporal_queries for r in t5.rows} == {96}
    t6 = load_table("6")
    assert [r.config.propagation for r in t6.rows] == ["direct_static", "forecast", "forecast"]
    assert [r.config.forecast.layers for r in t6.rows] == [2, 1, 2]


def test_rows_of_one_model_share_it() -> None:
    names = model_names([])
    assert names[("5", "th4")] == "full" and names[("6", "fd2")] == "full"
    assert names[("3", "fp4")] == "fp4" and names[("5", "th0")] == "th0" and names[("6", "static")] == "static"
    t5 = with_model_names(load_table("5"))
    assert [r.config.name for r in t5.rows] == ["th0", "th1", "th2", "full", "th8"]
    assert len({n for (t, _), n in names.items() if t == "3"}) == 6


def test_verdicts_by_hand() -> None:
    assert verdict(0.05, 0.01, 0.09, higher=True) == "holds"
    assert verdict(0.05, -0.01, 0.09, higher=True) == "holds, interval includes 0"
    assert verdict(-0.05, -0.09, 0.01, higher=True) == "does not hold"
    assert verdict(-0.05, -0.09, -0.01, higher=True) == "reversed"
    assert verdict(-0.3, -0.5, -0.1, higher=False) == "holds"  # minADE: lower is better
    assert verdict(0.3, 0.1, 0.5, higher=False) == "reversed"
    assert verdict(0.0, -0.1, 0.1, higher=False) == "does not hold"
    assert verdict(float("nan"), float("nan"), float("nan"), higher=True) == "not measured"
    assert verdict(0.1, float("nan"), float("nan"), higher=True) == "holds, no interval"


def _table(tmp_path: Path, rows: list[dict], orderings: list[dict] | None = None) -> str:
    path = tmp_path / "t.json"
    path.write_text(json.dumps({"table": "x", "label": "l", "title": "t", "rows": rows, "orderings": orderings or []}))
    return str(path)


ROW = {"id": "a", "label": "A", "model": "foresight", "base": "foresight-small", "overrides": {}}


def test_bad_tables_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"unknown ablation table '4' \(known: 3, 5, 6"):
        load_table("4")
    with pytest.raises(ConfigError, match="row id 'a' appears twice"):
        load_table(_table(tmp_path, [ROW, ROW]))
    with pytest.raises(ConfigError, match="input 'z' must be an earlier row"):
        load_table(_table(tmp_path, [ROW | {"input": "z"}]))
    with pytest.raises(ConfigError, match="model must be one of foresight, tf"):
        load_table(_table(tmp_path, [ROW | {"model": "unet"}]))
    with pytest.raises(ConfigError, match=r"rows\[0\] \(a\).*unknown key detection.querys"):
        load_table(_table(tmp_path, [ROW | {"overrides": {"detection": {"querys": 3}}}]))
    with pytest.raises(ConfigError, match=r"orderings\[0\]: no row 'b'"):
        load_table(_table(tmp_path, [ROW], [{"metric": "mAP", "better": "a", "worse": "b", "claim": "c"}]))
    with pytest.raises(ConfigError, match="metric must be one of"):
        load_table(_table(tmp_path, [ROW], [{"metric": "mota", "better": "a", "worse": "a", "claim": "c"}]))
    with pytest.raises(ConfigError, match=r"table x has no row 'q' \(rows: a\)"):
        load_table(_table(tmp_path, [ROW])).row("q")
