"""Peak memory and time of the lane graph of long highways: two parallel straight lanes (3.5 m apart,
neighbours of each other) of 5 to 40 km, centerlines and boundaries sampled every 5 m like HighwaySim's
export, cut into 3 m nodes. Each size runs in a fresh process (one thread): the builder's peak of traced
allocations (``tracemalloc``; numpy's arrays are traced), the process's peak resident memory above what
it held before the build, and the median time of 3 untraced builds.

``--all-pairs`` measures every (node, candidate) pair of each lane pair and lane (what the searches
replace; quadratic in nodes per lane) for comparison.

    python benchmarks/bench_lane_graph_memory.py [--km 5 10 20 40] [--all-pairs]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
import tracemalloc

import numpy as np


def parallel_lanes(km: float, gap: float = 3.5, sample: float = 5.0):
    from pyg_gorela.data import Lane, MapElements

    length = 1000.0 * km

    def line(y: float) -> np.ndarray:
        n = int(np.ceil(length / sample)) + 1
        return np.stack([np.linspace(0.0, length, n), np.full(n, y)], 1)

    lanes = [
        Lane(0, line(0.0), left_boundary=line(0.5 * gap), right_boundary=line(-0.5 * gap), left_neighbor=1),
        Lane(1, line(gap), left_boundary=line(1.5 * gap), right_boundary=line(0.5 * gap), right_neighbor=0),
    ]
    return MapElements(lanes)


def child(km: float, all_pairs: bool) -> None:
    import torch

    import pyg_gorela.data.lane_graph as lane_graph
    from pyg_gorela.data import build_lane_graph

    torch.set_num_threads(1)
    if all_pairs:
        lane_graph._ALL_PAIRS_LIMIT = sys.maxsize
    m = parallel_lanes(km)
    build_lane_graph(parallel_lanes(0.1))  # warm-up of the code paths
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    times = []
    for _ in range(1 if all_pairs else 3):
        start = time.perf_counter()
        g = build_lane_graph(m)
        times.append(time.perf_counter() - start)
    rss_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tracemalloc.start()
    build_lane_graph(m)
    traced = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    edges = sum(g[et].num_edges for et in g.edge_types)
    print(
        json.dumps(
            dict(
                km=km,
                nodes=g["lane"].num_nodes,
                edges=edges,
                seconds=statistics.median(times),
                traced_mib=traced / 2**20,
                rss_mib=max(0, rss_peak - rss_before) / 1024,
            )
        )
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--km", type=float, nargs="+", default=[5, 10, 20, 40])
    parser.add_argument("--all-pairs", action="store_true")
    parser.add_argument("--child", type=float, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        child(args.child, args.all_pairs)
        return
    search = "all pairs" if args.all_pairs else "grouped spatial search"
    print(f"two parallel lanes, 3 m nodes, {search}, 1 thread")
    print(f"{'km':>5}{'nodes':>8}{'edges':>9}{'seconds':>10}{'traced MiB':>12}{'RSS MiB':>10}")
    for km in args.km:
        cmd = [sys.executable, __file__, "--child", str(km)] + (["--all-pairs"] if args.all_pairs else [])
        row = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
        print(
            f"{row['km']:>5g}{row['nodes']:>8}{row['edges']:>9}{row['seconds']:>10.3f}"
            f"{row['traced_mib']:>12.1f}{row['rss_mib']:>10.1f}"
        )


if __name__ == "__main__":
    main()
