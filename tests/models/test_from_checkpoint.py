"""``GoRela.from_checkpoint``: every variant back from its file with the same forecasts, from a ``gorela train``
checkpoint as from ``save_checkpoint``, with and without Lightning importable."""

import os
import os.path as osp
import subprocess
import sys

import pytest
import torch

from pyg_gorela.models import CheckpointError, GoRela
from pyg_gorela.models.checkpoint import read_checkpoint
from pyg_gorela.models.gorela import VARIANTS

REPO = osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))
TINY = dict(hidden_channels=16, num_future_steps=30, num_lane_layers=1, num_scene_layers=1, num_decoder_layers=1)


def forecast(model, scene):
    with torch.no_grad():
        out = model(scene)
    return out.trajectories, out.probabilities


def lightning_style_checkpoint(path, model, name="gorela", model_kwargs=None):
    """What ``gorela train`` writes for the model: ForecastingModule's hyper-parameters, ``model.`` tensors."""
    torch.save(
        {
            "epoch": 0,
            "global_step": 1,
            "state_dict": {"model." + k: v for k, v in model.state_dict().items()},
            "hyper_parameters": {
                "model": name,
                "num_future_steps": model.config.num_future_steps,
                "model_kwargs": {k: v for k, v in TINY.items() if k != "num_future_steps"}
                if model_kwargs is None
                else model_kwargs,
                "lr": 5e-4,
                "scale_augment": (0.8, 1.2),
                "ks": (1, 6),
            },
            "datamodule_hyper_parameters": {"dataset": "highway", "root": "data/highway_sim"},
        },
        path,
    )


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_every_variant_round_trips(name, scene, tmp_path):
    torch.manual_seed(0)
    model = GoRela.variant(name, **TINY)
    path = tmp_path / f"{name}.ckpt"
    model.save_checkpoint(path)
    loaded = GoRela.from_checkpoint(path)
    assert type(loaded) is GoRela and not loaded.training and loaded.config == model.config
    assert read_checkpoint(path)["hyper_parameters"]["model"] == name  # the name the tables show
    expected = forecast(model.eval(), scene)
    for a, b in zip(expected, forecast(loaded, scene)):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
    # from a gorela train checkpoint of that variant (only the overrides of the variant are saved there)
    lightning_style_checkpoint(tmp_path / "trained.ckpt", model, name)
    again = GoRela.from_checkpoint(str(tmp_path / "trained.ckpt"))
    assert again.config == model.config
    torch.testing.assert_close(forecast(again, scene)[0], expected[0], atol=0, rtol=0)


def test_from_a_real_forecasting_module_checkpoint(scene, tmp_path):
    pytest.importorskip("lightning")
    import lightning

    from pyg_gorela.training import ForecastingModule, load_checkpoint

    torch.manual_seed(1)
    module = ForecastingModule(
        model="m3", num_future_steps=30, model_kwargs={k: v for k, v in TINY.items() if k != "num_future_steps"}
    )
    path = tmp_path / "module.ckpt"
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": dict(module.hparams),
            "pytorch-lightning_version": lightning.__version__,
        },
        path,
    )
    model = GoRela.from_checkpoint(path, map_location=torch.device("cpu"))
    assert model.config.sampler == "topk" and not model.training
    expected = forecast(module.model.eval(), scene)
    torch.testing.assert_close(forecast(model, scene)[0], expected[0], atol=0, rtol=0)
    # load_checkpoint reads the file the same way, from its path or the dictionary read once
    for source in (str(path), read_checkpoint(path)):
        torch.testing.assert_close(forecast(load_checkpoint(source).model, scene)[0], expected[0], atol=0, rtol=0)


def test_checkpoints_that_give_no_gorela(scene, tmp_path):
    model = GoRela(**TINY)
    path = tmp_path / "cv.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"model": "constant_velocity"}}, path)
    with pytest.raises(CheckpointError, match=r"holds a 'constant_velocity' model, not a GoRela variant \(one of"):
        GoRela.from_checkpoint(path)
    wider = {**{k: v for k, v in TINY.items() if k != "num_future_steps"}, "hidden_channels": 32}
    lightning_style_checkpoint(tmp_path / "wider.ckpt", model, model_kwargs=wider)
    with pytest.raises(
        CheckpointError,
        match=r"checkpoint '.*wider.ckpt' does not fit the model its hyper_parameters build: size mismatch",
    ):
        GoRela.from_checkpoint(tmp_path / "wider.ckpt")
    lightning_style_checkpoint(tmp_path / "typo.ckpt", model, model_kwargs={"hiden_channels": 16})
    with pytest.raises(CheckpointError, match=r"typo.ckpt': its hyper_parameters do not build a GoRela: .*hiden"):
        GoRela.from_checkpoint(tmp_path / "typo.ckpt")
    torch.save({"state_dict": {"w": torch.zeros(1)}, "hyper_parameters": {"model": "gorela"}}, tmp_path / "bare.ckpt")
    with pytest.raises(CheckpointError, match=r"has no model tensors \(no state_dict entry starts with 'model.'\)"):
        GoRela.from_checkpoint(tmp_path / "bare.ckpt")
    with pytest.raises(CheckpointError, match=r"checkpoint '.*missing.ckpt' does not exist: pass a .ckpt file"):
        GoRela.from_checkpoint(tmp_path / "missing.ckpt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "tensor.pt")
    with pytest.raises(CheckpointError, match=r"is a PyTorch file but not a gorela checkpoint"):
        GoRela.from_checkpoint(tmp_path / "tensor.pt")


BLOCK_LIGHTNING = """
import sys

class NoLightning:  # the core install: Lightning cannot be imported
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("lightning", "pytorch_lightning", "lightning_fabric"):
            raise ImportError(f"No module named {name!r} (blocked)")

sys.meta_path.insert(0, NoLightning())
try:
    import lightning
except ImportError:
    pass
else:
    raise SystemExit("the blocker did not block lightning")

import torch
from pyg_gorela.data import build_lane_graph, build_scene_graph
from pyg_gorela.data.synthetic import crossing_map, crossing_tracks
from pyg_gorela.models import GoRela

model = GoRela.from_checkpoint(sys.argv[1])
scene = build_scene_graph(build_lane_graph(crossing_map(), spacing=3.0), crossing_tracks(num_history=20, num_future=30))
with torch.no_grad():
    torch.save(model(scene).trajectories, sys.argv[2])
loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("lightning", "pytorch_lightning", "lightning_fabric"))
assert not loaded, loaded
print("eval" if not model.training else "train")
"""


def test_without_lightning(scene, tmp_path):
    # the subprocess builds the same scene as the ``scene`` fixture (tests/models/conftest.py)
    torch.manual_seed(2)
    model = GoRela.variant("heat", **TINY).eval()
    lightning_style_checkpoint(tmp_path / "heat.ckpt", model, "heat")
    env = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", ""), "OMP_NUM_THREADS": "1"}
    run = subprocess.run(
        [sys.executable, "-c", BLOCK_LIGHTNING, str(tmp_path / "heat.ckpt"), str(tmp_path / "out.pt")],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert run.returncode == 0 and run.stdout.strip() == "eval", run.stderr[-3000:]
    out = torch.load(tmp_path / "out.pt", weights_only=True)
    torch.testing.assert_close(out, forecast(model, scene)[0], atol=0, rtol=0)
