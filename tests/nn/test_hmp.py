import math

import pytest
import torch
import torch.nn.functional as F
from torch_geometric.data import HeteroData
from torch_geometric.nn import HeteroConv, SAGEConv, to_hetero
from torch_geometric.testing import get_random_edge_index, withDevice
from torch_geometric.utils import scatter

from pyg_gorela.geometry import transform_poses
from pyg_gorela.nn import HeteroHMP, HeteroPairPose, HMPConv, scatter_max
from pyg_gorela.nn.hmp import HMPUpdate

EDGE_TYPES = [("lane", "succ", "lane"), ("lane", "left", "lane"),
              ("agent", "to_lane", "lane"), ("lane", "to_agent", "agent"),
              ("agent", "to_agent", "agent")]


def reference_update(update, aggr, x):
    """The paper's update for one node, written out with its weights."""
    fused = update.lin_fuse.weight @ torch.cat(
        [aggr, update.lin_dst.weight @ x + update.lin_dst.bias]) \
        + update.lin_fuse.bias
    if isinstance(update.norm, torch.nn.LayerNorm):
        fused = update.norm(fused)
    h = torch.relu(fused)
    prev = x if isinstance(update.lin_state, torch.nn.Identity) else \
        update.lin_state.weight @ x
    return update.gru(h.unsqueeze(0), prev.unsqueeze(0))[0]


def make_scene(dtype=torch.float32, channels=(8, 6), seed=0):
    gen = torch.Generator().manual_seed(seed)
    data = HeteroData()
    for node_type, num, width in (("lane", 12, channels[0]),
                                  ("agent", 5, channels[1])):
        data[node_type].x = torch.randn(num, width, generator=gen,
                                        dtype=dtype)
        xy = (torch.rand(num, 2, generator=gen, dtype=dtype) - 0.5) * 60
        yaw = (torch.rand(num, 1, generator=gen, dtype=dtype) - 0.5) * 6
        data[node_type].pose = torch.cat([xy, yaw], -1)
    sizes = {"lane": 12, "agent": 5}
    for i, (src, rel, dst) in enumerate(EDGE_TYPES):
        data[src, rel, dst].edge_index = get_random_edge_index(
            sizes[src], sizes[dst], 14)
        data[src, rel, dst].edge_attr = torch.randn(14, 4, generator=gen,
                                                    dtype=dtype)
    return data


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
        msgs = [conv.lin_src.weight @ x_src[edge_index[0, e]]
                + conv.lin_edge.weight @ edge_attr[e] + conv.lin_edge.bias
                for e in incoming]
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
                    msgs.append(layer.lin_src[key].weight
                                @ data[src_type].x[ei[0, e]]
                                + layer.lin_edge[key].weight
                                @ data[edge_type].edge_attr[e]
                                + layer.lin_edge[key].bias)
            aggr = torch.stack(msgs).amax(0) if msgs else torch.zeros(7)
            expected = reference_update(layer.update_fn[node_type], aggr,
                                        x[j])
            assert torch.allclose(out[node_type][j], expected, atol=1e-5)


def test_heteroconv_max_is_not_exact_but_hetero_hmp_is():
    # Node 0 receives only negative messages from relation A and none from
    # relation B: HeteroConv's per-relation zero for B wins the max.
    torch.manual_seed(0)
    x = {"n": torch.randn(3, 4)}
    ei = {("n", "a", "n"): torch.tensor([[1, 2], [0, 0]]),
          ("n", "b", "n"): torch.tensor([[0], [1]])}
    layer = HeteroHMP(4, 4, list(ei))
    messages = layer.message(("n", "a", "n"), x["n"], ei[("n", "a", "n")][0],
                             None)
    exact = messages.amax(0)
    per_relation_max = torch.maximum(exact, torch.zeros(4))
    out = layer(x, ei)["n"][0]
    assert torch.allclose(out, reference_update(layer.update_fn["n"], exact,
                                                x["n"][0]), atol=1e-6)
    if not torch.equal(exact, per_relation_max):
        assert not torch.allclose(
            out, reference_update(layer.update_fn["n"], per_relation_max,
                                  x["n"][0]), atol=1e-6)


