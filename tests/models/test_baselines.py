"""The graph-layer baselines: they see what HMP sees, with as many
parameters, and a layer a user registers is used the same way."""

import pytest
import torch
from torch.nn import LayerNorm, Module, ModuleDict, ModuleList
from torch_geometric.nn import GATv2Conv, HeteroConv, TransformerConv

from pyg_gorela.models import GoRela
from pyg_gorela.models.baselines import HEATStack, parameter_count, to_homogeneous
from pyg_gorela.models.graph_layers import GRAPH_LAYERS, PlainStack, register_graph_layer
from pyg_gorela.models.hmp_stack import HMPStack
from pyg_gorela.models.gorela import LANE_EDGE_TYPES, SCENE_EDGE_TYPES
from pyg_gorela.testing import assert_geometry_reaches_output, goal_logit_change


class PerRelationGATv2(Module):
    """The old GATv2 stack: HeteroConv gives each relation its own GATv2Conv,
    whose softmax spans that relation's incoming edges only."""

    def __init__(self, channels, edge_types, num_layers, edge_dim=None, node_types=None):
        super().__init__()
        types = node_types or sorted({t for e in edge_types for t in (e[0], e[-1])})
        self.layers = ModuleList(
            [
                HeteroConv(
                    {e: GATv2Conv(channels, channels, edge_dim=edge_dim, add_self_loops=False) for e in edge_types},
                    aggr="max",
                )
                for _ in range(num_layers)
            ]
        )
        self.norms = ModuleList([ModuleDict({t: LayerNorm(channels) for t in types}) for _ in range(num_layers)])

    def forward(self, x_dict, edge_index_dict, edge_attr_dict=None):
        for layer, norms in zip(self.layers, self.norms):
            kwargs = {}
            if edge_attr_dict:
                kwargs["edge_attr_dict"] = {e: edge_attr_dict[e] for e in edge_index_dict}
            out = layer(x_dict, edge_index_dict, **kwargs)
            x_dict = {t: norms[t](x + out[t]) if t in out else x for t, x in x_dict.items()}
        return x_dict


class UserTransformer(Module):
    """A layer a user might plug in: HeteroConv over TransformerConv, whose
    edge features enter the messages."""

    def __init__(self, channels, edge_types, num_layers, edge_dim=None, node_types=None):
        super().__init__()
        self.layers = ModuleList(
            [
                HeteroConv(
                    {e: TransformerConv(channels, channels, edge_dim=edge_dim, root_weight=True) for e in edge_types},
                    aggr="sum",
                )
                for _ in range(num_layers)
            ]
        )

    def forward(self, x_dict, edge_index_dict, edge_attr_dict=None):
        for layer in self.layers:
            out = layer(x_dict, edge_index_dict, edge_attr_dict={e: edge_attr_dict[e] for e in edge_index_dict})
            x_dict = {t: torch.relu(out[t]) if t in out else x for t, x in x_dict.items()}
        return x_dict


@pytest.fixture
def registered():
    register_graph_layer("per_relation_gatv2", PerRelationGATv2)
    register_graph_layer("user_transformer", UserTransformer)
    yield
    GRAPH_LAYERS.pop("per_relation_gatv2")
    GRAPH_LAYERS.pop("user_transformer")


@pytest.mark.parametrize("layer", ["hmp", "gatv2", "heat", "user_transformer"])
def test_geometry_reaches_the_goal_logits(layer, registered, scene, small):
    torch.manual_seed(0)
    model = GoRela(layer=layer, **small).double()
    change = assert_geometry_reaches_output(model, _double(scene))
    assert change > 1e-4


def test_every_layer_is_built_through_the_registry(registered, small):
    # a user's stack without ``shared`` is wrapped and sees the expanded graph; the built-in ones take it
    model = GoRela(layer="user_transformer", **small)
    for stage in ("scene_encoder", "decoder"):
        stack = graph_stack(model, stage)
        assert isinstance(stack, PlainStack) and isinstance(stack.module, UserTransformer)
    for layer in ("hmp", "gatv2", "heat"):
        model = GoRela(layer=layer, **small)
        assert type(graph_stack(model, "decoder")) is GRAPH_LAYERS[layer]
    with pytest.raises(ValueError, match=r"kind must be one of \['hmp', 'gatv2', 'heat'"):
        from pyg_gorela.models import graph_stack as build

        build("gat", 8, [("lane", "to", "lane")], 1)


def test_per_relation_gatv2_is_blind_to_the_agent_map_geometry(registered, scene, small):
    # Every copy of the goal decoder has exactly one incoming agent edge: the
    # attention weight is 1 and the copy's relative pose never reaches the
    # output.
    torch.manual_seed(0)
    model = GoRela(layer="per_relation_gatv2", **small).double()
    assert goal_logit_change(model, _double(scene)) == 0
    with pytest.raises(AssertionError, match="does not reach the output"):
        assert_geometry_reaches_output(model, _double(scene))


def graph_stack(model, stage):
    """The graph-layer stack of GoRela's scene encoder or goal decoder."""
    return model.scene_encoder.stack if stage == "scene_encoder" else model.decoder.goal_decoder.stack


def _double(scene):
    out = scene.clone()
    for store in out.node_stores:
        for key, value in store.items():
            if torch.is_tensor(value) and value.is_floating_point():
                store[key] = value.double()
    return out


