"""PairPose and HMPConv inside a model converted by torch_geometric.nn.to_hetero."""

import pytest
import torch
from torch_geometric.nn import to_hetero

from pyg_gorela.data import build_lane_graph, build_scene_graph
from pyg_gorela.data.synthetic import crossing_map, crossing_tracks
from pyg_gorela.nn import HMPConv, PairPose


class PosedGNN(torch.nn.Module):
    """What the user wrote: PairPose inside the model, its edge embeddings into two HMPConv layers."""

    def __init__(self):
        super().__init__()
        self.pair_pose = PairPose(16)
        self.conv1 = HMPConv((-1, -1), 32, edge_dim=16)
        self.conv2 = HMPConv((32, 32), 32, edge_dim=16)

    def forward(self, x, pose, edge_index):
        edge_attr = self.pair_pose(pose, edge_index)
        x = self.conv1(x, edge_index, edge_attr)
        return self.conv2(x, edge_index, edge_attr)


class EdgeAttrGNN(torch.nn.Module):
    """The other pattern: edge attributes computed outside and passed in."""

    def __init__(self):
        super().__init__()
        self.conv = HMPConv((-1, -1), 32, edge_dim=16)

    def forward(self, x, edge_index, edge_attr):
        return self.conv(x, edge_index, edge_attr)


@pytest.fixture(scope="module")
def scene():
    data = build_scene_graph(build_lane_graph(crossing_map(), spacing=3.0), crossing_tracks())
    data["agent"].x = data["agent"].x.flatten(1)  # one row of history inputs per agent
    return data


def per_relation_max(outputs, node_types):
    """``to_hetero(aggr="max")``'s combination of per-relation outputs: the element-wise maximum per type."""
    combined = {}
    for (_, _, dst), out in outputs.items():
        combined[dst] = out if dst not in combined else torch.maximum(combined[dst], out)
    return {t: combined[t] for t in node_types}


def test_pair_pose_inside_to_hetero_is_an_edge_level_layer(scene):
    torch.manual_seed(0)
    model = to_hetero(PosedGNN(), scene.metadata(), aggr="max")
    out = model(scene.x_dict, scene.pose_dict, scene.edge_index_dict)  # raised a size mismatch before
    assert {t: tuple(v.shape) for t, v in out.items()} == {"lane": (115, 32), "agent": (4, 32)}
    # the converted model is the per-relation computation with each relation's own copies
    edge_attr = {}
    for edge_type, edge_index in scene.edge_index_dict.items():
        src, _, dst = edge_type
        pose = scene[src].pose if src == dst else (scene[src].pose, scene[dst].pose)
        edge_attr[edge_type] = model.pair_pose["__".join(edge_type)](pose, edge_index)
    assert edge_attr[("agent", "to_lane", "lane")].shape == (4, 16)
    h = scene.x_dict
    for conv in (model.conv1, model.conv2):
        h = per_relation_max(
            {e: conv["__".join(e)]((h[e[0]], h[e[2]]), ei, edge_attr[e]) for e, ei in scene.edge_index_dict.items()},
            h,
        )
    for node_type in out:
        torch.testing.assert_close(out[node_type], h[node_type], atol=1e-6, rtol=0)
    # each relation's PairPose copy is trained through its relation (where its messages win a max)
    sum(v.sum() for v in out.values()).backward()
    trained = [e for e in scene.edge_types if model.pair_pose["__".join(e)].mlp.lins[0].weight.grad.abs().sum() > 0]
    assert {("lane", "successor_1", "lane"), ("agent", "to_lane", "lane"), ("lane", "to_agent", "agent")} <= set(
        trained
    )


def test_to_hetero_model_is_se2_invariant(scene):
    from pyg_gorela.testing import assert_graph_invariant

    torch.manual_seed(0)
    model = to_hetero(PosedGNN(), scene.metadata(), aggr="max").eval()
    model(scene.x_dict, scene.pose_dict, scene.edge_index_dict)  # initialises the lazy layers
    error = assert_graph_invariant(lambda d: model(d.x_dict, d.pose_dict, d.edge_index_dict), scene, atol=1e-4)
    assert error < 1e-4


def test_to_hetero_with_edge_attributes_passed_in(scene):
    torch.manual_seed(0)
    pair_pose = PairPose(16)
    edge_attr = {
        e: pair_pose(scene[e[0]].pose if e[0] == e[2] else (scene[e[0]].pose, scene[e[2]].pose), ei)
        for e, ei in scene.edge_index_dict.items()
    }
    model = to_hetero(EdgeAttrGNN(), scene.metadata(), aggr="max")
    out = model(scene.x_dict, scene.edge_index_dict, edge_attr)
    expected = per_relation_max(
        {
            e: model.conv["__".join(e)]((scene.x_dict[e[0]], scene.x_dict[e[2]]), ei, edge_attr[e])
            for e, ei in scene.edge_index_dict.items()
        },
        scene.x_dict,
    )
    for node_type in out:
        torch.testing.assert_close(out[node_type], expected[node_type], atol=1e-6, rtol=0)
