r"""A trained model's checkpoint, read without Lightning: tensors and plain settings, opened with
:func:`~pyg_gorela.serialization.safe_load`.

A checkpoint of ``gorela train`` (a Lightning checkpoint of :class:`~pyg_gorela.training.ForecastingModule`)
and a file of :meth:`GoRela.save_checkpoint <pyg_gorela.models.GoRela.save_checkpoint>` share the entries a
model needs: ``hyper_parameters`` (``model``: the variant name, ``num_future_steps``, ``model_kwargs``: the
:class:`~pyg_gorela.models.GoRelaConfig` fields) and ``state_dict`` (the model's tensors under ``model.``).
"""

from __future__ import annotations

import os
import os.path as osp
import pickle
import zipfile
from typing import Any, Dict, Tuple, Union

import torch

from pyg_gorela.serialization import UnsafeFileError, safe_load

__all__ = [
    "CheckpointError",
    "UnsafeCheckpointError",
    "CHECKPOINT_HINT",
    "open_checkpoint",
    "read_checkpoint",
    "model_state_dict",
    "load_model_state",
]

#: What a command or function that wants a checkpoint asks for.
CHECKPOINT_HINT = "pass a .ckpt file written by `gorela train` (for example runs/gorela/checkpoints/last.ckpt)"
_PREFIX = "model."

Checkpoint = Union[str, "os.PathLike[str]", Dict[str, Any]]


class CheckpointError(ValueError):
    r"""A checkpoint path that does not exist, cannot be read, is not a checkpoint of a GoRela model, or
    does not fit what is asked of it (another horizon, an empty split); the message names the file or
    setting and what to pass."""


class UnsafeCheckpointError(CheckpointError, UnsafeFileError):
    r"""A checkpoint that holds an object other than tensors and plain settings: it was refused before any
    of it was built (loading it could run code). Both a :class:`CheckpointError` and an
    :class:`~pyg_gorela.serialization.UnsafeFileError`."""


def open_checkpoint(path: Union[str, "os.PathLike[str]"]) -> Any:
    r"""The object in the file ``path`` (on the CPU), loaded with ``weights_only=True``; no check of what it
    holds (:func:`read_checkpoint` checks).

    Raises:
        UnsafeCheckpointError: the file holds another object (nothing of it ran).

    The other errors of :func:`~pyg_gorela.serialization.safe_load` (a missing or unreadable file) pass through.
    """
    try:
        return safe_load(os.fspath(path), map_location="cpu", what="checkpoint")
    except UnsafeFileError as e:
        raise UnsafeCheckpointError(
            f"{e} (a checkpoint you trust can be converted: see 'Opening files safely' in docs/model.md)"
        ) from None


def read_checkpoint(path: Union[str, "os.PathLike[str]"]) -> Dict[str, Any]:
    r"""The checkpoint dictionary at ``path`` (on the CPU), opened with ``weights_only=True`` and checked to
    hold a GoRela model's ``state_dict`` and ``hyper_parameters``.

    Raises:
        UnsafeCheckpointError: the file holds an object other than tensors and plain settings (nothing of
            it ran).
        CheckpointError: ``path`` is missing, a folder, unreadable, not a PyTorch file, or a PyTorch file
            without a ``state_dict`` and ``hyper_parameters`` naming a model.
    """
    path = os.fspath(path)
    if not osp.exists(path):
        raise CheckpointError(f"checkpoint '{path}' does not exist: {CHECKPOINT_HINT}")
    if osp.isdir(path):
        raise CheckpointError(f"checkpoint '{path}' is a folder, not a file: {CHECKPOINT_HINT}")
    try:
        with open(path, "rb"):
            pass
    except OSError as e:
        raise CheckpointError(f"cannot read checkpoint '{path}' ({e.strerror or e}): check its permissions")
    try:
        ckpt = open_checkpoint(path)
    except UnsafeCheckpointError:
        raise
    except (
        pickle.UnpicklingError,
        zipfile.BadZipFile,
        EOFError,
        RuntimeError,
        KeyError,
        ValueError,
        AttributeError,
        ImportError,
        IndexError,
        TypeError,
        UnicodeDecodeError,
        OSError,
    ) as e:
        raise CheckpointError(
            f"'{path}' is not a checkpoint (torch.load failed: {type(e).__name__}: {e}): {CHECKPOINT_HINT}"
        ) from e
    hp = ckpt.get("hyper_parameters") if isinstance(ckpt, dict) else None
    if not isinstance(hp, dict) or "model" not in hp or not isinstance(ckpt.get("state_dict"), dict):
        raise CheckpointError(
            f"'{path}' is a PyTorch file but not a gorela checkpoint (no ForecastingModule "
            f"state_dict and hyper_parameters): {CHECKPOINT_HINT}"
        )
    return ckpt


def checkpoint_source(checkpoint: Checkpoint) -> Tuple[Dict[str, Any], str]:
    r"""``(checkpoint dictionary, its name for messages)`` of a path (read with :func:`read_checkpoint`) or of
    a dictionary :func:`read_checkpoint` returned."""
    if isinstance(checkpoint, dict):
        return checkpoint, "the checkpoint"
    return read_checkpoint(checkpoint), f"checkpoint '{os.fspath(checkpoint)}'"


def model_state_dict(checkpoint: Dict[str, Any]) -> Dict[str, torch.Tensor]:
    r"""The model's tensors of a checkpoint dictionary: its ``state_dict`` entries under ``model.`` (the
    attribute of :class:`~pyg_gorela.training.ForecastingModule`), without that prefix."""
    return {k[len(_PREFIX) :]: v for k, v in checkpoint["state_dict"].items() if k.startswith(_PREFIX)}


def load_model_state(model: torch.nn.Module, checkpoint: Dict[str, Any], name: str = "the checkpoint") -> None:
    r"""Loads :func:`model_state_dict` of ``checkpoint`` into ``model`` (strictly: every parameter and
    buffer, nothing else).

    Raises:
        CheckpointError: the tensors do not fit the model (missing, unexpected or differently shaped
            entries), naming ``name`` and the first mismatch.
    """
    state = model_state_dict(checkpoint)
    if not state:
        raise CheckpointError(f"{name} has no model tensors (no state_dict entry starts with '{_PREFIX}')")
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        detail = " ".join(line.strip() for line in str(e).splitlines()[1:3])
        raise CheckpointError(f"{name} does not fit the model its hyper_parameters build: {detail or e}") from None
