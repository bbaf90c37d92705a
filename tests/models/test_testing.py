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


# Any model on any heterogeneous graph ##########################################################################

from torch_geometric.data import HeteroData  # noqa: E402

from pyg_gorela.nn import HeteroHMP, HeteroPairPose  # noqa: E402
from pyg_gorela.testing import (  # noqa: E402
    assert_graph_invariant,
    geometric_attributes,
    graph_invariance_errors,
    transform_graph,
    transform_scene,
)


def with_signs(scene):
    """The scene plus a node type of the user's own: three signs with poses, each linked to two lane nodes."""
    data = scene.clone()
    data["sign"].pose = torch.tensor([[5.0, 3.0, 0.2], [-20.0, -4.0, 1.0], [30.0, 8.0, -2.5]])
    data["sign"].x = torch.randn(3, 4, generator=torch.Generator().manual_seed(0))
    data["sign", "near", "lane"].edge_index = torch.tensor([[0, 0, 1, 1, 2, 2], [0, 5, 10, 15, 20, 25]])
    return data


class SignModel(torch.nn.Module):
    """A user's model: PairPose over every relation, one exact HMP layer."""

    def __init__(self, data):
        super().__init__()
        self.pair_pose = HeteroPairPose(16, data.edge_types)
        widths = {t: data[t].x.flatten(1).size(1) for t in data.node_types}
        self.hmp = HeteroHMP(widths, 32, data.edge_types, edge_dim=16)

    def forward(self, data):
        x_dict = {t: data[t].x.flatten(1) for t in data.node_types}
        edge_attr = self.pair_pose(data.pose_dict, data.edge_index_dict)
        return self.hmp(x_dict, data.edge_index_dict, edge_attr)


def test_transform_scene_moves_the_poses_of_every_node_type(scene):
    data = with_signs(scene)
    moved = transform_scene(data, 0.5, (100.0, -50.0))
    # the user's node type was left unchanged before: a model reading it looked broken
    expected = torch.cat(
        [
            torch.stack(
                [
                    data["sign"].pose[:, 0] * math.cos(0.5) - data["sign"].pose[:, 1] * math.sin(0.5),
                    data["sign"].pose[:, 0] * math.sin(0.5) + data["sign"].pose[:, 1] * math.cos(0.5),
                ],
                -1,
            ),
            data["sign"].pose[:, 2:] + 0.5,
        ],
        -1,
    )
    torch.testing.assert_close(moved["sign"].pose, expected)
    for node_type in ("lane", "agent"):
        assert not torch.equal(moved[node_type].pose, data[node_type].pose)
    torch.testing.assert_close(
        moved.origin, transform_graph(data, 0.5, (100.0, -50.0), points=[("agent", "y")]).origin, atol=0, rtol=0
    )


def test_graph_invariance_of_a_user_model_on_a_user_graph(scene):
    torch.manual_seed(0)
    data = with_signs(scene)
    model = SignModel(data).eval()
    errors = graph_invariance_errors(model, data)
    assert set(errors) == {"lane", "agent", "sign"}
    assert max(errors.values()) < 1e-4
    assert assert_graph_invariant(model, data) < 1e-4
    # what the naive check did: the sign poses not moved -> the invariant model looks broken
    naive = graph_invariance_errors(model, data, fixed=[("sign", "pose")])
    assert naive["lane"] > 1e-2


def test_nothing_is_left_unmoved_silently(scene):
    data = with_signs(scene)
    with pytest.raises(ValueError, match=r"data\['sign'\].pose looks like a pose or position but would not be moved"):
        transform_graph(data, 0.3, poses=[("lane", "pose"), ("agent", "pose"), ("agent", "history_pose")])
    with pytest.raises(
        ValueError, match=r"data\['agent'\].pose, data\['agent'\].history_pose, data\['sign'\].pose look like a pose"
    ):
        graph_invariance_errors(SignModel(data), data, poses=[("lane", "pose")])
    data["sign"].corner_pos = torch.zeros(3, 2)
    assert geometric_attributes(data) == (
        [("lane", "pose"), ("agent", "pose"), ("agent", "history_pose"), ("sign", "pose")],
        [("sign", "corner_pos")],
    )
    moved = transform_graph(data, 0.3, (1.0, 2.0))  # by name: both moved
    assert torch.equal(moved["sign"].corner_pos, torch.zeros(3, 2))  # relative to the moved origin: rotated zeros
    with pytest.raises(ValueError, match=r"has no attribute 'heading'"):
        transform_graph(data, 0.3, vectors=[("sign", "heading")])
    with pytest.raises(ValueError, match=r"named in both poses= and fixed="):
        transform_graph(data, 0.3, poses=[("sign", "pose")], fixed=[("sign", "pose")])
    with pytest.raises(ValueError, match=r"points= needs floating tensors of shape \[\.\.\., 2\], but data\['sign'\]"):
        transform_graph(data, 0.3, points=[("sign", "pose"), ("sign", "corner_pos")])


def test_graph_without_origin_is_translated_and_outputs_are_mapped_back():
    gen = torch.Generator().manual_seed(0)
    data = HeteroData()
    data["car"].pose = torch.randn(6, 3, generator=gen, dtype=torch.float64) * 10
    data["car"].velocity = torch.randn(6, 2, generator=gen, dtype=torch.float64)
    angle, t = 1.1, (30.0, -40.0)
    moved = transform_graph(data, angle, t, vectors=[("car", "velocity")])
    c, s = math.cos(angle), math.sin(angle)
    R = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    torch.testing.assert_close(moved["car"].pose[:, :2], data["car"].pose[:, :2] @ R.T + torch.tensor(t).double())
    torch.testing.assert_close(moved["car"].velocity, data["car"].velocity @ R.T)

    def model(d):  # equivariant outputs of each kind, and one invariant
        pose, vel = d["car"].pose, d["car"].velocity
        ahead = pose[:, :2] + vel  # a point
        return {"ahead": ahead, "pose": pose, "vel": 2 * vel, "speed": vel.norm(dim=-1)}

    kinds = {"ahead": "points", "pose": "poses", "vel": "vectors", "speed": "invariant"}
    errors = graph_invariance_errors(model, data, kinds, vectors=[("car", "velocity")])
    assert max(errors.values()) < 1e-9
    # compared as the wrong kind, an equivariant output is not invariant
    with pytest.raises(AssertionError, match=r"outputs moved \('ahead' by .*\)"):
        assert_graph_invariant(model, data, {"ahead": "invariant"}, vectors=[("car", "velocity")])
    # a velocity left out of vectors= is not moved: the check says the model is not invariant
    assert graph_invariance_errors(model, data, {"vel": "vectors"}, fixed=[])["vel"] > 0.1


def test_graph_invariance_output_errors(scene):
    model = FanModel()
    with pytest.raises(ValueError, match=r"the model returned a Forecast: name the outputs"):
        graph_invariance_errors(model, scene)
    with pytest.raises(ValueError, match=r"has no 'trajectory'"):
        graph_invariance_errors(model, scene, {"trajectory": "points"})
    with pytest.raises(ValueError, match=r"outputs\['trajectories'\] is 'point'"):
        graph_invariance_errors(model, scene, {"trajectories": "point"})
    # a Forecast's fields by name: the mode order of the fans depends on the frame, so compare the set elsewhere
    error = graph_invariance_errors(model, scene, {"probabilities": "invariant", "agent_index": "invariant"})
    assert error == {"probabilities": 0.0, "agent_index": 0.0}
    assert math.isnan(graph_invariance_errors(FanModel(nan=True), scene, {"trajectories": "points"})["trajectories"])
