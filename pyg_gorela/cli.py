r"""The ``gorela`` command: ``gorela train``, ``gorela evaluate``, ``gorela submit``, ``gorela export``.

    gorela train                                   # the main job: HighwaySim, ~10 min on 2 CPU cores
    gorela train --full                            # the paper's configuration
    gorela train --dataset av2 --root /data/av2    # Argoverse 2 (root/train/<id>/, root/val/<id>/)
    gorela train --devices 4 --accelerator gpu     # DDP, no code change
    gorela train --resume last                     # continue the run in --out from its last checkpoint
    gorela evaluate runs/gorela/checkpoints/last.ckpt [--split val]
    gorela evaluate CKPT --dataset commonroad --root DIR --split test   # CommonRoad XML files in DIR/test/
    gorela submit CKPT --root /data/av2 --split test --output submission.parquet
    gorela export OUT_DIR --maps 4                 # HighwaySim maps and traffic as CommonRoad XML
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from typing import List, Optional

__all__ = ["main", "train_main", "evaluate_main", "submit_main", "export_main", "train_parser", "config_from_args"]


def _opt_int(v: str) -> Optional[int]:
    return None if v.lower() in ("none", "all") else int(v)


class MissingExtraError(ImportError):
    r"""A command needs an optional extra that is not installed."""


def _require_lightning() -> None:
    r"""Raises :class:`MissingExtraError` without PyTorch Lightning: the core install (the layer library) ships
    the ``gorela`` script, but every command needs Lightning (checkpoints are LightningModules)."""
    try:
        import lightning  # noqa: F401
    except ImportError as e:
        raise MissingExtraError(f"gorela needs PyTorch Lightning, which is not installed ({e}): pip install "
                                f"'pyg-gorela[train]' (or pip install lightning)") from e


def train_parser(prog: str = "gorela train") -> argparse.ArgumentParser:
    from pyg_gorela.training.module import MODEL_NAMES
    from pyg_gorela.training.run import SMALL
    d = SMALL
    p = argparse.ArgumentParser(prog=prog, description="Train a GoRela variant and print its validation "
                                "metrics against constant velocity. Defaults: the small CPU run (HighwaySim); "
                                "--full: the paper's configuration; --smoke: seconds (tests).")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--full", action="store_true", help="the paper's configuration (hidden 128, 3 layers, "
                      "all agents decoded, batch 64, 17 epochs, 60k/5k scenes)")
    size.add_argument("--smoke", action="store_true", help="a seconds-long run (CI)")
    trainable = [m for m in MODEL_NAMES if m != "constant_velocity"]
    p.add_argument("--model", choices=trainable, help=f"variant (default: {d.model})")
    p.add_argument("--dataset", choices=["highway", "av2"], help="default: highway")
    p.add_argument("--root", help="data folder (highway: generated there, default data/highway_sim; av2: "
                   "the folder holding <split>/<scenario_id>/)")
    p.add_argument("--processed-root", help="av2: where processed files go (default: ROOT/processed)")
    p.add_argument("--train-split", help="av2 training split folder (default: train)")
    p.add_argument("--val-split", help="av2 validation split folder (default: val)")
    p.add_argument("--num-train", type=_opt_int, help=f"training scenes (default: {d.num_train}; av2: 'all')")
    p.add_argument("--num-val", type=_opt_int, help=f"validation scenes (default: {d.num_val})")
    p.add_argument("--train-fraction", type=float, help="use this fraction of the training split")
    p.add_argument("--hidden-channels", type=int, help=f"default: {d.hidden_channels} (paper: 128)")
    p.add_argument("--num-layers", type=int, help=f"layers per graph stack (default: {d.num_layers}; paper: 3)")
    p.add_argument("--max-train-agents", type=_opt_int,
                   help=f"decoded agents per training scene, 'all' = paper (default: {d.max_train_agents})")
    p.add_argument("--decoder-radius", type=lambda v: None if v.lower() in ("none", "all") else float(v),
                   help=f"metres of map in each agent's decoder copy, 'all' = paper (default: {d.decoder_radius})")
    p.add_argument("--decoder-reach", type=float, metavar="SECONDS",
                   help="also keep only the lane nodes each agent can reach in this time (e.g. the horizon)")
    p.add_argument("--batch-size", type=int, help=f"scenes per batch and process (default: {d.batch_size}; "
                   "paper: 64 in total)")
    p.add_argument("--lr", type=float, help="Adam learning rate (default: 5e-4, the paper's main text; its "
                   "appendix says 1e-5)")
    p.add_argument("--lr-step-size", type=int, help="StepLR period in epochs (default: 15)")
    p.add_argument("--lr-gamma", type=float, help="StepLR factor (default: 0.25)")
    p.add_argument("--no-scale-augment", action="store_true", help="disable the 0.8-1.2 scale augmentation")
    p.add_argument("--max-epochs", type=int, help=f"default: {d.max_epochs} (paper: 17)")
    p.add_argument("--max-steps", type=int, help="stop after this many optimiser steps (default: -1, none)")
    p.add_argument("--val-every", type=int, help="validate every N epochs during training (default: only at "
                   "the end)")
    p.add_argument("--checkpoint-every-steps", type=int, help="also checkpoint every N steps")
    p.add_argument("--accelerator", help="cpu, gpu, auto (default: auto)")
    p.add_argument("--devices", help="number of devices (processes) per node (default: 1)")
    p.add_argument("--num-nodes", type=int, help="nodes (default: 1)")
    p.add_argument("--strategy", help="Lightning strategy (default: auto; DDP when devices * nodes > 1)")
    p.add_argument("--precision", help="Lightning precision, e.g. bf16-mixed")
    p.add_argument("--num-workers", type=int, help="DataLoader workers")
    p.add_argument("--threads", type=int, help="torch CPU threads per process")
    p.add_argument("--out", help=f"run folder: logs, checkpoints, metrics.json (default: {d.out})")
    p.add_argument("--resume", help="checkpoint to resume from, or 'last' (OUT/checkpoints/last.ckpt)")
    p.add_argument("--seed", type=int, help="default: 0")
    p.add_argument("--no-baseline", action="store_true", help="skip the constant-velocity row")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (training and data generation)")
    return p


def config_from_args(args: argparse.Namespace):
    from pyg_gorela.training.run import FULL, SMALL, SMOKE
    cfg = FULL if args.full else SMOKE if args.smoke else SMALL
    names = {f.name for f in dataclasses.fields(cfg)}
    changes = {}
    for key, value in vars(args).items():
        if key in names and value is not None:
            changes[key] = value
    if args.no_scale_augment:
        changes["scale_augment"] = None
    if args.no_baseline:
        changes["compare_constant_velocity"] = False
    if args.no_progress:
        changes["progress"] = False
    if "devices" in changes and str(changes["devices"]).isdigit():
        changes["devices"] = int(changes["devices"])
    cfg = dataclasses.replace(cfg, **changes)
    if args.full and "batch_size" not in changes:
        # the paper's 64 is the total batch: split it over the processes
        world = (cfg.devices if isinstance(cfg.devices, int) else 1) * cfg.num_nodes
        cfg = dataclasses.replace(cfg, batch_size=max(1, 64 // world))
    return cfg


def train_main(argv: Optional[List[str]] = None):
    _require_lightning()
    from pyg_gorela.training.run import train
    args = train_parser().parse_args(argv)
    return train(config_from_args(args))


def evaluate_main(argv: Optional[List[str]] = None):
    r"""``gorela evaluate CKPT``: the metrics table of a checkpoint (and constant velocity) on a split."""
    _require_lightning()
    p = argparse.ArgumentParser(prog="gorela evaluate", description="Metrics of a checkpoint on a split.")
    p.add_argument("checkpoint")
    p.add_argument("--split", default="val", choices=["train", "val", "test"])
    p.add_argument("--dataset", choices=["highway", "av2", "commonroad"], help="default: the checkpoint's; "
                   "commonroad: ROOT/SPLIT/*.xml cut into windows of the checkpoint's protocol")
    p.add_argument("--root", help="default: the checkpoint's")
    p.add_argument("--processed-root")
    p.add_argument("--split-folder", help="av2: the folder name of the split (default: the checkpoint's)")
    p.add_argument("--num-scenes", type=_opt_int, help="scenes of the split (default: the checkpoint's)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--json", help="also write the metrics to this JSON file")
    p.add_argument("--no-baseline", action="store_true")
    p.add_argument("--bf16", action="store_true", help="run the model's weights in bfloat16 (geometry and "
                   "outputs stay float32): faster inference on CPUs with AVX512-BF16 or AMX")
    p.add_argument("--invariance", action="store_true", help="also report how far each agent's forecast moves "
                   "when every scene is rotated by 2 rad and shifted by (3, -7) km (modes matched as a set)")
    args = p.parse_args(argv)
    import torch

    if args.dataset == "commonroad":
        return _evaluate_commonroad(p, args)
    from pyg_gorela.training.evaluate_checkpoint import evaluate_checkpoint
    rows, table = evaluate_checkpoint(args.checkpoint, split=args.split, dataset=args.dataset, root=args.root,
                                      processed_root=args.processed_root, split_folder=args.split_folder,
                                      num_scenes=args.num_scenes, batch_size=args.batch_size,
                                      baseline=not args.no_baseline,
                                      dtype=torch.bfloat16 if args.bf16 else None, invariance=args.invariance)
    print(table)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return rows


def _require_commonroad() -> None:
    r"""Raises :class:`MissingExtraError` without commonroad-io (the ``commonroad`` extra)."""
    try:
        import commonroad  # noqa: F401
    except ImportError as e:
        raise MissingExtraError(f"reading and writing CommonRoad files needs commonroad-io, which is not installed "
                                f"({e}): pip install 'pyg-gorela[commonroad]' (or pip install commonroad-io)") from e


def _evaluate_commonroad(p: argparse.ArgumentParser, args: argparse.Namespace):
    _require_commonroad()
    if args.root is None:
        p.error("--dataset commonroad needs --root (the folder holding SPLIT/*.xml)")
    if args.bf16 or args.invariance or args.num_scenes is not None:
        p.error("--bf16, --invariance and --num-scenes are not supported with --dataset commonroad")
    from pyg_gorela.training.evaluate_commonroad import evaluate_commonroad
    try:
        rows, table, _ = evaluate_commonroad(args.checkpoint, args.root, split=args.split_folder or args.split,
                                             processed_root=args.processed_root, batch_size=args.batch_size,
                                             baseline=not args.no_baseline)
    except (ValueError, FileNotFoundError) as e:  # no folder or scene, or a protocol the model does not predict
        p.exit(2, f"gorela evaluate: {e}\n")
    print(table)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return rows


def export_main(argv: Optional[List[str]] = None):
    r"""``gorela export OUT_DIR --maps N``: HighwaySim maps with their traffic as CommonRoad XML files."""
    p = argparse.ArgumentParser(prog="gorela export", description="Write HighwaySim maps and their simulated "
                                "traffic (every step, all scenes of the map) as CommonRoad XML, one file per map.")
    p.add_argument("out_dir")
    p.add_argument("--maps", type=int, default=1, help="number of maps (default: 1)")
    p.add_argument("--seed", type=int, default=0, help="HighwaySim seed (default: 0)")
    p.add_argument("--split", default="test", choices=["train", "val", "test"], help="HighwaySim split whose "
                   "maps are exported (default: test)")
    args = p.parse_args(argv)
    _require_commonroad()
    import os.path as osp

    from pyg_gorela.sim.commonroad_export import export_highway_sim
    out = []
    for i in range(args.maps):
        info = export_highway_sim(osp.join(args.out_dir, f"highway_sim_{args.split}_{i:04d}.xml"), seed=args.seed,
                                  split=args.split, map_index=i)
        print(f"wrote {info['path']}: {info['num_lanes']} lanes, {info['num_vehicles']} vehicles, "
              f"{info['duration']:.1f} s")
        out.append(info)
    return out


def submit_main(argv: Optional[List[str]] = None):
    r"""``gorela submit CKPT --root AV2 --split test --output submission.parquet``."""
    _require_lightning()
    p = argparse.ArgumentParser(prog="gorela submit", description="Write an Argoverse 2 leaderboard submission "
                                "(one parquet, av2's ChallengeSubmission format) from a checkpoint.")
    p.add_argument("checkpoint")
    p.add_argument("--root", required=True, help="folder holding <split>/<scenario_id>/")
    p.add_argument("--split", default="test", help="split folder (default: test)")
    p.add_argument("--processed-root")
    p.add_argument("--output", default="submission.parquet")
    p.add_argument("--tracks", choices=["focal", "scored"], default="focal",
                   help="focal: the single-agent leaderboard (default); scored: focal + scored tracks")
    p.add_argument("--batch-size", type=int, default=8)
    args = p.parse_args(argv)
    from pyg_gorela.datasets.av2_submission import submission_from_checkpoint
    path = submission_from_checkpoint(args.checkpoint, args.root, args.split, args.output, tracks=args.tracks,
                                      processed_root=args.processed_root, batch_size=args.batch_size)
    print(f"wrote {path}")
    return path


COMMANDS = {"train": train_main, "evaluate": evaluate_main, "submit": submit_main, "export": export_main}


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print(__doc__.strip())
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    try:
        COMMANDS[argv[0]](argv[1:])
    except MissingExtraError as e:
        print(e, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
