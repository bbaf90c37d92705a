import math

import pytest
import torch
from torch_geometric.testing import get_random_edge_index, withDevice

from pyg_gorela.geometry import transform_poses
from pyg_gorela.nn import (
    PairPose,
    pair_pose_dim,
    pair_pose_features,
    pair_pose_frequencies,
)


def random_poses(num, dtype=torch.float64, scale=50.0, seed=0):
    gen = torch.Generator().manual_seed(seed)
    xy = (torch.rand(num, 2, generator=gen, dtype=dtype) - 0.5) * 2 * scale
    yaw = (torch.rand(num, 1, generator=gen, dtype=dtype) - 0.5) * 2 * math.pi
    return torch.cat([xy, yaw], dim=-1)


def test_features_match_hand_computed_geometry():
    # i at the origin heading east, j at (3, 4) heading north.
    src = torch.tensor([[0.0, 0.0, 0.0]], dtype=torch.float64)
    dst = torch.tensor([[3.0, 4.0, math.pi / 2]], dtype=torch.float64)
    out = pair_pose_features(src, dst, num_freqs=4)
    assert out.shape == (1, pair_pose_dim(4)) == (1, 12)
    # alpha = pi/2; v = c_i - c_j = (-3, -4); h_j = (0, 1); d = 5.
    # sin(beta) = (v x h_j)/d = (-3*1 - (-4)*0)/5, cos(beta) = v.h_j/d = -4/5
    expected_head = torch.tensor([1.0, 0.0, -0.6, -0.8], dtype=torch.float64)
    assert torch.allclose(out[0, :4], expected_head, atol=1e-12)
    freqs = torch.exp(-4.0 * torch.arange(1, 5, dtype=torch.float64) / 4)
    assert torch.allclose(out[0, 4:8], torch.sin(5 * freqs), atol=1e-12)
    assert torch.allclose(out[0, 8:], torch.cos(5 * freqs), atol=1e-12)


def test_frequency_modes_cover_documented_wavelengths():
    inverse = 2 * math.pi / pair_pose_frequencies(16, "inverse", torch.float64)
    assert inverse[0] == pytest.approx(2 * math.pi * math.exp(0.25))  # 8.1 m
    assert inverse[-1] == pytest.approx(2 * math.pi * math.exp(4.0))  # 343 m
    paper = 2 * math.pi / pair_pose_frequencies(16, "paper", torch.float64)
    assert paper[0] == pytest.approx(4.89, abs=0.01)
    assert paper[-1] == pytest.approx(0.115, abs=0.001)
    with pytest.raises(ValueError, match="freq_mode"):
        pair_pose_frequencies(16, "vaswani")
    with pytest.raises(ValueError, match="num_freqs"):
        pair_pose_frequencies(0)


@pytest.mark.parametrize("freq_mode", ["inverse", "paper"])
def test_features_are_se2_invariant_float64(freq_mode):
    pose = random_poses(40)
    edge_index = get_random_edge_index(40, 40, 200)
    before = pair_pose_features(pose[edge_index[0]], pose[edge_index[1]], freq_mode=freq_mode)
    moved = transform_poses(pose, 2.1, (734.5, -5120.25))
    after = pair_pose_features(moved[edge_index[0]], moved[edge_index[1]], freq_mode=freq_mode)
    assert (before - after).abs().max() < 1e-9


def test_module_is_se2_invariant_float32_local_coordinates():
    torch.manual_seed(0)
    pose = random_poses(40).float()
    edge_index = get_random_edge_index(40, 40, 200)
    layer = PairPose(32)
    moved = transform_poses(pose, -0.7, (12.5, 30.0))
    assert (layer(pose, edge_index) - layer(moved, edge_index)).abs().max() < 1e-4


def test_translation_changes_nothing_but_distance_changes_features():
    pose = random_poses(10)
    edge_index = get_random_edge_index(10, 10, 30)
    far = pose.clone()
    far[0, :2] += 25.0  # move one node: edges touching it must change
    a = pair_pose_features(pose[edge_index[0]], pose[edge_index[1]])
    b = pair_pose_features(far[edge_index[0]], far[edge_index[1]])
    touches = (edge_index == 0).any(dim=0)
    assert (a[~touches] - b[~touches]).abs().max() < 1e-12
    assert (a[touches] - b[touches]).abs().amax(dim=-1).min() > 1e-3


