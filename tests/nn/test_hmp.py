import math

import pytest
import torch
from torch_geometric.nn import HeteroConv, SAGEConv, to_hetero
from torch_geometric.testing import get_random_edge_index, withDevice
from torch_geometric.utils import scatter

from pyg_gorela.geometry import transform_poses
from pyg_gorela.nn import HeteroHMP, HeteroPairPose, HMPConv, PairPose, scatter_max

from hmp_reference import EDGE_TYPES, make_scene, reference_update  # noqa: E402


def test_hmpconv_matches_hand_written_formula():
    torch.manual_seed(0)
    conv = HMPConv((5, 3), 4, edge_dim=2)
    x_src, x_dst = torch.randn(6, 5), torch.randn(4, 3)
    edge_index = torch.tensor([[0, 1, 2, 3, 5, 5], [0, 0, 1, 1, 1, 2]])
    edge_attr = torch.randn(6, 2)
    out = conv((x_src, x_dst), edge_index, edge_attr)
    assert out.shape == (4, 4)
    for j in range(4):
        incoming = (edge_index[1] == j).nonzero().flatten().tolist()
        msgs = [
            conv.lin_src.weight @ x_src[edge_index[0, e]] + conv.lin_edge.weight @ edge_attr[e] + conv.lin_edge.bias
            for e in incoming
        ]
        aggr = torch.stack(msgs).amax(0) if msgs else torch.zeros(4)
        expected = reference_update(conv.update_fn, aggr, x_dst[j])
        assert torch.allclose(out[j], expected, atol=1e-5), j
    assert str(conv) == "HMPConv((5, 3), 4, edge_dim=2)"


def test_hmpconv_homogeneous_without_edge_attr():
    conv = HMPConv(8, 8)
    x = torch.randn(10, 8)
    out = conv(x, get_random_edge_index(10, 10, 30))
    assert out.shape == (10, 8)
    with pytest.raises(ValueError, match="edge_dim=None"):
        conv(x, get_random_edge_index(10, 10, 30), torch.randn(30, 2))


def test_hetero_hmp_is_one_max_over_all_relations():
    torch.manual_seed(0)
    data = make_scene()
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4)
    out = layer(data.x_dict, data.edge_index_dict, data.edge_attr_dict)
    for node_type in ("lane", "agent"):
        x = data[node_type].x
        for j in range(x.size(0)):
            msgs = []
            for edge_type in EDGE_TYPES:
                src_type, _, dst_type = edge_type
                if dst_type != node_type:
                    continue
                key = "__".join(edge_type)
                ei = data[edge_type].edge_index
                for e in (ei[1] == j).nonzero().flatten().tolist():
                    msgs.append(
                        layer.lin_src[key].weight @ data[src_type].x[ei[0, e]]
                        + layer.lin_edge[key].weight @ data[edge_type].edge_attr[e]
                        + layer.lin_edge[key].bias
                    )
            aggr = torch.stack(msgs).amax(0) if msgs else torch.zeros(7)
            expected = reference_update(layer.update_fn[node_type], aggr, x[j])
            assert torch.allclose(out[node_type][j], expected, atol=1e-5)


def test_heteroconv_max_is_not_exact_but_hetero_hmp_is():
    # Node 0 receives only negative messages from relation A and none from
    # relation B: HeteroConv's per-relation zero for B wins the max.
    torch.manual_seed(0)
    x = {"n": torch.randn(3, 4)}
    ei = {("n", "a", "n"): torch.tensor([[1, 2], [0, 0]]), ("n", "b", "n"): torch.tensor([[0], [1]])}
    layer = HeteroHMP(4, 4, list(ei))
    messages = layer.message(("n", "a", "n"), x["n"], ei[("n", "a", "n")][0], None)
    exact = messages.amax(0)
    per_relation_max = torch.maximum(exact, torch.zeros(4))
    out = layer(x, ei)["n"][0]
    assert torch.allclose(out, reference_update(layer.update_fn["n"], exact, x["n"][0]), atol=1e-6)
    if not torch.equal(exact, per_relation_max):
        assert not torch.allclose(out, reference_update(layer.update_fn["n"], per_relation_max, x["n"][0]), atol=1e-6)


