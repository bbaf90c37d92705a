import math

import pytest
import torch
from torch_geometric.data import Batch, HeteroData

from pyg_gorela.models import ConstantVelocity, Forecast
from pyg_gorela.models.constant_velocity import last_two_observed


def scene(origin=(0.0, 0.0)):
    """Four agents, history of 4 steps at 0.1 s, in the scene frame."""
    T = 4
    hist = torch.zeros(4, T, 3)
    t = torch.arange(T, dtype=torch.float32)
    # 0: moves +x at 10 m/s, fully observed.
    hist[0, :, 0] = 1.0 * t
    # 1: moves +y at 5 m/s, step 2 unobserved (gap of two steps at the end).
    hist[1, :, 1] = 0.5 * t
    hist[1, :, 2] = math.pi / 2
    # 2: only the current step observed -> zero velocity.
    hist[2, :, :2] = torch.tensor([3.0, 4.0])
    # 3: not predicted.
    hist[3, :, 0] = -t
    observed = torch.ones(4, T, dtype=torch.bool)
    observed[1, 2] = False
    observed[2, :3] = False
    data = HeteroData()
    data['agent'].x = torch.zeros(4, T, 1)  # lets PyG batch the agents
    data['agent'].history_pose = hist
    data['agent'].history_observed = observed
    data['agent'].pose = hist[:, -1].clone()
    data['agent'].predict = torch.tensor([True, True, True, False])
    data.origin = torch.tensor([origin], dtype=torch.float64)
    return data


def test_last_two_observed():
    observed = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 1], [0, 0, 0, 1], [0, 0, 0, 0], [1, 0, 1, 0]], dtype=torch.bool)
    last, prev, has_two = last_two_observed(observed)
    assert last.tolist() == [3, 3, 3, 3, 2]
    assert prev.tolist() == [2, 1, 3, 3, 0]
    assert has_two.tolist() == [True, True, False, False, True]


def test_constant_velocity_on_hand_made_scene():
    data = scene()
    model = ConstantVelocity(num_future_steps=5, future_dt=0.2, history_dt=0.1)
    out = model(data)
    assert isinstance(out, Forecast)
    assert out.trajectories.shape == (3, 1, 5, 2)
    assert out.agent_index.tolist() == [0, 1, 2]
    assert torch.equal(out.probabilities, torch.ones(3, 1))
    s = torch.arange(1, 6, dtype=torch.float32) * 0.2
    expect0 = torch.stack([3.0 + 10.0 * s, torch.zeros(5)], -1)
    expect1 = torch.stack([torch.zeros(5), 1.5 + 5.0 * s], -1)
    expect2 = torch.tensor([3.0, 4.0]).expand(5, 2)
    assert torch.allclose(out.trajectories[0, 0], expect0, atol=1e-5)
    assert torch.allclose(out.trajectories[1, 0], expect1, atol=1e-5)
    assert torch.allclose(out.trajectories[2, 0], expect2)
    assert list(model.parameters()) == []
    assert 'ConstantVelocity' in str(model)


def test_constant_yaw_rate():
    # An agent on a circle of radius 10 m at 10 m/s (yaw rate 1 rad/s).
    T, dt, R = 5, 0.1, 10.0
    ang = torch.arange(T, dtype=torch.float64) * dt  # omega = 1 rad/s
    hist = torch.stack([R * ang.sin(), R * (1 - ang.cos()), ang], -1)[None].float()
    data = HeteroData()
    data['agent'].history_pose = hist
    data['agent'].history_observed = torch.ones(1, T, dtype=torch.bool)
    data['agent'].pose = hist[:, -1].clone()
    data['agent'].predict = torch.tensor([True])
    out = ConstantVelocity(num_future_steps=20, future_dt=0.1, yaw_rate=True)(data)
    future = ang[-1] + torch.arange(1, 21, dtype=torch.float64) * dt
    truth = torch.stack([R * future.sin(), R * (1 - future.cos())], -1)
    # The finite-difference velocity is a chord; the model corrects for it.
    err = (out.trajectories[0, 0].double() - truth).norm(dim=-1).max()
    assert err < 1e-3
    straight = ConstantVelocity(num_future_steps=20, future_dt=0.1)(data)
    err_cv = (straight.trajectories[0, 0].double() - truth).norm(dim=-1).max()
    assert err_cv > 10 * err
    # Zero yaw rate: identical to the straight-line model.
    data = scene()
    a = ConstantVelocity(5, 0.2, 0.1, yaw_rate=True)(data).trajectories
    b = ConstantVelocity(5, 0.2, 0.1)(data).trajectories
    assert torch.allclose(a, b, atol=1e-5)


def test_batched_scenes_and_to_city():
    batch = Batch.from_data_list([scene((1000.0, 2000.0)), scene((-5.0, 7.5))])
    out = ConstantVelocity(num_future_steps=3)(batch)
    assert out.agent_index.tolist() == [0, 1, 2, 4, 5, 6]
    assert out.batch.tolist() == [0, 0, 0, 1, 1, 1]
    city = out.to_city(batch.origin)
    assert city.dtype == torch.float64 and city.shape == (6, 1, 3, 2)
    single = ConstantVelocity(num_future_steps=3)(scene())
    assert torch.allclose(city[:3] - torch.tensor([1000.0, 2000.0], dtype=torch.float64), single.trajectories.double())
    assert torch.allclose(city[3:] - torch.tensor([-5.0, 7.5], dtype=torch.float64), single.trajectories.double())
    assert torch.allclose(
        single.to_city(torch.tensor([[1.0, 2.0]], dtype=torch.float64)),
        single.trajectories.double() + torch.tensor([1.0, 2.0]).double(),
    )
    with pytest.raises(ValueError, match="'origin'"):
        single.to_city(batch.origin)  # two rows for a single scene
    with pytest.raises(ValueError, match="'origin'"):
        out.to_city(batch.origin[:1])


def test_forecast_validation_and_bad_scene():
    with pytest.raises(ValueError, match="'probabilities'"):
        Forecast(torch.zeros(2, 3, 4, 2), torch.ones(2, 2), torch.arange(2))
    with pytest.raises(ValueError, match="'agent_index'"):
        Forecast(torch.zeros(2, 3, 4, 2), torch.ones(2, 3), torch.arange(3))
    with pytest.raises(ValueError, match="'trajectories'"):
        Forecast(torch.zeros(2, 3, 4), torch.ones(2, 3), torch.arange(2))
    data = scene()
    del data['agent'].history_observed
    with pytest.raises(ValueError, match="history_observed"):
        ConstantVelocity()(data)
    with pytest.raises(ValueError, match="'num_future_steps'"):
        ConstantVelocity(num_future_steps=0)
