"""Runtime scaling plots (paper appendix, Figs. 8-9) from the output of benchmarks/bench_runtime_scaling.py:
encoder runtime relative to the smallest case, shared scene encoding (GoRela) vs per-agent encoding, against
the number of agents and the number of lane nodes.

    python examples/experiments/runtime_scaling.py --smoke                  # tiny benchmark run (CI)
    python examples/experiments/runtime_scaling.py --docs                   # runs the benchmark (minutes)
    python examples/experiments/runtime_scaling.py --from bench.txt --docs  # plots a saved benchmark output
"""

import argparse
import os
import os.path as osp
import re
import subprocess
import sys

sys.path.insert(0, osp.dirname(osp.abspath(__file__)))

from common import DOCS, REPO, command_line  # noqa: E402

BENCH = osp.join(REPO, "benchmarks", "bench_runtime_scaling.py")
SMOKE_ARGS = [
    "--hidden",
    "16",
    "--agents",
    "1",
    "4",
    "--lane-nodes",
    "10",
    "40",
    "--warmup",
    "0",
    "--repeats",
    "1",
    "--shared-repeats",
    "1",
]


def parse_tables(text: str):
    """``{title: [(value, shared_ms, per_agent_ms), ...]}`` of the benchmark's two scaling tables."""
    tables, title = {}, None
    for line in text.splitlines():
        if line.startswith("Encoder runtime"):
            title = line.strip()
            tables[title] = []
        elif title and re.match(r"^\|\s*\d", line):
            cells = [c.strip() for c in line.strip("|\n ").split("|")]
            tables[title].append((int(cells[0]), float(cells[1]), float(cells[2])))
        elif title and line.strip() == "":
            title = None
    if len(tables) != 2:
        raise ValueError("the benchmark output has no 'Encoder runtime vs agents' / 'vs lane nodes' tables")
    return tables


def figure(tables, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for ax, (title, rows) in zip(axes, tables.items()):
        x = [r[0] for r in rows]
        base_s, base_p = rows[0][1], rows[0][2]
        # the paper normalises the node plot by the shared model's smallest case, the agent plot per model
        by_nodes = title.startswith("Encoder runtime vs lane nodes")
        ax.plot(x, [r[1] / base_s for r in rows], marker="o", label="shared scene encoding (GoRela)")
        ax.plot(
            x, [r[2] / (base_s if by_nodes else base_p) for r in rows], marker="s", label="per-agent scene encoding"
        )
        ax.set_xlabel("lane nodes" if by_nodes else "agents")
        ax.set_ylabel("runtime relative to the smallest case")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--smoke", action="store_true")
    p.add_argument("--from", dest="source", help="a saved output of bench_runtime_scaling.py")
    p.add_argument("--out", default=osp.join("results", "runtime_scaling"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--docs", action="store_true")
    args, bench_args = p.parse_known_args(argv)
    if args.source:
        text = open(args.source).read()
    else:
        cmd = [sys.executable, BENCH, "--threads", str(args.threads)] + (SMOKE_ARGS if args.smoke else []) + bench_args
        text = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    tables = parse_tables(text)
    os.makedirs(args.out, exist_ok=True)
    with open(osp.join(args.out, "benchmark_output.md"), "w") as f:
        f.write(text)
    path = osp.join(args.out, "runtime_scaling.png")
    figure(tables, path)
    print(text)
    if args.docs:
        import shutil

        os.makedirs(osp.join(DOCS, "experiments"), exist_ok=True)
        shutil.copyfile(path, osp.join(DOCS, "img", "experiment_runtime_scaling.png"))
        page = [
            "# Runtime scaling",
            "",
            "Encoder runtime (history, lane-graph and scene encoders) of one scene "
            "when the scene is encoded once for all agents (GoRela) and when it is re-encoded in every agent's "
            "frame (a non-invariant, agent-centric model, as one batch of copies), relative to the smallest "
            "case. Measured on this project's shared 2-core CPU machine, so the absolute numbers are noisy.",
            "",
            "```",
            text.strip(),
            "```",
            "",
            "![Runtime scaling](../img/experiment_runtime_scaling.png)",
            "",
            "Produced by:",
            "",
            "```bash",
            command_line(),
            "```",
            "",
        ]
        with open(osp.join(DOCS, "experiments", "runtime_scaling.md"), "w") as f:
            f.write("\n".join(page))
    return tables


if __name__ == "__main__":
    main()