def test_locality_and_duplicate_edges():
    torch.manual_seed(0)
    data = make_scene()
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4)
    out = layer(data.x_dict, data.edge_index_dict, data.edge_attr_dict)
    lane_ei = {e: data[e].edge_index for e in EDGE_TYPES if e[2] == "lane"}
    j = 3
    sources = {(e[0], int(s)) for e, ei in lane_ei.items()
               for s in ei[0][ei[1] == j]}
    # Perturb every node that is neither j nor a source of j.
    x_dict = {t: v.clone() for t, v in data.x_dict.items()}
    for node_type, x in x_dict.items():
        for i in range(x.size(0)):
            if (node_type, i) not in sources and \
                    not (node_type == "lane" and i == j):
                x[i] += torch.randn_like(x[i]) * 10
    # Remove every edge not arriving at lane j, and duplicate those that do.
    ei_dict, ea_dict = {}, {}
    for e in EDGE_TYPES:
        ei, ea = data[e].edge_index, data[e].edge_attr
        keep = (ei[1] == j) if e[2] == "lane" else torch.zeros_like(ei[1],
                                                                   dtype=bool)
        ei_dict[e] = torch.cat([ei[:, keep], ei[:, keep]], dim=1)
        ea_dict[e] = torch.cat([ea[keep], ea[keep]])
    out2 = layer(x_dict, ei_dict, ea_dict)
    assert torch.allclose(out["lane"][j], out2["lane"][j], atol=1e-6)
    # Perturbing an incoming edge attribute does change node j.
    e = next(e for e, ei in ei_dict.items() if (ei[1] == j).any())
    ea_dict[e] = ea_dict[e] + 1.0
    assert not torch.allclose(layer(x_dict, ei_dict, ea_dict)["lane"][j],
                              out["lane"][j], atol=1e-4)


def test_missing_relations_and_nodes_without_incoming_edges():
    data = make_scene()
    layer = HeteroHMP({"lane": 8, "agent": 6, "crosswalk": 3}, 7,
                      EDGE_TYPES, edge_dim=4)
    x_dict = dict(data.x_dict, crosswalk=torch.randn(2, 3))
    only_lanes = {EDGE_TYPES[0]: data[EDGE_TYPES[0]].edge_index}
    out = layer(x_dict, only_lanes, data.edge_attr_dict)
    assert set(out) == {"lane", "agent", "crosswalk"}
    expected = reference_update(layer.update_fn["crosswalk"], torch.zeros(7),
                                x_dict["crosswalk"][0])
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


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9),
                                       (torch.float32, 1e-4)])
def test_three_layer_stack_with_pair_pose_is_se2_invariant(dtype, tol):
    torch.manual_seed(0)
    data = make_scene(dtype, channels=(16, 16))
    encoder = HeteroPairPose(16, EDGE_TYPES).to(dtype)
    layers = [HeteroHMP(16, 16, EDGE_TYPES, edge_dim=16).to(dtype)
              for _ in range(3)]
    poses = {t: data[t].pose for t in ("lane", "agent")}
    out = stack_outputs(encoder, layers, data, poses)
    for angle in (0.5, math.pi, -2.5):
        moved = {t: transform_poses(p, angle, (40.0, -25.0))
                 for t, p in poses.items()}
        out2 = stack_outputs(encoder, layers, data, moved)
        for t in out:
            assert (out[t] - out2[t]).abs().max() < tol
    # The stack does look at geometry: moving one node changes its outputs.
    poses["agent"] = poses["agent"].clone()
    poses["agent"][0, :2] += 30.0
    out3 = stack_outputs(encoder, layers, data, poses)
    assert (out3["agent"] - out["agent"]).abs().max() > 1e-3


