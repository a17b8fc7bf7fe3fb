"""Queries over a :class:`~fsbench.map.graph.LaneGraph` (pure functions; the graph's k-d tree of
pose positions is built on first use).

The distance from a point to a node is the distance to the node's nearest pose (the devkit's
``get_closest_lane`` rule, over the discretised poses).
"""

from __future__ import annotations

import math

import numpy as np

from fsbench.map.arcline import wrap_angle
from fsbench.map.graph import LaneGraph
from fsbench.typing import FloatArray, IntArray


def _node_min(pose_idx: IntArray, dist: FloatArray, pose_node: IntArray) -> tuple[IntArray, FloatArray]:
    """Nodes of the poses ``pose_idx`` with their smallest distance, nearest first (ties: lower id)."""
    nodes = pose_node[pose_idx]
    order = np.lexsort((nodes, dist))
    nodes, dist = nodes[order], dist[order]
    _, first = np.unique(nodes, return_index=True)
    first = np.sort(first)
    return nodes[first], dist[first]


def nodes_within(graph: LaneGraph, xy: FloatArray, radius_m: float) -> tuple[IntArray, FloatArray]:
    """Nodes with a pose within ``radius_m`` of the point ``xy`` (2,), nearest first (ties: lower
    node id), and their distances: ((M,) node ids, (M,) metres)."""
    pts = np.asarray(graph.tree.query_ball_point(np.asarray(xy, np.float64), radius_m), dtype=np.int64)
    d = np.hypot(*(graph.poses[pts, :2] - np.asarray(xy, np.float64)).T) if len(pts) else np.zeros(0)
    return _node_min(pts, d, graph.pose_node)


def successors(graph: LaneGraph, node: int) -> IntArray:
    """(S,) the successor nodes of ``node`` (sorted)."""
    indptr, dst = graph.successor_csr
    return dst[indptr[node]:indptr[node + 1]]


def predecessors(graph: LaneGraph, node: int) -> IntArray:
    """(S,) the nodes whose successor is ``node`` (sorted)."""
    indptr, src = graph.predecessor_csr
    return src[indptr[node]:indptr[node + 1]]


def lane_outgoing(graph: LaneGraph, token: str) -> list[str]:
    """Tokens of the lanes and connectors that start where lane ``token`` ends (the devkit's
    ``get_outgoing_lane_ids`` after dropping dangling tokens; [] for a lane without any), sorted."""
    nodes = np.flatnonzero(graph.lane_tokens == token)
    if not len(nodes):
        raise KeyError(token)
    return sorted({str(graph.lane_tokens[d]) for d in successors(graph, int(nodes[-1]))})


def lane_incoming(graph: LaneGraph, token: str) -> list[str]:
    """Tokens of the lanes and connectors that end where lane ``token`` starts, sorted."""
    nodes = np.flatnonzero(graph.lane_tokens == token)
    if not len(nodes):
        raise KeyError(token)
    return sorted({str(graph.lane_tokens[s]) for s in predecessors(graph, int(nodes[0]))})


