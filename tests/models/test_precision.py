"""GoRela in bfloat16 (weights cast with ``model.to(torch.bfloat16)``, or
``torch.autocast``) on float32 scenes: geometry and outputs stay float32."""

import copy

import pytest
import torch

from pyg_gorela.models import GoRela
from pyg_gorela.models.gorela import VARIANTS


def _check_forecast(out, num_pred):
    assert out.trajectories.dtype == torch.float32
    assert out.probabilities.dtype == torch.float32
    assert out.trajectories.shape == (num_pred, 6, 30, 2)
    assert torch.isfinite(out.trajectories).all()
    # probabilities are normalised at float32 precision, not bfloat16's
    assert torch.allclose(out.probabilities.sum(-1), torch.ones(num_pred), atol=1e-5)


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_bfloat16_weights_on_float32_scenes(name, scene, small):
    torch.manual_seed(0)
    model = GoRela.variant(name, **small).eval()
    low = copy.deepcopy(model).to(torch.bfloat16)
    num_pred = int(scene["agent"].predict.sum())
    with torch.no_grad():
        out = low(scene)
    _check_forecast(out, num_pred)


def test_bfloat16_goal_logits_follow_float32(scene, small):
    # The layers' outputs differ by bfloat16 rounding only: the goal logits
    # of the cast model track the float32 ones closely.
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    low = copy.deepcopy(model).to(torch.bfloat16)
    agents = model.predicted_agents(scene)
    with torch.no_grad():
        ref = model.decode_goals(scene, model.encode_scene(scene), agents)
        got = low.decode_goals(scene, low.encode_scene(scene), agents)
    assert got["logits"].dtype == torch.float32
    assert got["position"].dtype == torch.float32
    with torch.autocast("cpu", dtype=torch.bfloat16), torch.no_grad():
        mixed = model.decode_goals(scene, model.encode_scene(scene), agents)
    for out in (got, mixed):
        for key in ("logits", "offset"):
            # bfloat16 keeps 8 significant bits: about 1 % after the stacks
            err = (out[key] - ref[key]).abs().max()
            assert err < 0.02 * ref[key].abs().max(), (key, err)


def test_autocast_forward(scene, small):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    with torch.autocast("cpu", dtype=torch.bfloat16), torch.no_grad():
        out = model(scene)
    _check_forecast(out, int(scene["agent"].predict.sum()))


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_loss_under_autocast(name, scene, small):
    # what Lightning's precision="bf16-mixed" runs
    torch.manual_seed(0)
    model = GoRela.variant(name, **small)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        losses = model.loss(scene)
    assert losses["total"].dtype == torch.float32
    assert torch.isfinite(losses["total"])
    losses["total"].backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
