"""Sim to real: a HighwaySim checkpoint, a model trained on recordings only, and the checkpoint fine-tuned on
recordings, on recorded US-101 traffic (CommonRoad files), each beside constant velocity and constant velocity
along the lane, with bootstrap intervals over recordings and windows.

The recordings are split by file, leave-one-recording-out: every file is scored once, by models trained on
the other files (never on windows of the file itself). Each run writes its checkpoint (under --out) and a
small JSON record (under --records); a rerun skips what its records hold, and --docs writes
docs/experiments/sim_to_real.md from the records alone.

    python examples/experiments/sim_to_real.py --checkpoint runs/gorela/checkpoints/last.ckpt
    python examples/experiments/sim_to_real.py --docs          # the page from the records, no training
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import os.path as osp
import sys

sys.path.insert(0, osp.dirname(osp.abspath(__file__)))

import numpy as np  # noqa: E402

from common import REPO, run_minutes, train_or_load  # noqa: E402

from pyg_gorela.datasets.highway_sim import SIMULATOR_VERSION  # noqa: E402
from pyg_gorela.training import SMALL, TrainConfig  # noqa: E402
from pyg_gorela.training.evaluate_checkpoint import read_checkpoint  # noqa: E402
from pyg_gorela.training.run import with_init_checkpoint  # noqa: E402
from pyg_gorela.training.evaluate_commonroad import (  # noqa: E402
    DIFFERENCE_COLUMNS,
    commonroad_agent_errors,
    scene_settings_from_checkpoint,
)
from pyg_gorela.training.evaluation import (  # noqa: E402
    HIGHWAY_TABLE_COLUMNS,
    AgentErrors,
    bootstrap_difference,
    difference_table,
    metrics_table,
    speed_table,
)

DATA = osp.join(REPO, "..", "shared", "data", "commonroad", "us101")
RECORDS = osp.join(REPO, "docs", "experiments", "runs", "sim_to_real")
PAGE = osp.join(REPO, "docs", "experiments", "sim_to_real.md")
#: The rows of the page, in order: what each model is.
LABELS = {
    "highway_only": "HighwaySim only",
    "recordings_only": "recordings only",
    "finetuned": "HighwaySim, then fine-tuned on recordings",
    "constant_velocity": "constant velocity",
    "constant_velocity_lane": "constant velocity along the lane",
}
TRAINED = ("recordings_only", "finetuned")
BASELINES = ("constant_velocity", "constant_velocity_lane")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", help="the HighwaySim checkpoint (the main job's: runs/gorela/checkpoints/last.ckpt)")
    p.add_argument("--data", default=DATA, help="folder of the CommonRoad XML recordings (default: %(default)s)")
    p.add_argument("--out", default=osp.join("results", "sim_to_real"), help="runs, checkpoints and split folders")
    p.add_argument("--records", default=RECORDS, help="the runs' JSON records (default: %(default)s)")
    p.add_argument("--page", default=PAGE, help="the page --docs writes (default: %(default)s)")
    p.add_argument("--docs", action="store_true", help="write the page from the records (nothing is trained)")
    p.add_argument("--held-out", nargs="+", help="score only these files (default: every file, one fold each)")
    p.add_argument("--steps", type=int, default=150, help="optimiser steps of each training run (default: 150)")
    p.add_argument("--batch-size", type=int, default=4, help="windows per batch (default: 4)")
    p.add_argument("--lr", type=float, default=5e-4, help="Adam rate of the recordings-only runs (default: 5e-4)")
    p.add_argument("--finetune-lr", type=float, default=2e-4, help="Adam rate of fine-tuning (default: 2e-4)")
    p.add_argument("--train-stride", type=float, default=0.5, help="seconds between training windows (default: 0.5)")
    p.add_argument("--stride", type=float, default=1.0, help="seconds between scored windows (default: 1)")
    p.add_argument("--smoke", action="store_true", help="2 steps per run, 200 resamples: seconds (CI)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples (default: 2000)")
    return p


# --- records -------------------------------------------------------------------------------------
def sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_record(path: str, config: dict):
    """The record at ``path`` if it holds the run ``config`` describes, else ``None`` (a record of another
    configuration, e.g. of an earlier checkpoint, is run again and replaced)."""
    if not osp.isfile(path):
        return None
    with open(path) as f:
        record = json.load(f)
    if record.get("config") != config:
        print(f"{path} records another configuration: running it again", flush=True)
        return None
    return record


def rounded(errors: AgentErrors) -> dict:
    """Per-agent errors as JSON, to 0.1 mm: the records stay small."""
    d = errors.to_dict()
    d["values"] = {k: np.round(v, 4).tolist() for k, v in errors.values.items()}
    d["speed"] = np.round(errors.speed, 4).tolist()
    return d


def write_record(path: str, record: dict) -> None:
    os.makedirs(osp.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(record, f)
        f.write("\n")
    os.replace(tmp, path)


# --- folders -------------------------------------------------------------------------------------
def link_folder(folder: str, files: list) -> None:
    """``folder`` holding symbolic links to exactly ``files`` (the recordings are never copied)."""
    os.makedirs(folder, exist_ok=True)
    for name in os.listdir(folder):
        if name not in {osp.basename(f) for f in files}:
            os.remove(osp.join(folder, name))
    for f in files:
        link = osp.join(folder, osp.basename(f))
        if not osp.lexists(link):
            os.symlink(osp.abspath(f), link)


def fold_root(out: str, held_out: str, files: list) -> str:
    """``out/folds/<held-out stem>/`` with ``train/`` (the other files) and ``val/`` (the held-out one)."""
    root = osp.join(out, "folds", osp.splitext(held_out)[0])
    link_folder(osp.join(root, "train"), [f for f in files if osp.basename(f) != held_out])
    link_folder(osp.join(root, "val"), [f for f in files if osp.basename(f) == held_out])
    return root


# --- runs ----------------------------------------------------------------------------------------
def checkpoint_summary(path: str) -> dict:
    """What the page says about the HighwaySim checkpoint: its file, steps and data."""
    ckpt = read_checkpoint(path)
    hp, dm = ckpt["hyper_parameters"], ckpt.get("datamodule_hyper_parameters", {})
    return {
        "file": osp.basename(path),
        "sha256": sha256(path),
        "global_step": int(ckpt.get("global_step", 0)),
        "model": hp["model"],
        "hidden_channels": (hp.get("model_kwargs") or {}).get("hidden_channels"),
        "dataset": dm.get("dataset", "highway"),
        "num_train": dm.get("num_train"),
        # the checkpoint does not record it: the version of the code that scores it, which trained it
        "simulator_version": SIMULATOR_VERSION,
    }


def highway_only(args, summary: dict, files: list) -> dict:
    """The HighwaySim checkpoint and both baselines on every recording (nothing is trained)."""
    config = {"checkpoint": summary["sha256"], "stride": args.stride, "files": [osp.basename(f) for f in files]}
    path = osp.join(args.records, "highway_only.json")
    record = load_record(path, config)
    if record is None:
        root = osp.join(args.out, "all")
        link_folder(osp.join(root, "test"), files)
        errors, ds = commonroad_agent_errors(
            args.checkpoint, root, "test", stride=args.stride, processed_root=osp.join(args.out, "processed")
        )
        names = list(errors)
        record = {
            "config": config,
            "checkpoint": summary,
            "protocol": ds.protocol.to_dict(),
            "windows": {f: int(r["scenes"]) for f, r in ds.records.items()},
            "durations": {f: r["duration"] for f, r in ds.records.items()},
            "skipped": ds.skipped,
            "errors": {"highway_only": rounded(errors[names[0]]), **{b: rounded(errors[b]) for b in BASELINES}},
        }
        write_record(path, record)
    return record


def train_config(args, kind: str, root: str, summary: dict) -> TrainConfig:
    """The training run of ``kind`` on the fold ``root``: the HighwaySim checkpoint's model and windows (its
    protocol, lane spacing and scene settings; windows ``--train-stride`` apart), a budget of ``--steps``."""
    protocol, spacing, scene_kwargs = scene_settings_from_checkpoint(read_checkpoint(args.checkpoint))
    # the checkpoint's model for both kinds (as the fine-tuning run records it), its weights for one
    model = with_init_checkpoint(dataclasses.replace(SMALL, init_from=osp.abspath(args.checkpoint)))
    return dataclasses.replace(
        model,
        dataset="commonroad",
        root=root,
        processed_root=osp.join(args.out, "processed"),
        commonroad_kwargs={
            "protocol": dataclasses.replace(protocol, stride=args.train_stride).to_dict(),
            "spacing": spacing,
            "scene_kwargs": scene_kwargs,
        },
        num_train=None,
        num_val=None,
        batch_size=args.batch_size,
        max_epochs=10**6,
        max_steps=args.steps,
        lr=args.finetune_lr if kind == "finetuned" else args.lr,
        init_from=osp.abspath(args.checkpoint) if kind == "finetuned" else None,
        threads=args.threads,
        compare_constant_velocity=False,
        progress=False,
    )


def trained_run(args, kind: str, held_out: str, files: list, summary: dict) -> dict:
    """Train ``kind`` on every file but ``held_out`` (or reuse its run) and score it on ``held_out``."""
    stem = osp.splitext(held_out)[0]
    config = {
        "kind": kind,
        "checkpoint": summary["sha256"],
        "held_out": held_out,
        "train_files": sorted(osp.basename(f) for f in files if osp.basename(f) != held_out),
        "steps": args.steps,
        "batch_size": args.batch_size,
        "lr": args.finetune_lr if kind == "finetuned" else args.lr,
        "train_stride": args.train_stride,
        "stride": args.stride,
        "seed": args.seed,
    }
    path = osp.join(args.records, f"{kind}__{stem}.json")
    record = load_record(path, config)
    if record is not None:
        return record
    root = fold_root(args.out, held_out, files)
    cfg = train_config(args, kind, root, summary)
    run = osp.join(args.out, "runs", f"{kind}__{stem}")
    print(f"training {kind} without {held_out} ({args.steps} steps) in {run}", flush=True)
    train_or_load(cfg, cfg.model, args.seed, run, need_model=False)
    with open(osp.join(run, "metrics.json")) as f:
        saved = json.load(f)
    errors, _ = commonroad_agent_errors(
        saved["checkpoint"], root, "val", stride=args.stride, baselines=(), processed_root=cfg.processed_root
    )
    from pyg_gorela.training.run import make_datamodule

    train_windows = len(make_datamodule(cfg).make_dataset("train", log=False))
    record = {
        "config": config,
        "global_step": saved["global_step"],
        "minutes": run_minutes(run),
        "train_windows": train_windows,
        "errors": rounded(next(iter(errors.values()))),
    }
    write_record(path, record)
    return record


# --- the page ------------------------------------------------------------------------------------
def aligned(errors: AgentErrors, reference: AgentErrors) -> AgentErrors:
    """``errors`` reordered to the agents of ``reference`` (the same windows and agents, pooled over folds)."""
    key = {(w, int(a)): i for i, (w, a) in enumerate(zip(errors.window, errors.agent))}
    want = [(w, int(a)) for w, a in zip(reference.window, reference.agent)]
    missing = [k for k in want if k not in key]
    if missing or len(key) != len(want):
        raise ValueError(f"the folds' scored agents are not those of the recordings ({len(missing)} missing)")
    order = np.asarray([key[k] for k in want])
    return errors.select(order)


def tables(highway: dict, runs: dict, resamples: int) -> tuple:
    """``(results section, numbers)`` of the page from the records."""
    held = sorted(runs["recordings_only"])
    ref = {k: AgentErrors.from_dict(v) for k, v in highway["errors"].items()}
    keep = np.isin(ref["highway_only"].recording, held)
    errors = {"highway_only": ref["highway_only"].select(keep)}
    for kind in TRAINED:
        pooled = AgentErrors.concat([AgentErrors.from_dict(runs[kind][f]["errors"]) for f in held])
        errors[kind] = aligned(pooled, errors["highway_only"])
    for b in BASELINES:
        errors[b] = ref[b].select(keep)
    named = {LABELS[k]: v for k, v in errors.items()}
    rows = {name: e.means() for name, e in named.items()}
    main = metrics_table(rows, HIGHWAY_TABLE_COLUMNS)
    pairs = [(LABELS[m], LABELS[b]) for m in ("highway_only", *TRAINED) for b in BASELINES]
    pairs += [(LABELS["finetuned"], LABELS["highway_only"]), (LABELS["finetuned"], LABELS["recordings_only"])]
    diff = difference_table(named, pairs, DIFFERENCE_COLUMNS, resamples=resamples)
    speed = speed_table(named, metrics=("minFDE_1",))
    return main, diff, speed, rows, errors, verdict_table(errors, resamples)


#: The columns of the highway target: the single most likely mode, six modes with their probabilities, and the
#: cross-track error that decides the lane.
VERDICT_COLUMNS = ("minFDE_1", "brier_minFDE_6", "minCTE_6")


def verdict_table(errors: dict, resamples: int) -> str:
    """Each model's error as a multiple of constant velocity's, and whether the 95 % interval of the
    difference resolves which one is smaller."""
    cv = errors["constant_velocity"]
    lines = [
        "| model | " + " | ".join(f"{c} / constant velocity" for c in VERDICT_COLUMNS) + " |",
        "|---|" + "---|" * len(VERDICT_COLUMNS),
    ]
    for kind in ("highway_only", *TRAINED, "constant_velocity_lane"):
        cells = []
        for column in VERDICT_COLUMNS:
            _, low, high = bootstrap_difference(errors[kind], cv, column, resamples=resamples)
            ratio = errors[kind].means()[column] / cv.means()[column]
            word = "smaller" if high < 0 else "larger" if low > 0 else "not resolved"
            cells.append(f"{ratio:.2f}x ({word})")
        lines.append(f"| {LABELS[kind]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def page(args, highway: dict, runs: dict) -> str:
    main, diff, speed, rows, errors, verdict = tables(highway, runs, args.resamples)
    summary, protocol = highway["checkpoint"], highway["protocol"]
    held = sorted(runs["recordings_only"])
    first = errors["highway_only"]
    windows = len(set(first.window.tolist()))
    per_file = highway.get("windows", {})
    train_windows = [runs["recordings_only"][f]["train_windows"] for f in held]
    any_run = runs["recordings_only"][held[0]]
    cfg = any_run["config"]
    minutes = [runs[k][f]["minutes"] for k in TRAINED for f in held]
    main_job_steps = SMALL.max_epochs * -(-SMALL.num_train // SMALL.batch_size)
    banner = ""
    if summary["global_step"] < main_job_steps:
        banner = (
            f"```{{admonition}} Placeholder numbers\n:class: warning\n\nThe tables below come from a HighwaySim "
            f"checkpoint trained for {summary['global_step']} steps, not from the main job ({main_job_steps} steps): "
            f"they show the page's layout, not a result. Regenerate them with the main job's checkpoint (the command "
            f"below).\n```\n\n"
        )
    num_files = len(highway["config"]["files"])
    short, long = min(highway["durations"].values()), max(highway["durations"].values())
    folds = "each file is" if len(held) == num_files else f"{', '.join(held)} {'is' if len(held) == 1 else 'are'}"
    command = "python examples/experiments/sim_to_real.py --checkpoint runs/gorela/checkpoints/last.ckpt"
    if (cfg["steps"], cfg["batch_size"], cfg["train_stride"]) != (150, 4, 0.5):
        command += f" --steps {cfg['steps']} --batch-size {cfg['batch_size']} --train-stride {cfg['train_stride']:g}"
    lines = [
        "# Sim to real: HighwaySim models on recorded traffic",
        "",
        "The paper's second domain is highway traffic; here the highway model is trained on HighwaySim, our "
        "simulator. This page scores it on traffic that people drove (NGSIM US-101 freeway recordings in the "
        "[CommonRoad](https://commonroad.in.tum.de) format), beside a model trained on those recordings only and "
        "beside the HighwaySim model fine-tuned on them, each against two kinematic baselines: constant velocity "
        "and constant velocity along the lane "
        "([`ConstantVelocityAlongLane`](#pyg_gorela.models.lane_following.ConstantVelocityAlongLane): the "
        "current speed kept, the path on the centreline of the lane the vehicle is on).",
        "",
        "## The commands",
        "",
        "Evaluate a checkpoint on a folder of CommonRoad XML files (`DIR/test/*.xml`), its windows 1 s apart:",
        "",
        "```bash",
        'pip install "pyg-gorela[train]"',
        "gorela train                                            # the main job: runs/gorela/checkpoints/last.ckpt",
        "gorela evaluate runs/gorela/checkpoints/last.ckpt --dataset commonroad --root DIR --split test --stride 1",
        "```",
        "",
        "It prints the highway table for the checkpoint and both baselines, the differences between the "
        "checkpoint and each baseline on the same vehicles with 95 % bootstrap intervals (resampling the "
        "recordings, then the windows within each drawn recording), and the K = 1 errors by current speed. "
        "The windows are those of the checkpoint's protocol (the main job: 5 history steps at 0.1 s, 12 future "
        "steps at 0.5 s, every vehicle present at t = 0 scored) on its lane spacing (10 m); `--stride` sets "
        "the seconds between windows (default: the protocol's, 6.5 s for the main job), and overlapping windows "
        "give many more scenes from short recordings.",
        "",
        "Train on recordings (`DIR/train/*.xml`, `DIR/val/*.xml`), or fine-tune a checkpoint on them:",
        "",
        "```bash",
        "gorela train --dataset commonroad --root DIR --protocol-from runs/gorela/checkpoints/last.ckpt --out runs/cr",
        "gorela train --dataset commonroad --root DIR --init-from runs/gorela/checkpoints/last.ckpt --lr 2e-4 \\",
        "    --max-steps 150 --batch-size 4 --stride 0.5 --out runs/finetuned",
        "```",
        "",
        "`--init-from` takes the weights, the model and its hyper-parameters from the checkpoint (the optimiser "
        "and the schedule start afresh) and implies its windows; `--protocol-from` takes only the windows "
        "(steps, scored rule, lane spacing); `--history-steps`, `--future-steps`, `--history-dt`, `--future-dt`, "
        "`--scored`, `--lane-spacing` and `--stride` (default 1 s) set them one by one. How CommonRoad's "
        "lanelets and obstacles map onto the library's schema is in [Data: CommonRoad](../data.md#commonroad).",
        "",
        "## Results on the shared US-101 recordings",
        "",
        banner + f"**The real set is small.** {num_files} recordings of {short:.0f} to {long:.0f} s "
        f"({', '.join(f'{k}: {v} windows' for k, v in sorted(per_file.items()))} at {protocol['stride']:g} s); "
        f"scored here: {windows} windows and {len(first)} vehicles. The split is by file, "
        f"leave-one-recording-out: {folds} held out once and scored by models trained on the other "
        f"{num_files - 1} recordings ({', '.join(str(n) for n in train_windows)} training windows "
        f"{cfg['train_stride']:g} s apart, per fold), never on windows of the file itself. The held-out file "
        f"is also the run's validation folder, from which nothing is chosen (a fixed step budget, the last "
        f"checkpoint). With so few recordings the intervals are wide, and a difference whose interval holds 0 "
        f"is not resolved.",
        "",
        f"HighwaySim checkpoint: `{summary['file']}` ({summary['model']}, hidden {summary['hidden_channels']}, "
        f"{summary['global_step']} training steps on {summary['dataset']}, HighwaySim version "
        f"{summary.get('simulator_version', SIMULATOR_VERSION)}, sha256 `{summary['sha256'][:12]}`). "
        f"Recordings only: the same model from scratch, {cfg['steps']} steps, batch {cfg['batch_size']}, Adam "
        f"{runs['recordings_only'][held[0]]['config']['lr']:g}; fine-tuned: from the checkpoint's weights, "
        f"{cfg['steps']} steps, batch {cfg['batch_size']}, Adam {runs['finetuned'][held[0]]['config']['lr']:g} "
        f"(training {min(minutes):.1f}-{max(minutes):.1f} min per run). Windows "
        f"{protocol['stride']:g} s apart, {protocol['num_history']} history steps at {protocol['history_dt']:g} s, "
        f"{protocol['num_future']} future steps at {protocol['future_dt']:g} s.",
        "",
        main,
        "",
        "Against constant velocity, on the columns of the highway target (in brackets: whether the 95 % interval "
        "below resolves the difference):",
        "",
        verdict,
        "",
        "Differences on the same vehicles (negative: the first model has the smaller error), 95 % intervals of a "
        f"bootstrap over the {len(set(first.recording.tolist()))} recordings and the windows within them:",
        "",
        diff,
        "",
        "K = 1 final error (m) by current speed:",
        "",
        speed,
        "",
        "Produced by (the runs write their records to `docs/experiments/runs/sim_to_real/`; `--docs` writes "
        "this page from them without training):",
        "",
        "```bash",
        command,
        "python examples/experiments/sim_to_real.py --docs",
        "```",
        "",
        "Metrics in metres (MR: miss rate at 2 m; brier adds (1 - p)^2 of the best mode; ATE / CTE: along- and "
        "cross-track error at the horizon), over every scored vehicle whose final position is recorded.",
        "",
        "## What to download",
        "",
        "Recorded highway scenarios in CommonRoad format, from the "
        "[CommonRoad scenario database](https://commonroad.in.tum.de/scenarios) (the scenarios repository is "
        "also on GitLab, `tum-cps/commonroad-scenarios`):",
        "",
        "- **NGSIM US-101** (`USA_US101-*`): Los Angeles, 5-6 lanes with an on- and an off-ramp, 10 Hz;",
        "- **NGSIM I-80** (`USA_I80-*`): Emeryville, 6 lanes with an on-ramp, 10 Hz;",
        "- **highD-derived** scenarios (`DEU_Location*`; the highD recordings themselves are distributed by their "
        "publisher, ika RWTH Aachen, on request): German highways recorded at 25 Hz; check each file's "
        "`timeStepSize`.",
        "",
        "A scenario's `dt` must divide the protocol's steps or be finer than them (0.04 s is interpolated to "
        "0.1 s and 0.5 s; see [Data: CommonRoad](../data.md#commonroad)). A window of the main job's protocol "
        "spans 6.4 s: shorter recordings are reported as skipped (`RecordingTooShortError`) with their reason. "
        "HighwaySim itself exports to the format (`gorela export OUT_DIR --maps 4`), and the test suite checks "
        "that evaluating the exported files gives exactly HighwaySim's own table.",
        "",
    ]
    return "\n".join(lines)


def collect(args, files: list, summary: dict, train: bool) -> tuple:
    """The HighwaySim-only record and ``runs[kind][held-out file]``, trained where missing when ``train``."""
    held = args.held_out or [osp.basename(f) for f in files]
    if train:
        highway = highway_only(args, summary, files)
        runs = {k: {h: trained_run(args, k, h, files, summary) for h in held} for k in TRAINED}
        return highway, runs
    path = osp.join(args.records, "highway_only.json")
    if not osp.isfile(path):
        raise FileNotFoundError(f"no record {path}: run the script with --checkpoint first")
    with open(path) as f:
        highway = json.load(f)
    runs = {k: {} for k in TRAINED}
    for k in TRAINED:
        for h in args.held_out or highway["config"]["files"]:
            p = osp.join(args.records, f"{k}__{osp.splitext(h)[0]}.json")
            if not osp.isfile(p):
                raise FileNotFoundError(f"no record {p}: run the script with --checkpoint first")
            with open(p) as f:
                runs[k][h] = json.load(f)
            if runs[k][h]["config"]["checkpoint"] != highway["config"]["checkpoint"]:
                raise ValueError(f"{p} was trained from another checkpoint than {path}: rerun the script")
    return highway, runs


def main(argv=None) -> dict:
    args = parser().parse_args(argv)
    if args.smoke:
        args.steps, args.resamples = 2, 200
    if args.docs and args.checkpoint is None:
        highway, runs = collect(args, [], {}, train=False)
    else:
        if args.checkpoint is None:
            raise SystemExit("--checkpoint CKPT is needed to train (or pass --docs to write the page from records)")
        files = sorted(osp.join(args.data, f) for f in os.listdir(args.data) if f.endswith(".xml"))
        if not files:
            raise SystemExit(f"no .xml file in {args.data}")
        unknown = sorted(set(args.held_out or []) - {osp.basename(f) for f in files})
        if unknown:
            raise SystemExit(f"--held-out: {unknown} not in {args.data}")
        highway, runs = collect(args, files, checkpoint_summary(args.checkpoint), train=True)
    main_table, diff, speed, rows, _, _ = tables(highway, runs, args.resamples)
    print(main_table + "\n\n" + diff + "\n\n" + speed)
    if args.docs:
        os.makedirs(osp.dirname(osp.abspath(args.page)), exist_ok=True)
        with open(args.page, "w") as f:
            f.write(page(args, highway, runs))
        print(f"wrote {args.page}")
    return rows


if __name__ == "__main__":
    main()
