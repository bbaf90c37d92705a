"""The torch-version shims of :mod:`pyg_gorela.compat`."""

import re

import pytest
import torch

from pyg_gorela import compat


def test_is_exporting_only_under_torch_export():
    seen = []

    class Probe(torch.nn.Module):
        def forward(self, x):
            seen.append(compat.is_exporting())
            return x + 1

    # (not asserted under torch.compile: some torch releases say True there too, pytorch#176347)
    Probe()(torch.ones(2))
    if compat.TORCH_VERSION >= compat.EXPORT_TORCH:
        torch.export.export(Probe(), (torch.ones(2),), strict=False)
        assert seen == [False, True]
    else:
        assert seen == [False]


def test_torch_version_and_a_too_old_torch_named(monkeypatch):
    assert compat.TORCH_VERSION == tuple(int(p) for p in torch.__version__.split(".")[:2])
    compat.require_torch(compat.TORCH_VERSION, "anything")  # the installed release is enough
    monkeypatch.setattr(compat, "TORCH_VERSION", (2, 6))
    message = rf"^export_gorela needs torch>=2\.7; this is torch {re.escape(torch.__version__)}$"
    with pytest.raises(RuntimeError, match=message):
        compat.require_torch(compat.EXPORT_TORCH, "export_gorela")