def test_gradients_reach_every_parameter():
    data = make_scene(channels=(16, 16))
    encoder = HeteroPairPose(16, EDGE_TYPES, shared=False)
    layers = torch.nn.ModuleList(
        [HeteroHMP(16, 16, EDGE_TYPES, edge_dim=16) for _ in range(2)])
    poses = {t: data[t].pose for t in ("lane", "agent")}
    out = stack_outputs(encoder, layers, data, poses)
    sum(o.pow(2).sum() for o in out.values()).backward()
    for name, p in [*encoder.named_parameters(), *layers.named_parameters()]:
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_inside_heteroconv_next_to_a_stock_layer():
    data = make_scene(channels=(8, 8))
    conv = HeteroConv({
        ("lane", "succ", "lane"): HMPConv(8, 16, edge_dim=4),
        ("agent", "to_lane", "lane"): HMPConv((8, 8), 16, edge_dim=4),
        ("lane", "to_agent", "agent"): SAGEConv((8, 8), 16),
    }, aggr="max")
    out = conv(data.x_dict, data.edge_index_dict,
               edge_attr_dict={k: v for k, v in data.edge_attr_dict.items()
                               if k != ("lane", "to_agent", "agent")})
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
    with pytest.raises(ValueError, match=r"must have shape \[E, 4\], got "
                       r"\[14, 5\]"):
        layer(data.x_dict, data.edge_index_dict, ea)
    ei = dict(data.edge_index_dict)
    ei[EDGE_TYPES[2]] = torch.tensor([[5], [0]])  # only 5 agents
    with pytest.raises(IndexError, match="source index 5 is out of range"):
        layer(data.x_dict, ei, data.edge_attr_dict)
    with pytest.raises(ValueError, match="no features for node types"):
        layer({"lane": data["lane"].x}, data.edge_index_dict,
              data.edge_attr_dict)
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


def test_edge_index_checks_read_back_once_and_name_the_bad_relation(
        monkeypatch):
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
    for module, inputs in ((layer, (data.x_dict, ei, data.edge_attr_dict)),
                           (pair_pose, (data.pose_dict, ei))):
        # the first bad relation in the layer's order, by name
        with pytest.raises(IndexError, match=r"edge_index_dict\[\('lane', "
                           r"'to_agent', 'agent'\)\] target index 5 is out "
                           r"of range for 5 target nodes"):
            module(*inputs)
    ei[EDGE_TYPES[3]] = data.edge_index_dict[EDGE_TYPES[3]]
    with pytest.raises(IndexError, match=r"'to_agent', 'agent'\)\] holds "
                       r"negative node indices"):
        layer(data.x_dict, ei, data.edge_attr_dict)


def test_scatter_max_matches_pyg_and_has_valid_subgradient():
    torch.manual_seed(0)
    src = torch.randn(50, 6, dtype=torch.float64, requires_grad=True)
    index = torch.randint(0, 9, (50, ))
    index[index == 4] = 3  # node 4 gets nothing
    out = scatter_max(src, index, 10)
    assert torch.equal(out, scatter(src, index, 0, 10, reduce="max"))
    assert torch.equal(out[4], torch.zeros(6, dtype=torch.float64))
    assert torch.autograd.gradcheck(lambda s: scatter_max(s, index, 10),
                                    (src, ))
    # Ties: the whole gradient goes to one of the tied edges.
    tied = torch.ones(3, 2, requires_grad=True)
    scatter_max(tied, torch.zeros(3, dtype=torch.long), 1).sum().backward()
    assert torch.equal(tied.grad.sum(0), torch.ones(2))


@withDevice
def test_runs_on_device(device):
    data = make_scene().to(device)
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES,
                      edge_dim=4).to(device)
    out = layer(data.x_dict, data.edge_index_dict, data.edge_attr_dict)
    assert out["agent"].device.type == torch.device(device).type


def test_fused_message_max_matches_concatenated_scatter_and_gradcheck():
    from pyg_gorela.nn.fused_max import RelationMessages, fused_message_max
    torch.manual_seed(0)
    kw = dict(dtype=torch.float64, requires_grad=True)
    src_a, src_b = torch.randn(6, 3, **kw), torch.randn(4, 3, **kw)
    edge_a, shared_b = torch.randn(10, 3, **kw), torch.randn(2, 3, **kw)
    ei_a, ei_b = get_random_edge_index(6, 7, 10), get_random_edge_index(4, 7, 9)
    ei_c = get_random_edge_index(4, 7, 5)
    share = torch.randint(0, 2, (9, ))

    def fused(src_a, src_b, edge_a, shared_b):
        return fused_message_max([
            RelationMessages(src_a, ei_a[0], ei_a[1], edge_a),
            RelationMessages(src_b, ei_b[0], ei_b[1], shared_b, share),
            RelationMessages(src_b, ei_c[0], ei_c[1]),
        ], 8)

    def reference(src_a, src_b, edge_a, shared_b):
        msgs = torch.cat([src_a[ei_a[0]] + edge_a,
                          src_b[ei_b[0]] + shared_b[share], src_b[ei_c[0]]])
        dst = torch.cat([ei_a[1], ei_b[1], ei_c[1]])
        return scatter(msgs, dst, 0, 8, reduce="max")

    inputs = (src_a, src_b, edge_a, shared_b)
    out = fused(*inputs)
    assert torch.equal(out, reference(*inputs))
    assert torch.equal(out[7], torch.zeros(3, dtype=torch.float64))
    assert torch.autograd.gradcheck(fused, inputs)
    grads = torch.autograd.grad(fused(*inputs).sum(), inputs)
    expected = torch.autograd.grad(reference(*inputs).sum(), inputs)
    for g, e in zip(grads, expected):
        assert torch.allclose(g, e)


