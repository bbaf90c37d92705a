"""HighwaySim generation speed: scenes per second, per stage and end to end (maps, traffic, lane graphs,
scene graphs, files).

    OMP_NUM_THREADS=1 python benchmarks/bench_highway_sim.py --num-scenes 512 --workers 0 2 --repeats 3

Prints a Markdown table: the median rate over ``--repeats`` runs and its range (min-max), in wall-clock
time and, for the in-process stages, in CPU time of this process (``time.process_time``), which is what
one core achieves and is much less sensitive to other jobs on the machine than wall time. End-to-end
timings include everything a user waits for in ``HighwaySim(...)`` the first time (with workers: their
start-up too). Repeats are interleaved (every measurement once, then again), so a change of machine load
affects all rows alike.
"""

import argparse
import shutil
import statistics
import tempfile
import time
from collections import defaultdict

import torch

from pyg_gorela.data import build_lane_graph, build_scene_graph
from pyg_gorela.datasets import HighwaySim
from pyg_gorela.datasets.highway_sim import map_seeds
from pyg_gorela.sim import SceneProtocol, generate_highway_map, simulate_scenes


def _timed(fn):
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t, time.process_time() - c


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--num-scenes", type=int, default=512)
    ap.add_argument("--workers", type=int, nargs="*", default=[0, 2])
    ap.add_argument("--maps-per-batch", type=int, default=None, help="default: HighwaySim's choice")
    ap.add_argument("--scenes-per-map", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    proto = SceneProtocol(scenes_per_map=args.scenes_per_map)
    n_maps = -(-args.num_scenes // args.scenes_per_map)
    stage_maps = min(n_maps, args.maps_per_batch or 128)  # one batch, as HighwaySim(num_workers=0) runs it
    seeds = map_seeds(0, "train", stage_maps)
    wall, cpu = defaultdict(list), defaultdict(list)
    units = {}

    def add(name, count, unit, dt, dc=None):
        units[name] = unit
        wall[name].append(count / dt)
        if dc is not None:
            cpu[name].append(count / dc)

    for _ in range(args.repeats):
        maps, dt, dc = _timed(lambda: [generate_highway_map(int(s)) for s, _ in seeds])
        add("map generation", len(maps), "maps/s", dt, dc)
        scenes, dt, dc = _timed(lambda: simulate_scenes(maps, [int(k) for _, k in seeds], proto))
        add(f"traffic simulation + scene cutting ({stage_maps} maps batched)", len(scenes), "scenes/s", dt, dc)
        lgs, dt, dc = _timed(lambda: [build_lane_graph(m.to_map_elements(), spacing=10.0) for m in maps])
        add("lane graphs (one per map)", len(maps), "maps/s", dt, dc)
        _, dt, dc = _timed(lambda: [build_scene_graph(lgs[s.map_index], s.tracks) for s in scenes])
        add("scene graphs", len(scenes), "scenes/s", dt, dc)
        for w in args.workers:
            root = tempfile.mkdtemp()
            try:
                kw = dict(num_scenes=args.num_scenes, scenes_per_map=args.scenes_per_map, log=False)
                _, dt, dc = _timed(
                    lambda: HighwaySim(root, "train", num_workers=w, maps_per_batch=args.maps_per_batch, **kw)
                )
                add(f"HighwaySim end to end, num_workers={w}", args.num_scenes, "scenes/s", dt, dc if w == 0 else None)
                _, dt, _ = _timed(lambda: HighwaySim(root, "train", **kw))
                add("HighwaySim reopen (cached on disk)", 1, "opens/s", dt)
            finally:
                shutil.rmtree(root)

    def fmt(v):
        return f"{statistics.median(v):.1f} ({min(v):.1f}-{max(v):.1f})" if v else "-"

    print(
        f"| measurement ({args.num_scenes} scenes, {args.scenes_per_map} per map, median (min-max) of "
        f"{args.repeats}) | wall clock | CPU time (one core) |"
    )
    print("|---|---|---|")
    for name in wall:
        print(f"| {name} | {fmt(wall[name])} {units[name]} | {fmt(cpu[name])} {units[name] if cpu[name] else ''} |")


if __name__ == "__main__":
    main()
