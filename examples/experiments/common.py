"""Shared pieces of the experiment scripts: the run configuration, training a variant, and writing the
results folder and the docs page (every number and figure in docs/experiments/ comes from here)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import os.path as osp
import shlex
import sys
import time
from typing import Callable, Dict, Optional

import numpy as np

from pyg_gorela.datasets.highway_sim import SIMULATOR_VERSION
from pyg_gorela.metrics import ForecastMetrics
from pyg_gorela.training import SMALL, SMOKE, TrainConfig, evaluate, train
from pyg_gorela.training.evaluation import update_metrics
from pyg_gorela.training.datamodule import ForecastingDataModule
from pyg_gorela.training.evaluate_checkpoint import load_checkpoint, read_checkpoint

REPO = osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))
DOCS = osp.join(REPO, "docs")
#: The fixed validation set of every experiment: HighwaySim's validation split of this seed, the same for
#: every model and training seed (the splits never share a map), NUM_VAL scenes from NUM_VAL / 4 maps.
VAL_SEED = 1000
NUM_VAL = 256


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
    p.add_argument("--max-steps", type=int, default=None, help="optimiser steps per training run")


def base_config(args: argparse.Namespace) -> TrainConfig:
    """The main job's configuration (smoke / small / full) on the fixed validation set, changed by the
    command line's options."""
    from pyg_gorela.training import FULL

    cfg = SMOKE if args.smoke else FULL if args.full else SMALL
    if not args.smoke:
        cfg = dataclasses.replace(cfg, val_seed=VAL_SEED, num_val=max(cfg.num_val, NUM_VAL))
    changes = {
        k: getattr(args, k)
        for k in (
            "root",
            "max_epochs",
            "max_steps",
            "num_train",
            "num_val",
            "threads",
            "accelerator",
            "hidden_channels",
        )
        if getattr(args, k, None) is not None
    }
    return dataclasses.replace(cfg, compare_constant_velocity=False, progress=False, **changes)


def train_or_load(cfg: TrainConfig, model: str, seed: int, out: str, need_model: bool = True, **changes):
    """Trains ``model`` with ``seed`` into ``out``, or reuses that run if it already finished with the same
    configuration, or resumes it from its last epoch's checkpoint if it was interrupted (``started.json``
    records the configuration a run started with). Returns ``(torch model or None when not need_model,
    validation metrics)``."""
    cfg = dataclasses.replace(cfg, model=model, seed=seed, out=out, **changes)
    done = osp.join(out, "metrics.json")
    if osp.isfile(done) and _same_training(done, cfg):
        with open(done) as f:
            saved = json.load(f)
        return (load_checkpoint(saved["checkpoint"]).model if need_model else None), saved["metrics"]
    started, last = osp.join(out, "started.json"), osp.join(out, "checkpoints", "last.ckpt")
    if osp.isfile(started) and osp.isfile(last) and _same_training(started, cfg):
        record = started_record(out)
        # the interrupted piece's useful time ended with its last checkpoint
        record["earlier_seconds"] += max(0.0, osp.getmtime(last) - record["start"])
        cfg = dataclasses.replace(cfg, resume="last")
    else:  # the machine is probed once, when the run starts
        record = {"config": dataclasses.asdict(cfg), "earlier_seconds": 0.0, "machine": machine(torch_threads(cfg))}
        # a run of another configuration in the folder is replaced, not continued
        cfg = dataclasses.replace(cfg, overwrite=True)
    os.makedirs(out, exist_ok=True)
    with open(started, "w") as f:
        json.dump({**record, "start": time.time()}, f, indent=1, default=str)
    result = train(cfg, print_table=False)
    return (load_checkpoint(result.checkpoint).model if need_model else None), result.metrics


def steps_per_epoch(cfg: TrainConfig) -> int:
    """Optimiser steps of one epoch over the run's share of the training split."""
    return math.ceil(max(1, round(cfg.train_fraction * cfg.num_train)) / cfg.batch_size)


def training_steps(cfg: TrainConfig) -> int:
    """Optimiser steps a run of ``cfg`` takes (``max_steps``, or its epochs)."""
    return cfg.max_steps if cfg.max_steps > 0 else cfg.max_epochs * steps_per_epoch(cfg)


