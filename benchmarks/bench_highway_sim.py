"""HighwaySim generation speed: scenes per second, simulation alone and end to end (maps, traffic, lane
graphs, scene graphs, files).

    python benchmarks/bench_highway_sim.py --num-scenes 512 --workers 0 2

Prints a Markdown table. Timings include everything a user waits for in ``HighwaySim(...)`` the first time.
"""
import argparse
import shutil
import tempfile
import time

from pyg_gorela.datasets import HighwaySim
from pyg_gorela.sim import SceneProtocol, generate_highway_map, simulate_scenes


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--num-scenes", type=int, default=512)
    ap.add_argument("--workers", type=int, nargs="*", default=[0, 2])
    ap.add_argument("--maps-per-batch", type=int, default=32)
    args = ap.parse_args()
    rows = []
    proto = SceneProtocol()
    n_maps = args.maps_per_batch
    t = time.perf_counter()
    maps = [generate_highway_map(s) for s in range(n_maps)]
    t_maps = time.perf_counter() - t
    t = time.perf_counter()
    scenes = simulate_scenes(maps, list(range(n_maps)), proto)
    t_sim = time.perf_counter() - t
    rows.append(("map generation only", n_maps / t_maps, "maps/s"))
    rows.append((f"traffic simulation + scene cutting ({n_maps} maps batched)", len(scenes) / t_sim, "scenes/s"))
    for w in args.workers:
        root = tempfile.mkdtemp()
        try:
            t = time.perf_counter()
            HighwaySim(root, "train", num_scenes=args.num_scenes, num_workers=w,
                       maps_per_batch=args.maps_per_batch, log=False)
            dt = time.perf_counter() - t
            rows.append((f"HighwaySim end to end, num_workers={w}", args.num_scenes / dt, "scenes/s"))
            t = time.perf_counter()
            HighwaySim(root, "train", num_scenes=args.num_scenes, log=False)
            rows.append(("HighwaySim reopen (cached on disk)", 1.0 / (time.perf_counter() - t), "opens/s"))
        finally:
            shutil.rmtree(root)
    print(f"| measurement ({args.num_scenes} scenes, {SceneProtocol().scenes_per_map} per map) | rate |")
    print("|---|---|")
    for name, rate, unit in rows:
        print(f"| {name} | {rate:.1f} {unit} |")


if __name__ == "__main__":
    main()