def test_locality_and_duplicate_edges():
    torch.manual_seed(0)
    data = make_scene()
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4)
    out = layer(data.x_dict, data.edge_index_dict, data.edge_attr_dict)
    lane_ei = {e: data[e].edge_index for e in EDGE_TYPES if e[2] == "lane"}
    j = 3
    sources = {(e[0], int(s)) for e, ei in lane_ei.items() for s in ei[0][ei[1] == j]}
    # Perturb every node that is neither j nor a source of j.
    x_dict = {t: v.clone() for t, v in data.x_dict.items()}
    for node_type, x in x_dict.items():
        for i in range(x.size(0)):
            if (node_type, i) not in sources and not (node_type == "lane" and i == j):
                x[i] += torch.randn_like(x[i]) * 10
    # Remove every edge not arriving at lane j, and duplicate those that do.
    ei_dict, ea_dict = {}, {}
    for e in EDGE_TYPES:
        ei, ea = data[e].edge_index, data[e].edge_attr
        keep = (ei[1] == j) if e[2] == "lane" else torch.zeros_like(ei[1], dtype=bool)
        ei_dict[e] = torch.cat([ei[:, keep], ei[:, keep]], dim=1)
        ea_dict[e] = torch.cat([ea[keep], ea[keep]])
    out2 = layer(x_dict, ei_dict, ea_dict)
    assert torch.allclose(out["lane"][j], out2["lane"][j], atol=1e-6)
    # Perturbing an incoming edge attribute does change node j.
    e = next(e for e, ei in ei_dict.items() if (ei[1] == j).any())
    ea_dict[e] = ea_dict[e] + 1.0
    assert not torch.allclose(layer(x_dict, ei_dict, ea_dict)["lane"][j], out["lane"][j], atol=1e-4)


def test_missing_relations_and_nodes_without_incoming_edges():
    data = make_scene()
    layer = HeteroHMP({"lane": 8, "agent": 6, "crosswalk": 3}, 7, EDGE_TYPES, edge_dim=4)
    x_dict = dict(data.x_dict, crosswalk=torch.randn(2, 3))
    only_lanes = {EDGE_TYPES[0]: data[EDGE_TYPES[0]].edge_index}
    out = layer(x_dict, only_lanes, data.edge_attr_dict)
    assert set(out) == {"lane", "agent", "crosswalk"}
    expected = reference_update(layer.update_fn["crosswalk"], torch.zeros(7), x_dict["crosswalk"][0])
    assert torch.allclose(out["crosswalk"][0], expected, atol=1e-6)
    assert all(torch.isfinite(v).all() for v in out.values())
    empty = {EDGE_TYPES[0]: torch.empty(2, 0, dtype=torch.long)}
    out = layer(x_dict, empty, {EDGE_TYPES[0]: torch.empty(0, 4)})
    assert out["lane"].shape == (12, 7)


def stack_outputs(encoder, layers, data, pose_dict):
    edge_attr = encoder(pose_dict, data.edge_index_dict)
    x_dict = data.x_dict
    for layer in layers:
        x_dict = layer(x_dict, data.edge_index_dict, edge_attr)
    return x_dict


