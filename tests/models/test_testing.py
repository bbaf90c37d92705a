"""pyg_gorela.testing: the viewpoint-invariance tools themselves."""

import math

import pytest
import torch

from pyg_gorela.models import Forecast
from pyg_gorela.testing import MAX_MATCHED_MODES, assert_se2_invariant, mode_set_distance, se2_invariance_error


def random_forecast(agents=5, modes=4, steps=7, seed=0):
    gen = torch.Generator().manual_seed(seed)
    traj = torch.randn(agents, modes, steps, 2, generator=gen, dtype=torch.float64) * 10
    prob = torch.rand(agents, modes, generator=gen, dtype=torch.float64)
    return traj, prob / prob.sum(-1, keepdim=True)


def test_mode_set_distance_ignores_the_order_of_the_modes():
    traj, prob = random_forecast()
    perm = torch.tensor([2, 0, 3, 1])
    shuffled, shuffled_prob = traj[:, perm], prob[:, perm]
    assert torch.equal(mode_set_distance(traj, prob, traj, prob), torch.zeros(5, dtype=torch.float64))
    assert torch.equal(mode_set_distance(traj, prob, shuffled, shuffled_prob), torch.zeros(5, dtype=torch.float64))
    # compared mode by mode, the same sets are far apart
    unmatched = mode_set_distance(traj, prob, shuffled, shuffled_prob, match_modes=False)
    assert (unmatched > 1.0).all()


def test_mode_set_distance_measures_the_moved_mode_and_never_exceeds_the_unmatched():
    traj, prob = random_forecast()
    moved = traj.clone()
    moved[1, 2, 4] += torch.tensor([0.3, -0.4], dtype=torch.float64)  # 0.5 m
    dist = mode_set_distance(traj, prob, moved, prob)
    torch.testing.assert_close(dist, torch.tensor([0, 0.5, 0, 0, 0], dtype=torch.float64))
    other, other_prob = random_forecast(seed=1)
    matched = mode_set_distance(traj, prob, other, other_prob)
    unmatched = mode_set_distance(traj, prob, other, other_prob, match_modes=False)
    assert (matched <= unmatched).all() and (matched > 0).all()
    # a probability difference counts where it is the larger one
    tilted = prob.clone()
    tilted[3] = torch.tensor([0.7, 0.1, 0.1, 0.1], dtype=torch.float64)
    expected = (tilted[3] - prob[3]).abs().max()
    assert mode_set_distance(traj, prob, traj, tilted)[3] >= expected - 1e-12


def test_mode_set_distance_errors():
    traj, prob = random_forecast()
    with pytest.raises(ValueError, match=r"\[A, K, T, 2\]"):
        mode_set_distance(traj, prob, traj[:, :3], prob)
    with pytest.raises(ValueError, match="prob and other_prob"):
        mode_set_distance(traj, prob[:, :3], traj, prob)
    many, many_prob = random_forecast(modes=MAX_MATCHED_MODES + 1)
    with pytest.raises(ValueError, match="match_modes=False"):
        mode_set_distance(many, many_prob, many, many_prob)
    assert mode_set_distance(many, many_prob, many, many_prob, match_modes=False).eq(0).all()


class FanModel(torch.nn.Module):
    """Three straight 20 m fans per agent with equal probabilities, ranked by
    the scene-frame x of their end points: the same set in every frame, but
    an order that depends on the frame."""

    def __init__(self, nan: bool = False):
        super().__init__()
        self.nan = nan

    def forward(self, data):
        agent = data["agent"]
        index = agent.predict.nonzero().view(-1)
        pose = agent.pose[index]
        yaw = pose[:, 2:] + torch.tensor([-0.4, 0.0, 0.4])  # [P, 3]
        step = torch.arange(1, 6, dtype=pose.dtype) * 4.0  # [5]
        direction = torch.stack([yaw.cos(), yaw.sin()], -1)  # [P, 3, 2]
        traj = pose[:, None, None, :2] + direction[:, :, None] * step[None, None, :, None]
        order = traj[:, :, -1, 0].argsort(dim=1)
        traj = torch.gather(traj, 1, order[..., None, None].expand_as(traj))
        if self.nan:
            traj = traj.clone()
            traj[0, 0, 0, 0] = float("nan")
        return Forecast(traj, torch.full((index.numel(), 3), 1 / 3), index)


def test_se2_invariance_error_matches_modes_across_frames(scene):
    model = FanModel()
    transforms = [(2.0, (3000.0, -7000.0)), (math.pi / 2, (0.0, 0.0))]
    # the fans' rank order changes with the rotation, the set does not
    assert se2_invariance_error(model, scene, transforms, match_modes=False) > 1.0
    assert assert_se2_invariant(model, scene, transforms=transforms) < 1e-4


def test_se2_invariance_error_reports_nan(scene):
    error = se2_invariance_error(FanModel(nan=True), scene)
    assert math.isnan(error)
    with pytest.raises(AssertionError, match="not SE\\(2\\) invariant"):
        assert_se2_invariant(FanModel(nan=True), scene)
