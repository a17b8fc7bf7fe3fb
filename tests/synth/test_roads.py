"""Road network and lane connectivity."""

from __future__ import annotations

import numpy as np
import pytest

from fsbench.synth.roads import LANE_WIDTH_M, build_network, route


@pytest.fixture(scope="module", params=[False, True], ids=["right-hand", "left-hand"])
def network(request: pytest.FixtureRequest):
    return build_network(np.random.default_rng(3), "test", request.param, grid=5)


def test_every_lane_continues(network) -> None:
    for lane in network.lanes:
        assert lane.successors, f"lane {lane.id} ({lane.kind}) is a dead end"
        if lane.kind == "connector":
            assert len(lane.successors) == 1 and len(lane.predecessors) == 1


def test_connectors_join_their_lanes_end_to_start(network) -> None:
    for con in (lane for lane in network.lanes if lane.kind == "connector"):
        before, after = network.lanes[con.predecessors[0]], network.lanes[con.successors[0]]
        np.testing.assert_allclose(con.points[0], before.points[-1], atol=1e-9)
        np.testing.assert_allclose(con.points[-1], after.points[0], atol=1e-9)


def test_intersections_offer_turns(network) -> None:
    turns = {lane.turn for lane in network.lanes if lane.kind == "connector"}
    assert turns == {"straight", "left", "right"}


def test_traffic_keeps_to_its_side(network) -> None:
    """Lane centres lie on the curb side of the road's centre line, half a lane per index."""
    for road in network.roads:
        for k, lane_id in enumerate(road.lanes):
            lane = network.lanes[lane_id]
            offset = float(np.dot(lane.points[0] - road.start, road.right))
            assert offset == pytest.approx((k + 0.5) * LANE_WIDTH_M)
    road = network.roads[0]
    left_normal = np.array([-road.direction[1], road.direction[0]])
    side = float(np.dot(road.right, left_normal))
    assert side == pytest.approx(1.0 if network.left_hand else -1.0)


def test_routes_are_long_enough_and_smooth(network) -> None:
    rng = np.random.default_rng(0)
    lane = next(lane for lane in network.lanes if lane.kind == "road")
    path = route(network, rng, lane.id, 0.2, 400.0)
    steps = np.linalg.norm(np.diff(path.xy, axis=0), axis=1)
    assert len(path.xy) * path.ds >= 400.0
    assert steps.max() < 0.6  # resampled every 0.5 m, no jumps
    assert np.all(np.diff(path.stop_s) > 0)
    assert path.speed_cap.min() > 2.0


def test_map_expansion_document_follows_the_network(network) -> None:
    """Every v1.3 key; straight road lanes as one LSR path; connectors as arcs through every
    Bezier point the traffic drives, within 5 cm of its polyline; connectivity = the network's."""
    from fsbench.map.arcline import discretize_paths, segment_signs
    from fsbench.map.expansion import TOP_LEVEL_KEYS
    from fsbench.synth.hdmap import expansion_json

    doc = expansion_json(network, 3, 0)
    assert set(doc) == set(TOP_LEVEL_KEYS) and doc["version"] == "1.3"
    tokens = [r["token"] for r in doc["lane"]] + [r["token"] for r in doc["lane_connector"]]
    assert len(tokens) == len(set(tokens)) == len(network.lanes)
    roads = [lane for lane in network.lanes if lane.kind == "road"]
    assert len(doc["lane"]) == len(roads)
    worst = 0.0
    for lane, token in zip(network.lanes, doc["connectivity"]):  # written in the network's lane order
        paths = doc["arcline_path_3"][token]
        links = doc["connectivity"][token]
        assert len(links["outgoing"]) == len(lane.successors) and len(links["incoming"]) == len(lane.predecessors)
        start = np.array([p["start_pose"] for p in paths])
        kappa = np.array([segment_signs(p["shape"]) for p in paths]) / np.array([[p["radius"]] for p in paths])
        seg = np.array([p["segment_length"] for p in paths])
        poses, _ = discretize_paths(start, kappa, seg, 0.25)
        if lane.kind == "road":
            assert len(paths) == 1 and paths[0]["shape"] == "LSR" and paths[0]["radius"] == 999.999
            assert paths[0]["segment_length"][0] == paths[0]["segment_length"][2] == 0.0
            np.testing.assert_allclose(poses[[0, -1], :2], lane.points[[0, -1]], atol=1e-9)
        else:
            assert len(paths) == len(lane.points) - 1
            np.testing.assert_allclose(start[:, :2], lane.points[:-1], atol=1e-12)
            np.testing.assert_allclose(np.array([p["end_pose"][:2] for p in paths]), lane.points[1:], atol=1e-9)
            a, b = lane.points[:-1], lane.points[1:]
            d = b - a
            t = np.clip(((poses[:, None, :2] - a) * d).sum(-1) / (d * d).sum(-1), 0, 1)
            dist = np.linalg.norm(poses[:, None, :2] - (a + t[..., None] * d), axis=-1).min(axis=1)
            worst = max(worst, float(dist.max()))
    assert 0 < worst < 0.05