def test_fused_message_max_projects_sending_rows_on_the_fly():
    # source_weight: the sending rows are projected inside the message
    # buffer (inference) or as an ordinary table (autograd); both equal the
    # materialised messages.
    from pyg_gorela.nn.fused_max import RelationMessages, fused_message_max
    torch.manual_seed(0)
    kw = dict(dtype=torch.float64, requires_grad=True)
    rows, weight = torch.randn(6, 4, **kw), torch.randn(3, 4, **kw)
    edge, shared = torch.randn(5, 3, **kw), torch.randn(2, 3, **kw)
    src_b = torch.randn(4, 3, **kw)
    ei_a, ei_b = get_random_edge_index(6, 7, 5), get_random_edge_index(6, 7, 4)
    ei_c = get_random_edge_index(4, 7, 6)
    share = torch.tensor([1, 0, 1, 1])

    def fused(rows, weight, edge, shared, src_b):
        return fused_message_max([
            RelationMessages(rows, ei_a[0], ei_a[1], edge,
                             source_weight=weight),
            RelationMessages(rows, ei_b[0], ei_b[1], shared, share, weight),
            RelationMessages(src_b, ei_c[0], ei_c[1]),
            RelationMessages(rows, ei_c[0], ei_c[1], source_weight=weight),
        ], 8)

    def reference(rows, weight, edge, shared, src_b):
        proj = rows @ weight.t()
        msgs = torch.cat([proj[ei_a[0]] + edge, proj[ei_b[0]] + shared[share],
                          src_b[ei_c[0]], proj[ei_c[0]]])
        dst = torch.cat([ei_a[1], ei_b[1], ei_c[1], ei_c[1]])
        return scatter(msgs, dst, 0, 8, reduce="max")

    inputs = (rows, weight, edge, shared, src_b)
    expected = reference(*inputs)
    with torch.no_grad():
        torch.testing.assert_close(fused(*inputs), expected, atol=1e-12,
                                   rtol=0)
    torch.testing.assert_close(fused(*inputs), expected, atol=1e-12, rtol=0)
    assert torch.autograd.gradcheck(fused, inputs)
    # under autocast the edge term comes out of F.linear in bfloat16 while the
    # rows stay float32: the on-the-fly projection follows autocast too
    rows32, weight32 = rows.detach().float(), weight.detach().float()
    attr = torch.randn(5, 4)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        edge16 = F.linear(attr, weight32)
        out = fused_message_max([RelationMessages(rows32, ei_a[0], ei_a[1],
                                                  edge16,
                                                  source_weight=weight32)], 8)
    expected = scatter((rows32 @ weight32.t())[ei_a[0]] + attr @ weight32.t(),
                       ei_a[1], 0, 8, reduce="max")
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), expected, atol=0.1, rtol=0.02)


def test_inference_forward_equals_the_autograd_forward():
    # Without autograd, relations with fewer edges than source rows project
    # only their sending rows, straight into the message buffer.
    torch.manual_seed(0)
    data = make_scene(torch.float64)
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES,
                      edge_dim=4).double()
    for edge_type in EDGE_TYPES[:2]:  # fewer edges than source rows
        data[edge_type].edge_index = data[edge_type].edge_index[:, :4]
        data[edge_type].edge_attr = data[edge_type].edge_attr[:4]
    with torch.no_grad():
        fast = layer(data.x_dict, data.edge_index_dict, data.edge_attr_dict)
    slow = layer(data.x_dict, data.edge_index_dict, data.edge_attr_dict)
    for t in slow:
        torch.testing.assert_close(fast[t], slow[t], atol=1e-12, rtol=0)


