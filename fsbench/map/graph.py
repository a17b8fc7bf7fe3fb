"""The lane graph of one map: lanes and lane connectors discretised into poses, split into nodes
of at most ``polyline_length`` poses, joined by successor and proximal edges (PGP's graph,
precomputed for the whole map; docs/formats.md "HD map" gives the tables and every rule).

- Poses: :func:`fsbench.map.arcline.discretize_paths` of every lane at ``resolution_m`` (the
  devkit's ``discretize_lane``, duplicate end poses of consecutive paths kept).
- Nodes: a lane of P poses is cut into nseg = ceil(P / polyline_length) pieces of
  m = ceil(P / nseg) poses: node j holds poses [j m, (j + 1) m).
- Successor edges (type 1, directed): node j -> j + 1 of a lane (``intra_lane``), and the last
  node of a lane -> the first node of each lane it connects to (connectivity).
- Proximal edges (type 2, one row per direction): two nodes of which some poses are within
  ``prox_dist_m`` of each other, whose circular-mean yaws differ by at most ``prox_yaw_rad``,
  and with no successor edge between them in either direction.
- Pose flags: inside a ``stop_line`` / ``ped_crossing`` polygon (holes excluded).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any, Final

import numpy as np
import pyarrow as pa

from fsbench.errors import DataError
from fsbench.io.parquet import read_table, write_table
from fsbench.map.arcline import discretize_paths, wrap_angle
from fsbench.map.expansion import MapExpansion, Polygons
from fsbench.typing import BoolArray, FloatArray, IntArray

RESOLUTION_M: Final[float] = 1.0
POLYLINE_LENGTH: Final[int] = 20
PROX_DIST_M: Final[float] = 4.0
PROX_YAW_RAD: Final[float] = math.pi / 4
SUCCESSOR: Final[int] = 1
PROXIMAL: Final[int] = 2
FILES: Final[tuple[str, ...]] = ("lane_nodes.parquet", "lane_poses.parquet", "lane_edges.parquet", "map_meta.parquet")


@dataclasses.dataclass(frozen=True)
class GraphConfig:
    resolution_m: float = RESOLUTION_M
    polyline_length: int = POLYLINE_LENGTH
    prox_dist_m: float = PROX_DIST_M
    prox_yaw_rad: float = PROX_YAW_RAD


@dataclasses.dataclass(frozen=True, eq=False)
class LaneGraph:
    """One map's lane graph as arrays (N nodes, K poses, E edges); the tables of docs/formats.md."""

    map_name: str
    lane_tokens: np.ndarray  # (N,) object: the node's lane or lane connector
    is_connector: BoolArray  # (N,)
    lane_type: np.ndarray  # (N,) object, None for connectors
    seg_idx: IntArray  # (N,) position of the node in its lane
    n_segs: IntArray  # (N,) nodes of its lane
    pose_start: IntArray  # (N,) first row in the pose arrays
    n_poses: IntArray  # (N,)
    length_m: FloatArray  # (N,) sum of the distances between consecutive poses of the node
    lane_length_m: FloatArray  # (N,) the lane's length (sum of its arcline segment lengths)
    centroid: FloatArray  # (N, 2)
    mean_yaw: FloatArray  # (N,) circular mean of the poses' yaws
    bbox: FloatArray  # (N, 4) xmin, ymin, xmax, ymax
    pose_node: IntArray  # (K,)
    pose_k: IntArray  # (K,) index within its node
    poses: FloatArray  # (K, 3) x, y, yaw
    on_stop_line: BoolArray  # (K,)
    on_ped_crossing: BoolArray  # (K,)
    edge_src: IntArray  # (E,)
    edge_dst: IntArray  # (E,)
    edge_type: IntArray  # (E,) 1 successor, 2 proximal
    intra_lane: BoolArray  # (E,)
    meta: dict[str, object]
    drivable_area: Polygons | None = None  # the map's drivable-area polygons (written beside the graph)

    @property
    def n_nodes(self) -> int:
        return len(self.lane_tokens)

    @functools.cached_property
    def tree(self) -> Any:  # scipy.spatial.cKDTree, built on first query
        from scipy.spatial import cKDTree

        return cKDTree(self.poses[:, :2] if len(self.poses) else np.zeros((0, 2)))

    @functools.cached_property
    def node_tree(self) -> Any:  # scipy.spatial.cKDTree of the node centroids
        from scipy.spatial import cKDTree

        return cKDTree(self.centroid)

    @functools.cached_property
    def pose_xy(self) -> tuple[FloatArray, FloatArray]:
        """Contiguous (K,) x and (K,) y of the poses."""
        return np.ascontiguousarray(self.poses[:, 0]), np.ascontiguousarray(self.poses[:, 1])

    @functools.cached_property
    def node_radius(self) -> FloatArray:
        """(N,) the largest distance from a node's centroid to one of its poses."""
        d = np.hypot(*(self.poses[:, :2] - self.centroid[self.pose_node]).T)
        out = np.zeros(self.n_nodes)
        np.maximum.at(out, self.pose_node, d)
        return out

    @functools.cached_property
    def successor_csr(self) -> tuple[IntArray, IntArray]:
        """(indptr (N+1,), dst) of the successor edges by source node."""
        return _csr(self.edge_src, self.edge_dst, self.edge_type == SUCCESSOR, self.n_nodes)

    @functools.cached_property
    def predecessor_csr(self) -> tuple[IntArray, IntArray]:
        """(indptr (N+1,), src) of the successor edges by destination node."""
        return _csr(self.edge_dst, self.edge_src, self.edge_type == SUCCESSOR, self.n_nodes)

    def node_poses(self, node: int) -> FloatArray:
        """(n, 3) the poses of ``node``."""
        s = int(self.pose_start[node])
        return self.poses[s:s + int(self.n_poses[node])]

    def lane_poses(self, token: str) -> FloatArray:
        """(P, 3) every pose of lane ``token`` (its nodes' poses in order); KeyError if unknown."""
        nodes = np.flatnonzero(self.lane_tokens == token)
        if not len(nodes):
            raise KeyError(token)
        return self.poses[self.pose_start[nodes[0]]:self.pose_start[nodes[-1]] + self.n_poses[nodes[-1]]]