@pytest.mark.parametrize("channels,num_layers", [(64, 2), (128, 3)])
@pytest.mark.parametrize("layer", ["gatv2", "heat"])
def test_parameter_counts_within_a_quarter_of_hmp(layer, channels, num_layers):
    kwargs = dict(
        hidden_channels=channels,
        num_lane_layers=num_layers,
        num_scene_layers=num_layers,
        num_decoder_layers=num_layers,
        num_future_steps=12,
    )
    hmp, other = GoRela(**kwargs), GoRela(layer=layer, **kwargs)
    for stack in ("scene_encoder", "decoder"):
        ratio = parameter_count(graph_stack(other, stack)) / parameter_count(graph_stack(hmp, stack))
        assert 0.75 <= ratio <= 1.25, (stack, ratio)
    # The lane-graph encoder stays HMP (the paper swaps the scene encoder
    # and goal decoder only).
    assert isinstance(other.lane_encoder.stack, HMPStack)
    assert parameter_count(other.lane_encoder.stack) == parameter_count(hmp.lane_encoder.stack)


def test_attention_spans_every_incoming_edge_and_a_self_edge(scene):
    x = {"agent": torch.randn(scene["agent"].num_nodes, 4), "lane": torch.randn(scene["lane"].num_nodes, 4)}
    ei = {e: scene[e].edge_index for e in SCENE_EDGE_TYPES}
    attr = {e: torch.randn(v.size(1), 3) for e, v in ei.items()}
    graph = to_homogeneous(x, ei, attr, ["agent", "lane"], SCENE_EDGE_TYPES)
    num_nodes = sum(v.size(0) for v in x.values())
    num_edges = sum(v.size(1) for v in ei.values())
    assert graph.edge_index.shape == (2, num_edges + num_nodes)
    self_edges = graph.edge_type == len(SCENE_EDGE_TYPES)
    assert self_edges.sum() == num_nodes
    assert torch.equal(graph.edge_index[0, self_edges], graph.edge_index[1, self_edges])
    assert torch.equal(graph.edge_attr[self_edges], torch.zeros(num_nodes, 3))
    # A lane node's first incoming relation edge keeps its attributes and
    # lands at the lane offset.
    rel = ("agent", "to_lane", "lane")
    first = (graph.edge_type == SCENE_EDGE_TYPES.index(rel)).nonzero()[0, 0]
    src, dst = scene[rel].edge_index[:, 0]
    assert graph.edge_index[:, first].tolist() == [int(src), x["agent"].size(0) + int(dst)]
    assert torch.equal(graph.edge_attr[first], attr[rel][0])
    # Every node with a neighbour now has at least two incoming edges.
    degree = torch.bincount(graph.edge_index[1], minlength=num_nodes)
    assert degree.min() >= 1 and (degree[degree > 1].numel() > 0)
    with pytest.raises(ValueError, match="has no attributes of the relations"):
        to_homogeneous(x, ei, {SCENE_EDGE_TYPES[0]: attr[SCENE_EDGE_TYPES[0]]}, ["agent", "lane"], SCENE_EDGE_TYPES)


@pytest.mark.parametrize("layer", ["gatv2", "heat"])
def test_baselines_train_every_parameter_and_reset(layer, scene, small):
    torch.manual_seed(0)
    model = GoRela(layer=layer, **small)
    model.loss(scene)["total"].backward()
    for stack in ("scene_encoder", "decoder"):
        for name, p in graph_stack(model, stack).named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    decoder = graph_stack(model, "decoder")
    before = [p.detach().clone() for p in decoder.parameters()]
    decoder.reset_parameters()
    model.scene_encoder.stack.reset_parameters()
    model.lane_encoder.stack.reset_parameters()
    after = list(decoder.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after))


def test_unknown_layer_and_registration_errors(small):
    with pytest.raises(ValueError, match="layer must be one of"):
        GoRela(layer="gat", **small)
    for name in ("hmp", "gatv2", ""):
        with pytest.raises(ValueError, match=r"needs a new name other than \['gatv2', 'heat', 'hmp'\]"):
            register_graph_layer(name, PerRelationGATv2)
    with pytest.raises(TypeError, match="factory must be callable"):
        register_graph_layer("x", 3)
    with pytest.raises(ValueError, match="needs edge attributes"):
        HEATStack(8, LANE_EDGE_TYPES, 1, edge_dim=None)


def test_mean_heads_heat_conv_equals_pyg_heat_conv():
    """HEATStack's convolution factors HEAT's linear maps and averages the
    heads' attention before the messages: outputs and gradients are PyG's HEATConv's, same parameters."""
    from torch_geometric.nn import HEATConv

    from pyg_gorela.models.baselines import _FactoredHEATConv

    torch.manual_seed(0)
    args = dict(
        in_channels=8,
        out_channels=8,
        num_node_types=2,
        num_edge_types=3,
        edge_type_emb_dim=4,
        edge_dim=5,
        edge_attr_emb_dim=6,
        heads=4,
        concat=False,
    )
    ours, theirs = _FactoredHEATConv(**args).double(), HEATConv(**args).double()
    theirs.load_state_dict(ours.state_dict())
    x = torch.randn(10, 8, dtype=torch.double)
    edge_index = torch.randint(0, 10, (2, 40))
    node_type, edge_type = torch.randint(0, 2, (10,)), torch.randint(0, 3, (40,))
    edge_attr = torch.randn(40, 5, dtype=torch.double)
    outs = []
    for conv in (ours, theirs):
        out = conv(x, edge_index, node_type, edge_type, edge_attr)
        grads = torch.autograd.grad(out.square().sum(), list(conv.parameters()))
        outs.append((out, grads))
    torch.testing.assert_close(outs[0][0], outs[1][0], atol=1e-12, rtol=0)
    for a, b in zip(outs[0][1], outs[1][1]):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="needs concat=False"):
        _FactoredHEATConv(**{**args, "concat": True})


def test_gatv2_heads_split_the_width(small):
    with pytest.raises(ValueError, match="channels=12 among heads=8"):
        GoRela.variant("gatv2", **{**small, "hidden_channels": 12})