def lane_at_pose(graph: LaneGraph, xy: FloatArray, yaw: FloatArray, max_dist_m: float = 5.0,
                 max_yaw_rad: float = math.pi / 3) -> tuple[IntArray, FloatArray]:
    """For each pose ((N, 2) positions, (N,) yaws) the node holding the nearest lane pose within
    ``max_dist_m`` whose yaw differs by at most ``max_yaw_rad`` (PGP's pose-to-node assignment, 5 m
    and pi/3): ((N,) node ids, -1 where there is none, (N,) distances, inf there).
    ``graph.lane_tokens[node]`` is the lane."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    yaw = np.asarray(yaw, np.float64).reshape(-1)
    node = np.full(len(xy), -1, np.int64)
    dist = np.full(len(xy), np.inf)
    if not len(graph.poses) or not len(xy):
        return node, dist
    k = min(32, len(graph.poses))
    d, idx = graph.tree.query(xy, k=k, distance_upper_bound=max_dist_m)
    d, idx = d.reshape(len(xy), k), idx.reshape(len(xy), k)
    found = np.isfinite(d)
    ok = found & (np.abs(wrap_angle(graph.poses[np.minimum(idx, len(graph.poses) - 1), 2] - yaw[:, None]))
                  <= max_yaw_rad)
    hit = ok.any(axis=1)
    first = ok.argmax(axis=1)
    rows = np.flatnonzero(hit)
    node[rows] = graph.pose_node[idx[rows, first[rows]]]
    dist[rows] = d[rows, first[rows]]
    # rows whose k nearest poses are all in range but of the wrong yaw: look further, exactly
    for r in np.flatnonzero(~hit & found.all(axis=1)):
        pts = np.asarray(graph.tree.query_ball_point(xy[r], max_dist_m), dtype=np.int64)
        dd = np.hypot(*(graph.poses[pts, :2] - xy[r]).T)
        good = np.abs(wrap_angle(graph.poses[pts, 2] - yaw[r])) <= max_yaw_rad
        if good.any():
            j = np.lexsort((pts[good], dd[good]))[0]
            node[r], dist[r] = graph.pose_node[pts[good][j]], dd[good][j]
    return node, dist


def ragged_ranges(start: IntArray, length: IntArray) -> tuple[IntArray, IntArray]:
    """The concatenation of ranges [start_i, start_i + length_i) ((R,) each) and, for each of its
    elements, the range it belongs to: ((sum length,), (sum length,))."""
    owner = np.repeat(np.arange(len(start)), length)
    offsets = np.concatenate([[0], np.cumsum(length)[:-1]]).astype(np.int64)
    return start[owner] + np.arange(len(owner)) - offsets[owner], owner


def nearest_nodes(graph: LaneGraph, xy: FloatArray, n: int) -> tuple[IntArray, FloatArray]:
    """The ``n`` nodes nearest each point of ``xy`` (..., 2) (e.g. B x A agents), nearest first
    (ties: lower node id): ((..., n) node ids, (..., n) distances), padded with -1 and inf when the
    map has fewer nodes.

    Exact, by bounds: the distance to 5 poses spread over each of the 2n nodes of nearest centroid
    bounds their d_i from above, so the n-th smallest of these bounds, U, bounds the n-th smallest
    d from above. A node with d_i <= U has its centroid c_i within U + R_i of the point (R_i: the
    largest distance from c_i to one of its poses) and its bounding box within U, so the nodes of
    the centroids within U + max R whose box is within U hold the n nearest; their d_i are
    computed over their poses.
    """
    xy = np.asarray(xy, np.float64)
    shape = xy.shape[:-1]
    q = xy.reshape(-1, 2)
    out_i = np.full((len(q), n), -1, np.int64)
    out_d = np.full((len(q), n), np.inf)
    if not graph.n_nodes or not len(q) or n <= 0:
        return out_i.reshape(*shape, n), out_d.reshape(*shape, n)
    tree, radius = graph.node_tree, graph.node_radius
    k = min(2 * n, graph.n_nodes)
    _, ic = tree.query(q, k=k)
    ic = ic.reshape(len(q), k)
    # upper bounds: the distance to 5 poses spread over each of the 2n nodes of nearest centroid
    px, py = graph.pose_xy
    frac = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    sample = graph.pose_start[ic][..., None] + np.round(frac * (graph.n_poses[ic][..., None] - 1)).astype(np.int64)
    ub = np.sqrt(np.min(np.square(px[sample] - q[:, None, None, 0]) + np.square(py[sample] - q[:, None, None, 1]),
                        axis=2))
    upper = np.partition(ub, min(n, k) - 1, axis=1)[:, min(n, k) - 1] if k > n else ub.max(axis=1)
    upper = upper * (1 + 1e-12) + 1e-9  # (a node at exactly U stays in despite rounding)
    balls = tree.query_ball_point(q, upper + radius.max(), return_sorted=True)
    counts = np.fromiter((len(b) for b in balls), np.int64, len(q))
    cand = np.fromiter((i for b in balls for i in b), np.int64, int(counts.sum()))
    owner = np.repeat(np.arange(len(q)), counts)
    # lower bounds: the distance to the node's bounding box
    box = graph.bbox[cand]
    gx = np.maximum(np.maximum(box[:, 0] - q[owner, 0], q[owner, 0] - box[:, 2]), 0.0)
    gy = np.maximum(np.maximum(box[:, 1] - q[owner, 1], q[owner, 1] - box[:, 3]), 0.0)
    keep = gx * gx + gy * gy <= np.square(upper[owner])
    cand, owner = cand[keep], owner[keep]
    pose, pair = ragged_ranges(graph.pose_start[cand], graph.n_poses[cand])
    who = owner[pair]
    d2 = np.square(px[pose] - q[who, 0]) + np.square(py[pose] - q[who, 1])
    first = np.concatenate([[0], np.cumsum(graph.n_poses[cand])[:-1]]).astype(np.int64)
    dist = np.sqrt(np.minimum.reduceat(d2, first)) if len(d2) else np.zeros(0)
    # one row per point, its candidates in node-id order (the ball's order): a stable sort ranks ties by id
    starts = np.concatenate([[0], np.cumsum(np.bincount(owner, minlength=len(q)))[:-1]])
    col = np.arange(len(owner)) - starts[owner]
    width = int(col.max()) + 1 if len(col) else 1
    mat_d = np.full((len(q), width), np.inf)
    mat_i = np.full((len(q), width), -1, np.int64)
    mat_d[owner, col], mat_i[owner, col] = dist, cand
    top = np.argsort(mat_d, axis=1, kind="stable")[:, :n]
    m = top.shape[1]
    out_d[:, :m] = np.take_along_axis(mat_d, top, 1)
    out_i[:, :m] = np.where(np.isfinite(out_d[:, :m]), np.take_along_axis(mat_i, top, 1), -1)
    return out_i.reshape(*shape, n), out_d.reshape(*shape, n)
