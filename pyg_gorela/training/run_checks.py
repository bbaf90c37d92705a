r"""Checks of a training run before any work: a run folder holds one run, a resume continues the run its
checkpoint came from, and the checkpoint files of a folder are that run's latest state.

Each check raises :class:`RunConfigError` with a one-line message naming the folder, file or options and
what to pass instead (``gorela train`` prints it and exits with status 2).
"""

from __future__ import annotations

import os
import os.path as osp
import re
import shutil
from dataclasses import asdict
from typing import Any, Dict, List, Optional, Tuple

__all__ = [
    "RunConfigError",
    "run_in_folder",
    "check_run_folder",
    "clear_run_folder",
    "check_resume",
    "remove_stray_checkpoints",
]


class RunConfigError(ValueError):
    r"""A training run that cannot start as configured: its ``out`` folder holds another run, the
    checkpoint it resumes from belongs to another configuration or has more epochs than asked for, the
    trainer options do not work on this machine, or a split has no scene."""


#: What a run writes into its folder (``--overwrite`` removes exactly these).
RUN_FILES = ("checkpoints", "logs", "tensorboard", "metrics.json")

# Lightning's name for a second file of the same name ("last-v1.ckpt", "epoch003-step12-v2.ckpt").
_VERSIONED = re.compile(r".*-v\d+\.ckpt$")


def run_in_folder(out: str) -> Optional[str]:
    r"""The file that shows ``out`` holds a run (its last checkpoint, another checkpoint, or its
    ``metrics.json``), or :obj:`None`."""
    ckpt_dir = osp.join(out, "checkpoints")
    last = osp.join(ckpt_dir, "last.ckpt")
    if osp.isfile(last):
        return last
    if osp.isdir(ckpt_dir):
        found = sorted(f for f in os.listdir(ckpt_dir) if f.endswith(".ckpt"))
        if found:
            return osp.join(ckpt_dir, found[0])
    metrics = osp.join(out, "metrics.json")
    return metrics if osp.isfile(metrics) else None


def _inside(path: str, folder: str) -> bool:
    path, folder = osp.realpath(path), osp.realpath(folder)
    return osp.commonpath([path, folder]) == folder


def check_run_folder(out: str, resume: Optional[str], overwrite: bool) -> None:
    r"""A new run (``resume`` is :obj:`None`, or a checkpoint of another folder) may only start in an
    ``out`` that holds no run, unless ``overwrite``. Raises :class:`RunConfigError` naming ``--resume
    last``, a new ``--out`` and ``--overwrite``."""
    if osp.exists(out) and not osp.isdir(out):
        raise RunConfigError(f"--out '{out}' is a file: pass a folder for the run's checkpoints and logs")
    if overwrite and resume is not None:
        raise RunConfigError("--overwrite starts a new run and --resume continues one: pass only one of them")
    if overwrite:
        return
    held = run_in_folder(out)
    if held is None:
        return
    if resume == "last" or (resume is not None and _inside(resume, osp.join(out, "checkpoints"))):
        return
    what = "a new run" if resume is None else f"a run from '{resume}'"
    raise RunConfigError(
        f"--out '{out}' holds another run ({held}): continue it with --resume last, or start {what} in a new "
        f"--out (or pass --overwrite to delete the old run)"
    )


def clear_run_folder(out: str) -> None:
    r"""Removes what a run wrote into ``out`` (:data:`RUN_FILES`), nothing else."""
    for name in RUN_FILES:
        path = osp.join(out, name)
        if osp.isdir(path):
            shutil.rmtree(path)
        elif osp.exists(path):
            os.remove(path)


def remove_stray_checkpoints(ckpt_dir: str, keep: Tuple[str, ...] = ()) -> List[str]:
    r"""Removes the versioned copies Lightning writes next to a file of the same name (``*-vN.ckpt``:
    left by a second run into one folder or a kill between two saves), except the paths in ``keep``.
    Returns the removed paths."""
    if not osp.isdir(ckpt_dir):
        return []
    kept = {osp.realpath(p) for p in keep if p}
    removed = []
    for name in sorted(os.listdir(ckpt_dir)):
        path = osp.join(ckpt_dir, name)
        if _VERSIONED.match(name) and osp.realpath(path) not in kept:
            os.remove(path)
            removed.append(path)
    return removed


