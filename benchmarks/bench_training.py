"""Training throughput of the main job (``gorela train``): supervised agents per second of one training step
(augmentation + agent sub-sampling, loss, backward, Adam step) on HighwaySim batches, for the previous recipe
and the current one side by side, timed interleaved in one run, with the machine's float32 GEMM speed read in
the same run and each step's matrix-product work, so the table shows how far a step is from the machine's
matrix-product limit::

    python benchmarks/bench_training.py --threads 2

Recipes: ``previous`` is the main job before the recipe change (4 decoded agents per scene, 250 m decoder
copies); ``current`` is :data:`pyg_gorela.training.SMALL` (every agent decoded, copies restricted to the lane
nodes an agent can reach within the horizon). Both are hidden 64, 2 layers a stack, batch 8. ``--variants gatv2
heat`` adds the current recipe with those models (what a step of the model comparison costs)::

    python benchmarks/bench_training.py --threads 2 --repeats 5 --variants gatv2 heat
"""

import argparse
import dataclasses
import os.path as osp
import statistics
import tempfile

import torch

from bench_support import gemm_gmacs, gemm_macs, interleaved_times_ms, paired_ratio_interval

from pyg_gorela.training import SMALL
from pyg_gorela.training.run import make_datamodule, make_module

#: The main job's configuration before the recipe change: the paper's epoch-based StepLR (which never fired
#: in 8 epochs), 4 decoded agents per training scene, decoder copies of 250 m.
PREVIOUS = dataclasses.replace(SMALL, max_train_agents=4, decoder_radius=250.0, decoder_reach=None)
RECIPES = {"previous": PREVIOUS, "current": SMALL}


def training_step(cfg, root: str, num_scenes: int):
    """A closure running one optimisation step of ``cfg`` on the next batch, and the supervised agents and
    matrix-product multiply-adds of a step (averaged over the batches)."""
    cfg = dataclasses.replace(
        cfg, root=root, num_train=num_scenes, num_val=0, progress=False, batch_size=cfg.batch_size
    )
    dm = make_datamodule(cfg)
    dm.prepare_data()
    dm.setup("fit")
    module = make_module(cfg, dm)
    optimizer = torch.optim.Adam(module.parameters(), lr=cfg.lr)
    batches = list(dm.train_dataloader())
    state = {"i": 0}

    def step():
        batch = module.prepare_batch(batches[state["i"] % len(batches)])
        state["i"] += 1
        optimizer.zero_grad(set_to_none=True)
        module.model.loss(batch)["total"].backward()
        optimizer.step()
        return batch

    agents = []
    for b in batches:
        prepared = module.prepare_batch(b)
        a = prepared["agent"]
        agents.append(int((a.predict & a.supervise).sum()))
    macs = gemm_macs(step)
    return step, statistics.mean(agents), macs


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=15, help="timed steps per recipe (interleaved)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--scenes", type=int, default=32, help="HighwaySim training scenes the steps cycle over")
    p.add_argument("--root", default=None, help="HighwaySim folder (default: a temporary one)")
    p.add_argument("--variants", nargs="*", default=[], help="also the current recipe with these models")
    args = p.parse_args(argv)
    recipes = dict(RECIPES)
    for variant in args.variants:
        recipes[f"current, {variant}"] = dataclasses.replace(SMALL, model=variant)
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.root or osp.join(tmp, "highway_sim")
        runs = {name: training_step(cfg, root, args.scenes) for name, cfg in recipes.items()}
        gmacs_before = gemm_gmacs()
        times = interleaved_times_ms([r[0] for r in runs.values()], args.warmup, args.repeats)
        gmacs_after = gemm_gmacs()
    print(
        f"torch {torch.__version__}, {args.threads} threads; float32 GEMM {gmacs_before:.0f} GMAC/s before, "
        f"{gmacs_after:.0f} after; median of {args.repeats} interleaved steps of batch {SMALL.batch_size}\n"
    )
    print(
        "| recipe | decoded agents / step | step (ms) | agents / s | GEMM work (GMAC) | "
        "GEMM-bound step (ms) | share of the step |"
    )
    print("|---|---|---|---|---|---|---|")
    gmacs = (gmacs_before + gmacs_after) / 2
    rates = {}
    for (name, (_, agents, macs)), bucket in zip(runs.items(), times):
        ms = statistics.median(bucket)
        rates[name] = agents / ms * 1e3
        bound = macs / gmacs / 1e6
        print(
            f"| {name} | {agents:.1f} | {ms:.0f} | {rates[name]:.1f} | {macs / 1e9:.2f} | {bound:.0f} | "
            f"{bound / ms:.0%} |"
        )
    names = list(runs)
    per_round = [[runs[n][1] / t for t in bucket] for n, bucket in zip(names, times)]
    median, low, high = paired_ratio_interval(per_round[1], per_round[0])
    print(
        f"\ncurrent / previous agents per second: {median:.2f}x (90% bootstrap interval over the "
        f"{args.repeats} rounds: {low:.2f}-{high:.2f}x)"
    )
    return rates


if __name__ == "__main__":
    main()
