"""Qualitative figures (paper Fig. 4, appendix Fig. 9 in kind): HighwaySim validation scenes with the lane
graph, agent histories, the K = 6 forecasts of one agent with their probabilities, and the ground truth, for
GoRela and M4 side by side.

    python examples/experiments/qualitative.py --smoke
    python examples/experiments/qualitative.py --checkpoints results/compare_models --docs
"""

import argparse
import os.path as osp
import sys

sys.path.insert(0, osp.dirname(osp.abspath(__file__)))

import torch  # noqa: E402

from common import add_common_args, base_config, datamodule, trained_model, write_results  # noqa: E402

MODELS = {"gorela": "GoRela", "m4": "M4 (no PairPose)"}


def pick_agent(data) -> int:
    """The predicted agent that travels farthest in its future (the most informative one to show)."""
    a = data["agent"]
    ok = a.predict & a.y_valid[:, -1]
    dist = (a.y[:, -1] - a.pose[:, :2]).norm(dim=-1).masked_fill(~ok, -1)
    return int(dist.argmax())


@torch.no_grad()
def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p, osp.join("results", "qualitative"))
    p.add_argument(
        "--checkpoints", default=None, help="compare_models.py results folder: use its finished runs (read only)"
    )
    p.add_argument("--scenes", type=int, default=3, help="number of validation scenes")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pyg_gorela.viz import plot_scene

    cfg = base_config(args)
    models = {}
    for key, label in MODELS.items():
        models[label] = trained_model(cfg, key, args.seed, args.out, args.checkpoints)
    ds = datamodule(cfg).make_dataset("val", log=False)
    n = min(args.scenes, len(ds))
    step = max(1, len(ds) // n)
    fig, axes = plt.subplots(n, len(models), figsize=(5 * len(models), 4.2 * n), squeeze=False)
    shown = []
    for row in range(n):
        data = ds[row * step]
        agent = pick_agent(data)
        for col, (label, model) in enumerate(models.items()):
            fc = model.eval()(data)
            where = (fc.agent_index == agent).nonzero().view(-1)
            plot_scene(
                data,
                ax=axes[row, col],
                forecasts=fc.trajectories[where],
                probabilities=fc.probabilities[where],
                forecast_agents=[agent],
                highlight=[agent],
                radius=150.0,
                legend=row == 0 and col == 0,
                title=f"{label}: {data.scenario_id}, agent {agent}",
            )
        shown.append({"scenario_id": data.scenario_id, "agent": agent})
    fig.tight_layout()
    path = osp.join(args.out, "qualitative.png")
    import os

    os.makedirs(args.out, exist_ok=True)
    fig.savefig(path, dpi=60)
    plt.close(fig)
    table = "| scene | agent |\n|---|---|\n" + "\n".join(f"| {s['scenario_id']} | {s['agent']} |" for s in shown)
    intro = (
        "Validation scenes with the lane graph (grey), the agents at t = 0 (boxes) with their 0.5 s "
        "histories, the ground-truth 6 s future (dashed) and the 6 forecasts of the highlighted (orange) "
        "agent, opacity and label by probability. Left: GoRela; right: M4. The agent shown is the one "
        "that travels farthest in its future."
    )
    write_results(args.out, "qualitative", table, {"shown": shown}, path, "Qualitative results", intro, cfg, args.docs)
    return shown


if __name__ == "__main__":
    main()
