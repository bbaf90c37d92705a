"""What differs between the torch releases the package supports (``torch>=2.5,<2.16``).

:func:`torch.compiler.is_exporting` is torch 2.7: the layers ask :func:`is_exporting`
instead, so that an older torch runs everything but
:func:`pyg_gorela.models.export.export_gorela`, which says that it needs torch 2.7.
"""

import torch

#: ``(major, minor)`` of the installed torch.
TORCH_VERSION = tuple(int(part) for part in torch.__version__.split(".")[:2])
#: The lowest torch that :func:`pyg_gorela.models.export.export_gorela` runs on
#: (:obj:`torch.export.Dim.AUTO` and :func:`torch.compiler.is_exporting`).
EXPORT_TORCH = (2, 7)


def is_exporting() -> bool:
    r"""Whether ``torch.export`` is tracing the caller (:obj:`False` on a torch that cannot export)."""
    return hasattr(torch.compiler, "is_exporting") and torch.compiler.is_exporting()


def require_torch(version: tuple, feature: str) -> None:
    r"""Raises :class:`RuntimeError` naming ``feature`` if the installed torch is older than ``version``."""
    if TORCH_VERSION < version:
        need = ".".join(map(str, version))
        raise RuntimeError(f"{feature} needs torch>={need}; this is torch {torch.__version__}")
