"""The exported inference program (:mod:`pyg_gorela.models.export`): the eager forecasts on scenes of other
sizes, on the real AV2 scenario, and after ``torch.export.save/load`` in a process without this library."""

import subprocess
import sys

import pytest
import torch
from torch_geometric.data import Batch

from pyg_gorela.compat import EXPORT_TORCH, TORCH_VERSION
from pyg_gorela.datasets import HighwaySim
from pyg_gorela.models import GoRela
from pyg_gorela.models.export import export_gorela, program_inputs


pytestmark = pytest.mark.skipif(TORCH_VERSION < EXPORT_TORCH, reason="export_gorela needs torch>=2.7")


@pytest.fixture(scope="module")
def highway_scenes(tmp_path_factory):
    ds = HighwaySim(
        str(tmp_path_factory.mktemp("hs")), "val", num_scenes=6, warmup_seconds=8.0, scenes_per_map=2, log=False
    )
    return [ds[i] for i in range(len(ds))]


@pytest.fixture(scope="module")
def highway_program(highway_scenes):
    model = GoRela.from_pretrained("highway").eval()
    return model, export_gorela(model, highway_scenes[0])


def _eager(model, scene):
    with torch.no_grad():
        out = model(scene)
    return out.trajectories, out.probabilities


def _assert_same(program_out, eager_out):
    trajectories, probabilities = program_out
    torch.testing.assert_close(trajectories, eager_out[0], atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(probabilities, eager_out[1], atol=1e-5, rtol=1e-5)


def test_program_forecasts_scenes_of_other_sizes(highway_program, highway_scenes):
    model, program = highway_program
    run = program.module()
    sizes = set()
    for scene in highway_scenes:
        sizes.add((scene["agent"].num_nodes, scene["lane"].num_nodes))
        _assert_same(run(program_inputs(model, scene)), _eager(model, scene))
    assert len(sizes) > 2  # the scenes really differ in size


def test_saved_program_runs_without_the_library(highway_program, highway_scenes, tmp_path):
    model, program = highway_program
    torch.export.save(program, tmp_path / "gorela.pt2")
    scene = highway_scenes[-1]
    torch.save(program_inputs(model, scene), tmp_path / "inputs.pt")
    script = (
        "import sys, torch\n"
        f"program = torch.export.load({str(tmp_path / 'gorela.pt2')!r})\n"
        f"inputs = torch.load({str(tmp_path / 'inputs.pt')!r}, weights_only=True)\n"
        "out = program.module()(inputs)\n"
        "assert 'pyg_gorela' not in sys.modules\n"
        f"torch.save(out, {str(tmp_path / 'out.pt')!r})\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    _assert_same(torch.load(tmp_path / "out.pt", weights_only=True), _eager(model, scene))


def test_program_on_the_real_av2_scenario(av2_scenario_dir):
    from pyg_gorela.datasets.argoverse2 import build_av2_scene

    scene = build_av2_scene(av2_scenario_dir)
    torch.manual_seed(0)
    # the paper's decoder (a full map copy per agent), as a user's AV2 model has it
    model = GoRela(hidden_channels=32, num_lane_layers=2, num_scene_layers=2, num_decoder_layers=2).eval()
    program = export_gorela(model, scene)
    _assert_same(program.module()(program_inputs(model, scene)), _eager(model, scene))


def test_program_refuses_what_it_cannot_run(highway_scenes):
    model = GoRela.from_pretrained("highway").eval()
    with pytest.raises(ValueError, match="program_inputs takes one scene, got a batch of 2"):
        program_inputs(model, Batch.from_data_list(highway_scenes[:2]))
    m3 = GoRela.variant("m3", hidden_channels=16, num_future_steps=12).eval()
    with pytest.raises(ValueError, match="only the greedy goal sampler is exported, this GoRela has TopKGoalSampler"):
        export_gorela(m3, highway_scenes[0])


def test_gorela_export_model_writes_a_program(highway_scenes, tmp_path, monkeypatch, capsys):
    from pyg_gorela.cli import main

    monkeypatch.chdir(tmp_path)  # the checkpoint's HighwaySim scenes are generated here
    assert main(["export-model", "--pretrained", "highway", "gorela.pt2"]) == 0
    assert "wrote gorela.pt2: exported in" in capsys.readouterr().out
    model = GoRela.from_pretrained("highway").eval()
    scene = highway_scenes[1]
    program = torch.export.load(tmp_path / "gorela.pt2").module()
    _assert_same(program(program_inputs(model, scene)), _eager(model, scene))
    assert main(["export-model", "gorela.pt2"]) == 2
    assert "export-model: give a checkpoint file or --pretrained NAME (one of the two)" in capsys.readouterr().err