#: Options a reused run may differ in from the asking script's: how its budget is written (epochs or
#: steps, checked as the steps it took instead), how often it validated, and where it lives.
_BUDGET_OPTIONS = ("max_epochs", "max_steps", "val_every", "out", "model", "seed")


def finished_run(folder: str, model: str, seed: int, cfg: TrainConfig):
    """``(torch model, run folder)`` of the finished run ``<folder>/<model>_seed<seed>`` that another script
    (compare_models.py) trained, loaded from the checkpoint its metrics.json records. The folder is only
    read, never trained into. Raises ``FileNotFoundError`` if the run has not finished and ``ValueError`` if
    it is not the training ``cfg`` asks for: another option, another number of steps, or a share of the
    training split."""
    run = osp.join(folder, f"{model}_seed{seed}")
    done = osp.join(run, "metrics.json")
    if not osp.isfile(done):
        raise FileNotFoundError(f"{run} holds no finished run (no metrics.json): run compare_models.py first")
    with open(done) as f:
        saved = json.load(f)
    steps = _check_full_split_run(run, saved["config"], saved["global_step"], cfg)
    ckpt = read_checkpoint(saved["checkpoint"])
    if ckpt.get("global_step") != steps:
        raise ValueError(f"{saved['checkpoint']} is no longer the {steps}-step checkpoint {done} records")
    return load_checkpoint(ckpt).model, run


def full_split_record(folder: str, model: str, seed: int, cfg: TrainConfig) -> dict:
    """The :func:`run_record` of compare_models.py's finished run of ``model`` and ``seed``: ``folder`` is
    either its records folder (``<folder>/<model>_seed<seed>.json``) or its results folder (the run is
    then scored from its checkpoint, see :func:`finished_run`). Raises as :func:`finished_run` if it is not
    the full-split training ``cfg`` asks for."""
    path = osp.join(folder, f"{model}_seed{seed}.json")
    if osp.isfile(path):
        with open(path) as f:
            record = json.load(f)
        _check_data_version(path, record)
        _check_full_split_run(path, record["config"], record["global_step"], cfg, _LOCATION_OPTIONS)
        return record
    net, run = finished_run(folder, model, seed, cfg)
    return {
        "names": METRIC_NAMES,
        "val_states": val_states(net, cfg, osp.join(run, "val_states.json")).tolist(),
        "minutes": run_minutes(run),
        "machine": started_record(run).get("machine"),
    }


def _check_full_split_run(what: str, recorded: dict, global_step: int, cfg: TrainConfig, may_differ=()) -> int:
    """Checks that a run (its recorded configuration and steps) is the training ``cfg`` asks for on the whole
    training split, whatever ``cfg``'s own share and however its budget was written (and whatever the
    options ``may_differ``); returns the steps."""
    full = dataclasses.replace(cfg, train_fraction=1.0)
    return _check_training(what, recorded, global_step, full, may_differ=_BUDGET_OPTIONS + tuple(may_differ))


def _check_training(what: str, recorded: dict, global_step: int, cfg: TrainConfig, may_differ: tuple) -> int:
    """Raises ``ValueError`` naming ``what`` unless the run it records (configuration ``recorded``,
    ``global_step`` steps) trained what ``cfg`` asks for: the same options but ``may_differ`` (and the
    speed-only ones), and as many steps; returns the steps."""
    current, recorded = _as_json(cfg), _with_defaults(recorded)
    other = sorted(k for k in _what_is_trained(current) if k not in may_differ and recorded.get(k) != current[k])
    if other:
        raise ValueError(f"{what} trained with other options than asked: {other}")
    steps = training_steps(cfg)
    if global_step != steps:
        asked = "the whole split" if cfg.train_fraction == 1 else f"{100 * cfg.train_fraction:g} % of it"
        raise ValueError(
            f"{what} is a {global_step}-step run on {100 * recorded['train_fraction']:g} % of the training "
            f"split, not a {steps}-step run on {asked}"
        )
    return steps