# --- resume --------------------------------------------------------------------------------------
#: Options a resumed run may change: where it runs and how, how long, not what it trains.
_FREE_TO_CHANGE = {"root", "processed_root", "num_workers", "progress", "eval_batch_size", "along_cross_track"}

_MODEL_FLAGS = {
    "hidden_channels": "--hidden-channels",
    "num_lane_layers": "--num-layers",
    "num_scene_layers": "--num-layers",
    "num_decoder_layers": "--decoder-layers",
    "pair_pose_displacement": "--pair-pose-displacement",
    "decoder_radius": "--decoder-radius",
    "decoder_reach": "--decoder-reach",
}
_FLAGS = {"scale_augment": "--no-scale-augment", "num_future_steps": "the horizon (steps)"}


def _flag(name: str) -> str:
    return _FLAGS.get(name, "--" + name.replace("_", "-"))


def _differences(saved: Dict[str, Any], wanted: Dict[str, Any]) -> Dict[str, Tuple[Any, Any]]:
    r"""``flag -> (checkpoint's value, this run's value)`` of the options that differ."""
    out: Dict[str, Tuple[Any, Any]] = {}
    for name in sorted(set(saved) | set(wanted)):
        if name in _FREE_TO_CHANGE:
            continue
        a, b = saved.get(name), wanted.get(name)
        if name == "model_kwargs":
            from pyg_gorela.models import GoRelaConfig

            # a field absent from one side is at its default there (an option added since that run)
            defaults = asdict(GoRelaConfig())
            a, b = dict(a or {}), dict(b or {})
            for key in sorted(set(a) | set(b)):
                a_value, b_value = a.get(key, defaults.get(key)), b.get(key, defaults.get(key))
                if a_value != b_value:
                    out.setdefault(_MODEL_FLAGS.get(key, f"model_kwargs['{key}']"), (a_value, b_value))
        elif _normal(a) != _normal(b):
            out.setdefault(_flag(name), (a, b))
    return out


def _normal(value: Any) -> Any:
    # a checkpoint keeps tuples as lists (and may keep ints as floats)
    if isinstance(value, (list, tuple)):
        return [_normal(v) for v in value]
    if isinstance(value, dict):
        return {k: _normal(v) for k, v in value.items()}
    return value


def epochs_done(ckpt: Dict[str, Any]) -> int:
    r"""Epochs whose training a checkpoint has finished, from Lightning's loop progress (``epoch`` for files
    without it). A save at the end of an epoch's last batch (``checkpoint_every_steps``) comes before the
    epoch counts as processed: its last batch done finishes it."""
    try:
        loop = ckpt["loops"]["fit_loop"]
        epoch = loop["epoch_progress"]["current"]
        done = int(epoch["processed"])
        if epoch["processed"] < epoch["started"] and loop["epoch_loop.batch_progress"]["is_last_batch"]:
            done += 1
        return done
    except (KeyError, TypeError):
        return int(ckpt.get("epoch", 0))


def check_resume(
    ckpt: Dict[str, Any],
    flag: str,
    module_hparams: Dict[str, Any],
    datamodule_hparams: Dict[str, Any],
    max_epochs: int,
) -> None:
    r"""A resume continues the checkpoint's run: the same model, data and optimisation options (the
    differing ones are named with both values), and ``max_epochs`` not below the epochs it has done.
    ``flag`` names the checkpoint in the message (``"--resume last"``)."""
    # an option of both (--seed) is named once
    diff = _differences(dict(ckpt.get("datamodule_hyper_parameters", {})), datamodule_hparams)
    for key, value in _differences(dict(ckpt.get("hyper_parameters", {})), module_hparams).items():
        diff.setdefault(key, value)
    if diff:
        listed = ", ".join(f"{k} {a} (this command: {b})" for k, (a, b) in sorted(diff.items()))
        raise RunConfigError(
            f"{flag}: the checkpoint's run was trained with other options: {listed}; pass the run's options to "
            f"continue it, or start a new run in a new --out"
        )
    done = epochs_done(ckpt)
    if max_epochs != -1 and max_epochs < done:
        raise RunConfigError(
            f"{flag}: --max-epochs {max_epochs} is below the {done} epochs the checkpoint has done: pass "
            f"--max-epochs {done} or more (or start a new run in a new --out)"
        )
