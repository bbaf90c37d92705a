"""The torch-version shims of :mod:`pyg_gorela.compat`."""

import re

import pytest
import torch

from pyg_gorela import compat


def test_tracing_flags_are_false_in_eager_code():
    assert compat.is_compiling() is False
    assert compat.is_exporting() is False


def test_is_compiling_is_true_inside_torch_compile():
    seen = []

    def f(x):
        seen.append(compat.is_compiling())
        return x + 1

    torch.compile(f, backend="eager")(torch.ones(2))
    assert seen == [True]


def test_torch_version_and_a_too_old_torch_named(monkeypatch):
    assert compat.TORCH_VERSION == tuple(int(p) for p in torch.__version__.split(".")[:2])
    compat.require_torch(compat.TORCH_VERSION, "anything")  # the installed release is enough
    monkeypatch.setattr(compat, "TORCH_VERSION", (2, 6))
    message = rf"^export_gorela needs torch>=2\.7; this is torch {re.escape(torch.__version__)}$"
    with pytest.raises(RuntimeError, match=message):
        compat.require_torch(compat.EXPORT_TORCH, "export_gorela")