def test_coincident_and_duplicate_poses_are_finite_with_finite_grads():
    pose = torch.tensor([[1.0, 2.0, 0.3], [1.0, 2.0, 0.3], [1.0, 2.0, -2.0]], requires_grad=True)
    edge_index = torch.tensor([[0, 1, 0, 2], [0, 0, 1, 0]])
    layer = PairPose(8)
    out = layer(pose, edge_index)
    feats = pair_pose_features(pose[edge_index[0]], pose[edge_index[1]])
    # d = 0: sin(beta) = 0, cos(beta) = 1, sin(d w) = 0, cos(d w) = 1.
    assert torch.equal(feats[0, 2:4].detach(), torch.tensor([0.0, 1.0]))
    assert torch.equal(feats[0, 4:20].detach(), torch.zeros(16))
    assert torch.equal(feats[0, 20:].detach(), torch.ones(16))
    (out.sum() + feats.sum()).backward()
    assert torch.isfinite(pose.grad).all()


def test_yaw_outside_pi_and_large_coordinates():
    pose = random_poses(20, seed=3)
    edge_index = get_random_edge_index(20, 20, 60)
    wound = pose.clone()
    wound[:, 2] += 2 * math.pi * torch.arange(-10, 10, dtype=pose.dtype)
    a = pair_pose_features(pose[edge_index[0]], pose[edge_index[1]])
    b = pair_pose_features(wound[edge_index[0]], wound[edge_index[1]])
    assert (a - b).abs().max() < 1e-9
    huge = pose.clone()
    huge[:, :2] += 1e7
    c = pair_pose_features(huge[edge_index[0]].float(), huge[edge_index[1]].float())
    assert torch.isfinite(c).all()


def test_bipartite_and_repr():
    src, dst = random_poses(7).float(), random_poses(4, seed=1).float()
    edge_index = get_random_edge_index(7, 4, 12)
    layer = PairPose(16, num_freqs=8, num_layers=3)
    out = layer((src, dst), edge_index)
    assert out.shape == (12, 16)
    expected = layer.mlp(pair_pose_features(src[edge_index[0]], dst[edge_index[1]], 8))
    assert torch.allclose(out, expected)
    assert str(layer) == "PairPose(16, num_freqs=8, freq_mode='inverse')"


def test_bad_inputs_get_clear_errors():
    pose = random_poses(5).float()
    layer = PairPose(8)
    with pytest.raises(ValueError, match=r"pose_src must have shape \[N, 3\]"):
        layer(pose[:, :2], torch.tensor([[0], [1]]))
    with pytest.raises(ValueError, match="one pose per edge"):
        pair_pose_features(pose[:3], pose[:4])
    with pytest.raises(IndexError, match="source index 5 is out of range"):
        layer(pose, torch.tensor([[5], [0]]))
    with pytest.raises(IndexError, match="target index 9 is out of range"):
        layer((pose, pose[:3]), torch.tensor([[0], [9]]))
    bad = pose.clone()
    bad[2, 1] = float("nan")
    with pytest.raises(ValueError, match="1 non-finite"):
        layer(bad, torch.tensor([[0], [1]]))
    with pytest.raises(TypeError, match="int64 or int32"):
        layer(pose, torch.tensor([[0.0], [1.0]]))


@withDevice
def test_runs_on_device(device):
    pose = random_poses(6).float().to(device)
    edge_index = get_random_edge_index(6, 6, 10).to(device)
    assert PairPose(8).to(device)(pose, edge_index).shape == (10, 8)


def test_builder_float64_poses_feed_the_layer():
    # What a user did: the lane graph builder's float64 map-frame poses straight into the layer.
    from pyg_gorela.data import build_lane_graph
    from pyg_gorela.data.synthetic import crossing_map
    from pyg_gorela.nn import HeteroPairPose

    torch.manual_seed(0)
    lane_graph = build_lane_graph(crossing_map(), spacing=3.0)
    pose = lane_graph["lane"].pose
    rel = ("lane", "successor_1", "lane")
    edge_index = lane_graph[rel].edge_index
    assert pose.dtype == torch.float64
    layer = PairPose(16)
    out = layer((pose, pose), edge_index)
    assert out.dtype == torch.float32 and out.shape == (edge_index.size(1), 16)
    # the geometry in float64, the MLP in the layer's dtype: HeteroPairPose's rule
    expected = layer.mlp(pair_pose_features(pose[edge_index[0]], pose[edge_index[1]]).float())
    torch.testing.assert_close(out, expected, atol=0, rtol=0)
    hetero = HeteroPairPose(16, [rel])
    hetero.encoder.load_state_dict(layer.state_dict())
    torch.testing.assert_close(hetero({"lane": pose}, {rel: edge_index})[rel], out, atol=0, rtol=0)
    # a float64 layer returns float64
    assert PairPose(16).double()(pose, edge_index).dtype == torch.float64