@pytest.mark.parametrize("displacement", ["polar", "polar+cartesian"])
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 1e-4)])
def test_three_layer_stack_with_pair_pose_is_se2_invariant(dtype, tol, displacement):
    torch.manual_seed(0)
    data = make_scene(dtype, channels=(16, 16))
    encoder = HeteroPairPose(16, EDGE_TYPES, displacement=displacement).to(dtype)
    layers = [HeteroHMP(16, 16, EDGE_TYPES, edge_dim=16).to(dtype) for _ in range(3)]
    poses = {t: data[t].pose for t in ("lane", "agent")}
    out = stack_outputs(encoder, layers, data, poses)
    for angle in (0.5, math.pi, -2.5):
        moved = {t: transform_poses(p, angle, (40.0, -25.0)) for t, p in poses.items()}
        out2 = stack_outputs(encoder, layers, data, moved)
        for t in out:
            assert (out[t] - out2[t]).abs().max() < tol
    # The stack does look at geometry: moving one node changes its outputs.
    poses["agent"] = poses["agent"].clone()
    poses["agent"][0, :2] += 30.0
    out3 = stack_outputs(encoder, layers, data, poses)
    assert (out3["agent"] - out["agent"]).abs().max() > 1e-3


def test_hetero_pair_pose_gives_each_encoder_the_displacement_terms():
    data = make_scene(channels=(16, 16))
    poses = {t: data[t].pose for t in ("lane", "agent")}
    for shared in (True, False):
        torch.manual_seed(0)
        encoder = HeteroPairPose(8, EDGE_TYPES, shared=shared, displacement="polar+cartesian")
        assert all(m.displacement == "polar+cartesian" for m in encoder.modules() if isinstance(m, PairPose))
        out = encoder(poses, data.edge_index_dict)
        for e in EDGE_TYPES:
            ei = data[e].edge_index
            feats = encoder.features(poses, e, ei)
            assert feats.shape == (ei.size(1), 4 + 6 * 16)
            mlp = encoder.encoder.mlp if shared else encoder.encoders["__".join(e)].mlp
            assert torch.allclose(out[e], mlp(feats), atol=1e-6)


def test_gradients_reach_every_parameter():
    data = make_scene(channels=(16, 16))
    encoder = HeteroPairPose(16, EDGE_TYPES, shared=False)
    layers = torch.nn.ModuleList([HeteroHMP(16, 16, EDGE_TYPES, edge_dim=16) for _ in range(2)])
    poses = {t: data[t].pose for t in ("lane", "agent")}
    out = stack_outputs(encoder, layers, data, poses)
    sum(o.pow(2).sum() for o in out.values()).backward()
    for name, p in [*encoder.named_parameters(), *layers.named_parameters()]:
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_inside_heteroconv_next_to_a_stock_layer():
    data = make_scene(channels=(8, 8))
    conv = HeteroConv(
        {
            ("lane", "succ", "lane"): HMPConv(8, 16, edge_dim=4),
            ("agent", "to_lane", "lane"): HMPConv((8, 8), 16, edge_dim=4),
            ("lane", "to_agent", "agent"): SAGEConv((8, 8), 16),
        },
        aggr="max",
    )
    out = conv(
        data.x_dict,
        data.edge_index_dict,
        edge_attr_dict={k: v for k, v in data.edge_attr_dict.items() if k != ("lane", "to_agent", "agent")},
    )
    assert out["lane"].shape == (12, 16) and out["agent"].shape == (5, 16)
    sum(o.sum() for o in out.values()).backward()
    assert all(p.grad is not None for p in conv.parameters())


class HomogeneousNet(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.conv1 = HMPConv(8, 16)
        self.conv2 = HMPConv(16, 16)

    def forward(self, x, edge_index):
        return self.conv2(self.conv1(x, edge_index), edge_index)


def test_to_hetero_conversion():
    data = make_scene(channels=(8, 8))
    model = to_hetero(HomogeneousNet(), data.metadata(), aggr="max")
    out = model(data.x_dict, data.edge_index_dict)
    assert out["lane"].shape == (12, 16) and out["agent"].shape == (5, 16)


def test_bad_inputs_get_clear_errors():
    data = make_scene()
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4)
    ea = dict(data.edge_attr_dict)
    ea[EDGE_TYPES[1]] = torch.randn(14, 5)
    with pytest.raises(
        ValueError,
        match=r"must have shape \[E, 4\], got "
        r"\[14, 5\]",
    ):
        layer(data.x_dict, data.edge_index_dict, ea)
    ei = dict(data.edge_index_dict)
    ei[EDGE_TYPES[2]] = torch.tensor([[5], [0]])  # only 5 agents
    with pytest.raises(IndexError, match="source index 5 is out of range"):
        layer(data.x_dict, ei, data.edge_attr_dict)
    with pytest.raises(ValueError, match="no features for node types"):
        layer({"lane": data["lane"].x}, data.edge_index_dict, data.edge_attr_dict)
    with pytest.raises(ValueError, match="in_channels has no width"):
        HeteroHMP({"lane": 8}, 7, EDGE_TYPES)
    with pytest.raises(ValueError, match="is required"):
        layer(data.x_dict, data.edge_index_dict, {})


