"""Benchmark the HD map layer: importing the four synthetic maps, and the nearest-node queries.

Usage::

    python benchmarks/bench_map.py [--seed 0] [--agents 500] [--n 16] [--repeat 5] [--devkit]

- import: ``read_expansion`` + ``build_lane_graph`` (1 m, 20-pose nodes, proximal edges) of each of
  the four synthetic maps of ``--seed`` written to a temporary DATAROOT, and the four written as
  Parquet (the best of ``--repeat``);
- queries: ``nearest_nodes`` for ``--agents`` agents (a B x A = 10 x agents/10 batch, on and
  around the lanes of boston-seaport) with ``--n`` nodes each (the k-d tree built beforehand, as
  a model holding the map has it), ``nodes_within`` (80 m around one agent) and ``lane_at_pose``
  for the same agents; median of ``--repeat`` x 20 calls;
- ``--devkit``: the devkit's ``NuScenesMap.discretize_lanes`` over every lane and connector at
  1 m in the oracle venv (tests/helpers/devkit_oracle.py), against ours (discretisation alone).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np

from fsbench.map.arcline import discretize_paths
from fsbench.map.expansion import read_expansion
from fsbench.map.graph import build_lane_graph, write_lane_graph
from fsbench.map.query import lane_at_pose, nearest_nodes, nodes_within
from fsbench.synth.config import LOCATIONS
from fsbench.synth.writer import map_bytes, map_file


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def median_call(fn, repeat: int, calls: int = 20) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - t0) / calls)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--agents", type=int, default=500)
    parser.add_argument("--n", type=int, default=16)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--devkit", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-map-") as tmp:
        root = Path(tmp)
        paths = []
        for m in range(len(LOCATIONS)):
            path = root / map_file(m)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(map_bytes(args.seed, m))
            paths.append(path)
        size = sum(p.stat().st_size for p in paths) / 2**20
        graphs = {}

        def import_all() -> None:
            for p in paths:
                graphs[p.stem] = build_lane_graph(read_expansion(p))

        t_import = best(import_all, args.repeat)
        t_write = best(lambda: [write_lane_graph(g, root / "out" / k) for k, g in graphs.items()], args.repeat)
        exps = [read_expansion(p) for p in paths]
        t_disc = best(lambda: [discretize_paths(e.start_pose, e.kappa, e.segment_length, 1.0) for e in exps],
                      args.repeat)
        nodes = sum(g.n_nodes for g in graphs.values())
        poses = sum(len(g.poses) for g in graphs.values())
        print(f"import of the 4 synthetic maps (seed {args.seed}, {size:.1f} MiB JSON, {nodes} nodes, {poses} poses): "
              f"{t_import:.3f} s (discretisation alone {t_disc * 1e3:.1f} ms); writing their tables {t_write:.3f} s")
        g = graphs["boston-seaport"]
        rng = np.random.default_rng(0)
        picks = rng.integers(len(g.poses), size=args.agents)
        xy = (g.poses[picks, :2] + rng.normal(0, 3.0, (args.agents, 2))).reshape(10, -1, 2)
        yaw = g.poses[picks, 2] + rng.normal(0, 0.2, args.agents)
        _ = g.tree, g.node_tree, g.node_radius, g.pose_xy
        t_near = median_call(lambda: nearest_nodes(g, xy, args.n), args.repeat)
        t_within = median_call(lambda: nodes_within(g, xy[0, 0], 80.0), args.repeat)
        t_lane = median_call(lambda: lane_at_pose(g, xy.reshape(-1, 2), yaw), args.repeat)
        print(f"nearest_nodes, {args.agents} agents x {args.n} nodes ({xy.shape[0]} x {xy.shape[1]}): "
              f"{t_near * 1e3:.2f} ms; nodes_within 80 m: {t_within * 1e3:.3f} ms; "
              f"lane_at_pose, {args.agents} poses: {t_lane * 1e3:.2f} ms")
        if args.devkit:
            from tests.helpers.devkit_oracle import run_oracle

            out = root / "dump.json"
            run_oracle("map_lanes.py", root, out, "1.0")
            dk = sum(rec["discretize_s"]["1.0"] for rec in json.loads(out.read_text()).values())
            print(f"devkit NuScenesMap.discretize_lanes, every lane and connector of the 4 maps at 1 m: {dk:.3f} s "
                  f"(ours {t_disc * 1e3:.1f} ms, {dk / t_disc:.0f}x)")


if __name__ == "__main__":
    main()
