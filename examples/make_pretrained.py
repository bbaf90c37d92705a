"""Ship a trained checkpoint as pretrained weights: ``pyg_gorela/pretrained/NAME.pt`` and its metrics ``NAME.json``.

    gorela train                                        # the main job: runs/gorela/checkpoints/last.ckpt
    python examples/make_pretrained.py --checkpoint runs/gorela/checkpoints/last.ckpt --name highway

Keeps what a user of the weights needs and nothing that can run code: the model's ``hyper_parameters`` and
``state_dict`` (floating tensors in ``--dtype``, bfloat16 by default: half the size), the training data's
``datamodule_hyper_parameters`` (its protocol, for ``gorela evaluate --pretrained NAME``) and the package
version. Both files are evaluated on the fixed scenes of the documentation: HighwaySim's test split
(``--num-scenes`` scenes, generated under ``--root``) and, when present, the recorded US-101 windows 1 s
apart; the float32 and the shipped weights are printed side by side, and the shipped ones are written to
``NAME.json`` (what ``tests/models/test_pretrained.py`` checks the shipped file against).
"""

import argparse
import json
import os
import os.path as osp
import tempfile
from dataclasses import replace

import torch

from pyg_gorela.models.checkpoint import read_checkpoint
from pyg_gorela.training.evaluate_checkpoint import evaluate_checkpoint

HERE = osp.dirname(osp.abspath(__file__))
PRETRAINED_DIR = osp.join(HERE, "..", "pyg_gorela", "pretrained")
US101 = osp.join(HERE, "..", "..", "shared", "data", "commonroad")


def slim(ckpt: dict, dtype: torch.dtype) -> dict:
    """The entries a user of the weights needs, floating tensors cast to ``dtype``."""
    state = {k: v.to(dtype) if v.is_floating_point() else v for k, v in ckpt["state_dict"].items()}
    out = {"hyper_parameters": ckpt["hyper_parameters"], "state_dict": state}
    for key in ("datamodule_hyper_parameters", "pyg_gorela_version"):
        if key in ckpt:
            out[key] = ckpt[key]
    return out


def evaluate_sets(path: str, root: str, num_scenes: int) -> dict:
    """The documented evaluation sets of the weights at ``path``."""
    rows, _ = evaluate_checkpoint(path, split="test", root=root, num_scenes=num_scenes)
    sets = {"highway_sim_test": {"scenes": f"HighwaySim test split, first {num_scenes} scenes", "rows": rows}}
    if osp.isdir(osp.join(US101, "us101")):
        from pyg_gorela.datasets.protocol import protocol_from_checkpoint
        from pyg_gorela.training.evaluate_commonroad import evaluate_commonroad

        protocol = replace(protocol_from_checkpoint(path), stride=1.0)
        processed = tempfile.mkdtemp(prefix="us101_")
        rows, _, _ = evaluate_commonroad(path, US101, "us101", protocol=protocol, processed_root=processed)
        sets["us101"] = {"scenes": "the four recorded NGSIM US-101 scenes, windows 1 s apart", "rows": rows}
    return sets


def table(sets: dict, label: str) -> str:
    lines = []
    for name, s in sets.items():
        for model, m in s["rows"].items():
            cells = " | ".join(
                f"{m[k]:.3f}" for k in ("minADE_1", "minFDE_1", "minFDE_6", "brier_minFDE_6", "minCTE_6") if k in m
            )
            lines.append(f"| {label} | {name} | {model} | {cells} |")
    return "\n".join(lines)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--name", default="highway")
    p.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    p.add_argument("--root", default="data/highway_sim", help="HighwaySim root of the test scenes")
    p.add_argument("--num-scenes", type=int, default=16)
    args = p.parse_args()
    ckpt = read_checkpoint(args.checkpoint)
    with tempfile.TemporaryDirectory() as tmp:
        full = osp.join(tmp, "float32.pt")
        torch.save(slim(ckpt, torch.float32), full)
        shipped = osp.join(tmp, f"{args.name}.pt")
        torch.save(slim(ckpt, getattr(torch, args.dtype)), shipped)
        before = evaluate_sets(full, args.root, args.num_scenes)
        after = evaluate_sets(shipped, args.root, args.num_scenes)
        print("| weights | set | model | minADE_1 | minFDE_1 | minFDE_6 | brier_minFDE_6 | minCTE_6 |")
        print("|---|---|---|---|---|---|---|---|")
        print(table(before, "float32"))
        print(table(after, args.dtype))
        os.makedirs(PRETRAINED_DIR, exist_ok=True)
        with open(shipped, "rb") as src, open(osp.join(PRETRAINED_DIR, f"{args.name}.pt"), "wb") as dst:
            dst.write(src.read())
    meta = {"dtype": args.dtype, "num_scenes": args.num_scenes, "sets": after}
    with open(osp.join(PRETRAINED_DIR, f"{args.name}.json"), "w") as f:
        json.dump(meta, f, indent=1, sort_keys=True)
    print(f"wrote {osp.join(PRETRAINED_DIR, args.name)}.pt and .json")


if __name__ == "__main__":
    main()