def _csr(src: IntArray, dst: IntArray, keep: BoolArray, n: int) -> tuple[IntArray, IntArray]:
    s, d = src[keep], dst[keep]
    order = np.lexsort((d, s))
    return np.concatenate([[0], np.cumsum(np.bincount(s, minlength=n))]).astype(np.int64), d[order]


# ---------------------------------------------------------------------------- pure maths
def split_into_nodes(lane_of_pose: IntArray, n_lanes: int, polyline_length: int) -> tuple[IntArray, IntArray, IntArray]:
    """Node of each pose (K,), node count of each lane (L,) and first node of each lane (L,), for
    poses grouped by lane in order (``lane_of_pose`` (K,) non-decreasing): a lane of P poses has
    m = ceil(P / ceil(P / polyline_length)) poses per node; pose k of it is in node k // m."""
    p = np.bincount(lane_of_pose, minlength=n_lanes)
    nseg = np.maximum(-(-p // polyline_length), 1)
    m = np.maximum(-(-p // nseg), 1)
    n_nodes = -(-p // m)
    first_node = np.concatenate([[0], np.cumsum(n_nodes)[:-1]]).astype(np.int64)
    first_pose = np.concatenate([[0], np.cumsum(p)[:-1]]).astype(np.int64)
    k = np.arange(len(lane_of_pose)) - first_pose[lane_of_pose]
    return first_node[lane_of_pose] + k // m[lane_of_pose], n_nodes, first_node


def node_statistics(pose_node: IntArray, poses: FloatArray, n: int) -> tuple[FloatArray, FloatArray, FloatArray,
                                                                               FloatArray]:
    """Per node (N): centroid (N, 2) (mean of the poses), circular-mean yaw (N,)
    atan2(sum sin, sum cos), bounding box (N, 4) and length (N,) (sum of |p_{i+1} - p_i| within
    the node), for poses sorted by node."""
    count = np.bincount(pose_node, minlength=n).astype(np.float64)
    sums = np.stack([np.bincount(pose_node, poses[:, 0], n), np.bincount(pose_node, poses[:, 1], n)], 1)
    centroid = sums / count[:, None]
    yaw = np.arctan2(np.bincount(pose_node, np.sin(poses[:, 2]), n), np.bincount(pose_node, np.cos(poses[:, 2]), n))
    starts = np.concatenate([[0], np.cumsum(count.astype(np.int64))[:-1]])
    bbox = np.stack([np.minimum.reduceat(poses[:, 0], starts), np.minimum.reduceat(poses[:, 1], starts),
                     np.maximum.reduceat(poses[:, 0], starts), np.maximum.reduceat(poses[:, 1], starts)], 1)
    same = pose_node[1:] == pose_node[:-1]
    step = np.hypot(*(poses[1:, :2] - poses[:-1, :2]).T) * same
    length = np.bincount(pose_node[:-1], step, n) if len(step) else np.zeros(n)
    return centroid, yaw, bbox, length


def proximal_pairs(xy: FloatArray, pose_node: IntArray, mean_yaw: FloatArray, succ: IntArray, dist_m: float,
                   yaw_rad: float) -> IntArray:
    """(Q, 2) node pairs a < b with some poses within ``dist_m``, |wrap(yaw_a - yaw_b)| <=
    ``yaw_rad`` and no successor edge between them (``succ`` (S, 2) src, dst), sorted."""
    from scipy.spatial import cKDTree

    n = len(mean_yaw)
    if len(xy) < 2:
        return np.zeros((0, 2), np.int64)
    pairs = cKDTree(xy).query_pairs(dist_m, output_type="ndarray")
    a, b = pose_node[pairs[:, 0]], pose_node[pairs[:, 1]]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    key = np.unique((lo * n + hi)[lo != hi])
    lo, hi = key // n, key % n
    ok = np.abs(wrap_angle(mean_yaw[lo] - mean_yaw[hi])) <= yaw_rad
    linked = np.concatenate([succ[:, 0] * n + succ[:, 1], succ[:, 1] * n + succ[:, 0]])
    ok &= ~np.isin(lo * n + hi, linked)
    return np.stack([lo[ok], hi[ok]], 1)


def in_polygons(xy: FloatArray, polygons: Polygons) -> BoolArray:
    """(K,) whether each point (K, 2) lies inside one of the polygons (holes excluded)."""
    import shapely

    out = np.zeros(len(xy), dtype=bool)
    for ext, holes in zip(polygons.exteriors, polygons.holes):
        if len(ext) < 3:
            continue
        lo, hi = ext.min(axis=0), ext.max(axis=0)
        cand = np.flatnonzero((xy[:, 0] >= lo[0]) & (xy[:, 0] <= hi[0]) & (xy[:, 1] >= lo[1]) & (xy[:, 1] <= hi[1]))
        if len(cand):
            poly = shapely.Polygon(ext, [h for h in holes if len(h) >= 3])
            out[cand] |= shapely.contains_xy(poly, xy[cand, 0], xy[cand, 1])
    return out


# ---------------------------------------------------------------------------- building
def build_lane_graph(exp: MapExpansion, config: GraphConfig | None = None) -> LaneGraph:
    """The lane graph of one map expansion (module docstring)."""
    config = config or GraphConfig()
    poses, path = discretize_paths(exp.start_pose, exp.kappa, exp.segment_length, config.resolution_m)
    lane_of_pose = exp.path_lane[path]
    n_lanes = len(exp.lane_tokens)
    pose_node, n_nodes_lane, first_node = split_into_nodes(lane_of_pose, n_lanes, config.polyline_length)
    n = int(n_nodes_lane.sum())
    node_lane = np.repeat(np.arange(n_lanes), n_nodes_lane)
    seg_idx = np.arange(n) - first_node[node_lane]
    n_poses = np.bincount(pose_node, minlength=n)
    pose_start = np.concatenate([[0], np.cumsum(n_poses)[:-1]]).astype(np.int64)
    centroid, mean_yaw, bbox, length = node_statistics(pose_node, poses, n)
    lane_length = np.bincount(exp.path_lane, exp.segment_length.sum(axis=1), n_lanes)
    # successor edges: within a lane, then lane end -> start of each connected lane
    intra = np.flatnonzero(seg_idx[:-1] + 1 == seg_idx[1:]) if n > 1 else np.zeros(0, np.int64)
    last_node = first_node + n_nodes_lane - 1
    inter_src, inter_dst = last_node[exp.links[:, 0]], first_node[exp.links[:, 1]]
    succ = np.concatenate([np.stack([intra, intra + 1], 1), np.stack([inter_src, inter_dst], 1)]).astype(np.int64)
    succ_intra = np.concatenate([np.ones(len(intra), bool), np.zeros(len(inter_src), bool)])
    _, first = np.unique(succ[:, 0] * max(n, 1) + succ[:, 1], return_index=True)
    succ, succ_intra = succ[first], succ_intra[first]
    prox = proximal_pairs(poses[:, :2], pose_node, mean_yaw, succ, config.prox_dist_m, config.prox_yaw_rad)
    prox_both = np.concatenate([prox, prox[:, ::-1]])
    src = np.concatenate([succ[:, 0], prox_both[:, 0]])
    dst = np.concatenate([succ[:, 1], prox_both[:, 1]])
    etype = np.concatenate([np.full(len(succ), SUCCESSOR), np.full(len(prox_both), PROXIMAL)]).astype(np.int64)
    intra_lane = np.concatenate([succ_intra, node_lane[prox_both[:, 0]] == node_lane[prox_both[:, 1]]])
    order = np.lexsort((dst, src, etype))
    tokens = np.asarray(exp.lane_tokens, dtype=object)
    lane_type = np.asarray(exp.lane_type, dtype=object)
    meta = {
        "map_name": exp.location, "json_version": exp.version, "canvas_w": float(exp.canvas_edge[0]),
        "canvas_h": float(exp.canvas_edge[1]), "resolution_m": config.resolution_m,
        "polyline_length": config.polyline_length, "prox_dist": config.prox_dist_m, "prox_yaw": config.prox_yaw_rad,
        "n_lanes": exp.n_lanes, "n_connectors": exp.n_connectors, "n_dropped_edges": exp.dropped_links,
        "source_sha256": exp.sha256,
    }
    return LaneGraph(
        map_name=exp.location, lane_tokens=tokens[node_lane], is_connector=exp.is_connector[node_lane],
        lane_type=lane_type[node_lane], seg_idx=seg_idx, n_segs=n_nodes_lane[node_lane], pose_start=pose_start,
        n_poses=n_poses, length_m=length, lane_length_m=lane_length[node_lane], centroid=centroid, mean_yaw=mean_yaw,
        bbox=bbox, pose_node=pose_node, pose_k=np.arange(len(pose_node)) - pose_start[pose_node], poses=poses,
        on_stop_line=in_polygons(poses[:, :2], exp.stop_lines),
        on_ped_crossing=in_polygons(poses[:, :2], exp.ped_crossings),
        edge_src=src[order], edge_dst=dst[order], edge_type=etype[order], intra_lane=intra_lane[order], meta=meta,
        drivable_area=exp.drivable_area)


# ---------------------------------------------------------------------------- tables
def graph_tables(g: LaneGraph) -> dict[str, pa.Table]:
    """The four tables of docs/formats.md ("HD map") of ``g``, by file name."""
    name = pa.DictionaryArray.from_arrays(pa.array(np.zeros(0, np.int32)), pa.array([g.map_name]))

    def map_col(k: int) -> pa.DictionaryArray:
        return pa.DictionaryArray.from_arrays(pa.array(np.zeros(k, np.int32)), name.dictionary)

    n, k, e = g.n_nodes, len(g.poses), len(g.edge_src)
    nodes = pa.table({
        "map_name": map_col(n), "node_id": pa.array(np.arange(n, dtype=np.int32)),
        "lane_token": pa.array(list(g.lane_tokens), pa.string()), "is_connector": pa.array(g.is_connector),
        "lane_type": pa.array(list(g.lane_type), pa.string()),
        "seg_idx": pa.array(g.seg_idx.astype(np.int16)), "n_segs": pa.array(g.n_segs.astype(np.int16)),
        "pose_start": pa.array(g.pose_start.astype(np.int32)), "n_poses": pa.array(g.n_poses.astype(np.int16)),
        "length_m": pa.array(g.length_m.astype(np.float32)), "lane_length_m": pa.array(g.lane_length_m),
        "cx": pa.array(g.centroid[:, 0]), "cy": pa.array(g.centroid[:, 1]),
        "mean_yaw": pa.array(g.mean_yaw.astype(np.float32)),
        "xmin": pa.array(g.bbox[:, 0]), "ymin": pa.array(g.bbox[:, 1]),
        "xmax": pa.array(g.bbox[:, 2]), "ymax": pa.array(g.bbox[:, 3]),
    })
    poses = pa.table({
        "map_name": map_col(k), "node_id": pa.array(g.pose_node.astype(np.int32)),
        "k": pa.array(g.pose_k.astype(np.int16)), "x": pa.array(g.poses[:, 0]), "y": pa.array(g.poses[:, 1]),
        "yaw": pa.array(g.poses[:, 2]), "on_stop_line": pa.array(g.on_stop_line),
        "on_ped_crossing": pa.array(g.on_ped_crossing),
    })
    edges = pa.table({
        "map_name": map_col(e), "src": pa.array(g.edge_src.astype(np.int32)),
        "dst": pa.array(g.edge_dst.astype(np.int32)), "edge_type": pa.array(g.edge_type.astype(np.int8)),
        "intra_lane": pa.array(g.intra_lane),
    })
    meta = pa.table({key: [value] for key, value in g.meta.items()})
    return dict(zip(FILES, (nodes, poses, edges, meta)))


def write_lane_graph(g: LaneGraph, folder: Path) -> None:
    """Write the four tables of ``g`` into ``folder`` (created), and its drivable area
    (``drivable_area.parquet``) when it has one."""
    from fsbench.map.drivable import write_drivable_area

    folder.mkdir(parents=True, exist_ok=True)
    for file, table in graph_tables(g).items():
        write_table(table, folder / file)
    if g.drivable_area is not None:
        write_drivable_area(g.drivable_area, folder)


def read_lane_graph(folder: Path) -> LaneGraph:
    """The lane graph written by :func:`write_lane_graph` in ``folder``; DataError naming the file
    when one is missing or unreadable."""
    hint = "rebuild it with `fsbench build-gt`"
    t = {f: read_table(folder / f, hint=hint, threads=False) for f in FILES}
    try:
        nodes, poses, edges = t[FILES[0]], t[FILES[1]], t[FILES[2]]
        meta = t[FILES[3]].to_pylist()[0]

        def col(table: pa.Table, name: str, dtype: type = np.int64) -> np.ndarray:
            return table.column(name).to_numpy().astype(dtype)

        n = nodes.num_rows
        if not np.array_equal(col(nodes, "node_id"), np.arange(n)):
            raise ValueError("node_id is not 0 .. N-1 in order")
        e_src, e_dst = col(edges, "src"), col(edges, "dst")
        if len(e_src) and (min(e_src.min(), e_dst.min()) < 0 or max(e_src.max(), e_dst.max()) >= n):
            raise ValueError("an edge names a node_id that is not in lane_nodes.parquet")
        return LaneGraph(
            map_name=str(meta["map_name"]),
            lane_tokens=np.asarray(nodes.column("lane_token").to_pylist(), dtype=object),
            is_connector=col(nodes, "is_connector", bool),
            lane_type=np.asarray(nodes.column("lane_type").to_pylist(), dtype=object),
            seg_idx=col(nodes, "seg_idx"), n_segs=col(nodes, "n_segs"), pose_start=col(nodes, "pose_start"),
            n_poses=col(nodes, "n_poses"), length_m=col(nodes, "length_m", np.float64),
            lane_length_m=col(nodes, "lane_length_m", np.float64),
            centroid=np.stack([col(nodes, "cx", np.float64), col(nodes, "cy", np.float64)], 1).reshape(n, 2),
            mean_yaw=col(nodes, "mean_yaw", np.float64),
            bbox=np.stack([col(nodes, c, np.float64) for c in ("xmin", "ymin", "xmax", "ymax")], 1).reshape(n, 4),
            pose_node=col(poses, "node_id"), pose_k=col(poses, "k"),
            poses=np.stack([col(poses, c, np.float64) for c in ("x", "y", "yaw")], 1).reshape(-1, 3),
            on_stop_line=col(poses, "on_stop_line", bool), on_ped_crossing=col(poses, "on_ped_crossing", bool),
            edge_src=e_src, edge_dst=e_dst, edge_type=col(edges, "edge_type"),
            intra_lane=col(edges, "intra_lane", bool),
            meta=meta)
    except (KeyError, ValueError, IndexError, pa.ArrowInvalid) as exc:
        raise DataError(f"{folder}: not a lane graph as docs/formats.md describes it ({exc}); {hint}") from None
