r"""Opening files that cannot run code: every ``torch.load`` of the library goes through :func:`safe_load`.

PyTorch's ``weights_only=True`` unpickler accepts tensors, plain containers and the globals that were
allow-listed with :func:`torch.serialization.add_safe_globals` (PyG allow-lists its ``Data`` and
``HeteroData``); anything else (a class, a function such as ``os.system``) is refused before it is built.
"""

from __future__ import annotations

import pickle
import re
from typing import Any, Optional

import torch

__all__ = ["safe_load", "UnsafeFileError"]

# "Unsupported global: GLOBAL a.b.C was not an allowed global ..." or "unsupported GLOBAL posix.system whose ..."
_GLOBAL = re.compile(r"GLOBAL ([\w.]+)")


class UnsafeFileError(ValueError):
    r"""A file that :func:`safe_load` refused: it holds an object that is not a tensor, a plain container or
    an allow-listed type, so loading it could run code. The message names the file and the type."""


def safe_load(path: str, map_location: Optional[Any] = "cpu", what: str = "file") -> Any:
    r"""``torch.load(path, weights_only=True)``, with a one-line :class:`UnsafeFileError` that names the
    file and the refused type instead of PyTorch's multi-paragraph message.

    Args:
        path (str): the file.
        map_location: as in :func:`torch.load`. (default: ``"cpu"``)
        what (str): what the file is meant to be, for the message (``"checkpoint"``, ``"processed scene"``).
            (default: ``"file"``)

    Raises:
        UnsafeFileError: the file needs a type outside the allow-list; nothing of it was executed.
        Any error of :func:`torch.load` for a missing, truncated or non-PyTorch file.
    """
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        match = _GLOBAL.search(str(e))
        if match is None:
            raise
        raise UnsafeFileError(
            f"refused to open {what} '{path}': it holds a '{match.group(1)}', which is not a tensor, a plain "
            f"container or an allow-listed type, so loading it could run code"
        ) from None
