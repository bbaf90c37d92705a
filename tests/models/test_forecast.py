"""Forecast.split: one scene of a batch, with scene-local agent indices."""

import pytest
import torch
from torch_geometric.data import Batch

from pyg_gorela.models import ConstantVelocity, Forecast, GoRela


@pytest.fixture(scope="module")
def batch(scene, other_scene):
    third = other_scene.clone()
    third["agent"].predict = torch.zeros_like(third["agent"].predict)  # nothing to forecast in scene 2
    first = scene.clone()
    first["agent"].predict = torch.tensor([False, True, True, True])
    return Batch.from_data_list([first, other_scene, third])


def test_split_gives_each_scene_its_own_forecast(batch, small):
    # What the user did by hand with batch, ptr and get_example, in one call.
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    with torch.no_grad():
        forecast = model(batch)
        parts = forecast.split(batch)
        assert len(parts) == batch.num_graphs == 3
        for i, part in enumerate(parts):
            scene = batch.get_example(i)
            assert part.batch is None
            assert torch.equal(part.agent_index, scene["agent"].predict.nonzero().view(-1))
            # the same forecast as the model gives on the scene alone
            alone = model(scene)
            torch.testing.assert_close(part.trajectories, alone.trajectories, atol=1e-4, rtol=0)
            torch.testing.assert_close(part.probabilities, alone.probabilities, atol=1e-5, rtol=0)
    assert [p.num_agents for p in parts] == [3, 2, 0]
    assert parts[2].trajectories.shape == (0, forecast.num_modes, forecast.num_steps, 2)


def test_split_of_one_scene_and_errors(scene, batch):
    single = ConstantVelocity()(scene)
    (part,) = single.split(scene)
    assert torch.equal(part.agent_index, single.agent_index) and part.trajectories is single.trajectories
    batched = ConstantVelocity()(batch)
    with pytest.raises(ValueError, match="refers to agent 5 but 'data' has 4 agents"):
        batched.split(scene)
    two = Forecast(single.trajectories, single.probabilities, single.agent_index, torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="the forecast is of a batch .* but 'data' is one scene"):
        two.split(scene)
    with pytest.raises(ValueError, match="'batch' is not data\\['agent'\\].batch"):
        single.split(batch)
    wrong = Forecast(batched.trajectories, batched.probabilities, batched.agent_index, batched.batch.flip(0))
    with pytest.raises(ValueError, match="'batch' is not data\\['agent'\\].batch"):
        wrong.split(batch)
    with pytest.raises(ValueError, match="refers to agent 9 but 'data' has 4 agents"):
        Forecast(single.trajectories[:1], single.probabilities[:1], torch.tensor([9])).split(scene)
