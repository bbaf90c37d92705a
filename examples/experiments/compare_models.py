"""Model comparison and ablations on HighwaySim (paper Tables I-III in kind): GoRela vs the HEAT and GATv2
layer swaps, the ablations M1-M4, and constant velocity; same data, same budget, several seeds, mean ± std.

    python examples/experiments/compare_models.py --smoke                       # seconds (CI)
    python examples/experiments/compare_models.py --max-epochs 4 --threads 1 --seeds 0 1 2 --docs
                                                   # the CPU-sized run in the docs (--one-seed m4: M4 once)
    python examples/experiments/compare_models.py --full --seeds 0 1 2          # the paper-sized run (GPU)

Checkpoints land in OUT/<model>_seed<s>/ (reused by viewpoint_sensitivity.py and qualitative.py, and by a
rerun with the same configuration).
"""
import argparse
import dataclasses
import os.path as osp
import sys

sys.path.insert(0, osp.dirname(osp.abspath(__file__)))

from common import (add_common_args, base_config, constant_velocity_metrics, datamodule, mean_std,  # noqa: E402
                    train_or_load, write_results)

from pyg_gorela.training import HIGHWAY_TABLE_COLUMNS, evaluate, metrics_table  # noqa: E402

MODELS = ["gorela", "heat", "gatv2", "m1", "m2", "m3", "m4"]
LABELS = {"gorela": "GoRela (HMP)", "heat": "HEAT layers", "gatv2": "GATv2 layers", "m1": "M1: no scene encoder",
          "m2": "M2: MLP decoder", "m3": "M3: top-k sampler", "m4": "M4: no PairPose (global frame)",
          "constant_velocity": "constant velocity"}


def figure(mean, std, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(mean)
    fig, ax = plt.subplots(figsize=(7, 3.2))
    vals = [mean[n]["brier_minFDE_6"] for n in names]
    errs = [std.get(n, {}).get("brier_minFDE_6", 0.0) for n in names]
    colors = ["tab:orange" if n.startswith("GoRela") else "tab:gray" if n == "constant velocity" else "tab:blue"
              for n in names]
    ax.barh(range(len(names)), vals, xerr=errs, color=colors, capsize=3)
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels(names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("brier-minFDE (K=6), m  (lower is better)")
    ax.set_title("HighwaySim validation", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def topk_of_gorela(cfg, seed, out):
    """M3 = GoRela's trained weights with the top-k goal sampler (the sampler is not trained): the GoRela
    run of the same seed is evaluated again, on that seed's validation scenes, instead of training an
    identical model twice."""
    model, _ = train_or_load(cfg, "gorela", seed, osp.join(out, f"gorela_seed{seed}"))
    model.config = dataclasses.replace(model.config, sampler="topk")
    dm = datamodule(dataclasses.replace(cfg, seed=seed))
    return evaluate(model, dm.eval_loader("val"), along_cross_track=dm.along_cross_track)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p, osp.join("results", "compare_models"))
    p.add_argument("--models", nargs="+", default=MODELS, choices=MODELS)
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--one-seed", nargs="*", default=[], choices=MODELS, metavar="MODEL",
                   help="models trained with the first seed only (their gap to the others is far beyond seed noise)")
    args = p.parse_args(argv)
    cfg = base_config(args)
    runs = {}
    for model in args.models:
        for seed in args.seeds[:1] if model in args.one_seed else args.seeds:
            if model == "m3":
                metrics = topk_of_gorela(cfg, seed, args.out)
            else:
                _, metrics = train_or_load(cfg, model, seed, osp.join(args.out, f"{model}_seed{seed}"),
                                           need_model=False)
            runs.setdefault(model, []).append(metrics)
            print(f"{model} seed {seed}: brier_minFDE_6 = {metrics['brier_minFDE_6']:.3f}", flush=True)
    # The seed also draws the HighwaySim splits (data and initialisation vary together): every model of a
    # seed sees the same scenes, and constant velocity is scored on each seed's validation scenes too.
    runs["constant_velocity"] = []
    for seed in args.seeds:
        cfg_s = dataclasses.replace(cfg, seed=seed)
        runs["constant_velocity"].append(constant_velocity_metrics(cfg_s, datamodule(cfg_s).eval_loader("val")))
    mean, std = {}, {}
    for model, r in runs.items():
        mean[LABELS[model]], std[LABELS[model]] = mean_std(r)
    table = metrics_table(mean, HIGHWAY_TABLE_COLUMNS, spread=std if len(args.seeds) > 1 else None)
    fig = osp.join(args.out, "compare_models.png")
    figure(mean, std, fig)
    if len(args.seeds) > 1:
        seeds = (f"{len(args.seeds)} seeds ({', '.join(map(str, args.seeds))}); a seed draws both the HighwaySim "
                 f"splits and the initialisation, every model of a seed sees the same scenes; cells are mean ± "
                 f"standard deviation over seeds")
    else:
        seeds = f"one seed ({args.seeds[0]}): no spread is measured, small differences are within seed noise"
    intro = ("Every variant is trained on the same HighwaySim split with the same budget (steps, batch, "
             "optimiser) and evaluated on the same validation scenes. The HEAT and GATv2 rows swap the graph "
             "layer of the scene encoder and goal decoder (paper Table III); M1-M4 are the paper's ablations "
             "(Table II): M1 bypasses the scene encoder, M2 replaces the goal decoder by an MLP, M3 replaces "
             "the greedy goal sampler by top-k, M4 removes PairPose (geometry as global-frame node features). "
             "M3 differs from GoRela only at inference (the sampler is not trained): it is each GoRela run "
             "evaluated with the top-k sampler, so it has the same weights and the same K=1 columns.")
    ranked = sorted(mean.items(), key=lambda kv: kv[1]["brier_minFDE_6"])
    reading = ("Ranking by brier-minFDE (K=6) at this budget: " +
               ", ".join(f"{name} {vals['brier_minFDE_6']:.2f}" for name, vals in ranked) + ".")
    write_results(args.out, "compare_models", table, {"mean": mean, "std": std, "runs": runs}, fig,
                  "Model comparison and ablations", intro, cfg, args.docs, scale_note=seeds + ". " + reading)
    return mean


if __name__ == "__main__":
    main()