def count_host_reads(monkeypatch):
    """Counts the ways a forward can read a tensor back to Python (each
    one a device synchronisation on a GPU)."""
    reads = []
    for name in ("item", "tolist", "__bool__", "__int__", "__float__"):
        original = getattr(torch.Tensor, name)

        def read(self, *args, _original=original, **kwargs):
            reads.append(1)
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(torch.Tensor, name, read)
    return reads


def test_edge_index_checks_read_back_once_and_name_the_bad_relation(monkeypatch):
    data = make_scene()
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4)
    pair_pose = HeteroPairPose(4, EDGE_TYPES)
    reads = count_host_reads(monkeypatch)
    layer(data.x_dict, data.edge_index_dict, data.edge_attr_dict)
    assert len(reads) == 1  # all five relations' ranges in one read-back
    pair_pose(data.pose_dict, data.edge_index_dict)
    # one for the ranges, one finiteness check per node type
    assert len(reads) == 1 + 1 + 2
    ei = dict(data.edge_index_dict)
    ei[EDGE_TYPES[3]] = torch.tensor([[0, 3], [1, 5]])  # lane -> 5 agents
    ei[EDGE_TYPES[4]] = torch.tensor([[-1], [0]])
    for module, inputs in ((layer, (data.x_dict, ei, data.edge_attr_dict)), (pair_pose, (data.pose_dict, ei))):
        # the first bad relation in the layer's order, by name
        with pytest.raises(
            IndexError,
            match=r"edge_index_dict\[\('lane', "
            r"'to_agent', 'agent'\)\] target index 5 is out "
            r"of range for 5 target nodes",
        ):
            module(*inputs)
    ei[EDGE_TYPES[3]] = data.edge_index_dict[EDGE_TYPES[3]]
    with pytest.raises(
        IndexError,
        match=r"'to_agent', 'agent'\)\] holds "
        r"negative node indices",
    ):
        layer(data.x_dict, ei, data.edge_attr_dict)


def test_scatter_max_matches_pyg_and_has_valid_subgradient():
    torch.manual_seed(0)
    src = torch.randn(50, 6, dtype=torch.float64, requires_grad=True)
    index = torch.randint(0, 9, (50,))
    index[index == 4] = 3  # node 4 gets nothing
    out = scatter_max(src, index, 10)
    assert torch.equal(out, scatter(src, index, 0, 10, reduce="max"))
    assert torch.equal(out[4], torch.zeros(6, dtype=torch.float64))
    assert torch.autograd.gradcheck(lambda s: scatter_max(s, index, 10), (src,))
    # Ties: the whole gradient goes to one of the tied edges.
    tied = torch.ones(3, 2, requires_grad=True)
    scatter_max(tied, torch.zeros(3, dtype=torch.long), 1).sum().backward()
    assert torch.equal(tied.grad.sum(0), torch.ones(2))


@withDevice
def test_runs_on_device(device):
    data = make_scene().to(device)
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4).to(device)
    out = layer(data.x_dict, data.edge_index_dict, data.edge_attr_dict)
    assert out["agent"].device.type == torch.device(device).type