def test_update_folds_the_destination_projection_exactly():
    # The fused layer folds W_d into W_f when nodes outnumber the input
    # width; both branches are the paper's update.
    torch.manual_seed(0)
    update = HMPUpdate(6, 5).double()
    for num in (3, 40):  # below and above the input width
        aggr, x = torch.randn(num, 5).double(), torch.randn(num, 6).double()
        out = update(aggr, x)
        expected = torch.stack([reference_update(update, aggr[j], x[j])
                                for j in range(num)])
        torch.testing.assert_close(out, expected, atol=1e-12, rtol=0)


def test_x_index_dict_equals_gathered_copies_with_gradients():
    # Nodes given as copies of a few rows (GoRela's decoder map copies):
    # same outputs and gradients as the gathered features, in float64.
    torch.manual_seed(0)
    data = make_scene(torch.float64)
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES,
                      edge_dim=4).double()
    base = data["lane"].x[:5].clone().requires_grad_()
    index = torch.tensor([0, 1, 1, 2, 3, 4, 4, 4, 0, 2, 3, 1])  # 12 copies
    agent = data["agent"].x
    shared = layer({"lane": base, "agent": agent}, data.edge_index_dict,
                   data.edge_attr_dict, x_index_dict={"lane": index})
    loss = sum((v * v.detach().sin()).sum() for v in shared.values())
    grads = torch.autograd.grad(loss, [base, *layer.parameters()],
                                allow_unused=True)
    gathered = layer({"lane": base[index], "agent": agent},
                     data.edge_index_dict, data.edge_attr_dict)
    for t in shared:
        torch.testing.assert_close(shared[t], gathered[t], atol=1e-12, rtol=0)
    loss = sum((v * v.detach().sin()).sum() for v in gathered.values())
    expected = torch.autograd.grad(loss, [base, *layer.parameters()],
                                   allow_unused=True)
    for g, e in zip(grads, expected):
        if e is None:
            assert g is None
        else:
            torch.testing.assert_close(g, e, atol=1e-10, rtol=0)
    with pytest.raises(IndexError, match=r"x_index_dict\['lane'\]"):
        layer({"lane": base, "agent": agent}, data.edge_index_dict,
              data.edge_attr_dict, x_index_dict={"lane": index + 1})
    with pytest.raises(ValueError, match="x_dict lacks"):
        layer({"lane": base, "agent": agent}, data.edge_index_dict,
              data.edge_attr_dict, x_index_dict={"road": index})


@pytest.mark.parametrize("grad", [False, True])
def test_row_edges_equal_the_copies_edges(grad):
    # Full copies of 5 lane rows for 3 agents (GoRela's faithful decoder):
    # the lane-lane relations given among the rows (row_edge_index_dict)
    # give the layer of the copies' own edges, outputs and gradients.
    torch.manual_seed(0)
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES,
                      edge_dim=4).double()
    rows, groups = torch.randn(5, 8).double(), 3
    agent = torch.randn(groups, 6).double()
    index = torch.arange(5).repeat(groups)
    owner = torch.arange(groups).repeat_interleave(5)
    # row 4 receives no lane-lane edge; copies 0-3 no agent message
    row_edges = {EDGE_TYPES[0]: torch.tensor([[0, 1, 2, 3, 1], [1, 2, 3, 0, 0]]),
                 EDGE_TYPES[1]: torch.tensor([[4, 2], [3, 1]])}
    attrs = {e: torch.randn(v.size(1), 4).double()
             for e, v in row_edges.items()}
    copies = torch.arange(groups * 5)
    agent_edges = {
        EDGE_TYPES[2]: torch.stack([owner[4:], copies[4:]]),
        EDGE_TYPES[3]: torch.stack([copies, owner]),
        EDGE_TYPES[4]: torch.tensor([[0, 1, 2], [1, 2, 0]])}
    copy_edges, attr_index = dict(agent_edges), {}
    for e, v in row_edges.items():
        shift = (5 * torch.arange(groups)).repeat_interleave(v.size(1))
        copy_edges[e] = v.repeat(1, groups) + shift
        attr_index[e] = torch.arange(v.size(1)).repeat(groups)
    attrs.update({e: torch.randn(v.size(1), 4).double()
                  for e, v in agent_edges.items()})
    params = [p for p in layer.parameters()]

    def run(row_edge_index_dict, edge_index_dict):
        base = rows.clone().requires_grad_()
        with torch.set_grad_enabled(grad):
            out = layer({"lane": base, "agent": agent}, edge_index_dict,
                        attrs, attr_index, x_index_dict={"lane": index},
                        row_edge_index_dict=row_edge_index_dict)
        if not grad:
            return out, []
        loss = sum((v * v.detach().sin()).sum() for v in out.values())
        return out, torch.autograd.grad(loss, [base, *params],
                                        allow_unused=True)

    shared, shared_grads = run(row_edges, agent_edges)
    copied, copied_grads = run(None, copy_edges)
    for t in copied:
        torch.testing.assert_close(shared[t], copied[t], atol=1e-12, rtol=0)
    for g, e in zip(shared_grads, copied_grads):
        assert (g is None) == (e is None)
        if e is not None:
            torch.testing.assert_close(g, e, atol=1e-10, rtol=0)
    with pytest.raises(ValueError, match="not a relation of this layer "
                       "between node types of x_index_dict"):
        layer({"lane": rows, "agent": agent}, agent_edges, attrs,
              x_index_dict={"lane": index},
              row_edge_index_dict={EDGE_TYPES[4]: agent_edges[EDGE_TYPES[4]]})
    with pytest.raises(IndexError, match=r"row_edge_index_dict\[\('lane', "
                       r"'succ', 'lane'\)\] target index 5 is out of range"):
        layer({"lane": rows, "agent": agent}, agent_edges, attrs,
              x_index_dict={"lane": index},
              row_edge_index_dict={EDGE_TYPES[0]: torch.tensor([[0], [5]])})


