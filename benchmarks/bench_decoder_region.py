"""What the restricted decoders keep: map copies per predicted agent and how
often the ground-truth goal node is among them (goal coverage), for the
paper-faithful decoder, ``decoder_radius`` and ``decoder_reach``.

A goal outside an agent's copy cannot be classified (the goal decoder can
still reach it through the offset of a kept node, but the focal loss has no
target), so coverage is the price of a restricted decoder's speed. Measured
on HighwaySim validation scenes (generated into a temporary folder) and on
the real Argoverse 2 scenario (``PYG_GORELA_AV2_DIR``, default
``<repo>/../shared/data/av2``) when present::

    python benchmarks/bench_decoder_region.py [--num-scenes 64] [--radius 50] [--reach 6]
"""

import argparse
import tempfile

import torch

from pyg_gorela.datasets import HighwaySim
from pyg_gorela.models import GoRela

from bench_support import av2_scenario_dirs


def av2_scenes():
    from pyg_gorela.datasets.argoverse2 import build_av2_scene

    return [build_av2_scene(d) for d in av2_scenario_dirs()]


def region_stats(model: GoRela, scenes):
    """(mean copies per predicted agent, goal coverage, agents with a goal)."""
    copies = agents = with_goal = covered = 0
    for data in scenes:
        index = model.predicted_agents(data)
        graph = model.build_decoder_graph(data, index)
        goal = data["agent"].goal_node[index]
        copies += graph.num_copies
        agents += index.numel()
        has = goal >= 0
        with_goal += int(has.sum())
        # copy nodes that are their owner's ground-truth goal node
        hit = torch.zeros(index.numel(), dtype=torch.bool)
        hit[graph.owner[graph.lane == goal[graph.owner]]] = True
        covered += int((hit & has).sum())
    return copies / max(agents, 1), covered / max(with_goal, 1), with_goal


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num-scenes", type=int, default=64)
    ap.add_argument("--radius", type=float, default=50.0)
    ap.add_argument("--reach", type=float, default=6.0, help="seconds")
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as root:
        datasets = {"HighwaySim val": list(HighwaySim(root, "val", num_scenes=args.num_scenes, log=False))}
    av2 = av2_scenes()
    if av2:
        datasets[f"Argoverse 2 ({len(av2)} real scenario)"] = av2
    configs = {
        "faithful (every lane node)": {},
        f"decoder_radius={args.radius:g}": dict(decoder_radius=args.radius),
        f"decoder_reach={args.reach:g}": dict(decoder_reach=args.reach),
    }
    print("| data | decoder | copies per predicted agent | goal coverage | agents with a goal |")
    print("|---|---|---:|---:|---:|")
    with torch.no_grad():
        for name, scenes in datasets.items():
            for label, kwargs in configs.items():
                per_agent, coverage, n = region_stats(GoRela(**kwargs).eval(), scenes)
                print(f"| {name} | {label} | {per_agent:.0f} | {100 * coverage:.1f}% | {n} |")


if __name__ == "__main__":
    main()
