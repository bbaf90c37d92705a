"""Statistics and a figure of HighwaySim: writes the table into docs/highway_sim.md and docs/img/highway_sim.png.

    python examples/highway_sim_stats.py --root /tmp/highway_sim --num-scenes 1000

Prints a Markdown table of per-scene statistics (mean, 10th / 50th / 90th percentile) and the fraction of
agents whose future contains a lane change or leaves the map. With ``--write-docs`` it replaces the section
between the ``<!-- stats -->`` markers of docs/highway_sim.md.
"""

import argparse
import os
import os.path as osp

import numpy as np

from pyg_gorela.datasets import HighwaySim

ROWS = [
    ("num_agents", "agents per scene"),
    ("mean_speed", "mean speed (m/s)"),
    ("lane_changes", "lane changes per scene (6.4 s window)"),
    ("merges", "merges per scene"),
    ("exits", "exits (off-ramp) per scene"),
    ("branch_choices", "fork branch entries per scene"),
    ("agents_changing_lane_in_future", "agents changing lane in the 6 s future"),
    ("agents_leaving_in_future", "agents leaving the map in the future"),
]


def stats_table(ds: HighwaySim) -> str:
    st = ds.stats
    lines = ["| statistic | mean | p10 | p50 | p90 |", "|---|---|---|---|---|"]
    for key, name in ROWS:
        v = np.array([s[key] for s in st], dtype=np.float64)
        lines.append(
            f"| {name} | {v.mean():.2f} | {np.percentile(v, 10):.1f} | {np.percentile(v, 50):.1f} "
            f"| {np.percentile(v, 90):.1f} |"
        )
    agents = sum(s["num_agents"] for s in st)
    lc = sum(s["agents_changing_lane_in_future"] for s in st)
    lines.append("")
    lines.append(
        f"{len(st)} scenes ({ds.num_maps} maps), {agents} agents; {100.0 * lc / agents:.1f} % of the agents "
        "change lanes within their 6 s future."
    )
    # agent types over all scenes
    types = []
    for i in range(len(ds)):
        d = ds[i]
        types.append(d["agent"].type.numpy())
        hp = d["agent"].x  # noqa: F841 - loaded to make sure the scene is complete
    t = np.concatenate(types)
    names = {0: "car/van", 2: "motorcycle", 4: "truck/bus"}
    mix = ", ".join(f"{names.get(k, k)} {100.0 * np.mean(t == k):.1f} %" for k in (0, 4, 2))
    lines.append(f"Agent types: {mix}.")
    return "\n".join(lines)


def figure(ds: HighwaySim, path: str, num: int = 4) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pyg_gorela.viz import plot_scene

    fig, axes = plt.subplots(2, num, figsize=(5 * num, 10))
    for c in range(num):
        d = ds[c * ds.protocol.scenes_per_map]
        plot_scene(d, ax=axes[0, c], title=f"{d.scenario_id}: whole map", legend=c == 0)
        focal = int(d["agent"].focal.nonzero()[0, 0]) if "focal" in d["agent"] else 0
        plot_scene(
            d,
            ax=axes[1, c],
            highlight=[focal],
            radius=120.0,
            legend=False,
            title="zoom: history (solid), future (dashed)",
        )
    fig.tight_layout()
    os.makedirs(osp.dirname(path), exist_ok=True)
    fig.savefig(path, dpi=90)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", default="/tmp/highway_sim")
    ap.add_argument("--num-scenes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--figure", default=osp.join(osp.dirname(__file__), "..", "docs", "img", "highway_sim.png"))
    ap.add_argument("--write-docs", action="store_true")
    args = ap.parse_args()
    ds = HighwaySim(args.root, "train", num_scenes=args.num_scenes, seed=args.seed)
    table = stats_table(ds)
    print(table)
    figure(ds, args.figure)
    print(f"figure: {args.figure}")
    if args.write_docs:
        doc = osp.join(osp.dirname(__file__), "..", "docs", "highway_sim.md")
        text = open(doc).read()
        a, b = text.index("<!-- stats -->"), text.index("<!-- /stats -->")
        cmd = f"python examples/highway_sim_stats.py --num-scenes {args.num_scenes} --seed {args.seed} --write-docs"
        text = text[:a] + "<!-- stats -->\n" + f"`{cmd}`:\n\n" + table + "\n" + text[b:]
        open(doc, "w").write(text)


if __name__ == "__main__":
    main()
