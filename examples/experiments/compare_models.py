"""Model comparison and ablations (paper Tables II-III, HighwaySim): GoRela vs the HEAT and GATv2 layer swaps
(scene encoder and goal decoder; the lane encoder stays HMP), the ablations M1-M4 and constant velocity; same
data, recipe and budget, every model scored on one fixed validation set (256 scenes from 64 maps, independent of
the training seed), 3 seeds, mean ± std, and each variant's paired difference to GoRela with a 90 % bootstrap
interval over seeds and validation scenes; learning curves (seed 0) of GoRela, GATv2, HEAT and M4.

    python examples/experiments/compare_models.py --smoke                       # seconds (CI)
    python examples/experiments/compare_models.py --threads 2 --docs            # the CPU-sized run in the docs
    python examples/experiments/compare_models.py --full                        # the paper-sized run (GPU)

Every run lands in OUT/<model>_seed<s>/ with its checkpoint, logs and validation states; a rerun skips what is
done, so an interrupted comparison resumes where it stopped (viewpoint_sensitivity.py and qualitative.py reuse
the checkpoints). With ``--records FOLDER`` every finished run also gets a small JSON record there, and a
recorded run is not trained again: commit the folder, and the comparison goes on from a fresh clone, one
``--models`` / ``--seeds`` piece at a time, on any machine (docs/experiments.md, Resuming).
"""

import argparse
import dataclasses
import os
import os.path as osp
import sys
import time

sys.path.insert(0, osp.dirname(osp.abspath(__file__)))

from common import (
    add_common_args,
    base_config,
    batch_states,
    learning_curve,
    machines_note,
    mean_std,
    metrics_of,  # noqa: E402
    minutes_cell,
    paired_difference,
    paper_verdict,
    protocol,
    record_states,
    run_record,
    steps_per_epoch,
    training_steps,
    val_states,
    write_results,
)

from pyg_gorela.training import HIGHWAY_TABLE_COLUMNS, build_model, metrics_table  # noqa: E402

MODELS = ["gorela", "heat", "gatv2", "m1", "m2", "m3", "m4"]
LABELS = {
    "gorela": "GoRela (HMP)",
    "heat": "HEAT layers",
    "gatv2": "GATv2 layers",
    "m1": "M1: no scene encoder",
    "m2": "M2: MLP decoder",
    "m3": "M3: top-k sampler",
    "m4": "M4: no PairPose (global frame)",
    "constant_velocity": "constant velocity",
}


def topk_states(model, cfg, run: str) -> list:
    """M3's validation states: M3 is GoRela's trained weights with the top-k goal sampler (the sampler is
    not trained), so each GoRela run is scored again instead of training an identical model twice."""
    trained = model.config
    model.config = dataclasses.replace(trained, sampler="topk")
    try:
        return val_states(model, cfg, osp.join(run, "val_states_m3.json")).tolist()
    finally:
        model.config = trained


def paper_table(differences: dict) -> str:
    """Each variant's difference to GoRela in the paper beside the one measured here, and whether the
    paper's finding shows (:func:`common.paper_verdict`)."""
    lines = [
        "What the paper reports (Argoverse 2 val, 25 % of its training set) beside what this run measured:",
        "",
        "| model | metric | paper: GoRela's | paper: - GoRela's | here: - GoRela's (90 % interval) | the paper's "
        "finding here |",
        "|---|---|---:|---:|---|---|",
    ]
    for model in PAPER:
        if model not in differences:
            continue
        for i, metric in enumerate(("brier_minFDE_6", "minFDE_1")):
            d, lo, hi = differences[model][metric]
            paper = PAPER[model][i] - PAPER["gorela"][i]
            lines.append(
                f"| {LABELS[model]} | {metric} | {PAPER['gorela'][i]:.2f} | {paper:+.2f} | "
                f"{d:+.2f} ({lo:+.2f} to {hi:+.2f}) | {paper_verdict(paper, lo, hi)} |"
            )
    return "\n".join(lines)