@pytest.mark.parametrize("grad", [False, True])
def test_precomputed_edge_terms_equal_edge_attributes(grad):
    # A fixed geometry's edge terms (W_e e + b), computed once and passed as
    # edge_term_dict, give the same layer, per edge or shared
    # (edge_attr_index), with and without autograd.
    torch.manual_seed(0)
    data = make_scene(torch.float64)
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES,
                      edge_dim=4).double()
    shared = EDGE_TYPES[0]
    attr_index = {shared: torch.randint(0, 3, (14, ))}
    edge_attr = dict(data.edge_attr_dict)
    edge_attr[shared] = edge_attr[shared][:3]
    data[EDGE_TYPES[1]].edge_index = data[EDGE_TYPES[1]].edge_index[:, :4]
    edge_attr[EDGE_TYPES[1]] = edge_attr[EDGE_TYPES[1]][:4]  # fast path
    fixed = EDGE_TYPES[:3]
    terms = layer.edge_terms({e: edge_attr[e] for e in fixed})
    assert sorted(terms) == sorted(fixed)
    assert terms[shared].shape == (3, 7)
    rest = {e: v for e, v in edge_attr.items() if e not in fixed}
    with torch.set_grad_enabled(grad):
        expected = layer(data.x_dict, data.edge_index_dict, edge_attr,
                         attr_index)
        out = layer(data.x_dict, data.edge_index_dict, rest, attr_index,
                    edge_term_dict=terms)
    for t in expected:
        torch.testing.assert_close(out[t], expected[t], atol=1e-12, rtol=0)


def test_edge_term_errors():
    data = make_scene()
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4)
    rel = EDGE_TYPES[0]
    terms = layer.edge_terms({rel: data[rel].edge_attr})
    rest = {e: v for e, v in data.edge_attr_dict.items() if e != rel}
    with pytest.raises(ValueError, match="has both an edge_attr_dict and an "
                       "edge_term_dict entry"):
        layer(data.x_dict, data.edge_index_dict, data.edge_attr_dict,
              edge_term_dict=terms)
    with pytest.raises(ValueError, match=r"edge_term_dict\[\('lane', 'succ', "
                       r"'lane'\)\] must have shape \[E, 7\]"):
        layer(data.x_dict, data.edge_index_dict, rest,
              edge_term_dict={rel: data[rel].edge_attr})
    with pytest.raises(ValueError, match="has 13 rows but there are 14"):
        layer(data.x_dict, data.edge_index_dict, rest,
              edge_term_dict={rel: terms[rel][:-1]})
    plain = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES)
    assert plain.edge_terms(data.edge_attr_dict) == {}
    with pytest.raises(ValueError, match="relation has no edge attributes"):
        plain(data.x_dict, data.edge_index_dict, edge_term_dict=terms)
