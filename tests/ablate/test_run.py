"""``fsbench ablate`` end to end on a tiny synthetic world (2 train scenes, 1 val scene): every row trained,
predicted, scored and tabulated; reruns keep what is unchanged, resume what was interrupted and retrain
what changed; bad inputs fail before anything is trained."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cli.main import main
from fsbench.ablate.catalogue import load_table, with_model_names
from fsbench.ablate.run import (
    AblateOptions,
    ablate,
    model_state,
    plan_models,
    select_rows,
    train_config_of,
)
from fsbench.anchors.build import run_anchors
from fsbench.anchors.config import AnchorConfig
from fsbench.errors import ConfigError, DataError
from fsbench.models.foresight.config import (
    DenoisingConfig,
    DetectionDecoderConfig,
    ForecastDecoderConfig,
    LossConfig,
    MemoryConfig,
)
from fsbench.models.foresight.model import ForeSightConfig
from fsbench.models.foresight.train import train
from fsbench.models.tf.config import TFConfig, TFTrainConfig
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs import Workspace
from fsbench.synth.config import SynthConfig

pytestmark = pytest.mark.slow

WORLD = SynthConfig(train_scenes=2, val_scenes=1, samples_per_scene=8, seed=4, detector_presets=("strong",))
M_KM = 2


def _foresight_base() -> dict:
    rng = (-40.0, -40.0, -3.0, 40.0, 40.0, 3.0)
    return ForeSightConfig(
        memory=MemoryConfig(history_frames=2, temporal_queries=4),
        detection=DetectionDecoderConfig(width=16, heads=2, ffn=32, dropout=0.0, attn_dropout=0.0, layers=1, queries=6,
                                         temporal_queries=4, classes=len(DETECTION_CLASSES), pc_range=rng, pe_freqs=4),
        forecast=ForecastDecoderConfig(width=16, heads=2, ffn=32, dropout=0.0, attn_dropout=0.0, layers=1,
                                       modes=M_KM + 1, kmeans_modes=M_KM, det_width=16, query_layout="per_mode",
                                       xy_range=(-40.0, -40.0, 40.0, 40.0), waypoint_pe_freqs=4, mode_pe_freqs=2),
        loss=LossConfig(assign_radius_m=4.0), dn=DenoisingConfig(det_groups=0), name="tiny").to_json()


def _tf_base() -> dict:
    f = ForecastDecoderConfig(width=16, heads=2, ffn=32, dropout=0.0, attn_dropout=0.0, layers=1, modes=M_KM,
                              kmeans_modes=M_KM, future_steps=12, query_layout="per_mode", temporal_anchor=False,
                              det_width=16, waypoint_pe_freqs=4, mode_pe_freqs=2)
    return TFConfig(name="tiny-tf", width=16, gru_hidden=16, forecast=f,
                    train=TFTrainConfig(epochs=1, batch=4, lr=5e-3, warmup_steps=1, seed=0)).to_json()


def _write_table(root: Path) -> Path:
    fs, tf = root / "fs.json", root / "tf.json"
    fs.write_text(json.dumps(_foresight_base()))
    tf.write_text(json.dumps(_tf_base()))
    spatial = {"propagation": "none", "memory": {"history_frames": 0},
               "detection": {"queries": 10, "temporal_queries": 0}}
    table = {"table": "t", "label": "tab:test", "title": "a tiny table 3",
             "rows": [{"id": "det1", "label": "1-frame detector", "model": "foresight", "base": str(fs),
                       "overrides": spatial | {"forecast": {"enabled": False}}, "paper": {"mAP": 0.361}},
                      {"id": "tf", "label": "+ TF", "model": "tf", "base": str(tf), "input": "det1",
                       "paper": {"mAP": 0.361, "min_ade": 2.83}},
                      {"id": "df", "label": "+ DF", "model": "foresight", "base": str(fs), "overrides": spatial,
                       "paper": {"mAP": 0.361, "min_ade": 1.05}},
                      {"id": "fp", "label": "DF + FP", "model": "foresight", "base": str(fs),
                       "paper": {"mAP": 0.463, "min_ade": 0.735}},
                      {"id": "tfa", "label": "TF on the upstream boxes", "model": "tf", "base": str(tf)},
                      {"id": "tfb", "label": "TF on the upstream boxes, lr 1e-2", "model": "tf", "base": str(tf),
                       "overrides": {"train": {"lr": 1e-2}}}],
             "orderings": [{"metric": "min_ade", "better": "df", "worse": "tf", "claim": "DF beats TF on minADE"},
                           {"metric": "mAP", "better": "fp", "worse": "det1", "claim": "FP beats 1-frame on mAP"},
                           {"metric": "min_ade", "better": "fp", "worse": "det1", "claim": "not measurable"},
                           {"metric": "min_ade", "better": "tfb", "worse": "tfa", "claim": "lr 1e-2 is better"}]}
    path = root / "table.json"
    path.write_text(json.dumps(table))
    return path


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, synth_world) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("ablate")
    w = synth_world(WORLD)
    data = w.data
    w.work("train", root / "wt")
    w.work("val", root / "wv")
    run_anchors(root / "wt", AnchorConfig(modes=M_KM, seed=0, full_future_only=False), progress=False)
    return {"root": root, "wt": root / "wt", "wv": root / "wv", "table": _write_table(root),
            "dt": data / "detections" / "strong_train.json", "dv": data / "detections" / "strong_val.json"}


def _options(w: dict[str, Path], **kw: object) -> AblateOptions:
    return AblateOptions(w["wt"], w["wv"], w["dt"], w["dv"], table=str(w["table"]), epochs=1, resamples=20,
                         progress=False, **kw)  # type: ignore[arg-type]


def test_ablate_trains_predicts_scores_and_tabulates(world: dict[str, Path]) -> None:
    result = ablate(_options(world, jobs=2))
    wt, wv = Workspace(world["wt"]), Workspace(world["wv"])
    for name in ("abl-det1", "abl-tf", "abl-df", "abl-fp", "abl-tfb"):  # tfa is tf's model: shared
        assert (wt.model(name) / "checkpoint" / "model.safetensors").is_file()
        assert json.loads((wt.model(name) / "ablate.json").read_text())["train_seconds"] > 0
    assert not wt.model("abl-tfa").exists()
    for name in ("abl-det1", "abl-tf-on-det1", "abl-df", "abl-fp", "abl-tf", "abl-tfb"):
        assert (wv.run(name) / "predictions.parquet").is_file()
    # TF keeps det1's boxes: the same mAP; det1 is detection only: no forecast cells
    m = pq.read_table(wv.ablations / "tablet.parquet").to_pandas().set_index(["row", "metric"])
    assert m.loc[("tf", "mAP"), "value"] == m.loc[("det1", "mAP"), "value"]
    assert np.isnan(m.loc[("det1", "min_ade"), "value"]) and np.isnan(m.loc[("det1", "epa"), "value"])
    assert np.isfinite(m.loc[("tfa", "min_ade"), "value"]) and np.isfinite(m.loc[("tfb", "min_ade"), "value"])
    assert m.loc[("tfa", "mAP"), "value"] == m.loc[("tfb", "mAP"), "value"] > 0  # both keep the upstream boxes
    assert m.loc[("df", "mAP"), "paper_delta"] == 0.0 and m.loc[("fp", "mAP"), "paper_delta"] == pytest.approx(0.102)
    assert m.loc[("det1", "mAP"), "delta"] == 0.0
    assert np.isnan(m.loc[("tfa", "min_ade"), "delta"])  # the baseline det1 has no forecasts of its own
    d = m.loc[("fp", "mAP")]
    assert d["delta"] == pytest.approx(d["value"] - m.loc[("det1", "mAP"), "value"])
    assert d["ci_low"] <= d["ci_high"]
    o = pq.read_table(wv.ablations / "tablet_orderings.parquet").to_pylist()
    assert [x["claim"] for x in o] == ["DF beats TF on minADE", "FP beats 1-frame on mAP", "not measurable",
                                       "lr 1e-2 is better"]
    assert o[0]["paper_delta"] == pytest.approx(1.05 - 2.83) and o[2]["verdict"] == "not measured"
    assert o[3]["delta"] == pytest.approx(m.loc[("tfb", "min_ade"), "value"] - m.loc[("tfa", "min_ade"), "value"])
    assert o[3]["ci_low"] <= o[3]["delta"] <= o[3]["ci_high"] or o[3]["ci_low"] == o[3]["ci_high"]
    assert o[3]["verdict"] in ("holds", "holds, interval includes 0", "does not hold", "reversed")
    text = (wv.ablations / "tablet.md").read_text()
    assert text == result.markdown and "| DF beats TF on minADE (df vs tf) | minADE | - | not measured |" in text
    assert "paper mAP" in text and "## Time" in text


def test_rerun_keeps_resumes_and_retrains(world: dict[str, Path]) -> None:
    wt, wv = Workspace(world["wt"]), Workspace(world["wv"])
    ablate(_options(world))
    weights = {n: (wt.model(n) / "checkpoint" / "model.safetensors").stat().st_mtime_ns for n in ("abl-det1", "abl-df")}
    runs = {n: (wv.run(n) / "predictions.parquet").stat().st_mtime_ns for n in ("abl-det1", "abl-tf-on-det1")}
    result = ablate(_options(world))
    assert any("train abl-det1 (det1; kept)" in k for k in result.seconds)
    assert result.seconds["predict abl-tf-on-det1"] is None  # run kept
    assert {n: (wt.model(n) / "checkpoint" / "model.safetensors").stat().st_mtime_ns for n in weights} == weights
    assert {n: (wv.run(n) / "predictions.parquet").stat().st_mtime_ns for n in runs} == runs
    # an interrupted training (1 of 2 epochs) resumes; the other models are retrained for 2 epochs
    table = with_model_names(load_table(str(world["table"])))
    two = train_config_of(dataclasses.replace(_options(world), epochs=2))
    df = next(m for m in plan_models(select_rows(table, ("df",)), two) if m.name == "abl-df")
    shutil.rmtree(wt.model("abl-df"))
    train(wt.root, world["dt"], wt.anchors_file, df.config, two, wt.model("abl-df"), progress=False,
          stop_after_epoch=1)
    inputs = {"gt_boxes": "x"}
    assert model_state(df, wt.model("abl-df"), inputs)[0] == "stale"  # other inputs
    result = ablate(AblateOptions(world["wt"], world["wv"], world["dt"], world["dv"], table=str(world["table"]),
                                  rows=("df",), epochs=2, resamples=0, progress=False))
    assert [r.id for r in result.rows] == ["df"]
    assert any(k.startswith("train abl-df (df; resumed)") for k in result.seconds)
    assert json.loads((wt.model("abl-df") / "checkpoint" / "meta.json").read_text())["epoch"] == 2
    assert result.orderings.num_rows == 0  # df alone: no ordering has both of its rows


def test_bad_inputs_fail_before_training(world: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"has no row 'dp9' \(rows: det1, tf, df, fp, tfa, tfb\)"):
        ablate(_options(world, rows=("dp9",)))
    with pytest.raises(ConfigError, match="unknown ablation table"):
        ablate(AblateOptions(world["wt"], world["wv"], world["dt"], world["dv"], table="7"))
    with pytest.raises(DataError, match="--detections-train .*not samples of the ground truth's split"):
        ablate(AblateOptions(world["wt"], world["wv"], world["dv"], world["dv"], table=str(world["table"])))
    same = tmp_path / "same"
    shutil.copytree(world["wt"] / "gt", same / "gt", symlinks=False)
    with pytest.raises(ConfigError, match="hold the same samples"):
        ablate(AblateOptions(world["wt"], same, world["dt"], world["dv"], table=str(world["table"])))
    with pytest.raises(ConfigError, match="jobs must be an integer >= 1"):
        AblateOptions(world["wt"], world["wv"], world["dt"], world["dv"], jobs=0)
    res = CliRunner().invoke(main, ["ablate", "--work-train", str(world["wt"]), "--work-val", str(world["wv"]),
                                    "--detections-train", str(world["dt"]), "--detections-val", str(world["dv"]),
                                    "--table", str(world["table"]), "--rows", "nope", "--no-progress"])
    assert res.exit_code != 0 and "has no row 'nope'" in res.output