def _check_data_version(what: str, record: dict) -> None:
    """Raises ``ValueError`` naming ``what`` unless the record was trained and scored on this HighwaySim
    version: the experiments' options name the scenes' seeds and sizes, not the traffic a version draws."""
    version = record.get("highway_sim_version")
    if version != SIMULATOR_VERSION:
        written = (
            "records no HighwaySim version (written before version 4)"
            if version is None
            else f"was written on HighwaySim version {version}"
        )
        raise ValueError(f"{what} {written}, not on version {SIMULATOR_VERSION}: rerun it into a new records folder")


#: Options that say where a run's data and files live, not what it trains (HighwaySim is its seeds and sizes).
_LOCATION_OPTIONS = ("out", "root")


def run_record(
    cfg: TrainConfig,
    model: str,
    seed: int,
    run: str,
    records: Optional[str] = None,
    more: Optional[Callable] = None,
    **changes,
) -> dict:
    """The record of ``model`` trained with ``seed`` (and ``changes``) in the run folder ``run``: what the
    experiment pages need from a finished run, as a small JSON file ``<records>/<basename of run>.json``
    (the configuration, ``global_step``, ``minutes``, ``parameters``, the ``machine`` it trained on, the
    per-batch ``val_states`` of :func:`val_states`, and what ``more(torch model, run)`` adds).

    A record that holds this training is used as is: nothing is trained or loaded, so a comparison longer
    than one session resumes from a fresh clone whose records folder is committed (checkpoints are not).
    Otherwise the run is trained (or reused, or resumed, see :func:`train_or_load`) and its record written
    when ``records`` is given. A record of another training raises ``ValueError``: records are not written
    over."""
    run_cfg = dataclasses.replace(cfg, model=model, seed=seed, out=run, **changes)
    path = None if records is None else osp.join(records, osp.basename(osp.normpath(run)) + ".json")
    if path is not None and osp.isfile(path):
        with open(path) as f:
            record = json.load(f)
        _check_data_version(path, record)
        _check_training(path, record["config"], record["global_step"], run_cfg, may_differ=_LOCATION_OPTIONS)
        return record
    net, _ = train_or_load(cfg, model, seed, run, **changes)
    with open(osp.join(run, "metrics.json")) as f:
        saved = json.load(f)
    started = started_record(run)
    record = {
        "config": saved["config"],
        "global_step": saved["global_step"],
        "minutes": run_minutes(run),
        "highway_sim_version": SIMULATOR_VERSION,
        "parameters": parameter_count(net),
        # runs trained before machines were recorded: the machine that records them
        "machine": started.get("machine") or machine(torch_threads(run_cfg)),
        "names": METRIC_NAMES,
        "val_states": val_states(net, cfg, osp.join(run, "val_states.json")).tolist(),
        **(more(net, run) if more is not None else {}),
    }
    if path is not None:
        os.makedirs(records, exist_ok=True)
        with open(path, "w") as f:
            json.dump(record, f, default=str)
            f.write("\n")
    return record


def machines_note(machines: list) -> str:
    """A sentence on the machines that the runs' minutes were measured on (their records' ``machine``)."""
    if not machines:
        return ""
    by_cpu = {}
    for m in machines:
        by_cpu.setdefault((m["cpu"], m["threads"]), []).append(m["gemm_gmacs"])
    parts = [
        f"{len(g)} on {cpu} at {threads} thread{'s' if threads > 1 else ''} (float32 GEMM "
        + (f"{min(g):g}-{max(g):g}" if min(g) != max(g) else f"{g[0]:g}")
        + " GMAC/s)"
        for (cpu, threads), g in sorted(by_cpu.items())
    ]
    return f"Training minutes (wall clock, pauses included) of the {len(machines)} runs: " + "; ".join(parts) + "."


def minutes_cell(minutes: list, machines: list) -> str:
    """Each run's training minutes with, in brackets, the float32 GEMM speed (GMAC/s) of the machine it
    trained on (its record's ``machine``; none for a run without one): minutes compare only at like speeds."""
    return ", ".join(f"{t:.1f}" + (f" ({m['gemm_gmacs']:.0f})" if m else "") for t, m in zip(minutes, machines))


def torch_threads(cfg: TrainConfig) -> int:
    import torch

    return cfg.threads or torch.get_num_threads()


