r"""The ``gorela`` command: ``gorela train``, ``gorela evaluate``, ``gorela submit``, ``gorela export``.

    gorela train                                   # the main job: HighwaySim, about 11 min on 2 CPU cores
    gorela train --full                            # the paper's configuration
    gorela train --dataset av2 --root /data/av2    # Argoverse 2 (root/train/<id>/, root/val/<id>/)
    gorela train --dataset commonroad --root DIR   # recorded traffic: DIR/train/*.xml, DIR/val/*.xml
    gorela train --dataset commonroad --root DIR --init-from CKPT   # fine-tune a checkpoint on recordings
    gorela train --devices 4 --accelerator gpu     # DDP, no code change
    gorela train --resume last                     # continue the run in --out from its last checkpoint
    gorela evaluate runs/gorela/checkpoints/last.ckpt [--split val]
    gorela evaluate CKPT --dataset commonroad --root DIR --split test --stride 1   # CommonRoad XML files in DIR/test/
    gorela evaluate --pretrained highway             # the shipped HighwaySim model
    gorela submit CKPT --root /data/av2 --split test --output submission.parquet
    gorela export OUT_DIR --maps 4                 # HighwaySim maps and traffic as CommonRoad XML
    gorela export-model --pretrained highway gorela.pt2   # a torch.export inference program (docs/deploy.md)
    gorela stats highway:data/highway_sim:val commonroad:DIR:test   # traffic statistics side by side

A mistake on the command line (a missing file, a value out of range, an unknown command) prints one line
on stderr and exits with status 2; add --debug to any command for the full traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import os
import os.path as osp
import re
import sys
from typing import Any, Callable, Dict, List, Optional, Tuple

__all__ = [
    "main",
    "train_main",
    "evaluate_main",
    "submit_main",
    "export_main",
    "export_model_main",
    "stats_main",
    "train_parser",
    "config_from_args",
    "UsageError",
    "Stopped",
]


class UsageError(Exception):
    r"""A mistake in a ``gorela`` command line (a flag's value, a missing file or folder, an unknown
    command). :func:`main` prints its message as one line on stderr and returns 2; with ``--debug`` it is
    raised with its traceback."""


class Stopped(BaseException):
    r"""A command stopped by a signal (``gorela train`` on SIGTERM / SIGINT, after saving its checkpoint):
    :func:`main` prints its one line on stderr (when ``report``: once, on the first process of a DDP run)
    and returns ``status`` (128 + the signal's number)."""

    def __init__(self, message: str, status: int, report: bool = True) -> None:
        super().__init__(message)
        self.status = status
        self.report = report


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are :class:`UsageError` (one line) instead of usage + exit."""

    def error(self, message: str):
        command = self.prog[len("gorela ") :] if self.prog.startswith("gorela ") else self.prog
        raise UsageError(f"{command}: {message} (see '{self.prog} --help')")


def _number(
    kind: Callable[[str], Any],
    low: Optional[float] = None,
    high: Optional[float] = None,
    low_open: bool = False,
    all_is_none: bool = False,
    also: tuple = (),
) -> Callable[[str], Any]:
    r"""An argparse ``type`` that parses ``kind`` and checks the range; argparse names the flag in the
    error ("argument --num-val: must be at least 1, got 0"). ``all_is_none``: "all" / "none" give None;
    ``also``: further accepted values (e.g. ``-1`` for "no limit")."""

    def parse(text: str):
        if all_is_none and text.lower() in ("none", "all"):
            return None
        try:
            value = kind(text)
        except ValueError:
            what = "an integer" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"expected {what}{' or all' if all_is_none else ''}, got {text!r}")
        if value in also:
            return value
        if low is not None and (value <= low if low_open else value < low):
            raise argparse.ArgumentTypeError(f"must be {'above' if low_open else 'at least'} {low:g}, got {text}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"must be at most {high:g}, got {text}")
        return value

    return parse


_count = _number(int, low=1)
_opt_count = _number(int, low=1, all_is_none=True)
_positive = _number(float, low=0, low_open=True)


def _devices(text: str) -> Any:
    r"""``--devices``: ``auto``, a count >= 1, ``-1`` (every device), or device indices ``0,1``."""
    value = text.strip()
    if value == "auto" or re.fullmatch(r"-1|[1-9]\d*", value):
        return int(value) if value != "auto" else value
    if re.fullmatch(r"\d+(,\d+)+,?|\d+,", value):  # Lightning's GPU indices ("0," is GPU 0)
        return value
    raise argparse.ArgumentTypeError(
        f"expected a number of devices >= 1, -1 (every device), auto, or device indices such as 0,1; got {text!r}"
    )


def _lightning_names(kind: str) -> Optional[List[str]]:
    r"""Lightning's names of ``kind`` (accelerator, strategy, precision); None where this Lightning
    version keeps them elsewhere (the trainer then checks the value)."""
    try:
        return _read_lightning_names(kind)
    except (ImportError, AttributeError):
        return None


def _read_lightning_names(kind: str) -> List[str]:
    if kind == "accelerator":
        from lightning.pytorch.accelerators import AcceleratorRegistry

        return ["auto", "gpu"] + sorted(AcceleratorRegistry.available_accelerators())
    if kind == "strategy":
        from lightning.pytorch.strategies import StrategyRegistry

        return ["auto"] + sorted(StrategyRegistry.available_strategies())
    from typing import get_args

    from lightning.fabric.connector import _PRECISION_INPUT_STR, _PRECISION_INPUT_STR_ALIAS

    return [str(v) for v in get_args(_PRECISION_INPUT_STR) + get_args(_PRECISION_INPUT_STR_ALIAS)]


def _choice(kind: str) -> Callable[[str], str]:
    r"""An argparse ``type``: one of Lightning's names of ``kind`` (accelerator, strategy, precision)."""

    def parse(text: str) -> str:
        names = _lightning_names(kind)
        if names is not None and text not in names:
            close = difflib.get_close_matches(text, names, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise argparse.ArgumentTypeError(f"unknown {kind} {text!r}{hint}; the choices are {', '.join(names)}")
        return text

    return parse


_accelerator, _strategy, _precision = _choice("accelerator"), _choice("strategy"), _choice("precision")


def _check_checkpoint(path: str, flag: Optional[str] = None) -> Dict[str, Any]:
    r"""The checkpoint dict at ``path``, or a :class:`UsageError` naming the file (and ``flag``)."""
    from pyg_gorela.training.evaluate_checkpoint import CheckpointError, read_checkpoint

    try:
        return read_checkpoint(path)
    except CheckpointError as e:
        raise UsageError(f"{flag}: {e}" if flag else str(e)) from e


def _check_av2_root(root: Optional[str], splits: List[str], flag: str = "--root") -> None:
    r"""A :class:`UsageError` unless ``root/<split>/`` holds scenario folders for every split."""
    layout = "the folder holding <split>/<scenario_id>/scenario_<id>.parquet"
    if root is None:
        raise UsageError(f"--dataset av2 needs --root: {layout} (for example --root /data/av2)")
    if not osp.isdir(root):
        raise UsageError(
            f"{flag} '{root}' {'is not a folder' if osp.exists(root) else 'does not exist'}: pass {layout}"
        )
    for split in splits:
        folder = osp.join(root, split)
        if not osp.isdir(folder):
            raise UsageError(
                f"{flag} '{root}' has no '{split}' folder: pass {layout}, or name the split folder "
                f"with its flag (--train-split, --val-split, --split)"
            )
        if not any(osp.isdir(osp.join(folder, d)) for d in os.listdir(folder)):
            raise UsageError(f"{flag}: '{folder}' holds no scenario folders: pass {layout}")


_DEVICE_HELP = "where the models run: cpu (default), cuda, cuda:1, ... (any torch device)"


def _check_device(name: Optional[str], command: str):
    r"""``--device NAME`` as a :class:`torch.device` (:obj:`None` where not given), checked before any slow
    work: a :class:`UsageError` where torch cannot place a tensor there (no CUDA build, no such GPU, a
    typo)."""
    if name is None:
        return None
    import torch

    try:
        device = torch.device(name)
        torch.empty(0, device=device)
    except (RuntimeError, AssertionError, ValueError) as e:
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UsageError(f"{command}: --device {name} does not work here: {reason}") from e
    return device


def _resolve_pretrained(args: argparse.Namespace, command: str) -> None:
    r"""Sets ``args.checkpoint`` to the shipped weights of ``--pretrained NAME``; a :class:`UsageError` unless
    exactly one of the two was given or for an unknown name."""
    if (args.checkpoint is None) == (args.pretrained is None):
        raise UsageError(f"{command}: give a checkpoint file or --pretrained NAME (one of the two)")
    if args.pretrained is not None:
        from pyg_gorela.pretrained import pretrained_path

        try:
            args.checkpoint = pretrained_path(args.pretrained)
        except (ValueError, FileNotFoundError) as e:
            raise UsageError(f"{command}: {e}") from e


def _check_output_file(path: str, flag: str) -> None:
    r"""A :class:`UsageError` unless ``path`` can be written: its folder exists and it is not a folder."""
    folder = osp.dirname(osp.abspath(path))
    if not osp.isdir(folder):
        raise UsageError(f"{flag} '{path}': the folder '{folder}' does not exist: create it or pass another path")
    if osp.isdir(path):
        raise UsageError(f"{flag} '{path}' is a folder: pass a file name")


class MissingExtraError(ImportError):
    r"""A command needs an optional extra that is not installed."""


def _require_lightning() -> None:
    r"""Raises :class:`MissingExtraError` without PyTorch Lightning: the core install (the layer library) ships
    the ``gorela`` script, but every command needs Lightning (checkpoints are LightningModules)."""
    try:
        import lightning  # noqa: F401
    except ImportError as e:
        raise MissingExtraError(
            f"gorela needs PyTorch Lightning, which is not installed ({e}): pip install "
            f"'pyg-gorela[train]' (or pip install lightning)"
        ) from e


@dataclasses.dataclass(frozen=True)
class _TrainOption:
    r"""How a :class:`~pyg_gorela.training.TrainConfig` field reads on the ``gorela train`` command line: the
    flag is the field's name (``--max-epochs`` for ``max_epochs``) and the help ends with the field's default
    (``note`` after it), so the two cannot disagree. A boolean field is a switch (``store_true``); a field whose
    default is :obj:`None` shows ``unset`` (what :obj:`None` means there) or no default at all."""

    help: str
    type: Optional[Callable[[str], Any]] = None
    choices: Optional[List[str]] = None
    metavar: Optional[str] = None
    note: Optional[str] = None
    unset: Optional[str] = None


def _train_options() -> Dict[str, _TrainOption]:
    r"""The :class:`~pyg_gorela.training.TrainConfig` fields that are ``gorela train`` options, in the order of
    ``--help``, by field name."""
    from pyg_gorela.nn.pair_pose import DISPLACEMENTS
    from pyg_gorela.training.datamodule import DEFAULT_HIGHWAY_ROOT
    from pyg_gorela.training.module import BASELINE_NAMES, MODEL_NAMES

    opt = _TrainOption
    return {
        "model": opt("variant", choices=[m for m in MODEL_NAMES if m not in BASELINE_NAMES]),
        "dataset": opt("the training data", choices=["highway", "av2", "commonroad"]),
        "root": opt(
            "data folder (highway: generated there; av2: the folder holding <split>/<scenario_id>/; commonroad: "
            "the folder holding <split>/*.xml)",
            unset=f"{DEFAULT_HIGHWAY_ROOT} for highway",
        ),
        "processed_root": opt("av2, commonroad: where processed files go", unset="ROOT/processed"),
        "train_split": opt("av2, commonroad: training split folder"),
        "val_split": opt("av2, commonroad: validation split folder"),
        "num_train": opt("training scenes, or all", type=_opt_count, note="commonroad: all windows"),
        "num_val": opt("validation scenes, or all", type=_opt_count, note="commonroad: all"),
        "init_from": opt(
            "fine-tune: start from this checkpoint's weights, with its model and model hyper-parameters "
            "(a new optimiser and schedule; with --dataset commonroad it also gives the windows, see --protocol-from)",
            metavar="CKPT",
        ),
        "train_fraction": opt(
            "use this fraction of the training split", type=_number(float, low=0, high=1, low_open=True)
        ),
        "hidden_channels": opt("width of the embeddings and layers", type=_count, note="paper: 128"),
        "num_layers": opt("layers of the lane and scene graph stacks", type=_count, note="paper: 3"),
        "decoder_layers": opt("layers of the goal decoder's graph stack", type=_count, note="paper: 3"),
        "pair_pose_displacement": opt(
            "the edges' PairPose displacement terms: the paper's bearing and distance, or also Fourier terms of "
            "the longitudinal and lateral offsets in the receiver's frame",
            choices=list(DISPLACEMENTS),
            note="paper: polar",
        ),
        "max_train_agents": opt("decoded agents per training scene, 'all' = paper", type=_opt_count, unset="all"),
        "decoder_radius": opt(
            "metres of map in each agent's decoder copy, 'all' = paper",
            type=_number(float, low=0, low_open=True, all_is_none=True),
            unset="all",
        ),
        "decoder_reach": opt(
            "also keep only the lane nodes each agent can reach in this time (e.g. the horizon)",
            type=_positive,
            metavar="SECONDS",
        ),
        "batch_size": opt("scenes per batch and process", type=_count, note="paper: 64 in total"),
        "lr": opt("Adam learning rate", type=_positive, note="the paper's main text; its appendix says 1e-5"),
        "lr_schedule": opt(
            "by optimisation step: 'step' decays by --lr-gamma at --lr-decay-at of the run, 'cosine' anneals to "
            "--lr-gamma",
            choices=["step", "cosine"],
        ),
        "lr_decay_at": opt(
            "fraction of the run's steps where 'step' decays",
            type=_number(float, low=0, low_open=True, high=1),
            note="the paper's epoch 15 of 17",
        ),
        "lr_gamma": opt("decay factor", type=_positive),
        "lr_step_size": opt("StepLR by epoch with this period instead (the paper read literally)", type=_count),
        "max_epochs": opt("training epochs", type=_count, note="paper: 17"),
        "max_steps": opt("stop after this many optimiser steps (-1: no limit)", type=_number(int, low=1, also=(-1,))),
        "val_every": opt("validate every N epochs during training", type=_count, unset="only at the end"),
        "checkpoint_every_steps": opt("also checkpoint every N steps", type=_count),
        "accelerator": opt("cpu, gpu, auto", type=_accelerator),
        "devices": opt("number of devices (processes) per node, -1 for all, or GPU indices such as 0,1", type=_devices),
        "num_nodes": opt("nodes", type=_count),
        "strategy": opt("Lightning strategy", type=_strategy, note="DDP when devices * nodes > 1"),
        "precision": opt("Lightning precision, e.g. bf16-mixed", type=_precision),
        "num_workers": opt("DataLoader workers", type=_number(int, low=0)),
        "threads": opt("torch CPU threads per process", type=_count),
        "out": opt("run folder: logs, checkpoints, metrics.json"),
        "resume": opt("checkpoint to resume from, or 'last' (OUT/checkpoints/last.ckpt)"),
        "overwrite": opt("replace the run --out holds (its checkpoints and logs)"),
        "seed": opt("seed of the model, the training shuffle and HighwaySim", type=_number(int, low=0)),
        "val_seed": opt("seed of the HighwaySim validation split", type=_number(int, low=0), unset="--seed"),
    }


#: :class:`~pyg_gorela.training.TrainConfig` fields that are not ``gorela train`` options of their own name:
#: switched off by ``--no-scale-augment``, ``--no-baseline`` and ``--no-progress``, built from the window
#: options of ``--dataset commonroad``, or not on the command line (``model_kwargs``).
_NON_OPTION_FIELDS = ("scale_augment", "compare_constant_velocity", "progress", "commonroad_kwargs", "model_kwargs")


def _shown_default(value: Any) -> str:
    r"""A :class:`~pyg_gorela.training.TrainConfig` default as ``gorela train --help`` shows it (floats in
    ``%g``: ``0.0005``, ``250``)."""
    return f"{value:g}" if isinstance(value, float) else str(value)


def _add_train_option(group, name: str, option: _TrainOption, default: Any) -> None:
    flag = _flag(name)
    if isinstance(default, bool):
        group.add_argument(flag, action="store_true", help=option.help)
        return
    shown = _shown_default(default) if default is not None else option.unset
    help = (
        option.help if shown is None else f"{option.help} (default: {shown}{'; ' + option.note if option.note else ''})"
    )
    kwargs = {k: v for k, v in (("type", option.type), ("choices", option.choices), ("metavar", option.metavar)) if v}
    group.add_argument(flag, help=help, **kwargs)


def train_parser(prog: str = "gorela train") -> argparse.ArgumentParser:
    r"""The parser of ``gorela train``: the presets (``--full``, ``--smoke``), every
    :class:`~pyg_gorela.training.TrainConfig` field of :func:`_train_options` (its flag, type and, in the help,
    the default of :data:`~pyg_gorela.training.SMALL`), the window options of ``--dataset commonroad`` and the
    switches of ``--no-...``. Every option's parsed default is :obj:`None` (not given): the preset
    gives the value (:func:`config_from_args`)."""
    from pyg_gorela.training.run import SMALL

    d = SMALL
    p = _Parser(
        prog=prog,
        description="Train a GoRela variant and print its validation "
        "metrics against constant velocity. Defaults: the small CPU run (HighwaySim, about 11 min on 2 CPU cores); "
        "--full: the paper's configuration; --smoke: 7 s (tests).",
    )
    size = p.add_mutually_exclusive_group()
    size.add_argument(
        "--full",
        action="store_true",
        help="the paper's configuration (hidden 128, 3 layers, all agents decoded, batch 64, 17 epochs, 60k/5k scenes)",
    )
    size.add_argument("--smoke", action="store_true", help="a 7-second run on 2 CPU cores, data included (CI)")
    options = _train_options()
    for name, option in options.items():
        _add_train_option(p, name, option, getattr(d, name))
        if name == "init_from":  # the windows' options next to the fine-tuning source that also gives them
            _add_window_options(p)
    low, high = d.scale_augment
    p.add_argument("--no-scale-augment", action="store_true", help=f"disable the {low:g}-{high:g} scale augmentation")
    p.add_argument("--no-baseline", action="store_true", help="skip the constant-velocity row")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (training and data generation)")
    p.add_argument("--debug", action="store_true", help="show the traceback of errors")
    return p


def _add_window_options(p: argparse.ArgumentParser) -> None:
    rec = p.add_argument_group(
        "recorded traffic (--dataset commonroad)",
        "The windows cut from each recording. Default: HighwaySim's (5 history steps at 0.1 s, 12 future steps "
        "at 0.5 s, every agent present at t = 0 scored) on 10 m lane nodes; --protocol-from (or --init-from) "
        "takes the steps, the scored rule, the lane spacing and the scene settings of a checkpoint; the options "
        "below override them.",
    )
    rec.add_argument("--protocol-from", metavar="CKPT", help="cut the windows of this checkpoint's protocol")
    rec.add_argument("--history-steps", type=_count, help="history steps, t = 0 included")
    rec.add_argument("--history-dt", type=_positive, metavar="SECONDS", help="seconds between history steps")
    rec.add_argument("--future-steps", type=_count, help="future steps")
    rec.add_argument("--future-dt", type=_positive, metavar="SECONDS", help="seconds between future steps")
    rec.add_argument(
        "--stride", type=_positive, metavar="SECONDS", help="seconds between consecutive windows (default: 1)"
    )
    rec.add_argument("--scored", choices=["full_window", "present"], help="which agents of a window are scored")
    rec.add_argument("--lane-spacing", type=_positive, metavar="METRES", help="lane node spacing (default: 10)")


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
    if args.dataset == "commonroad":
        changes["commonroad_kwargs"] = commonroad_settings(args)
        # every window of the folders unless capped
        changes.setdefault("num_train", None)
        changes.setdefault("num_val", None)
    cfg = dataclasses.replace(cfg, **changes)
    if args.full and "batch_size" not in changes:
        # the paper's 64 is the total batch: split it over the processes
        world = (cfg.devices if isinstance(cfg.devices, int) else 1) * cfg.num_nodes
        cfg = dataclasses.replace(cfg, batch_size=max(1, 64 // world))
    return cfg


#: ``gorela train`` options that describe the windows of --dataset commonroad.
_WINDOW_OPTIONS = (
    "protocol_from",
    "history_steps",
    "history_dt",
    "future_steps",
    "future_dt",
    "stride",
    "scored",
    "lane_spacing",
)
#: ``gorela train`` options of the model's hyper-parameters, which --init-from takes from its checkpoint.
_MODEL_OPTIONS = (
    "model",
    "hidden_channels",
    "num_layers",
    "decoder_layers",
    "pair_pose_displacement",
    "decoder_radius",
    "decoder_reach",
)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def commonroad_settings(args: argparse.Namespace) -> Dict[str, Any]:
    r"""The ``commonroad_kwargs`` of ``gorela train --dataset commonroad``: the windows and lane graph of
    --protocol-from (else --init-from, else HighwaySim's), overridden by the window options; the stride is
    --stride (default: 1 s)."""
    from pyg_gorela.datasets.protocol import ForecastProtocol
    from pyg_gorela.training.datamodule import COMMONROAD_DEFAULTS
    from pyg_gorela.training.evaluate_commonroad import scene_settings_from_checkpoint

    source = args.protocol_from or args.init_from
    if source is not None:
        flag = "--protocol-from" if args.protocol_from else "--init-from"
        protocol, spacing, scene_kwargs = scene_settings_from_checkpoint(_check_checkpoint(source, flag))
        fields = protocol.to_dict()
    else:
        fields, spacing, scene_kwargs = dict(COMMONROAD_DEFAULTS["protocol"]), COMMONROAD_DEFAULTS["spacing"], {}
    given = {
        "num_history": args.history_steps,
        "num_future": args.future_steps,
        "history_dt": args.history_dt,
        "future_dt": args.future_dt,
        "scored": args.scored,
    }
    fields.update({k: v for k, v in given.items() if v is not None})
    fields["stride"] = args.stride if args.stride is not None else 1.0
    try:
        protocol = ForecastProtocol(**fields)
    except ValueError as e:
        raise UsageError(f"train: the windows of --dataset commonroad: {e}") from e
    spacing = args.lane_spacing if args.lane_spacing is not None else spacing
    return {"protocol": protocol.to_dict(), "spacing": float(spacing), "scene_kwargs": scene_kwargs}


def _check_commonroad_root(root: Optional[str], splits: List[str], flag: str = "--root") -> None:
    r"""A :class:`UsageError` unless ``root/<split>/`` holds ``.xml`` files for every split."""
    layout = "the folder holding <split>/*.xml (CommonRoad scenarios)"
    if root is None:
        raise UsageError(f"--dataset commonroad needs --root: {layout}, e.g. DIR with DIR/train/ and DIR/val/")
    if not osp.isdir(root):
        raise UsageError(
            f"{flag} '{root}' {'is not a folder' if osp.exists(root) else 'does not exist'}: pass {layout}"
        )
    for split in splits:
        folder = osp.join(root, split)
        if not osp.isdir(folder):
            raise UsageError(
                f"{flag} '{root}' has no '{split}' folder: pass {layout}, or name the split folder with its "
                f"flag (--train-split, --val-split)"
            )
        if not any(f.endswith(".xml") for f in os.listdir(folder)):
            raise UsageError(f"{flag}: '{folder}' holds no .xml file: pass {layout}")


def _check_train_args(args: argparse.Namespace) -> None:
    r"""The mistakes :func:`train_main` finds before any slow work (data generation, training)."""
    if args.dataset != "commonroad":
        given = [_flag(k) for k in _WINDOW_OPTIONS if getattr(args, k) is not None]
        if given:
            raise UsageError(f"train: {', '.join(given)} describe(s) the windows of --dataset commonroad")
    if args.init_from is not None:
        _check_checkpoint(args.init_from, "--init-from")
        given = [_flag(k) for k in _MODEL_OPTIONS if getattr(args, k) is not None]
        if given:
            raise UsageError(
                f"train: --init-from takes the model and its hyper-parameters from the checkpoint: drop "
                f"{', '.join(given)}"
            )
    if args.dataset == "commonroad":
        _check_commonroad_root(args.root, [args.train_split or "train", args.val_split or "val"])
        if args.protocol_from is not None:
            _check_checkpoint(args.protocol_from, "--protocol-from")
    if args.dataset == "av2":
        _check_av2_root(args.root, [args.train_split or "train", args.val_split or "val"])
    elif args.root is not None and osp.exists(args.root) and not osp.isdir(args.root):
        raise UsageError(f"--root '{args.root}' is a file: pass a folder (HighwaySim is generated there)")
    from pyg_gorela.training.run import FULL, SMALL, SMOKE
    from pyg_gorela.training.run_checks import RunConfigError, check_run_folder

    out = args.out or (FULL if args.full else SMOKE if args.smoke else SMALL).out
    if args.resume is not None:
        if args.resume == "last":
            path = osp.join(out, "checkpoints", "last.ckpt")
            if not osp.isfile(path):
                raise UsageError(
                    f"--resume last: no checkpoint at '{path}' (no earlier run in --out '{out}'); "
                    f"drop --resume to start a new run"
                )
            _check_checkpoint(path, "--resume last")
        else:
            _check_checkpoint(args.resume, "--resume")
    try:
        check_run_folder(out, args.resume, args.overwrite)
    except RunConfigError as e:
        raise UsageError(str(e)) from e


def train_main(argv: Optional[List[str]] = None):
    _require_lightning()
    from pyg_gorela.training.run import train

    from pyg_gorela.training.datamodule import EmptySplitError
    from pyg_gorela.training.evaluate_checkpoint import CheckpointError
    from pyg_gorela.training.interrupt import TrainingInterrupted
    from pyg_gorela.training.run_checks import RunConfigError

    args = train_parser().parse_args(argv)
    _check_train_args(args)
    cfg = config_from_args(args)
    if cfg.init_from is not None:
        from pyg_gorela.training.run import make_datamodule, with_init_checkpoint

        steps = _check_checkpoint(cfg.init_from)["hyper_parameters"].get("num_future_steps")
        data_steps = make_datamodule(with_init_checkpoint(cfg)).num_future_steps
        if steps != data_steps:
            raise UsageError(
                f"--init-from: the checkpoint predicts {steps} future steps but the data has {data_steps}: "
                f"fine-tune on windows of its protocol (drop --future-steps, or pass --future-steps {steps})"
            )
    from pyg_gorela.training.datamodule import CommonRoadFolderError

    try:
        return train(cfg)
    except (RunConfigError, EmptySplitError, CheckpointError) as e:  # found before training starts
        raise UsageError(str(e)) from e
    except CommonRoadFolderError as e:  # no file of a folder gives a window of the protocol
        raise UsageError(f"train: {e}") from e
    except TrainingInterrupted as e:
        raise Stopped(str(e), e.exit_status, report=e.rank == 0) from e


def evaluate_main(argv: Optional[List[str]] = None):
    r"""``gorela evaluate CKPT``: the metrics table of a checkpoint (and constant velocity) on a split."""
    _require_lightning()
    p = _Parser(prog="gorela evaluate", description="Metrics of a checkpoint on a split.")
    p.add_argument("checkpoint", nargs="?", help="a checkpoint file (or --pretrained NAME)")
    p.add_argument("--pretrained", help="the pretrained weights shipped with the package: highway")
    p.add_argument(
        "--split",
        default="val",
        help="train, val or test (default: val); commonroad: any folder of --root holding *.xml",
    )
    p.add_argument(
        "--dataset",
        choices=["highway", "av2", "commonroad"],
        help="default: the checkpoint's; commonroad: ROOT/SPLIT/*.xml cut into windows of the checkpoint's protocol",
    )
    p.add_argument("--root", help="default: the checkpoint's")
    p.add_argument("--processed-root")
    p.add_argument(
        "--split-folder", help="av2, commonroad: the folder name of the split (default: the checkpoint's, or --split)"
    )
    p.add_argument("--num-scenes", type=_opt_count, help="scenes of the split (default: the checkpoint's)")
    p.add_argument(
        "--stride",
        type=_positive,
        metavar="SECONDS",
        help="commonroad: seconds between consecutive windows (default: the checkpoint's protocol; overlapping "
        "windows give many more scenes from short recordings)",
    )
    p.add_argument("--batch-size", type=_count, default=8)
    p.add_argument("--device", help=_DEVICE_HELP)
    p.add_argument("--json", help="also write the metrics to this JSON file")
    p.add_argument("--no-baseline", action="store_true")
    p.add_argument(
        "--bf16",
        action="store_true",
        help="run the model's weights in bfloat16 (geometry and "
        "outputs stay float32): faster inference on CPUs with AVX512-BF16 or AMX",
    )
    p.add_argument(
        "--invariance",
        action="store_true",
        help="also report how far each agent's forecast moves "
        "when every scene is rotated by 2 rad and shifted by (3, -7) km (modes matched as a set)",
    )
    p.add_argument("--debug", action="store_true", help="show the traceback of errors")
    args = p.parse_args(argv)
    _resolve_pretrained(args, "evaluate")
    args.device = _check_device(args.device, "evaluate")
    if args.json:
        _check_output_file(args.json, "--json")
    if args.dataset is not None:  # before the checkpoint is read
        _check_split(args.split, args.dataset)
    ckpt = _check_checkpoint(args.checkpoint)
    saved = dict(ckpt.get("datamodule_hyper_parameters", {}))
    if args.dataset is None:  # the checkpoint's own data
        _check_split(args.split, saved.get("dataset", "highway"))
    same_data = args.dataset is None or args.dataset == saved.get("dataset")
    if (args.dataset or saved.get("dataset")) == "av2":
        folder = args.split_folder or (saved.get(f"{args.split}_split") if same_data else None) or args.split
        if args.root is None and same_data and saved.get("root") is not None:
            _check_av2_root(saved["root"], [folder], flag="the checkpoint's --root")
        else:
            _check_av2_root(args.root, [folder])
    import torch

    if args.dataset == "commonroad":
        return _evaluate_commonroad(args)
    if args.stride is not None:
        raise UsageError("evaluate: --stride cuts the windows of --dataset commonroad")
    from pyg_gorela.training.evaluate_checkpoint import CheckpointError, evaluate_checkpoint

    try:
        rows, table = evaluate_checkpoint(
            args.checkpoint,
            split=args.split,
            dataset=args.dataset,
            root=args.root,
            processed_root=args.processed_root,
            split_folder=args.split_folder,
            num_scenes=args.num_scenes,
            batch_size=args.batch_size,
            baseline=not args.no_baseline,
            dtype=torch.bfloat16 if args.bf16 else None,
            invariance=args.invariance,
            device=args.device,
        )
    except CheckpointError as e:  # the checkpoint does not fit the data asked for
        raise UsageError(str(e)) from e
    print(table)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return rows


def _check_split(split: str, dataset: str) -> None:
    r"""A :class:`UsageError` unless ``split`` is one of the splits of ``dataset``: HighwaySim's and a checkpoint's
    are train, val and test; a CommonRoad split is any folder of ``--root``."""
    if dataset != "commonroad" and split not in ("train", "val", "test"):
        hint = " (an Argoverse 2 folder of another name: --split-folder)" if dataset == "av2" else ""
        raise UsageError(f"evaluate: --split must be train, val or test for --dataset {dataset}, got {split!r}{hint}")


def _require_commonroad() -> None:
    r"""Raises :class:`MissingExtraError` without commonroad-io (the ``commonroad`` extra): its writer writes
    CommonRoad files (reading needs no extra)."""
    try:
        import commonroad  # noqa: F401
    except ImportError as e:
        raise MissingExtraError(
            f"writing CommonRoad files needs commonroad-io, which is not installed "
            f"({e}): pip install 'pyg-gorela[commonroad]' (or pip install commonroad-io)"
        ) from e


def _evaluate_commonroad(args: argparse.Namespace):
    if args.root is None:
        raise UsageError("evaluate: --dataset commonroad needs --root, the folder holding <split>/*.xml")
    if args.bf16 or args.invariance or args.num_scenes is not None:
        raise UsageError("evaluate: --bf16, --invariance and --num-scenes are not supported with --dataset commonroad")
    from pyg_gorela.training.evaluate_commonroad import evaluate_commonroad

    try:
        rows, table, _ = evaluate_commonroad(
            args.checkpoint,
            args.root,
            split=args.split_folder or args.split,
            stride=args.stride,
            processed_root=args.processed_root,
            batch_size=args.batch_size,
            baseline=not args.no_baseline,
            device=args.device,
        )
    except (ValueError, FileNotFoundError) as e:  # no folder or scene, or a protocol the model does not predict
        raise UsageError(f"evaluate: {e}") from e
    print(table)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return rows


def export_main(argv: Optional[List[str]] = None):
    r"""``gorela export OUT_DIR --maps N``: HighwaySim maps with their traffic as CommonRoad XML files."""
    p = _Parser(
        prog="gorela export",
        description="Write HighwaySim maps and their simulated traffic (every "
        "step, all scenes of the map) as CommonRoad XML, one file per map.",
    )
    p.add_argument("out_dir")
    p.add_argument("--maps", type=_count, default=1, help="number of maps (default: 1)")
    p.add_argument("--seed", type=_number(int, low=0), default=0, help="HighwaySim seed (default: 0)")
    p.add_argument(
        "--split",
        default="test",
        choices=["train", "val", "test"],
        help="HighwaySim split whose maps are exported (default: test)",
    )
    p.add_argument("--debug", action="store_true", help="show the traceback of errors")
    args = p.parse_args(argv)
    if osp.exists(args.out_dir) and not osp.isdir(args.out_dir):
        raise UsageError(f"export: '{args.out_dir}' is a file: pass a folder for the XML files (OUT_DIR)")
    _require_commonroad()

    from pyg_gorela.datasets.commonroad_export import export_highway_sim

    out = []
    for i in range(args.maps):
        info = export_highway_sim(
            osp.join(args.out_dir, f"highway_sim_{args.split}_{i:04d}.xml"),
            seed=args.seed,
            split=args.split,
            map_index=i,
        )
        print(
            f"wrote {info['path']}: {info['num_lanes']} lanes, {info['num_vehicles']} vehicles, "
            f"{info['duration']:.1f} s"
        )
        out.append(info)
    return out


def _check_submission_protocol(path: str, ckpt: Dict[str, Any]) -> None:
    r"""A :class:`UsageError` unless the checkpoint forecasts AV2's 60 steps of 0.1 s (before any processing)."""
    from pyg_gorela.training.av2_submission import AV2_PRED_STEPS
    from pyg_gorela.training.datamodule import ForecastingDataModule

    steps = ckpt["hyper_parameters"].get("num_future_steps")
    saved = dict(ckpt.get("datamodule_hyper_parameters", {}))
    try:
        dm = ForecastingDataModule(**saved)
        dataset, dt = dm.dataset_name, dm.future_dt
    except (TypeError, ValueError):  # data settings of another version: the horizon alone decides
        dataset, dt = saved.get("dataset", "unknown"), 0.1
    if steps != AV2_PRED_STEPS or abs(dt - 0.1) > 1e-9:
        raise UsageError(
            f"submit: '{path}' forecasts {steps} steps of {dt:g} s on {dataset} scenes, an Argoverse 2 submission "
            f"needs {AV2_PRED_STEPS} steps of 0.1 s: pass a checkpoint trained with --dataset av2"
        )


def submit_main(argv: Optional[List[str]] = None):
    r"""``gorela submit CKPT --root AV2 --split test --output submission.parquet``."""
    _require_lightning()
    p = _Parser(
        prog="gorela submit",
        description="Write an Argoverse 2 leaderboard submission "
        "(one parquet, av2's ChallengeSubmission format) from a checkpoint.",
    )
    p.add_argument("checkpoint")
    p.add_argument("--root", required=True, help="folder holding <split>/<scenario_id>/")
    p.add_argument("--split", default="test", help="split folder (default: test)")
    p.add_argument("--processed-root")
    p.add_argument("--output", default="submission.parquet")
    p.add_argument(
        "--tracks",
        choices=["focal", "scored"],
        default="focal",
        help="focal: the single-agent leaderboard (default); scored: focal + scored tracks",
    )
    p.add_argument("--batch-size", type=_count, default=8)
    p.add_argument("--device", help=_DEVICE_HELP)
    p.add_argument("--debug", action="store_true", help="show the traceback of errors")
    args = p.parse_args(argv)
    device = _check_device(args.device, "submit")
    _check_submission_protocol(args.checkpoint, _check_checkpoint(args.checkpoint))
    _check_av2_root(args.root, [args.split])
    from pyg_gorela.training.av2_submission import submission_from_checkpoint

    path = submission_from_checkpoint(
        args.checkpoint,
        args.root,
        args.split,
        args.output,
        tracks=args.tracks,
        processed_root=args.processed_root,
        batch_size=args.batch_size,
        device=device,
    )
    print(f"wrote {path}")
    return path


def _stats_source(spec: str) -> Tuple[str, str, str]:
    r"""``(kind, root, split)`` of ``KIND:ROOT[:SPLIT]`` (``highway``, ``commonroad``, ``av2``) for ``gorela
    stats``, its split defaulted and its folders checked, so that a mistake in the second source is found
    before the first one is generated or processed."""
    kind, _, rest = spec.partition(":")
    root, _, split = rest.rpartition(":") if rest.count(":") else (rest, "", "")
    if kind not in ("highway", "commonroad", "av2") or not root:
        raise UsageError(
            f"stats: {spec!r} is not KIND:ROOT[:SPLIT] with KIND one of highway, commonroad, av2 "
            "(e.g. highway:data/highway_sim:val, commonroad:../shared/data/commonroad:us101)"
        )
    split = split or {"highway": "val", "commonroad": "test", "av2": "val"}[kind]
    if kind == "commonroad":
        split_dir = osp.join(osp.expanduser(root), split)
        if not osp.isdir(split_dir):
            raise UsageError(f"stats: {spec!r}: no folder '{split_dir}' of CommonRoad .xml files")
    elif kind == "av2":
        _check_av2_root(root, [split])
    return kind, root, split


def _stats_dataset(source: Tuple[str, str, str], num_scenes: int, stride: float, processed_root: Optional[str]):
    r"""The dataset of a checked ``gorela stats`` source (:func:`_stats_source`)."""
    kind, root, split = source
    if kind == "highway":
        from pyg_gorela.datasets import HighwaySim

        return HighwaySim(root, split, num_scenes=num_scenes, log=False)
    if kind == "commonroad":
        from dataclasses import replace

        from pyg_gorela.datasets import HIGHWAY_SIM_PROTOCOL, CommonRoad

        # HighwaySim's protocol and lane spacing, so that the two are compared on the same windows
        protocol = replace(HIGHWAY_SIM_PROTOCOL, stride=stride)
        return CommonRoad(root, split, protocol=protocol, spacing=10.0, processed_root=processed_root, log=False)
    from pyg_gorela.datasets import Argoverse2

    return Argoverse2(root, split, processed_root=processed_root, log=False)


def stats_main(argv: Optional[List[str]] = None):
    r"""``gorela stats A B``: the traffic statistics of two datasets side by side, with a distance each."""
    p = _Parser(
        prog="gorela stats",
        description="Traffic statistics (speed, acceleration, jerk, distance from the lane centre, headway, "
        "travel beyond constant speed (of all agents and of followers), yaw rate, history noise, lane changes, "
        "slow vehicles) of two datasets side by side, with one distance "
        "each: the 1-D Wasserstein distance over the second one's interquartile range.",
    )
    p.add_argument("first", help="KIND:ROOT[:SPLIT], e.g. highway:data/highway_sim:val")
    p.add_argument("reference", help="KIND:ROOT[:SPLIT], e.g. commonroad:../shared/data/commonroad:us101")
    p.add_argument("--num-scenes", type=_count, default=256, help="HighwaySim scenes (default: 256)")
    p.add_argument(
        "--stride", type=_number(float, low=0.0, low_open=True), default=1.0, help="CommonRoad window stride, s"
    )
    p.add_argument(
        "--processed-root", help="CommonRoad / AV2: where their processed scenes go (default: ROOT/processed)"
    )
    p.add_argument("--plot", help="also draw overlaid histograms into this image file (needs matplotlib)")
    p.add_argument("--json", help="also write both datasets' statistics and the distances to this JSON file")
    p.add_argument("--debug", action="store_true", help="show the traceback of errors")
    args = p.parse_args(argv)
    from pyg_gorela.datasets.statistics import compare_statistics, traffic_statistics

    for path in (args.plot, args.json):
        if path and not osp.isdir(osp.dirname(osp.abspath(path))):
            raise UsageError(f"stats: the folder of '{path}' does not exist")
    sources = [_stats_source(spec) for spec in (args.first, args.reference)]
    stats = []
    for spec, source in zip((args.first, args.reference), sources):
        try:
            dataset = _stats_dataset(source, args.num_scenes, args.stride, args.processed_root)
            stats.append(traffic_statistics(dataset))
        except (ValueError, FileNotFoundError) as e:
            raise UsageError(f"stats: {spec}: {e}") from e
    comparison = compare_statistics(*stats)
    names = (args.first, args.reference)
    print(comparison.table(names))
    if args.plot:
        comparison.plot(args.plot, names)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"first": stats[0].to_dict(), "reference": stats[1].to_dict(), "distance": comparison.distance},
                f,
                indent=1,
            )
    return comparison


def export_model_main(argv: Optional[List[str]] = None):
    r"""``gorela export-model (CKPT | --pretrained NAME) OUT.pt2``: the checkpoint's inference as a
    ``torch.export`` program (:func:`~pyg_gorela.models.export.export_gorela`), traced on a scene of its own
    data (the fullest of the first few of ``--split``)."""
    p = _Parser(
        prog="gorela export-model",
        description="Export a checkpoint's inference as a torch.export program that runs with torch alone "
        "(docs/deploy.md). Not to be confused with `gorela export`, which writes HighwaySim as CommonRoad XML.",
    )
    p.add_argument("checkpoint", nargs="?", help="a checkpoint file (or --pretrained NAME)")
    p.add_argument("output", help="the program file to write (.pt2)")
    p.add_argument("--pretrained", help="the pretrained weights shipped with the package: highway")
    p.add_argument("--root", help="the data root of an av2 or commonroad checkpoint (default: the checkpoint's)")
    p.add_argument("--processed-root", help="where processed scenes are cached")
    p.add_argument("--split", default="val", help="the split the example scene comes from (default: val)")
    p.add_argument("--debug", action="store_true", help="show the traceback of errors")
    args = p.parse_args(argv)
    _resolve_pretrained(args, "export-model")
    _check_output_file(args.output, "OUT.pt2")
    ckpt = _check_checkpoint(args.checkpoint)
    import time

    import torch

    from pyg_gorela.models.export import export_gorela
    from pyg_gorela.training.evaluate_checkpoint import datamodule_from_checkpoint, load_checkpoint

    model = load_checkpoint(ckpt).model
    highway = ckpt.get("datamodule_hyper_parameters", {}).get("dataset") == "highway"
    sizes = {f"num_{args.split}": 4} if highway else {}  # a few scenes are enough
    dm = datamodule_from_checkpoint(ckpt, root=args.root, processed_root=args.processed_root, **sizes)
    scenes = dm.eval_loader(args.split).dataset
    # the fullest scene: sizes of 0 or 1 in the example are fixed in the program
    example = max((scenes[i] for i in range(min(len(scenes), 8))), key=lambda d: int(d["agent"].predict.sum()))
    start = time.perf_counter()
    program = export_gorela(model, example)
    torch.export.save(program, args.output)
    print(
        f"wrote {args.output}: exported in {time.perf_counter() - start:.0f} s on a scene of "
        f"{example['agent'].num_nodes} agents and {example['lane'].num_nodes} lane nodes; run it with "
        f"torch.export.load(path).module()(pyg_gorela.models.export.program_inputs(model, scene))"
    )
    return program


COMMANDS = {
    "train": train_main,
    "evaluate": evaluate_main,
    "submit": submit_main,
    "export": export_main,
    "export-model": export_model_main,
    "stats": stats_main,
}


def main(argv: Optional[List[str]] = None) -> int:
    r"""The ``gorela`` entry point. Returns the exit status: 0, or 2 after printing a user mistake
    (:class:`UsageError`, a missing extra) as one line on stderr; ``--debug`` shows its traceback instead."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    if argv and argv[0] == "--debug":  # `gorela --debug CMD ...` as well as `gorela CMD ... --debug`
        argv = argv[1:] + ["--debug"]
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        return 0
    try:
        if argv[0] not in COMMANDS:
            close = difflib.get_close_matches(argv[0], list(COMMANDS), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise UsageError(
                f"unknown command '{argv[0]}'{hint}; the commands are {', '.join(COMMANDS)} (see 'gorela --help')"
            )
        COMMANDS[argv[0]](argv[1:])
    except (UsageError, MissingExtraError) as e:
        if debug:
            raise
        print(f"gorela: error: {e}", file=sys.stderr)
        return 2
    except Stopped as e:
        if e.report:
            print(f"gorela: {e}", file=sys.stderr)
        return e.status
    return 0


if __name__ == "__main__":
    sys.exit(main())
