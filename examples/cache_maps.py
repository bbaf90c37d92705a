"""Offline map caching: do a map's work once, forecast every scene on it from the cache.

A vehicle's map is known before it drives. `GoRela.cache_map` runs once per map (offline), the cache is saved,
and every scene on that map reuses it, whatever the SDV's pose: the cache is viewpoint invariant. This script
does that on HighwaySim: one generated highway map and several scenes cut from one traffic run on it. For each
scene it prints the forecast latency with and without the cache and the largest difference between the two
forecasts.

    python examples/cache_maps.py                                              # an untrained GoRela
    python examples/cache_maps.py --checkpoint runs/gorela/checkpoints/last.ckpt --out map_cache.pt
"""

import argparse
import dataclasses
import os.path as osp
import sys
import tempfile
import time
from typing import List, Optional

import torch

from pyg_gorela.data import build_lane_graph, build_scene_graph
from pyg_gorela.models import GoRela, MapCache
from pyg_gorela.sim import SceneProtocol, generate_highway_map, simulate_scenes


def median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * sorted(times)[len(times) // 2]


def main(argv: Optional[List[str]] = None) -> List[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", help="a `gorela train` checkpoint (default: an untrained GoRela)")
    p.add_argument("--map-seed", type=int, default=0, help="HighwaySim map seed (default: 0)")
    p.add_argument("--scenes", type=int, default=4, help="scenes on that map (default: 4)")
    p.add_argument("--out", help="where to save the cache (default: a temporary file)")
    p.add_argument("--repeats", type=int, default=5, help="timed forwards per scene and setting (default: 5)")
    p.add_argument(
        "--decoder-reach",
        type=float,
        default=6.0,
        metavar="SECONDS",
        help="decode only the lane nodes each agent can reach in this time (default: 6, the "
        "horizon; 0: the paper's full map copy per agent)",
    )
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default: 2)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.checkpoint:
        model = GoRela.from_checkpoint(args.checkpoint)  # in eval mode; no Lightning needed
    else:
        torch.manual_seed(0)
        model = GoRela(num_future_steps=12).eval()  # HighwaySim: 6 s of future at 2 Hz
    # Which lane nodes each agent decodes is not a learned parameter: set it for deployment.
    model.config = dataclasses.replace(model.config, decoder_reach=args.decoder_reach or None)

    highway = generate_highway_map(args.map_seed)
    lane_graph = build_lane_graph(highway.to_map_elements(), spacing=10.0)  # HighwaySim's spacing
    sim_scenes = simulate_scenes([highway], [args.map_seed], SceneProtocol(scenes_per_map=args.scenes))

    # Offline, once per map: the map-frame lane graph in, a file out.
    with torch.inference_mode():
        cache = model.cache_map(lane_graph)
    with tempfile.TemporaryDirectory() as tmp:
        path = args.out or osp.join(tmp, "map_cache.pt")
        cache.save(path)
        cache = MapCache.load(path)

    # Online: every scene on that map (each in its own frame) reuses the cache.
    rows = []
    terms = [t for layers in cache.edge_terms.values() for layer in layers for t in layer.values()]
    print(
        f"map {args.map_seed}: {lane_graph['lane'].num_nodes} lane nodes; cache: "
        f"{sum(t.numel() * t.element_size() for t in terms) / 2**20:.1f} MB of edge terms"
    )
    print("| scene | agents | ms without cache | ms with cache | largest difference (m) |")
    print("|---:|---:|---:|---:|---:|")
    with torch.inference_mode():
        for sc in sim_scenes:
            scene = build_scene_graph(lane_graph, sc.tracks)
            plain = model(scene)
            cached = model(scene, cache=cache)
            row = dict(
                scene=sc.scene_index,
                agents=scene["agent"].num_nodes,
                ms_plain=median_ms(lambda: model(scene), args.repeats),
                ms_cached=median_ms(lambda: model(scene, cache=cache), args.repeats),
                difference=float((plain.trajectories - cached.trajectories).abs().max()),
            )
            rows.append(row)
            print(
                f"| {row['scene']} | {row['agents']} | {row['ms_plain']:.1f} | {row['ms_cached']:.1f} | "
                f"{row['difference']:.1e} |"
            )
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