def machine(threads: int) -> dict:
    """Which machine a run's minutes were measured on: its CPU, the run's torch threads, and the float32
    GEMM speed at those threads now (``benchmarks/bench_support.gemm_gmacs``; the machines these runs share
    differ by several times in it)."""
    import platform

    import torch

    if osp.join(REPO, "benchmarks") not in sys.path:
        sys.path.insert(0, osp.join(REPO, "benchmarks"))
    from bench_support import gemm_gmacs

    cpu = platform.processor() or platform.machine()
    if osp.isfile("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        cpu = names[0] if names else cpu
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        gmacs = gemm_gmacs(repeats=10)
    finally:
        torch.set_num_threads(before)
    return {"cpu": cpu, "threads": threads, "gemm_gmacs": round(gmacs, 1)}


def trained_model(cfg: TrainConfig, model: str, seed: int, out: str, reuse: Optional[str] = None):
    """The torch model of ``model`` trained with ``seed``: compare_models.py's finished run in the folder
    ``reuse`` when given (see :func:`finished_run`), otherwise trained (or reused) in ``out``."""
    if reuse:
        return finished_run(reuse, model, seed, cfg)[0]
    return train_or_load(cfg, model, seed, osp.join(out, f"{model}_seed{seed}"))[0]


def _same_training(record: str, cfg: TrainConfig) -> bool:
    """Whether the JSON file ``record`` holds the configuration of a run that trains what ``cfg`` does."""
    with open(record) as f:
        saved = json.load(f).get("config", {})
    return _what_is_trained(_with_defaults(saved)) == _what_is_trained(_as_json(cfg))


def _as_json(cfg: TrainConfig) -> dict:
    """``cfg`` as its run records write it."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def _with_defaults(recorded: dict) -> dict:
    """A run record's configuration, with the options added since that run at their defaults (a new option
    must not orphan old runs)."""
    # decoder_layers was num_layers before it was an option of its own; runs from before the PairPose option
    # had the paper's
    before = {"decoder_layers": recorded.get("num_layers"), "pair_pose_displacement": "polar"}
    return {**_as_json(TrainConfig()), **before, **recorded}


def paper_verdict(paper_difference: float, low: float, high: float) -> str:
    """Whether a measured difference to GoRela (its interval ``low``-``high``) shows the paper's finding
    (``paper_difference``, the same variant's difference in the paper): the sign of the paper's difference
    against an interval that excludes 0, or "not resolved" where the interval holds 0."""
    if paper_difference == 0:
        return "equal, as in the paper" if low == high == 0 else "the paper has them equal"
    if low > 0 if paper_difference > 0 else high < 0:
        return "reproduced"
    if high < 0 if paper_difference > 0 else low > 0:
        return "**the opposite**"
    return "not resolved (the interval holds 0)"


#: Options that change how fast a run goes, not what it trains: a finished run is reused whatever they were.
SPEED_ONLY_OPTIONS = ("threads", "progress", "resume", "overwrite")


def _what_is_trained(config: dict) -> dict:
    return {k: v for k, v in config.items() if k not in SPEED_ONLY_OPTIONS}


def run_minutes(out: str) -> float:
    """Minutes a finished training run took (data, fit and its final validation; the pieces of a resumed
    run added up), from its metrics.json and started.json."""
    with open(osp.join(out, "metrics.json")) as f:
        seconds = json.load(f)["seconds"]["total"]
    return (seconds + started_record(out).get("earlier_seconds", 0.0)) / 60


def started_record(run: str) -> dict:
    """What a run's started.json records (its configuration, machine and earlier pieces' seconds; see
    :func:`train_or_load`), or ``{}`` for a run without one."""
    path = osp.join(run, "started.json")
    if not osp.isfile(path):
        return {}
    with open(path) as f:
        return json.load(f)


def parameter_count(model) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def val_states(model, cfg: TrainConfig, path: str) -> np.ndarray:
    """``[batches, metrics + 1]`` summed per-agent metrics and agent counts of ``model`` on each batch of the
    validation split, in the split's fixed order (so two models' rows are paired), cached in the JSON file
    ``path``; the columns follow ``ForecastMetrics.names`` plus the count."""
    if osp.isfile(path):
        with open(path) as f:
            cached = json.load(f)
        return aligned_states(cached["states"], cached["names"])
    states = batch_states(model, cfg)
    with open(path, "w") as f:
        json.dump({"names": METRIC_NAMES, "states": states.tolist()}, f)
    return states


def batch_states(model, cfg: TrainConfig, transform=None) -> np.ndarray:
    """The rows of :func:`val_states`, computed."""
    import torch

    dm = datamodule(cfg)
    rows = []
    was_training = getattr(model, "training", False)
    if hasattr(model, "eval"):
        model.eval()
    with torch.no_grad():
        for batch in dm.eval_loader("val"):
            if transform is not None:
                batch = transform(batch)
            metrics = ForecastMetrics(along_cross_track=dm.along_cross_track, dist_sync=False)
            update_metrics(metrics, model(batch), batch)
            rows.append(metrics.state().numpy())
    if was_training:
        model.train()
    return np.stack(rows)


#: Column names of :func:`val_states` (HighwaySim: K = 1, 6 with along- and cross-track errors).
METRIC_NAMES = ForecastMetrics(along_cross_track=True).names


def aligned_states(states, names) -> np.ndarray:
    """``states`` (``[batches, len(names) + 1]``: the metrics ``names`` and the agent count) with the columns of
    :data:`METRIC_NAMES`, so that records written when the library computed other metrics read alike; a
    metric that ``names`` lacks is NaN."""
    states = np.asarray(states, dtype=np.float64)
    names = list(names)
    if states.ndim != 2 or states.shape[1] != len(names) + 1:
        raise ValueError(f"states of shape {list(states.shape)} do not hold the {len(names)} metrics named and a count")
    out = np.full((states.shape[0], len(METRIC_NAMES) + 1), np.nan)
    for j, name in enumerate(METRIC_NAMES):
        if name in names:
            out[:, j] = states[:, names.index(name)]
    out[:, -1] = states[:, -1]
    return out


def record_states(record: dict, key: str = "val_states") -> np.ndarray:
    """A run record's per-batch ``key`` states in the columns of :data:`METRIC_NAMES` (see
    :func:`aligned_states`)."""
    return aligned_states(record[key], record["names"])


def paired_difference(
    variant: list,
    reference: list,
    metric: str = "brier_minFDE_6",
    level: float = 0.9,
    resamples: int = 2000,
    seed: int = 0,
) -> tuple:
    """``(difference, low, high)``: the mean over seeds of ``metric(variant) - metric(reference)`` on the
    fixed validation set, paired by seed (run ``i`` of both lists used the same training seed) and by
    validation batch, with a ``level`` bootstrap interval that resamples both the seeds and the validation
    batches (seeded: the same runs print the same interval), so that it covers the spread of training seeds
    and of the scenes alike."""
    if len(variant) != len(reference) or not variant:
        raise ValueError(f"need the same number (>= 1) of runs of both models, got {len(variant)} and {len(reference)}")
    col = METRIC_NAMES.index(metric)
    a, b = np.stack(variant), np.stack(reference)  # [seeds, batches, metrics + 1]

    def diff(seeds, batches):
        sa, sb = a[seeds][:, batches], b[seeds][:, batches]
        return float(np.mean(sa[..., col].sum(1) / sa[..., -1].sum(1) - sb[..., col].sum(1) / sb[..., -1].sum(1)))

    rng = np.random.default_rng(seed)
    num_seeds, num_batches = a.shape[0], a.shape[1]
    boot = np.sort(
        [
            diff(rng.integers(0, num_seeds, num_seeds), rng.integers(0, num_batches, num_batches))
            for _ in range(resamples)
        ]
    )
    tail = int(round((1 - level) / 2 * resamples))
    return diff(np.arange(num_seeds), np.arange(num_batches)), float(boot[tail]), float(boot[resamples - 1 - tail])


def learning_curve(out: str, steps_per_epoch: int, total_steps: int, metric: str = "brier_minFDE_6") -> list:
    """``[(step, value)]`` of ``val/<metric>`` from a run folder's CSV logs (every version, so resumed runs
    count): each validation at the end of an epoch placed at that epoch's last step (the final validation of
    the finished run is the last point), sorted by step."""
    import csv
    import glob

    points = {}
    paths = glob.glob(osp.join(out, "logs", "version_*", "metrics.csv"))
    # in the order the versions were written (version_10 after version_9): a later one overrides
    for path in sorted(paths, key=lambda p: int(osp.basename(osp.dirname(p)).split("_")[1])):
        with open(path) as f:
            for row in csv.DictReader(f):
                value = row.get(f"val/{metric}")
                if value not in (None, ""):
                    points[min(total_steps, (int(row["epoch"]) + 1) * steps_per_epoch)] = float(value)
    return sorted(points.items())


def datamodule(cfg: TrainConfig) -> ForecastingDataModule:
    from pyg_gorela.training.run import make_datamodule

    return make_datamodule(cfg)


def protocol(cfg: TrainConfig) -> tuple:
    """``(num_future_steps, future_dt, history_dt)`` of the configuration's data."""
    dm = datamodule(cfg)
    return dm.num_future_steps, dm.future_dt, dm.history_dt