def figure(mean, std, curves, curve_seed, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(mean)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 3.4), gridspec_kw={"width_ratios": [1.1, 1]})
    vals = [mean[n]["brier_minFDE_6"] for n in names]
    errs = [std.get(n, {}).get("brier_minFDE_6", 0.0) for n in names]
    colors = [
        "tab:orange" if n.startswith("GoRela") else "tab:gray" if n == "constant velocity" else "tab:blue"
        for n in names
    ]
    ax.barh(range(len(names)), vals, xerr=errs, color=colors, capsize=3)
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels(names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("brier-minFDE (K=6), m  (lower is better)")
    ax.set_title("fixed HighwaySim validation set, mean ± std over seeds", fontsize=9)
    for name, points in curves.items():
        if points:
            steps, values = zip(*points)
            bx.plot(steps, values, marker="o", color=COLORS[name], label=LABELS[name])
    if "constant velocity" in mean:
        bx.axhline(mean["constant velocity"]["brier_minFDE_6"], color="gray", ls="--", lw=1, label="constant velocity")
    bx.set_xlabel("training step")
    bx.set_ylabel("validation brier-minFDE (K=6), m")
    bx.set_title(f"learning curves (seed {curve_seed})", fontsize=9)
    bx.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


CURVE_MODELS = ["gorela", "gatv2", "heat", "m4"]
#: The paper's brier-minFDE (K=6) and minFDE (K=1) on Argoverse 2 val, trained on 25 % of its training set
#: (appendix Table III for the graph layers, Table II for M1-M4; the paper's M2 also drops the greedy sampler).
PAPER = {
    "gorela": (1.45, 2.77),
    "heat": (1.52, 2.98),
    "gatv2": (1.48, 2.86),
    "m1": (1.53, 3.52),
    "m2": (2.19, 5.67),
    "m3": (1.65, 2.77),
    "m4": (1.89, 3.44),
}
COLORS = {"gorela": "tab:orange", "gatv2": "tab:blue", "heat": "tab:green", "m4": "tab:red"}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p, osp.join("results", "compare_models"))
    p.add_argument("--models", nargs="+", default=MODELS, choices=MODELS)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument(
        "--records",
        default=None,
        help="folder of the runs' records (small JSON files, meant to be committed): a run recorded there is "
        "not trained again, so a comparison resumes from a fresh clone",
    )
    p.add_argument("--curve-seed", type=int, default=0, help="the seed whose runs draw the learning curves")
    p.add_argument(
        "--curve-points",
        type=int,
        default=5,
        help="validations during training of the learning-curve models (GoRela, GATv2, HEAT, M4)",
    )
    args = p.parse_args(argv)
    cfg = base_config(args)
    os.makedirs(args.out, exist_ok=True)  # records alone may train nothing into it
    curve_every = max(1, cfg.max_epochs // max(1, args.curve_points))
    epoch_steps, total_steps = steps_per_epoch(cfg), training_steps(cfg)
    states, curves, params, minutes, machines = {}, {}, {}, {}, {}
    for model in args.models:
        for seed in args.seeds:
            t0 = time.perf_counter()
            # the learning-curve models validate during training with the curve seed (the training itself
            # is the same; M3 is GoRela's run)
            curve = model in CURVE_MODELS + ["m3"] and seed == args.curve_seed
            changes = {"val_every": curve_every} if curve else {}
            trained = "gorela" if model == "m3" else model

            def extras(net, run, trained=trained):  # what the comparison adds to a run's record
                more = {"curve": learning_curve(run, epoch_steps, total_steps)}
                if trained == "gorela":
                    more["val_states_topk"] = topk_states(net, cfg, run)
                return more

            run = osp.join(args.out, f"{trained}_seed{seed}")
            record = run_record(cfg, trained, seed, run, args.records, extras, **changes)
            st = record_states(record, "val_states_topk" if model == "m3" else "val_states")
            if model != "m3":  # M3 trains nothing of its own
                minutes.setdefault(model, []).append(record["minutes"])
                machines.setdefault(model, []).append(record["machine"])
                if curve:
                    curves[model] = [tuple(point) for point in record["curve"]]
            params[model] = record["parameters"]
            states.setdefault(model, []).append(st)
            print(
                f"{model} seed {seed}: brier_minFDE_6 = {metrics_of(st)['brier_minFDE_6']:.3f} "
                f"({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    # One fixed validation set: constant velocity scores the same on every seed.
    cv_states = batch_states(build_model("constant_velocity", *protocol(cfg)), cfg)
    states["constant_velocity"] = [cv_states] * len(args.seeds)
    params["constant_velocity"] = 0
    runs = {m: [metrics_of(s) for s in st] for m, st in states.items()}
    mean, std = {}, {}
    for model, r in runs.items():
        mean[LABELS[model]], std[LABELS[model]] = mean_std(r)
    table = metrics_table(mean, HIGHWAY_TABLE_COLUMNS, spread=std if len(args.seeds) > 1 else None)
    reference = states.get("gorela")
    lines = [
        "| model | parameters | training, min per run (GEMM GMAC/s) | "
        "brier-minFDE (K=6) - GoRela's, m (90 % interval) | minFDE (K=1) - GoRela's, m (90 % interval) |",
        "|---|---:|---:|---|---|",
    ]
    differences = {}
    for model, st in states.items():
        cells = []
        for metric in ("brier_minFDE_6", "minFDE_1"):
            if reference is None or model == "gorela":
                cells.append("(reference)" if model == "gorela" else "")
                continue
            d, lo, hi = paired_difference(st, reference, metric)
            differences.setdefault(model, {})[metric] = (d, lo, hi)
            cells.append(f"{d:+.2f} ({lo:+.2f} to {hi:+.2f})")
        took = minutes_cell(minutes[model], machines[model]) if model in minutes else ""
        lines.append(f"| {LABELS[model]} | {params[model]:,} | {took} | " + " | ".join(cells) + " |")
    table = table + "\n\n" + "\n".join(lines)
    if differences:
        table += "\n\n" + paper_table(differences)
    fig = osp.join(args.out, "compare_models.png")
    figure(mean, std, curves, args.curve_seed, fig)
    seeds = (
        f"{len(args.seeds)} training seeds ({', '.join(map(str, args.seeds))}) on one fixed validation "
        f"set; cells are mean ± standard deviation over seeds; the second table gives each variant's "
        f"paired difference to GoRela (mean over seeds) with a 90 % bootstrap interval that resamples the "
        f"seeds and the validation batches"
    )
    intro = (
        "Every variant is trained on the same HighwaySim training split with the same recipe and budget "
        "and scored on the same fixed validation set. The HEAT and GATv2 rows swap the graph layer of the "
        "scene encoder and goal decoder (paper Table III; the lane-graph encoder stays HMP, see "
        "[the model page](../model.md#graph-layer-baselines)); M1-M4 are the paper's ablations "
        "(Table II): M1 bypasses the scene encoder, M2 replaces the goal decoder by an MLP, M3 replaces "
        "the greedy goal sampler by top-k, M4 removes PairPose (geometry as global-frame node features). "
        "M3 differs from GoRela only at inference (the sampler is not trained): it is each GoRela run "
        "scored with the top-k sampler, so it has the same weights and the same K=1 columns. The last "
        "table sets each difference beside the paper's; the paper trains on Argoverse 2, so only the signs "
        "compare, and a finding counts as reproduced where the interval excludes 0 on the paper's side."
    )
    write_results(
        args.out,
        "compare_models",
        table,
        {
            "mean": mean,
            "std": std,
            "runs": runs,
            "params": params,
            "minutes": minutes,
            "machines": machines,
            "differences": differences,
            "curves": curves,
        },
        fig,
        "Model comparison and ablations",
        intro,
        cfg,
        args.docs,
        scale_note=seeds + ". " + machines_note([m for ms in machines.values() for m in ms]),
    )
    return mean


if __name__ == "__main__":
    main()
