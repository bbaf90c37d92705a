"""Milliseconds per scenario for reading, lane graph and scene graph (one thread).

Runs on the real AV2 scenario (``PYG_GORELA_AV2_DIR``, default ``<repo>/../shared/data/av2``) and on
synthetic maps made of ``k`` translated copies of its map (k = 1, 2, 5, 10), with the scenario's agents
(so the map-size scaling of both builders is visible). Prints median and interquartile range.

    python benchmarks/bench_builders.py [--repeats 30] [--scales 1 2 5 10]
"""

from __future__ import annotations

import argparse
import os.path as osp
import statistics
import time

import torch

from pyg_gorela.data import build_lane_graph, build_scene_graph
from pyg_gorela.data.synthetic import tiled_map
from pyg_gorela.datasets.argoverse2 import read_av2_scenario

from bench_support import av2_scenario_dirs


def av2_dir() -> str:
    dirs = av2_scenario_dirs()
    if not dirs:
        raise SystemExit("no AV2 scenario under $PYG_GORELA_AV2_DIR or <repo>/../shared/data/av2")
    return dirs[0]


def timeit(fn, repeats: int):
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(1e3 * (time.perf_counter() - t0))
    q = statistics.quantiles(times, n=4)
    return statistics.median(times), q[0], q[2], out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--scales", type=int, nargs="+", default=[1, 2, 5, 10])
    args = parser.parse_args()
    torch.set_num_threads(1)
    d = av2_dir()
    print(f"scenario {osp.basename(d)}, torch {torch.__version__}, 1 thread, {args.repeats} repeats, median [IQR] ms")
    med, lo, hi, (m, tracks, info) = timeit(lambda: read_av2_scenario(d), args.repeats)
    print(f"{'read parquet + map json':<34} {med:8.2f} [{lo:.2f}, {hi:.2f}]")
    print(f"{'map':<10}{'lanes':>7}{'nodes':>8}{'edges':>9}{'lane graph':>22}{'scene graph':>22}{'sum':>8}")
    for k in args.scales:
        mk = tiled_map(m, k)
        ml, ll, lh, lg = timeit(lambda: build_lane_graph(mk), args.repeats)
        ms, sl, sh, sg = timeit(lambda: build_scene_graph(lg, tracks, scenario_id=info["scenario_id"]), args.repeats)
        edges = sum(lg[et].num_edges for et in lg.edge_types)
        print(
            f"{'AV2 x' + str(k):<10}{len(mk.lanes):>7}{lg['lane'].num_nodes:>8}{edges:>9}"
            f"{ml:>9.2f} [{ll:5.2f},{lh:6.2f}]{ms:>9.2f} [{sl:5.2f},{sh:6.2f}]{ml + ms:>8.2f}"
        )


if __name__ == "__main__":
    main()
