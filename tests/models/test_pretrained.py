"""The shipped pretrained weights load in one line and reproduce their documented table."""

import os
import os.path as osp
import shutil
from dataclasses import replace

import pytest
import torch

from pyg_gorela.models import GoRela
from pyg_gorela.pretrained import PRETRAINED, pretrained_metrics, pretrained_path
from pyg_gorela.serialization import safe_load

REPO = osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))
SHARED = os.environ.get("PYG_GORELA_COMMONROAD_DIR", osp.join(REPO, "..", "shared", "data", "commonroad"))


def test_from_pretrained_is_safe_and_ready():
    model = GoRela.from_pretrained("highway")
    assert not model.training
    assert all(p.dtype == torch.float32 for p in model.parameters())
    shipped = safe_load(pretrained_path("highway"), what="pretrained weights")  # no code can run from it
    assert shipped["datamodule_hyper_parameters"]["dataset"] == "highway"
    with pytest.raises(ValueError, match="no pretrained weights named 'city'; the package ships"):
        GoRela.from_pretrained("city")
    assert set(PRETRAINED) == {"highway"}


@pytest.mark.parametrize("which", ["highway_sim_test", "us101"])
def test_shipped_weights_reproduce_their_table(which, tmp_path):
    pytest.importorskip("lightning")
    meta = pretrained_metrics("highway")
    if which not in meta["sets"]:
        pytest.skip(f"{which} was not evaluated when the weights were made")
    path = pretrained_path("highway")
    if which == "highway_sim_test":
        from pyg_gorela.training.evaluate_checkpoint import evaluate_checkpoint

        rows, _ = evaluate_checkpoint(path, split="test", root=str(tmp_path), num_scenes=meta["num_scenes"])
    else:
        if not osp.isdir(osp.join(SHARED, "us101")):
            pytest.skip("the recorded US-101 scenes are not in ../shared")
        from pyg_gorela.datasets.protocol import protocol_from_checkpoint
        from pyg_gorela.training.evaluate_commonroad import evaluate_commonroad

        protocol = replace(protocol_from_checkpoint(path), stride=1.0)
        rows, _, _ = evaluate_commonroad(path, SHARED, "us101", protocol=protocol, processed_root=str(tmp_path))
    expected = meta["sets"][which]["rows"]
    assert set(rows) == set(expected)
    for model, metrics in expected.items():
        for key, value in metrics.items():
            # a margin for other CPUs' float32 rounding (a flipped goal moves a mean by ~1 %), far below
            # what other weights or a wrong dtype give
            assert rows[model][key] == pytest.approx(value, rel=0.02, abs=2e-3), (model, key)


def test_gorela_evaluate_pretrained(tmp_path, capsys):
    """``gorela evaluate --pretrained highway`` on the recordings prints the documented numbers."""
    pytest.importorskip("lightning")
    from pyg_gorela import cli

    assert cli.main(["evaluate"]) == 2
    assert "give a checkpoint file or --pretrained NAME (one of the two)" in capsys.readouterr().err
    assert cli.main(["evaluate", "--pretrained", "city"]) == 2
    assert "no pretrained weights named 'city'; the package ships ['highway']" in capsys.readouterr().err
    meta = pretrained_metrics("highway")
    if "us101" not in meta["sets"] or not osp.isdir(osp.join(SHARED, "us101")):
        pytest.skip("the recorded US-101 scenes are not in ../shared")
    (tmp_path / "test").mkdir()  # the command's split folders are train / val / test
    for name in os.listdir(osp.join(SHARED, "us101")):
        if name.endswith(".xml"):
            shutil.copy(osp.join(SHARED, "us101", name), tmp_path / "test" / name)
    argv = ["evaluate", "--pretrained", "highway", "--dataset", "commonroad", "--root", str(tmp_path)]
    assert cli.main([*argv, "--split", "test", "--stride", "1", "--processed-root", str(tmp_path / "p")]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| gorela |"))
    expected = meta["sets"]["us101"]["rows"]["gorela"]["minFDE_1"]
    assert float(row.split("|")[3]) == pytest.approx(expected, rel=0.02)
