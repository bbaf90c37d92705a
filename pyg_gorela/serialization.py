r"""Opening files that cannot run code: every ``torch.load`` of the library goes through :func:`safe_load`.

PyTorch's ``weights_only=True`` unpickler accepts tensors, plain containers and the globals that were
allow-listed with :func:`torch.serialization.add_safe_globals` (PyG allow-lists its ``Data`` and
``HeteroData``); anything else (a class, a function such as ``os.system``) is refused before it is built.
What the library writes for that loader (a checkpoint's settings) is made of plain values, :func:`plain_value`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pickle
import re
from typing import Any, Optional, Sequence

import torch

__all__ = ["safe_load", "allow_globals", "UnsafeFileError", "plain_value"]

# "Unsupported global: GLOBAL a.b.C was not an allowed global ..." or "unsupported GLOBAL posix.system whose ..."
_GLOBAL = re.compile(r"GLOBAL ([\w.]+)")


class UnsafeFileError(ValueError):
    r"""A file that :func:`safe_load` refused: it holds an object that is not a tensor, a plain container or
    an allow-listed type, so loading it could run code. The message names the file and the type."""


def allow_globals(allow: Sequence[Any]) -> contextlib.AbstractContextManager:
    r"""A context in which ``weights_only=True`` loads also accept ``allow`` (PyTorch's
    :func:`torch.serialization.safe_globals`; a no-op for an empty ``allow`` or a PyTorch without it)."""
    if not allow or not hasattr(torch.serialization, "safe_globals"):
        return contextlib.nullcontext()
    return torch.serialization.safe_globals(list(allow))


def safe_load(path: str, map_location: Optional[Any] = "cpu", what: str = "file", allow: Sequence[Any] = ()) -> Any:
    r"""``torch.load(path, weights_only=True)``, with a one-line :class:`UnsafeFileError` that names the
    file and the refused type instead of PyTorch's multi-paragraph message.

    Args:
        path (str): the file.
        map_location: as in :func:`torch.load`. (default: ``"cpu"``)
        what (str): what the file is meant to be, for the message (``"checkpoint"``, ``"processed scene"``).
            (default: ``"file"``)
        allow (sequence): more globals to accept for this load only (the ``safe_globals`` of
            :func:`torch.serialization.safe_globals`): plain data classes whose unpickling only sets fields.
            (default: none)

    Raises:
        UnsafeFileError: the file needs a type outside the allow-list; nothing of it was executed.
        pickle.UnpicklingError: not a file PyTorch can read (a text file, a damaged one), with a one-line
            reason.

    Other errors of :func:`torch.load` (a missing or truncated file) pass through.
    """
    try:
        with allow_globals(allow):
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        match = _GLOBAL.search(str(e))
        if match is None:  # not a pickle PyTorch reads (a text file, a damaged one): its reason, on one line
            raise pickle.UnpicklingError(_reason(str(e))) from e
        raise UnsafeFileError(
            f"refused to open {what} '{path}': it holds a '{match.group(1)}', which is not a tensor, a plain "
            f"container or an allow-listed type, so loading it could run code"
        ) from None


def _reason(message: str) -> str:
    r"""The line of a ``weights_only`` unpickling error that says what went wrong (PyTorch wraps it in
    paragraphs of advice)."""
    _, found, rest = message.partition("WeightsUnpickler error:")
    lines = [line.strip() for line in (rest if found else message).splitlines() if line.strip()]
    return lines[0] if lines else message.strip()


def plain_value(value: Any, name: str) -> Any:
    r"""``value`` made of the plain types that :func:`safe_load` reads back without an allow-list: :obj:`None`,
    :obj:`bool`, :obj:`int`, :obj:`float`, :obj:`str`, and lists, tuples and string-keyed dicts of them.
    A NumPy scalar becomes the Python number, a path (:class:`os.PathLike`) its string, a data class
    instance the dict of its fields.

    Args:
        value: a setting to be saved in a file (a checkpoint's hyper-parameters).
        name (str): its name, for the message.

    Raises:
        ValueError: ``value`` holds anything else (a function, a module, an arbitrary object), naming
            ``name``, the key and the type.
    """
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if type(value).__module__ == "numpy" and hasattr(value, "item") and getattr(value, "ndim", None) == 0:
        return value.item()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        for key in value:
            if not isinstance(key, str):
                raise ValueError(f"{name} must have string keys to be saved, got the key {key!r}")
        return {key: plain_value(v, f"{name}[{key!r}]") for key, v in value.items()}
    if isinstance(value, (list, tuple)):
        items = [plain_value(v, f"{name}[{i}]") for i, v in enumerate(value)]
        return items if isinstance(value, list) else tuple(items)  # a named tuple becomes a tuple
    raise ValueError(
        f"{name} is a {type(value).__module__}.{type(value).__qualname__}: a checkpoint's settings hold "
        f"plain values only (None, bool, int, float, str, and lists, tuples and dicts of them), so that opening "
        f"it can never run code"
    )
