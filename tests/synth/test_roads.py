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


def test_lane_file_is_plain_json(network) -> None:
    doc = network.to_json()
    assert doc["format"] == "fsbench-lanes" and doc["frame"] == "global"
    lane = doc["lanes"][0]
    assert set(lane) >= {"id", "kind", "centerline", "successors", "predecessors", "turn", "width_m"}
    ids = {lane["id"] for lane in doc["lanes"]}
    assert all(s in ids for lane in doc["lanes"] for s in lane["successors"])
