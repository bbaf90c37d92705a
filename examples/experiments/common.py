"""Shared pieces of the experiment scripts: the run configuration, training a variant, and writing the
results folder and the docs page (every number and figure in docs/experiments/ comes from here)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import os.path as osp
import shlex
import sys
from typing import Dict, Optional

import numpy as np

from pyg_gorela.training import SMALL, SMOKE, TrainConfig, evaluate, train
from pyg_gorela.training.datamodule import ForecastingDataModule
from pyg_gorela.training.evaluate_checkpoint import load_checkpoint

REPO = osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))
DOCS = osp.join(REPO, "docs")


def add_common_args(p: argparse.ArgumentParser, default_out: str) -> None:
    p.add_argument("--smoke", action="store_true", help="seconds-sized run (CI)")
    p.add_argument("--full", action="store_true", help="the paper-sized training of every model (GPU)")
    p.add_argument("--root", default=None, help="HighwaySim folder (default: data/highway_sim)")
    p.add_argument("--out", default=default_out, help="results folder")
    p.add_argument("--max-epochs", type=int, default=None, help="epochs per training run")
    p.add_argument("--num-train", type=int, default=None)
    p.add_argument("--num-val", type=int, default=None)
    p.add_argument("--hidden-channels", type=int, default=None, help="model width")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--accelerator", default=None)
    p.add_argument("--docs", action="store_true", help="also write docs/experiments/<name>.md and docs/img/")


def base_config(args: argparse.Namespace) -> TrainConfig:
    from pyg_gorela.training import FULL
    cfg = SMOKE if args.smoke else FULL if args.full else SMALL
    changes = {k: getattr(args, k) for k in ("root", "max_epochs", "num_train", "num_val", "threads",
                                             "accelerator", "hidden_channels") if getattr(args, k, None) is not None}
    return dataclasses.replace(cfg, compare_constant_velocity=False, progress=False, **changes)


def train_or_load(cfg: TrainConfig, model: str, seed: int, out: str, need_model: bool = True, **changes):
    """Trains ``model`` with ``seed`` into ``out`` (or reuses that run if it already finished with the same
    configuration). Returns ``(torch model or None when not need_model, validation metrics)``."""
    cfg = dataclasses.replace(cfg, model=model, seed=seed, out=out, **changes)
    done = osp.join(out, "metrics.json")
    if osp.isfile(done):
        with open(done) as f:
            saved = json.load(f)
        current = json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
        # options added since that run count as their defaults (a new option must not orphan old runs)
        defaults = json.loads(json.dumps(dataclasses.asdict(TrainConfig()), default=str))
        if {**{k: defaults[k] for k in current if k not in saved.get("config", {})}, **saved.get("config", {})} \
                == current:
            return (load_checkpoint(saved["checkpoint"]).model if need_model else None), saved["metrics"]
    result = train(cfg, print_table=False)
    return (load_checkpoint(result.checkpoint).model if need_model else None), result.metrics


def datamodule(cfg: TrainConfig) -> ForecastingDataModule:
    from pyg_gorela.training.run import make_datamodule
    return make_datamodule(cfg)


def constant_velocity_metrics(cfg: TrainConfig, loader, transform=None) -> Dict[str, float]:
    from pyg_gorela.training import build_model
    dm = datamodule(cfg)
    cv = build_model("constant_velocity", dm.num_future_steps, dm.future_dt, dm.history_dt)
    return evaluate(cv, loader, along_cross_track=dm.along_cross_track, transform=transform)


def mean_std(runs: list) -> tuple:
    keys = [k for k in runs[0] if k != "num_agents"]
    mean = {k: float(np.mean([r[k] for r in runs])) for k in keys}
    std = {k: float(np.std([r[k] for r in runs], ddof=1)) if len(runs) > 1 else 0.0 for k in keys}
    mean["num_agents"] = runs[0].get("num_agents", 0)
    return mean, std


def command_line() -> str:
    rel = osp.relpath(osp.abspath(sys.argv[0]), REPO)
    return "python " + " ".join(shlex.quote(a) for a in [rel] + sys.argv[1:])


def scale_label(cfg: TrainConfig, extra: str = "") -> str:
    agents = "all" if cfg.max_train_agents is None else cfg.max_train_agents
    return (f"HighwaySim {cfg.num_train} train / {cfg.num_val} val scenes; hidden {cfg.hidden_channels}, "
            f"{cfg.num_layers} layers per stack, {agents} decoded agents per training scene, decoder map copies "
            f"{'whole map' if cfg.decoder_radius is None else f'{cfg.decoder_radius:g} m'}, batch "
            f"{cfg.batch_size}, {cfg.max_epochs} epochs, Adam {cfg.lr:g} + StepLR(15, 0.25), scale augmentation "
            f"{cfg.scale_augment}{extra}")


def write_results(out: str, name: str, table: str, data: dict, figure: Optional[str], title: str, intro: str,
                  cfg: TrainConfig, docs: bool, scale_note: str = "") -> None:
    os.makedirs(out, exist_ok=True)
    with open(osp.join(out, "table.md"), "w") as f:
        f.write(table + "\n")
    with open(osp.join(out, "results.json"), "w") as f:
        json.dump(data, f, indent=1, default=str)
    print(table)
    if not docs:
        return
    os.makedirs(osp.join(DOCS, "experiments"), exist_ok=True)
    os.makedirs(osp.join(DOCS, "img"), exist_ok=True)
    img = None
    if figure is not None:
        img = f"experiment_{name}.png"
        import shutil
        shutil.copyfile(figure, osp.join(DOCS, "img", img))
    lines = [f"# {title}", "", intro, "", "## Result", "",
             f"Scale: {scale_label(cfg)}.{(' ' + scale_note) if scale_note else ''}", "", table, ""]
    if img:
        lines += [f"![{title}](../img/{img})", ""]
    lines += ["Produced by (this page, its table and its figure are written by the script):", "", "```bash",
              command_line(), "```", "",
              "Metrics in metres (MR: miss rate at 2 m; brier-minFDE adds (1 - p)^2 of the best mode), on the "
              "validation split, in the scene frame, over every predicted agent.", ""]
    with open(osp.join(DOCS, "experiments", f"{name}.md"), "w") as f:
        f.write("\n".join(lines))