def test_relations_the_layer_does_not_know_are_refused():
    # A typo in a relation name must not read as a graph without its edges;
    # relations of the layer that are absent stay allowed (see
    # test_missing_relations_and_nodes_without_incoming_edges).
    data = make_scene()
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4)
    pair_pose = HeteroPairPose(4, EDGE_TYPES)
    typo = ("lane", "succesor_1", "lane")
    ei = {**data.edge_index_dict, typo: data[EDGE_TYPES[0]].edge_index}
    ea = {**data.edge_attr_dict, typo: data[EDGE_TYPES[0]].edge_attr}
    message = (
        r"edge_index_dict has relations \[\('lane', 'succesor_1', "
        r"'lane'\)\] that this layer has no weights for; its "
        r"relations are \[\('lane', 'succ', 'lane'\), "
    )
    with pytest.raises(ValueError, match=message):
        layer(data.x_dict, ei, data.edge_attr_dict)
    with pytest.raises(ValueError, match=message):
        pair_pose(data.pose_dict, ei)
    with pytest.raises(
        ValueError,
        match=r"edge_attr_dict has relations "
        r"\[\('lane', 'succesor_1', 'lane'\)\]",
    ):
        layer(data.x_dict, data.edge_index_dict, ea)


def test_hmpconv_aggregates_with_the_max_only():
    assert HMPConv(8, 8, aggr="max").aggr == "max"
    with pytest.raises(
        ValueError,
        match=r"HMPConv aggregates its messages "
        r"with the maximum \(the paper's layer\); got "
        r"aggr='mean'",
    ):
        HMPConv(8, 8, aggr="mean")


class LazyNet(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.conv1 = HMPConv((-1, -1), 16, edge_dim=-1)
        self.conv2 = HMPConv(16, 16)

    def forward(self, x, edge_index, edge_attr):
        return self.conv2(self.conv1(x, edge_index, edge_attr), edge_index)


def test_lazy_sizes_under_to_hetero_with_node_types_of_different_widths():
    torch.manual_seed(0)
    data = make_scene(channels=(8, 6))  # lanes 8 wide, agents 6
    # edge embeddings of two widths: PairPose(3) from lanes, PairPose(5)
    # from agents
    encoders = {"lane": PairPose(3), "agent": PairPose(5)}
    edge_attr = {e: encoders[e[0]]((data[e[0]].pose, data[e[2]].pose), v) for e, v in data.edge_index_dict.items()}
    model = to_hetero(LazyNet(), data.metadata(), aggr="max")
    out = model(data.x_dict, data.edge_index_dict, edge_attr)
    assert out["lane"].shape == (12, 16) and out["agent"].shape == (5, 16)
    conv = model.conv1["agent__to_lane__lane"]
    assert conv.lin_src.weight.shape == (16, 6)
    assert conv.lin_edge.weight.shape == (16, 5)
    assert conv.update_fn.lin_dst.weight.shape == (16, 8)
    sum(o.sum() for o in out.values()).backward()
    assert all(p.grad is not None for p in model.parameters())
    # initialised once: a second call uses the same weights
    again = model(data.x_dict, data.edge_index_dict, edge_attr)
    torch.testing.assert_close(again["lane"], out["lane"])
    assert str(HMPConv((-1, -1), 16, edge_dim=-1)) == "HMPConv((-1, -1), 16, edge_dim=-1)"


def test_lazy_hmpconv_equals_the_sized_one():
    torch.manual_seed(0)
    sized = HMPConv((5, 3), 4, edge_dim=2)
    lazy = HMPConv((-1, -1), 4, edge_dim=-1)
    x_src, x_dst = torch.randn(6, 5), torch.randn(4, 3)
    edge_index = torch.tensor([[0, 1, 2, 3, 5, 5], [0, 0, 1, 1, 1, 2]])
    edge_attr = torch.randn(6, 2)
    lazy((x_src, x_dst), edge_index, edge_attr)  # initialises
    lazy.load_state_dict(sized.state_dict())
    torch.testing.assert_close(
        lazy((x_src, x_dst), edge_index, edge_attr), sized((x_src, x_dst), edge_index, edge_attr)
    )