def test_float64_geometry_keeps_map_frame_precision():
    # Poses 5 km from the map origin: float64 geometry gives the local answer, float32 rounding would not.
    torch.manual_seed(0)
    pose = random_poses(30, scale=20.0)
    edge_index = get_random_edge_index(30, 30, 90)
    far = pose.clone()
    far[:, :2] += torch.tensor([5000.0, -3000.0], dtype=torch.float64)
    layer = PairPose(32, num_freqs=16, freq_mode="paper")  # the paper's frequencies amplify rounding
    local = layer(pose, edge_index)
    assert (layer(far, edge_index) - local).abs().max() < 1e-6
    assert (layer(far.float(), edge_index) - local).abs().max() > 1e-3  # 4e-3 measured


def test_bipartite_float32_and_float64_sides_are_promoted():
    agent = random_poses(3, seed=1).float()
    lane = random_poses(5, seed=2)  # float64
    edge_index = torch.tensor([[0, 1, 2, 2], [0, 4, 1, 3]])
    layer = PairPose(8)
    out = layer((agent, lane), edge_index)
    expected = layer.mlp(pair_pose_features(agent.double()[edge_index[0]], lane[edge_index[1]]).float())
    torch.testing.assert_close(out, expected, atol=0, rtol=0)


def test_cartesian_terms_match_the_displacement_in_the_targets_frame():
    # i at (10, 1) heading east, j at the origin heading north-east: v = c_i - c_j = (10, 1), and in j's frame
    # (x along h_j, y to its left) v is at lon = v.h_j, lateral y = v.(-sin, cos); w = v x h_j = -y.
    src = torch.tensor([[10.0, 1.0, 0.0]], dtype=torch.float64)
    dst = torch.tensor([[0.0, 0.0, math.pi / 4]], dtype=torch.float64)
    out = pair_pose_features(src, dst, num_freqs=4, displacement="polar+cartesian")
    assert out.shape == (1, pair_pose_dim(4, "polar+cartesian")) == (1, 28)
    # the paper's features come first, unchanged
    assert torch.equal(out[:, :12], pair_pose_features(src, dst, num_freqs=4))
    c = math.sqrt(0.5)
    lon, left = 10 * c + 1 * c, -10 * c + 1 * c
    freqs = torch.exp(-4.0 * torch.arange(1, 5, dtype=torch.float64) / 4)
    expected = torch.cat(
        [torch.sin(lon * freqs), torch.sin(-left * freqs), torch.cos(lon * freqs), torch.cos(-left * freqs)]
    )
    assert torch.allclose(out[0, 12:], expected, atol=1e-12)


def test_cartesian_features_and_module_are_se2_invariant():
    pose = random_poses(40)
    edge_index = get_random_edge_index(40, 40, 200)
    moved = transform_poses(pose, 2.1, (734.5, -5120.25))

    def feats(p):
        return pair_pose_features(p[edge_index[0]], p[edge_index[1]], displacement="polar+cartesian")

    assert (feats(pose) - feats(moved)).abs().max() < 1e-9
    torch.manual_seed(0)
    layer = PairPose(32, displacement="polar+cartesian")
    assert layer.mlp.lins[0].weight.shape[1] == 4 + 6 * 16
    small_move = transform_poses(pose.float(), -0.7, (12.5, 30.0))
    assert (layer(pose.float(), edge_index) - layer(small_move, edge_index)).abs().max() < 1e-4
    # unlike the polar terms alone, a lateral offset far ahead changes the features by more than rounding
    ahead = torch.tensor([[100.0, 0.0, 0.0], [100.0, 3.7, 0.0]], dtype=torch.float64)
    origin = torch.zeros(2, 3, dtype=torch.float64)
    polar = pair_pose_features(ahead, origin)
    both = pair_pose_features(ahead, origin, displacement="polar+cartesian")
    assert (polar[0] - polar[1]).abs().max() < (both[0] - both[1]).abs().max()


def test_cartesian_coincident_poses_have_finite_grads_and_bad_mode_is_named():
    pose = torch.tensor([[1.0, 2.0, 0.3], [1.0, 2.0, 0.3]], requires_grad=True)
    layer = PairPose(8, displacement="polar+cartesian")
    layer(pose, torch.tensor([[0, 1], [1, 0]])).sum().backward()
    assert torch.isfinite(pose.grad).all()
    assert str(layer) == "PairPose(8, num_freqs=16, freq_mode='inverse', displacement='polar+cartesian')"
    for make in (
        lambda: PairPose(8, displacement="cartesian"),
        lambda: pair_pose_dim(16, "cartesian"),
        lambda: pair_pose_features(pose, pose, displacement="cartesian"),
    ):
        with pytest.raises(ValueError, match=r"displacement must be one of \('polar', 'polar\+cartesian'\)"):
            make()
