"""The HD-map input and encoder of ForeSight's forecast decoder (docs/foresight.md part D, the map
encoder; PGP's ``pgp_encoder``, adapted to scene level) and the pure function that cuts a frame's
lane nodes out of a ``fsbench.map`` lane graph.

Shapes: B batch; V lane nodes per frame (the V nearest the ego, padded); L poses per node (padded);
F = 6 pose features (x, y normalised to the map range, sin yaw, cos yaw, on-stop-line, on-ped-crossing);
D width; A agents; n the nodes each agent reads (``n_nearest``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import Tensor, nn

from fsbench.errors import DataError
from fsbench.map.graph import PROXIMAL, SUCCESSOR, LaneGraph
from fsbench.map.query import nearest_nodes, ragged_ranges
from fsbench.models.foresight.config import MapConfig
from fsbench.models.foresight.pe import normalise_xy

POSE_FEATURES = 6
"""x, y (normalised to the map range), sin yaw, cos yaw, on_stop_line, on_ped_crossing."""


@dataclasses.dataclass(frozen=True)
class MapInput:
    """Lane nodes of one frame of B streams, in the current ego frame.

    poses (B, V, L, 3) x, y m and yaw rad; flags (B, V, L, 2) on_stop_line, on_ped_crossing (float 0/1);
    pose_valid (B, V, L) bool; node_valid (B, V) bool; centroid (B, V, 2) m; edges (B, V, V) int8: 0 none,
    1 successor (row i -> column j: j follows i), 2 proximal. Padding is 0 / False.
    """

    poses: Tensor
    flags: Tensor
    pose_valid: Tensor
    node_valid: Tensor
    centroid: Tensor
    edges: Tensor

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> MapInput:
        def f(x: Tensor) -> Tensor:
            return x.to(device, dtype) if dtype is not None and x.is_floating_point() else x.to(device)

        return MapInput(*(f(getattr(self, k.name)) for k in dataclasses.fields(MapInput)))


def lane_node_arrays(graph: LaneGraph | None, pose: np.ndarray, nodes: int, poses_per_node: int
                     ) -> dict[str, np.ndarray]:
    """The ``nodes`` lane nodes nearest the ego (``map.query.nearest_nodes``, nearest first) of one sample,
    cut to their first ``poses_per_node`` poses and put in the ego frame; pose (4, 4) ego -> global.

    Returns numpy arrays shaped as ``MapInput`` without the batch axis: poses (V, L, 3), flags (V, L, 2),
    pose_valid (V, L), node_valid (V,), centroid (V, 2), edges (V, V) int8 (the graph's successor and
    proximal edges between the chosen nodes), plus node_id (V,) int64 (the graph's node, -1 padding). A point p and yaw psi map to R^T (p - t) and psi - theta,
    R the ego rotation's 2-D part (theta its yaw), t its translation. No graph: every node invalid.
    """
    v, lp = nodes, poses_per_node
    out = {"poses": np.zeros((v, lp, 3)), "flags": np.zeros((v, lp, 2)), "pose_valid": np.zeros((v, lp), bool),
           "node_valid": np.zeros(v, bool), "centroid": np.zeros((v, 2)), "edges": np.zeros((v, v), np.int8),
           "node_id": np.full(v, -1, np.int64)}
    if graph is None or graph.n_nodes == 0:
        return out
    t = pose[:2, 3]
    rot = pose[:2, :2]
    theta = float(np.arctan2(rot[1, 0], rot[0, 0]))
    ids, _ = nearest_nodes(graph, t[None], v)
    ids = ids[0]
    ok = ids >= 0
    ids = ids[ok]
    k = len(ids)
    count = np.minimum(graph.n_poses[ids], lp)
    rows, owner = ragged_ranges(graph.pose_start[ids], count)
    slot = rows - graph.pose_start[ids][owner]
    xy = (graph.poses[rows, :2] - t) @ rot                      # R^T (p - t) for row vectors
    yaw = graph.poses[rows, 2] - theta
    out["poses"][owner, slot] = np.column_stack([xy, np.arctan2(np.sin(yaw), np.cos(yaw))])
    out["flags"][owner, slot] = np.column_stack([graph.on_stop_line[rows], graph.on_ped_crossing[rows]])
    out["pose_valid"][owner, slot] = True
    out["node_valid"][:k] = True
    out["node_id"][:k] = ids
    out["centroid"][:k] = (graph.centroid[ids] - t) @ rot
    where = np.full(graph.n_nodes, -1, np.int64)
    where[ids] = np.arange(k)
    src, dst = where[graph.edge_src], where[graph.edge_dst]
    keep = (src >= 0) & (dst >= 0)
    out["edges"][src[keep], dst[keep]] = graph.edge_type[keep].astype(np.int8)
    return out


def stack_map_arrays(items: list[dict[str, np.ndarray]], dtype: torch.dtype = torch.float32) -> MapInput:
    """B ``lane_node_arrays`` -> one ``MapInput`` (float fields in dtype)."""
    def t(name: str, kind: torch.dtype | None) -> Tensor:
        return torch.as_tensor(np.stack([it[name] for it in items]), dtype=kind)

    return MapInput(poses=t("poses", dtype), flags=t("flags", dtype), pose_valid=t("pose_valid", torch.bool),
                    node_valid=t("node_valid", torch.bool), centroid=t("centroid", dtype), edges=t("edges", torch.int8))


def pose_features(m: MapInput, xy_range: tuple[float, float, float, float]) -> Tensor:
    """(B, V, L, 6) [x_bar, y_bar, sin yaw, cos yaw, stop, crossing] of the map's poses, 0 where padded."""
    yaw = m.poses[..., 2]
    f = torch.cat([normalise_xy(m.poses[..., :2], xy_range), yaw.sin()[..., None], yaw.cos()[..., None], m.flags],
                  -1)
    return torch.where(m.pose_valid[..., None], f, torch.zeros((), dtype=f.dtype))


class GraphAttentionLayer(nn.Module):
    """Multi-head attention of each node over itself and its neighbours by successor and proximal edges
    (in either direction), GAT-style: x = LN(x + MHA(x, x, x; mask = no edge)) then LN(x + FFN(x)); each
    head adds a learned bias per relation class (self / successor / predecessor / proximal) to its attention
    logits, in place of PGP's separate GAT per edge type."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.relation = nn.Embedding(4, heads)                 # additive bias per head: self, succ, pred, prox
        self.ffn = nn.Sequential(nn.Linear(width, 2 * width), nn.ReLU(), nn.Linear(2 * width, width))
        self.norms = nn.ModuleList([nn.LayerNorm(width), nn.LayerNorm(width)])

    def forward(self, x: Tensor, edges: Tensor, valid: Tensor) -> Tensor:
        """x (B, V, D); edges (B, V, V) int8 (0 none, 1 successor i -> j, 2 proximal); valid (B, V). -> (B, V, D)."""
        b, v, _ = x.shape
        eye = torch.eye(v, dtype=torch.bool, device=x.device)[None]
        succ, pred, prox = edges == SUCCESSOR, (edges == SUCCESSOR).transpose(1, 2), edges == PROXIMAL
        prox = prox | prox.transpose(1, 2)
        relation = torch.where(eye, 0, torch.where(succ, 1, torch.where(pred, 2, 3)))           # (B, V, V)
        linked = (eye | succ | pred | prox) & valid[:, None, :] & valid[:, :, None] | eye
        bias = self.relation(relation).permute(0, 3, 1, 2)                                      # (B, H, V, V)
        mask = torch.where(linked[:, None], bias, torch.full((), float("-inf"), dtype=x.dtype))
        out = self.attn(x, x, x, attn_mask=mask.reshape(b * self.heads, v, v), need_weights=False)[0]
        x = self.norms[0](x + out)
        x = self.norms[1](x + self.ffn(x))
        return torch.where(valid[..., None], x, torch.zeros((), dtype=x.dtype))


@dataclasses.dataclass(frozen=True)
class MapTokens:
    """Encoded lane nodes: features (B, V, D), centroid (B, V, 2) m, valid (B, V)."""

    features: Tensor
    centroid: Tensor
    valid: Tensor


class MapEncoder(nn.Module):
    """PGP's lane-node encoder at scene level (docs/foresight.md D): Linear(6 -> H) + ReLU over each pose, a GRU
    (hidden H) over a node's valid poses (packed: its last valid state), Linear(H -> D), then
    ``gat_layers`` ``GraphAttentionLayer`` over the successor and proximal edges. -> ``MapTokens``."""

    def __init__(self, config: MapConfig, width: int, heads: int, xy_range: tuple[float, float, float, float]) -> None:
        super().__init__()
        self.config, self.xy_range = config, tuple(xy_range)
        h = config.gru_hidden
        self.embed = nn.Sequential(nn.Linear(POSE_FEATURES, h), nn.ReLU())
        self.gru = nn.GRU(h, h, batch_first=True)
        self.proj = nn.Linear(h, width)
        self.layers = nn.ModuleList([GraphAttentionLayer(width, heads) for _ in range(config.gat_layers)])

    def forward(self, m: MapInput) -> MapTokens:
        b, v, lp = m.pose_valid.shape
        if m.poses.shape != (b, v, lp, 3) or m.edges.shape != (b, v, v):
            raise DataError(f"map input: poses must be (B, V, L, 3) and edges (B, V, V), got {tuple(m.poses.shape)} "
                            f"and {tuple(m.edges.shape)}")
        f = self.embed(pose_features(m, self.xy_range)).reshape(b * v, lp, -1)
        length = m.pose_valid.reshape(b * v, lp).sum(-1)
        states, _ = self.gru(f)                                                                  # (B V, L, H)
        last = states[torch.arange(b * v, device=f.device), (length - 1).clamp(min=0)]           # last valid pose
        valid = m.node_valid & (length.reshape(b, v) > 0)
        x = torch.where(valid[..., None], self.proj(last).reshape(b, v, -1), torch.zeros((), dtype=f.dtype))
        for layer in self.layers:
            x = layer(x, m.edges, valid)
        return MapTokens(x, m.centroid, valid)


def nearest_map_nodes(agent_xy: Tensor, tokens: MapTokens, n: int) -> tuple[Tensor, Tensor]:
    """The n valid lane nodes of nearest centroid per agent (ties: lower node): index (B, A, n) long and
    valid (B, A, n) bool (False where a frame has fewer than n valid nodes). agent_xy (B, A, 2) m.
    (Centroid distance: the model's own cheap rule; ``fsbench.map.query.nearest_nodes`` is the exact
    pose-level query.)"""
    d = torch.cdist(agent_xy.to(tokens.centroid.dtype), tokens.centroid)                       # (B, A, V)
    d = torch.where(tokens.valid[:, None, :], d, torch.full((), float("inf"), dtype=d.dtype))
    k = min(n, d.shape[-1])
    dist, index = torch.sort(d, dim=-1, stable=True)
    index, dist = index[..., :k], dist[..., :k]
    if k < n:
        pad = n - k
        index = torch.cat([index, index.new_zeros(*index.shape[:-1], pad)], -1)
        dist = torch.cat([dist, dist.new_full((*dist.shape[:-1], pad), float("inf"))], -1)
    return index, torch.isfinite(dist)