def constant_velocity_metrics(cfg: TrainConfig, loader, transform=None) -> Dict[str, float]:
    from pyg_gorela.training import build_model

    dm = datamodule(cfg)
    cv = build_model("constant_velocity", *protocol(cfg))
    return evaluate(cv, loader, along_cross_track=dm.along_cross_track, transform=transform)


def metrics_of(states: np.ndarray) -> Dict[str, float]:
    """Dataset averages of :func:`val_states` rows (as ``ForecastMetrics.compute``)."""
    total = states.sum(0)
    return {**dict(zip(METRIC_NAMES, (total[:-1] / total[-1]).tolist())), "num_agents": float(total[-1])}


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
    copies = "whole map" if cfg.decoder_radius is None else f"{cfg.decoder_radius:g} m"
    if cfg.decoder_reach is not None:
        copies += f" and reachable in {cfg.decoder_reach:g} s"
    budget = f"{cfg.max_steps} steps" if cfg.max_steps and cfg.max_steps > 0 else f"{cfg.max_epochs} epochs"
    schedule = (
        f"StepLR({cfg.lr_step_size} epochs, {cfg.lr_gamma:g})"
        if cfg.lr_step_size
        else f"x{cfg.lr_gamma:g} at {cfg.lr_decay_at:.0%} of the steps"
        if cfg.lr_schedule == "step"
        else f"cosine to x{cfg.lr_gamma:g}"
    )
    val = f"validation seed {cfg.val_seed}" if cfg.val_seed is not None else "validation seed = training seed"
    return (
        f"HighwaySim {cfg.num_train} train / {cfg.num_val} val scenes ({val}); hidden {cfg.hidden_channels}, "
        f"{cfg.num_layers} layers per stack ({cfg.decoder_layers} in the goal decoder), PairPose "
        f"{cfg.pair_pose_displacement}, {agents} decoded agents per training scene, decoder map copies "
        f"{copies}, batch {cfg.batch_size}, {budget}, Adam {cfg.lr:g} + {schedule}, scale augmentation "
        f"{cfg.scale_augment}{extra}"
    )


def write_results(
    out: str,
    name: str,
    table: str,
    data: dict,
    figure: Optional[str],
    title: str,
    intro: str,
    cfg: TrainConfig,
    docs: bool,
    scale_note: str = "",
) -> None:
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
    lines = [
        f"# {title}",
        "",
        intro,
        "",
        "## Result",
        "",
        f"Data: HighwaySim version {SIMULATOR_VERSION}. Scale: {scale_label(cfg)}."
        + (f" {scale_note}" if scale_note else ""),
        "",
        table,
        "",
    ]
    if img:
        lines += [f"![{title}](../img/{img})", ""]
    lines += [
        "Produced by (this page, its table and its figure are written by the script):",
        "",
        "```bash",
        command_line(),
        "```",
        "",
        "Metrics in metres (MR: miss rate at 2 m; brier-minFDE adds (1 - p)^2 of the best mode), on the "
        "validation split, in the scene frame, over every predicted agent.",
        "",
    ]
    with open(osp.join(DOCS, "experiments", f"{name}.md"), "w") as f:
        f.write("\n".join(lines))
