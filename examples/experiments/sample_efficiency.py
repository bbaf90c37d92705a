"""Sample efficiency (paper appendix, Fig. 7): GoRela and M4 (no PairPose) trained on 10 %, 25 %, 50 % and
100 % of the HighwaySim training split with the same number of optimiser steps, brier-minFDE (K=6) on the
full validation split.

    python examples/experiments/sample_efficiency.py --smoke
    python examples/experiments/sample_efficiency.py --docs
    python examples/experiments/sample_efficiency.py --full
"""

import argparse
import dataclasses
import os
import os.path as osp
import sys

sys.path.insert(0, osp.dirname(osp.abspath(__file__)))

from common import (  # noqa: E402
    add_common_args,
    base_config,
    constant_velocity_metrics,
    datamodule,
    full_split_record,
    machines_note,
    metrics_of,
    minutes_cell,
    paired_difference,
    paper_verdict,
    record_states,
    run_record,
    training_steps,
    write_results,
)

FRACTIONS = [0.1, 0.25, 0.5, 1.0]
MODELS = {"gorela": "GoRela", "m4": "M4 (no PairPose)"}


def figure(curves, fractions, cv, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    for name, vals in curves.items():
        ax.plot([100 * f for f in fractions], vals, marker="o", label=name)
    ax.axhline(cv, color="gray", ls="--", lw=1, label="constant velocity")
    ax.set_xscale("log")
    ax.set_xticks([100 * f for f in fractions])
    ax.set_xticklabels([f"{100 * f:g}%" for f in fractions])
    ax.set_xlabel("fraction of the training split")
    ax.set_ylabel("brier-minFDE (K=6), m")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p, osp.join("results", "sample_efficiency"))
    p.add_argument("--fractions", nargs="+", type=float, default=FRACTIONS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--full-split-runs",
        default=None,
        help="compare_models.py's records folder or results folder: take the 100 %% points from its finished "
        "<model>_seed<s> runs (read only; they must be this training: the same options and as many steps)",
    )
    p.add_argument(
        "--records",
        default=None,
        help="folder of the runs' records (small JSON files, meant to be committed): a run recorded there is "
        "not trained again",
    )
    args = p.parse_args(argv)
    cfg = base_config(args)
    os.makedirs(args.out, exist_ok=True)  # records alone may train nothing into it
    # the same budget for every fraction: as many steps as the full split's epochs take
    steps = training_steps(cfg)
    label_cfg = cfg  # "N epochs" of the full split, for the docs
    cfg = dataclasses.replace(cfg, max_epochs=10**6, max_steps=steps)
    curves, rows, states = {label: [] for label in MODELS.values()}, [], {}
    minutes = {label: [] for label in MODELS.values()}
    took = {label: [] for label in MODELS.values()}  # the table's cells: minutes and the machine's speed
    machines = []
    for frac in args.fractions:
        for key, label in MODELS.items():
            if frac == 1.0 and args.full_split_runs:
                # the same training, recorded by compare_models.py under epochs instead of steps
                record = full_split_record(args.full_split_runs, key, args.seed, cfg)
            else:
                run = osp.join(args.out, f"{key}_frac{frac:g}_seed{args.seed}")
                record = run_record(cfg, key, args.seed, run, args.records, train_fraction=frac)
                machines.append(record["machine"])
            st = record_states(record)
            minutes[label].append(record["minutes"])
            took[label].append(minutes_cell([record["minutes"]], [record.get("machine")]))
            states[key, frac] = st
            m = metrics_of(st)
            curves[label].append(m["brier_minFDE_6"])
            rows.append((label, frac, m))
            print(f"{label} {frac:g}: brier_minFDE_6 {m['brier_minFDE_6']:.3f}", flush=True)
    cv = constant_velocity_metrics(cfg, datamodule(cfg).eval_loader("val"))["brier_minFDE_6"]
    head = (
        "| model | "
        + " | ".join(f"{100 * f:g}% ({max(1, round(f * cfg.num_train))} scenes)" for f in args.fractions)
        + " |"
    )
    lines = [head, "|---" * (len(args.fractions) + 1) + "|"]
    for name, vals in curves.items():
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    lines.append("| constant velocity | " + " | ".join(f"{cv:.2f}" for _ in args.fractions) + " |")
    for name, cells in took.items():
        lines.append(f"| {name}: training, min (GEMM GMAC/s) | " + " | ".join(cells) + " |")
    # The paper: GoRela beats the model without PairPose at every data scale, by more with less data.
    cells, gaps = [], []
    for frac in args.fractions:
        d, lo, hi = paired_difference([states["m4", frac]], [states["gorela", frac]])
        gaps.append((d, lo, hi))
        cells.append(f"{d:+.2f} ({lo:+.2f} to {hi:+.2f}), {paper_verdict(1.0, lo, hi)}")
    lines += [
        "",
        "M4's brier-minFDE (K=6) minus GoRela's, with a 90 % bootstrap interval over the validation batches "
        "(one training seed), and whether the paper's finding shows (GoRela better at every data scale):",
        "",
        "| | " + " | ".join(f"{100 * f:g}%" for f in args.fractions) + " |",
        "|---" * (len(args.fractions) + 1) + "|",
        "| M4 - GoRela, m | " + " | ".join(cells) + " |",
    ]
    table = "\n".join(lines)
    fig = osp.join(args.out, "sample_efficiency.png")
    figure(curves, args.fractions, cv, fig)
    intro = (
        f"GoRela and M4 are trained on the first 10-100 % of the training split, each for the same "
        f"{steps} optimiser steps (so a smaller split is seen for more epochs; the learning-rate schedule "
        f"runs by step, so it is the same for every fraction), and evaluated on the fixed validation set. "
        f"Cells: brier-minFDE at K=6 (m). The paper (appendix, Fig. 7; Argoverse 2, 20,000 to 200,000 "
        f"training examples) finds GoRela better than its baselines even with 90 % less data, and GoRela "
        f"without PairPose far less sample efficient."
    )
    write_results(
        args.out,
        "sample_efficiency",
        table,
        {
            "curves": curves,
            "fractions": args.fractions,
            "constant_velocity": cv,
            "steps": steps,
            "m4_minus_gorela": gaps,
            "minutes": minutes,
            "machines": machines,
        },
        fig,
        "Sample efficiency",
        intro,
        label_cfg,
        args.docs,
        scale_note=f"{steps} steps per run (the epochs above are those of the full split)."
        + (
            f" The 100 % points are compare_models.py's seed-{args.seed} runs; their minutes are those runs' own."
            if args.full_split_runs
            else ""
        )
        + (" " + machines_note(machines) if machines else ""),
    )
    return curves


if __name__ == "__main__":
    main()
