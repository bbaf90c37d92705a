"""Viewpoint sensitivity (paper appendix, Fig. 5): rotate every validation scene about its scene origin by an
angle drawn in each of 8 buckets of 45 degrees, and report brier-minFDE (K=6) per bucket for GoRela, M4 (no
PairPose, geometry in a global frame) and constant velocity, with a line plot and a box plot.

    python examples/experiments/viewpoint_sensitivity.py --smoke
    python examples/experiments/viewpoint_sensitivity.py --checkpoints results/compare_models --docs
    python examples/experiments/viewpoint_sensitivity.py --full

With ``--checkpoints DIR`` the finished runs of compare_models.py (DIR/<model>_seed0/) are used, and DIR is only
read; otherwise the models are trained here (in --out) with the same configuration.
"""

import argparse
import math
import os
import os.path as osp
import sys

sys.path.insert(0, osp.dirname(osp.abspath(__file__)))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from common import (
    add_common_args,
    base_config,
    constant_velocity_metrics,
    datamodule,
    trained_model,  # noqa: E402
    write_results,
)

from pyg_gorela.testing import transform_scene  # noqa: E402
from pyg_gorela.training import evaluate  # noqa: E402

NUM_BUCKETS = 8
MODELS = {"gorela": "GoRela", "m4": "M4 (no PairPose)"}


class RotateInBucket:
    """Rotates each scene of a batch about its scene origin by a random angle in [45 b, 45 (b + 1)) degrees
    (one draw per call, seeded)."""

    def __init__(self, bucket: int, seed: int = 0):
        self.bucket, self.gen = bucket, torch.Generator().manual_seed(1000 * seed + bucket)

    def __call__(self, batch):
        deg = 45.0 * (self.bucket + torch.rand((), generator=self.gen).item())
        return transform_scene(batch, math.radians(deg))


def figure(per_bucket, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2), gridspec_kw={"width_ratios": [1.6, 1]})
    centers = [45 * i + 22.5 for i in range(NUM_BUCKETS)]
    names = list(per_bucket)
    for name in names:
        a.plot(centers, per_bucket[name], marker="o", label=name)
    a.set_xticks([45 * i for i in range(NUM_BUCKETS + 1)])
    a.set_xlabel("scene rotation (degrees)")
    a.set_ylabel("brier-minFDE (K=6), m")
    a.legend(fontsize=8)
    a.set_title("error per rotation bucket", fontsize=9)
    b.boxplot([per_bucket[n] for n in names])
    b.set_xticks(range(1, len(names) + 1))
    b.set_xticklabels(names, fontsize=7)
    b.set_title("spread over the 8 buckets", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p, osp.join("results", "viewpoint_sensitivity"))
    p.add_argument(
        "--checkpoints", default=None, help="compare_models.py results folder: use its finished runs (read only)"
    )
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    cfg = base_config(args)
    os.makedirs(args.out, exist_ok=True)
    dm = datamodule(cfg)
    models = {}
    for key, label in MODELS.items():
        models[label] = trained_model(cfg, key, args.seed, args.out, args.checkpoints)
    loader = dm.eval_loader("val")
    per_bucket = {label: [] for label in list(models) + ["constant velocity"]}
    for b in range(NUM_BUCKETS):
        for label, model in models.items():
            m = evaluate(model, loader, along_cross_track=True, transform=RotateInBucket(b, args.seed))
            per_bucket[label].append(m["brier_minFDE_6"])
        cv = constant_velocity_metrics(cfg, loader, transform=RotateInBucket(b, args.seed))
        per_bucket["constant velocity"].append(cv["brier_minFDE_6"])
        print(f"bucket {b}: " + ", ".join(f"{k} {v[-1]:.3f}" for k, v in per_bucket.items()), flush=True)
    head = "| model | " + " | ".join(f"{45 * i}-{45 * (i + 1)}°" for i in range(NUM_BUCKETS)) + " | std over buckets |"
    lines = [head, "|---" * (NUM_BUCKETS + 2) + "|"]
    for name, vals in per_bucket.items():
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in vals) + f" | {np.std(vals):.3f} |")
    spread = {name: max(vals) - min(vals) for name, vals in per_bucket.items()}
    gorela, m4 = spread[MODELS["gorela"]], spread[MODELS["m4"]]
    m4_share = 100 * m4 / np.mean(per_bucket[MODELS["m4"]])
    lines += [
        "",
        f"The paper (appendix, Fig. 5) finds GoRela's error almost constant over the buckets and the models "
        f"without viewpoint invariance, GoRela without PairPose among them, much more variable. Here the largest "
        f"minus the smallest bucket is {gorela:.3f} m for GoRela and {m4:.3f} m for M4: M4 varies "
        + ("more than GoRela, as in the paper" if gorela < m4 else "**no more than GoRela, not as in the paper**")
        + f", by {m4_share:.1f} % of its mean error. HighwaySim draws every map at a uniformly random heading, so "
        "M4 was trained on scenes of every heading and a rotated scene is not a rare one for it; in the "
        "paper's setting (Argoverse 2, rotations about the SDV) a rotation makes the SDV's heading rare.",
    ]
    table = "\n".join(lines)
    fig = osp.join(args.out, "viewpoint_sensitivity.png")
    figure(per_bucket, fig)
    intro = (
        "Every validation scene is rotated about its scene origin by a random angle inside each 45° bucket "
        "(all scenes in every bucket, so the buckets differ only by the rotation; the paper instead puts "
        "different scenes in each bucket and rotates about the SDV). Cells: brier-minFDE at K=6 (m). GoRela "
        "and constant velocity are invariant by construction, so their rows are flat up to float32 "
        "rounding; M4 sees the geometry in the scene frame and was trained on unrotated scenes."
    )
    write_results(
        args.out,
        "viewpoint_sensitivity",
        table,
        {"per_bucket": per_bucket, "spread": spread},
        fig,
        "Viewpoint sensitivity",
        intro,
        cfg,
        args.docs,
    )
    return per_bucket


if __name__ == "__main__":
    main()
