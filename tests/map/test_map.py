"""The HD map layer on the hand-made map of tests/helpers/hand_map.py (poses derived by hand), its
bad inputs, and the queries against brute force on a synthetic map."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fsbench.errors import DataError
from fsbench.map.arcline import wrap_angle
from fsbench.map.build import import_maps
from fsbench.map.expansion import read_expansion
from fsbench.map.graph import (
    GraphConfig,
    build_lane_graph,
    read_lane_graph,
    write_lane_graph,
)
from fsbench.map.query import (
    lane_at_pose,
    lane_incoming,
    lane_outgoing,
    nearest_nodes,
    nodes_within,
    predecessors,
    successors,
)
from fsbench.synth.writer import map_bytes
from tests.helpers.hand_map import HAND_MAP, expansion_doc, straight


def _write(tmp_path: Path, doc: dict, name: str = "boston-seaport") -> Path:
    path = tmp_path / "maps" / "expansion" / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture
def hand(tmp_path: Path):
    return build_lane_graph(read_expansion(_write(tmp_path, HAND_MAP)))


def test_straight_lane_poses(hand) -> None:
    # L = 10, r = 1: n = ceil(10) + 1 = 11 poses at s = k, (k, 0, 0)
    a = hand.lane_poses("A")
    np.testing.assert_allclose(a, np.stack([np.arange(11.0), np.zeros(11), np.zeros(11)], 1), atol=1e-12)
    f = hand.lane_poses("F")  # L = 15: 16 poses (-10 + k, 3)
    np.testing.assert_allclose(f[:, :2], np.stack([np.arange(16.0) - 10, np.full(16, 3.0)], 1), atol=1e-12)


@pytest.mark.parametrize(("token", "sign"), [("B", 1.0), ("C", -1.0)])
def test_left_and_right_arc_poses(hand, token: str, sign: float) -> None:
    # quarter circle of radius 10 from (10, 0) heading +x: L = 5 pi = 15.71, n = 17, h = L / 16;
    # at s: (10 + 10 sin(s / 10), sign 10 (1 - cos(s / 10)), sign s / 10)
    p = hand.lane_poses(token)
    s = np.arange(17) * (5 * math.pi / 16)
    want = np.stack([10 + 10 * np.sin(s / 10), sign * 10 * (1 - np.cos(s / 10)), sign * s / 10], 1)
    np.testing.assert_allclose(p, want, atol=1e-9)
    np.testing.assert_allclose(p[-1], [20.0, sign * 10.0, sign * math.pi / 2], atol=1e-9)


def test_two_paths_repeat_their_shared_pose(tmp_path: Path) -> None:
    # two straight paths of 2 m: 3 + 3 poses, (2, 0) twice (the devkit's discretize_lane)
    doc = expansion_doc({"A": [straight(0, 0, 0, 2), straight(2, 0, 0, 2)]})
    g = build_lane_graph(read_expansion(_write(tmp_path, doc)))
    np.testing.assert_allclose(g.lane_poses("A")[:, 0], [0, 1, 2, 2, 3, 4], atol=1e-12)


def test_edges_flags_and_counts(hand) -> None:
    ids = {t: int(np.flatnonzero(hand.lane_tokens == t)[0]) for t in "ADEFBC"}
    assert [ids[t] for t in "ADEFBC"] == [0, 1, 2, 3, 4, 5]  # lanes in file order, then connectors
    assert list(successors(hand, ids["A"])) == [ids["B"], ids["C"]]
    assert list(predecessors(hand, ids["D"])) == [ids["B"]]
    for dead_end in "DEF":  # lanes with no successor
        assert len(successors(hand, ids[dead_end])) == 0 and lane_outgoing(hand, dead_end) == []
    assert lane_outgoing(hand, "A") == ["B", "C"] and lane_incoming(hand, "E") == ["C"]
    prox = hand.edge_type == 2
    assert sorted(zip(hand.edge_src[prox], hand.edge_dst[prox])) == [(0, 3), (3, 0)]  # A and F, 3 m apart
    assert hand.meta["n_lanes"] == 4 and hand.meta["n_connectors"] == 2 and hand.meta["n_dropped_edges"] == 0
    a = slice(hand.pose_start[0], hand.pose_start[0] + 11)
    assert list(np.flatnonzero(hand.on_ped_crossing[a])) == [3, 4]
    assert list(np.flatnonzero(hand.on_stop_line[a])) == [9]
    assert not hand.on_ped_crossing[11:].any()


def test_node_split(tmp_path: Path) -> None:
    # 11 poses, polyline length 5: nseg = 3, m = 4: nodes of 4, 4, 3 poses joined by intra-lane successors
    g = build_lane_graph(read_expansion(_write(tmp_path, HAND_MAP)), GraphConfig(polyline_length=5))
    a = np.flatnonzero(g.lane_tokens == "A")
    assert list(g.n_poses[a]) == [4, 4, 3] and list(g.seg_idx[a]) == [0, 1, 2]
    assert list(successors(g, int(a[0]))) == [a[1]] and list(successors(g, int(a[1]))) == [a[2]]
    intra = g.intra_lane & (g.edge_type == 1)
    assert {(s, d) for s, d in zip(g.edge_src[intra], g.edge_dst[intra])} >= {(a[0], a[1]), (a[1], a[2])}
    np.testing.assert_allclose(g.length_m[a], [3, 3, 2])
    np.testing.assert_allclose(g.centroid[a[0]], [1.5, 0.0])


def test_tables_round_trip(hand, tmp_path: Path) -> None:
    write_lane_graph(hand, tmp_path / "g")
    back = read_lane_graph(tmp_path / "g")
    for field in ("poses", "edge_src", "edge_dst", "edge_type", "n_poses", "centroid", "bbox", "on_ped_crossing"):
        np.testing.assert_array_equal(getattr(back, field), getattr(hand, field))
    assert list(back.lane_tokens) == list(hand.lane_tokens) and back.meta == hand.meta


def test_lane_at_pose_and_nodes_within(hand) -> None:
    node, dist = lane_at_pose(hand, np.array([[5.0, 0.4], [5.0, 0.4], [50.0, 50.0]]), np.array([0.1, math.pi, 0.0]))
    assert list(node) == [0, -1, -1] and dist[0] == pytest.approx(0.4)  # wrong heading / too far: none
    nodes, d = nodes_within(hand, np.array([5.0, 1.0]), 2.5)
    assert list(nodes) == [0, 3] and d == pytest.approx([1.0, 2.0])
    idx, dist = nearest_nodes(hand, np.array([[[5.0, 1.0]]]), 8)  # 6 nodes: padded with -1 / inf
    assert idx.shape == (1, 1, 8) and list(idx[0, 0, 2:]) == [4, 5, 1, 2, -1, -1] and np.isinf(dist[0, 0, 6:]).all()
    np.testing.assert_allclose(dist[0, 0, :2], [1.0, 2.0])


# ---------------------------------------------------------------------------- bad input
def _bad(tmp_path: Path, edit, match: str) -> None:
    doc = copy.deepcopy(HAND_MAP)
    edit(doc)
    with pytest.raises(DataError, match=match):
        read_expansion(_write(tmp_path, doc))


def test_version_below_1_3(tmp_path: Path) -> None:
    _bad(tmp_path, lambda d: d.update(version="1.2"), r"boston-seaport\.json: map version 1\.2 is below 1\.3")
    _bad(tmp_path, lambda d: d.pop("version"), r"boston-seaport\.json: no `version`")


def test_dangling_tokens(tmp_path: Path) -> None:
    def arcline_key(d: dict) -> None:
        d["arcline_path_3"]["ghost"] = d["arcline_path_3"]["A"]

    _bad(tmp_path, arcline_key, r"\.json: layer `arcline_path_3` token ghost: no lane or lane_connector")
    _bad(tmp_path, lambda d: d["lane"][0].update(polygon_token="nowhere"),
         r"layer `lane` token A: polygon_token nowhere has no record in layer `polygon`")
    _bad(tmp_path, lambda d: d["arcline_path_3"].pop("B"), r"layer `lane_connector` token B: no arcline path")


def test_unknown_segment_type(tmp_path: Path) -> None:
    _bad(tmp_path, lambda d: d["arcline_path_3"]["C"][0].update(shape="RXR"),
         r"layer `arcline_path_3` token C path 0: unknown segment type 'RXR'")
    _bad(tmp_path, lambda d: d["lane"][1].update(polygon_token=3),
         r"layer `lane` record 1 \(token D\): Expected `str`, got `int`")


def test_connectivity_to_unknown_tokens_is_dropped(tmp_path: Path) -> None:
    doc = copy.deepcopy(HAND_MAP)
    doc["connectivity"]["D"]["outgoing"].append("ghost")
    doc["connectivity"]["ghost2"] = {"incoming": ["E"], "outgoing": []}
    g = build_lane_graph(read_expansion(_write(tmp_path, doc)))
    assert g.meta["n_dropped_edges"] == 2 and lane_outgoing(g, "D") == [] and lane_outgoing(g, "E") == []


def test_missing_map_file_for_a_log(tmp_path: Path) -> None:
    _write(tmp_path, HAND_MAP)
    scenes = pd.DataFrame({"location": ["boston-seaport", "singapore-onenorth"], "log_token": ["log-a", "log-b"]})
    with pytest.raises(DataError, match=r"singapore-onenorth\.json: no map expansion file for location "
                                        r"'singapore-onenorth' of log log-b"):
        import_maps(tmp_path, scenes)
    assert import_maps(tmp_path / "elsewhere", scenes) == {}  # no maps/expansion folder: no maps
    assert list(import_maps(tmp_path, scenes.iloc[:1])) == ["boston-seaport"]


# ---------------------------------------------------------------------------- queries against brute force
@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory):
    path = tmp_path_factory.mktemp("map") / "singapore-onenorth.json"
    path.write_bytes(map_bytes(5, 1))
    return build_lane_graph(read_expansion(path))


def _brute(g, q: np.ndarray) -> np.ndarray:
    """(Q, N) distance of every point to every node (its nearest pose)."""
    d = np.hypot(q[:, None, 0] - g.poses[None, :, 0], q[:, None, 1] - g.poses[None, :, 1])
    out = np.full((len(q), g.n_nodes), np.inf)
    np.minimum.at(out.T, g.pose_node, d.T)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nearest_nodes_equal_brute_force(synthetic, seed: int) -> None:
    rng = np.random.default_rng(seed)
    lo, hi = synthetic.poses[:, :2].min(axis=0), synthetic.poses[:, :2].max(axis=0)
    xy = rng.uniform(lo - 30, hi + 30, (4, 10, 2))
    xy[0, :5] = synthetic.poses[rng.integers(len(synthetic.poses), size=5), :2]  # on lanes (ties at junctions)
    n = int(rng.integers(1, 40))
    idx, dist = nearest_nodes(synthetic, xy, n)
    assert idx.shape == dist.shape == (4, 10, n)
    brute = _brute(synthetic, xy.reshape(-1, 2))
    want = np.sort(brute, axis=1)[:, :n]
    np.testing.assert_allclose(dist.reshape(-1, n), want, rtol=0, atol=1e-9)
    got = np.take_along_axis(brute, idx.reshape(-1, n), 1)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)  # the nodes named are at those distances
    assert all(len(set(row)) == n for row in idx.reshape(-1, n))


def test_nodes_within_and_lane_at_pose_equal_brute_force(synthetic) -> None:
    rng = np.random.default_rng(7)
    picks = rng.integers(len(synthetic.poses), size=50)
    xy = synthetic.poses[picks, :2] + rng.normal(0, 2.0, (50, 2))
    yaw = synthetic.poses[picks, 2] + rng.normal(0, 0.5, 50)
    brute = _brute(synthetic, xy)
    for q, row in zip(xy, brute):
        nodes, d = nodes_within(synthetic, q, 12.0)
        inside = np.flatnonzero(row <= 12.0)
        assert set(nodes) == set(inside)
        np.testing.assert_allclose(d, np.sort(row[inside]), atol=1e-9)
    node, dist = lane_at_pose(synthetic, xy, yaw)
    pd_ = np.hypot(xy[:, None, 0] - synthetic.poses[None, :, 0], xy[:, None, 1] - synthetic.poses[None, :, 1])
    ok = (pd_ <= 5.0) & (np.abs(wrap_angle(synthetic.poses[None, :, 2] - yaw[:, None])) <= math.pi / 3)
    best = np.where(ok, pd_, np.inf).min(axis=1)
    np.testing.assert_allclose(dist, best, atol=1e-9)
    assert ((node >= 0) == np.isfinite(best)).all() and (node >= 0).sum() > 25
    found = np.isfinite(best)
    best_node = synthetic.pose_node[np.where(ok, pd_, np.inf).argmin(axis=1)]
    same_place = np.isclose(best[:, None], np.where(ok, pd_, np.inf), atol=1e-9)  # duplicate poses at junctions
    assert all(node[i] == best_node[i] or same_place[i, synthetic.pose_node == node[i]].any()
               for i in np.flatnonzero(found))
