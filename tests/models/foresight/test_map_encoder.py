"""The map branch: lane nodes cut from a hand-made lane graph into the ego frame, the encoder's masking and
graph attention, nearest nodes per agent, and the forecast decoder's map cross-attention."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from fsbench.errors import ConfigError
from fsbench.map.expansion import read_expansion
from fsbench.map.graph import build_lane_graph
from fsbench.models.foresight.config import ForecastDecoderConfig, MapConfig
from fsbench.models.foresight.forecast_decoder import ForecastDecoder
from fsbench.models.foresight.map_encoder import (
    MapEncoder,
    MapTokens,
    lane_node_arrays,
    nearest_map_nodes,
    stack_map_arrays,
)
from tests.helpers.hand_map import expansion_doc, straight

RANGE = (-40.0, -40.0, 40.0, 40.0)


@pytest.fixture
def graph(tmp_path: Path):
    # A: (0, 0) -> (10, 0) heading +x; B continues it to (20, 0); C beside A along y = 3 (proximal to A)
    doc = expansion_doc({"A": [straight(0, 0, 0, 10)], "B": [straight(10, 0, 0, 10)],
                         "C": [straight(0, 3, 0, 10)]}, links={"A": ["B"]})
    path = tmp_path / "maps" / "expansion" / "boston-seaport.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(doc))
    return build_lane_graph(read_expansion(path))


def ego_pose(x: float, y: float, yaw: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:2, 3] = [x, y]
    return pose


def test_lane_nodes_in_the_ego_frame_by_hand(graph) -> None:
    a = lane_node_arrays(graph, ego_pose(5.0, 2.0, math.pi / 2), nodes=4, poses_per_node=8)
    assert a["poses"].shape == (4, 8, 3) and a["edges"].shape == (4, 4)
    # nearest to the ego (5, 2): C (y = 3, 1 m), A (y = 0, 2 m), B (from x = 10, 5.39 m); one padding node
    assert [graph.lane_tokens[i] for i in a["node_id"][:3]] == ["C", "A", "B"] and a["node_id"][3] == -1
    assert a["node_valid"].tolist() == [True, True, True, False]
    # ego facing +y: a global point p maps to R^T (p - t) = (p_y - 2, 5 - p_x), a yaw to yaw - pi / 2
    k = np.arange(8.0)
    np.testing.assert_allclose(a["poses"][1], np.stack([np.full(8, -2.0), 5 - k, np.full(8, -math.pi / 2)], 1),
                               atol=1e-12)                                    # A's first 8 of 11 poses (k, 0)
    np.testing.assert_allclose(a["poses"][0], np.stack([np.full(8, 1.0), 5 - k, np.full(8, -math.pi / 2)], 1),
                               atol=1e-12)                                    # C's poses (k, 3)
    assert a["pose_valid"][:3].all() and not a["pose_valid"][3].any()
    np.testing.assert_allclose(a["centroid"][1], [-2.0, 0.0], atol=1e-12)     # A's centroid (5, 0)
    # edges: A -> B successor only one way; A and C proximal both ways; nothing to or from padding
    assert a["edges"][1, 2] == 1 and a["edges"][2, 1] == 0
    assert a["edges"][1, 0] == 2 and a["edges"][0, 1] == 2
    assert not a["edges"][3].any() and not a["edges"][:, 3].any()
    none = lane_node_arrays(None, ego_pose(0, 0, 0), 4, 8)
    assert not none["node_valid"].any() and not none["pose_valid"].any()


def test_nearest_map_nodes_skip_invalid_and_pad() -> None:
    centroid = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])
    valid = torch.tensor([[True, True, True, False]])
    tokens = MapTokens(torch.zeros(1, 4, 8), centroid, valid)
    index, ok = nearest_map_nodes(torch.tensor([[[0.9, 0.0], [4.0, 0.0]]]), tokens, 4)
    assert index[0, 0, :3].tolist() == [2, 0, 1] and ok[0, 0].tolist() == [True, True, True, False]
    assert index[0, 1, :3].tolist() == [1, 2, 0]
    index, ok = nearest_map_nodes(torch.zeros(1, 1, 2), tokens, 6)            # more than V: padded
    assert index.shape == (1, 1, 6) and ok.sum() == 3


@pytest.mark.parametrize("b", [1, 2])
def test_encoder_masks_padding_and_reads_the_graph(graph, b: int) -> None:
    torch.manual_seed(0)
    enc = MapEncoder(MapConfig(enabled=True, nodes=4, poses_per_node=8, n_nearest=2, gru_hidden=8, gat_layers=2),
                     16, 2, RANGE).eval()
    m = stack_map_arrays([lane_node_arrays(graph, ego_pose(5.0, 2.0, 0.3 * i), 4, 8) for i in range(b)])
    out = enc(m)
    assert out.features.shape == (b, 4, 16) and torch.isfinite(out.features).all()
    assert out.valid[:, 3].logical_not().all() and float(out.features[:, 3].detach().abs().sum()) == 0.0
    # padded poses change nothing
    junk = dataclasses.replace(m, poses=torch.where(m.pose_valid[..., None], m.poses, torch.full_like(m.poses, 7.0)))
    torch.testing.assert_close(enc(junk).features, out.features)
    # without edges a node sees only itself: cutting the edges changes the result
    cut = dataclasses.replace(m, edges=torch.zeros_like(m.edges))
    assert not torch.allclose(enc(cut).features, out.features)


def test_forecast_decoder_reads_the_map_only_when_built_with_it() -> None:
    cfg = ForecastDecoderConfig(width=16, heads=2, ffn=32, dropout=0.0, attn_dropout=0.0, layers=1, modes=2,
                                kmeans_modes=1, future_steps=3, det_width=16, query_layout="per_mode",
                                xy_range=RANGE, waypoint_pe_freqs=4, mode_pe_freqs=2)
    torch.manual_seed(1)
    dec = ForecastDecoder(cfg, use_map=True).eval()
    for head in dec.waypoint_heads:
        torch.nn.init.normal_(head[-1].weight, std=0.1)
    g = torch.Generator().manual_seed(2)
    feat, centre = torch.randn(1, 3, 16, generator=g), torch.randn(1, 3, 2, generator=g)
    anchors = torch.randn(1, 3, 2, 3, 2, generator=g)
    lanes = MapTokens(torch.randn(1, 5, 16, generator=g), torch.randn(1, 5, 2, generator=g) * 5,
                      torch.tensor([[True, True, True, True, False]]))
    with_map = dec(feat, centre, anchors, lanes=lanes, n_nearest=2)
    without = dec(feat, centre, anchors)
    assert not torch.allclose(with_map.waypoints, without.waypoints)
    far = dataclasses.replace(lanes, features=lanes.features.clone())
    far.features[:, 4] += 5.0                                               # an invalid node: ignored
    torch.testing.assert_close(dec(feat, centre, anchors, lanes=far, n_nearest=2).waypoints, with_map.waypoints)
    assert "layers.0.map_attn.in_proj_weight" not in ForecastDecoder(cfg).state_dict()


@pytest.mark.parametrize(("field", "value"), [("nodes", 0), ("n_nearest", 100), ("gat_layers", -1),
                                              ("enabled", 1)])
def test_map_config_checks(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=f"map.{field}"):
        MapConfig(**{field: value})
