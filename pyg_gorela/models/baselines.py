r"""The graph-layer baselines of the paper's ablation (appendix, "Graph layer
ablation"): stacks of PyG's :class:`~torch_geometric.nn.conv.GATv2Conv` and
:class:`~torch_geometric.nn.conv.HEATConv` that take the place of HMP in the
scene encoder and the goal decoder.

Both run on the heterogeneous graph made homogeneous once per forward, so
that a node's attention spans all of its incoming edges across relations (a
per-relation softmax, as :class:`~torch_geometric.nn.conv.HeteroConv` over
``GATv2Conv`` gives, sees one incoming edge for almost every receiver of
GoRela's graphs: its weight is then 1 and the edge features never reach the
output). Every node also gets a self edge of its own relation type, so that
its own state competes in the softmax. The relation enters as an edge type
(HEAT's type embedding; a learned embedding added to the edge features for
GATv2), PairPose as the edge features. Each layer is a post-norm
Transformer block: ``x = LN(x + conv(x))``, then ``x = LN(x + FFN(x))`` with a
ReLU MLP per node type, so that the stack has a nonlinearity between its
attention layers; the heads and FFN widths are chosen so that a stack has
about as many parameters as the HMP stack over the same relations
(``tests/models/test_baselines.py`` holds it within 25 %).
"""

from typing import Dict, List, Optional

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.nn import Embedding, LayerNorm, Module, ModuleDict, ModuleList
from torch_geometric.nn import MLP, GATv2Conv, HEATConv
from torch_geometric.typing import EdgeType, NodeType
from torch_geometric.utils import softmax

from pyg_gorela.models.shared_inputs import SharedInputs

__all__ = [
    "HomogeneousGraph",
    "to_homogeneous",
    "AttentionStack",
    "GATv2Stack",
    "HEATStack",
    "parameter_count",
]


class HomogeneousGraph:
    r"""A heterogeneous graph flattened for one attention layer over all
    relations: node features ``x [N, C]`` (node types in ``node_types``
    order), ``node_type [N]``, ``edge_index [2, E]`` (every relation's edges
    and one self edge per node), ``edge_type [E]`` (the relation's index in
    ``edge_types``, ``len(edge_types)`` for the self edges) and
    ``edge_attr [E, D]`` (zeros on the self edges) or :obj:`None`."""

    def __init__(
        self,
        x: Tensor,
        node_type: Tensor,
        sizes: List[int],
        node_types: List[NodeType],
        edge_index: Tensor,
        edge_type: Tensor,
        edge_attr: Optional[Tensor],
    ):
        self.x, self.node_type, self.sizes = x, node_type, sizes
        self.node_types = node_types
        self.edge_index, self.edge_type = edge_index, edge_type
        self.edge_attr = edge_attr

    def split(self, x: Tensor) -> Dict[NodeType, Tensor]:
        return dict(zip(self.node_types, x.split(self.sizes)))


def to_homogeneous(
    x_dict: Dict[NodeType, Tensor],
    edge_index_dict: Dict[EdgeType, Tensor],
    edge_attr_dict: Optional[Dict[EdgeType, Tensor]],
    node_types: List[NodeType],
    edge_types: List[EdgeType],
) -> HomogeneousGraph:
    r"""Flattens ``x_dict`` / ``edge_index_dict`` / ``edge_attr_dict`` (the
    node types of ``node_types`` present in ``x_dict``, the relations of
    ``edge_types`` present in ``edge_index_dict``) and adds a self edge per
    node (see :class:`HomogeneousGraph`)."""
    types = [t for t in node_types if t in x_dict]
    sizes = [x_dict[t].size(0) for t in types]
    x = torch.cat([x_dict[t] for t in types])
    device = x.device
    start = dict(zip(types, [0] + torch.tensor(sizes).cumsum(0).tolist()))
    node_type = torch.cat(
        [torch.full((n,), node_types.index(t), dtype=torch.long, device=device) for t, n in zip(types, sizes)]
    )
    present = [e for e in edge_types if e in edge_index_dict]
    loops = torch.arange(x.size(0), device=device)
    edge_index = torch.cat(
        [edge_index_dict[e] + torch.tensor([[start[e[0]]], [start[e[-1]]]], device=device) for e in present]
        + [loops.unsqueeze(0).expand(2, -1)],
        dim=1,
    )
    edge_type = torch.cat(
        [
            torch.full((edge_index_dict[e].size(1),), edge_types.index(e), dtype=torch.long, device=device)
            for e in present
        ]
        + [torch.full_like(loops, len(edge_types))]
    )
    edge_attr = None
    if edge_attr_dict:
        missing = [e for e in present if e not in edge_attr_dict]
        if missing:
            raise ValueError(f"edge_attr_dict has no attributes of the relations {missing}")
        dim = edge_attr_dict[present[0]].size(-1) if present else 0
        edge_attr = torch.cat([edge_attr_dict[e] for e in present] + [x.new_zeros(x.size(0), dim)])
    return HomogeneousGraph(x, node_type, sizes, types, edge_index, edge_type, edge_attr)


class AttentionStack(Module):
    r"""``num_layers`` Transformer-style blocks of one attention layer over
    all relations (:func:`to_homogeneous`), each followed by a per-node-type
    feed-forward network:

    .. math::
        \mathbf{X} \leftarrow \mathrm{LN}(\mathbf{X} + \mathrm{conv}(
        \mathbf{X}, \mathcal{E}, \mathbf{E})), \qquad
        \mathbf{x}_i \leftarrow \mathrm{LN}(\mathbf{x}_i +
        \mathbf{W}_2 \mathrm{ReLU}(\mathbf{W}_1 \mathbf{x}_i))

    Subclasses give the attention layer (:meth:`make_conv`) and how it is
    called (:meth:`conv`).

    Args:
        channels (int): Node width (inputs and outputs).
        edge_types (list): Relations.
        num_layers (int): Depth.
        edge_dim (int, optional): Edge attribute width (PairPose), or
            :obj:`None` for none.
        node_types (list, optional): Node types; defaults to those of
            ``edge_types``.
        heads (int): Attention heads (how they combine is the subclass's:
            GATv2 splits the width among them, HEAT averages them).
            (default: ``8``)
        ffn_ratio (int): Hidden width of the feed-forward networks in units
            of ``channels``. (default: ``4``)
    """

    def __init__(
        self,
        channels: int,
        edge_types: List[EdgeType],
        num_layers: int,
        edge_dim: Optional[int] = None,
        node_types: Optional[List[NodeType]] = None,
        heads: int = 8,
        ffn_ratio: int = 4,
    ):
        super().__init__()
        self.channels, self.heads, self.ffn_ratio = channels, heads, ffn_ratio
        self.edge_types = [tuple(e) for e in edge_types]
        self.node_types = node_types or sorted({t for e in self.edge_types for t in (e[0], e[-1])})
        self.edge_dim = edge_dim
        self.convs = ModuleList([self.make_conv() for _ in range(num_layers)])

        def per_type(make):
            return ModuleList([ModuleDict({t: make() for t in self.node_types}) for _ in range(num_layers)])

        self.norms = per_type(lambda: LayerNorm(channels))
        self.ffns = per_type(lambda: MLP([channels, ffn_ratio * channels, channels], norm=None))
        self.ffn_norms = per_type(lambda: LayerNorm(channels))

    @property
    def num_relations(self) -> int:
        """Relations plus the self relation."""
        return len(self.edge_types) + 1

    def make_conv(self) -> Module:  # pragma: no cover - abstract
        raise NotImplementedError

    def edge_features(self, graph: HomogeneousGraph) -> Optional[Tensor]:
        """What the attention layers take as edge features (the same in
        every layer)."""
        return graph.edge_attr

    def conv(
        self, conv: Module, x: Tensor, graph: HomogeneousGraph, edge: Optional[Tensor]
    ) -> Tensor:  # pragma: no cover
        raise NotImplementedError

    def reset_parameters(self):
        for module in self.modules():
            if module is not self and hasattr(module, "reset_parameters"):
                module.reset_parameters()

    def forward(
        self,
        x_dict: Dict[NodeType, Tensor],
        edge_index_dict: Dict[EdgeType, Tensor],
        edge_attr_dict: Optional[Dict[EdgeType, Tensor]] = None,
        shared: Optional[SharedInputs] = None,
    ) -> Dict[NodeType, Tensor]:
        r"""Node features of every node type of ``node_types`` present in
        ``x_dict`` after the stack (other types are returned unchanged).
        Attention has no shortcut for shared rows: ``shared`` is expanded
        (:meth:`SharedInputs.expand
        <pyg_gorela.models.shared_inputs.SharedInputs.expand>`)."""
        if shared is not None:
            x_dict, edge_attr_dict = shared.expand(x_dict, edge_attr_dict)
        graph = to_homogeneous(x_dict, edge_index_dict, edge_attr_dict, self.node_types, self.edge_types)
        x, edge = graph.x, self.edge_features(graph)
        for conv, norms, ffns, ffn_norms in zip(self.convs, self.norms, self.ffns, self.ffn_norms):
            x = self._norm(norms, x + self.conv(conv, x, graph, edge), graph)
            h = torch.cat([ffns[t](p) for t, p in zip(graph.node_types, x.split(graph.sizes))])
            x = self._norm(ffn_norms, x + h, graph)
        return {**x_dict, **graph.split(x)}

    @staticmethod
    def _norm(norms: ModuleDict, x: Tensor, graph: HomogeneousGraph):
        return torch.cat([norms[t](p) for t, p in zip(graph.node_types, x.split(graph.sizes))])

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}({self.channels}, "
            f"num_layers={len(self.convs)}, "
            f"num_relations={len(self.edge_types)}, heads={self.heads})"
        )


class GATv2Stack(AttentionStack):
    r"""GATv2 (`"How Attentive are Graph Attention Networks?"
    <https://arxiv.org/abs/2105.14491>`_) as GoRela's graph layer: one
    :class:`~torch_geometric.nn.conv.GATv2Conv` over all relations per block
    (:class:`AttentionStack`). The edge features are PairPose plus a learned
    embedding of the relation; as in PyG's layer they enter the attention
    logits only (the messages are the source nodes' projections), so
    geometry reaches the output through the attention over a node's
    incoming edges and its self edge. The heads split the width, as in a
    Transformer (``heads`` heads of ``channels / heads`` channels,
    concatenated), so that an edge costs ``channels`` wide vectors, as in
    HMP, not ``heads x channels``. (default: 8 heads, FFN ratio 12)"""

    def __init__(
        self,
        channels: int,
        edge_types: List[EdgeType],
        num_layers: int,
        edge_dim: Optional[int] = None,
        node_types: Optional[List[NodeType]] = None,
        heads: int = 8,
        ffn_ratio: int = 12,
    ):
        if channels % heads:
            raise ValueError(f"GATv2Stack splits channels={channels} among heads={heads}: it must be a multiple")
        super().__init__(channels, edge_types, num_layers, edge_dim, node_types, heads, ffn_ratio)
        self.relation_emb = Embedding(self.num_relations, channels)
        self.edge_input = torch.nn.Linear(edge_dim, channels) if edge_dim is not None else None

    def make_conv(self) -> Module:
        return GATv2Conv(
            self.channels,
            self.channels // self.heads,
            heads=self.heads,
            concat=True,
            edge_dim=self.channels,
            add_self_loops=False,
        )

    def edge_features(self, graph: HomogeneousGraph) -> Tensor:
        edge = self.relation_emb(graph.edge_type)
        if graph.edge_attr is not None and self.edge_input is not None:
            edge = edge + self.edge_input(graph.edge_attr)
        return edge

    def conv(self, conv: Module, x: Tensor, graph: HomogeneousGraph, edge: Optional[Tensor]) -> Tensor:
        return conv(x, graph.edge_index, edge)


class HEATStack(AttentionStack):
    r"""HEAT (`"Heterogeneous Edge-Enhanced Graph Attention Network For
    Multi-Agent Trajectory Prediction" <https://arxiv.org/abs/2106.07161>`_)
    as GoRela's graph layer: one :class:`~torch_geometric.nn.conv.HEATConv`
    over all relations per block (:class:`AttentionStack`), with node-type
    specific projections, the relation as its edge type (self edges a type of
    their own) and PairPose as its edge attribute at full width (the
    attribute enters both the attention and the messages).
    (default: 8 heads, FFN ratio 10)"""

    def __init__(
        self,
        channels: int,
        edge_types: List[EdgeType],
        num_layers: int,
        edge_dim: Optional[int] = None,
        node_types: Optional[List[NodeType]] = None,
        heads: int = 8,
        ffn_ratio: int = 10,
    ):
        if edge_dim is None:
            raise ValueError("HEATStack needs edge attributes (edge_dim)")
        super().__init__(channels, edge_types, num_layers, edge_dim, node_types, heads, ffn_ratio)

    def make_conv(self) -> Module:
        return _FactoredHEATConv(
            self.channels,
            self.channels,
            len(self.node_types),
            self.num_relations,
            edge_type_emb_dim=self.channels,
            edge_dim=self.edge_dim,
            edge_attr_emb_dim=self.channels,
            heads=self.heads,
            concat=False,
        )

    def conv(self, conv: Module, x: Tensor, graph: HomogeneousGraph, edge: Optional[Tensor]) -> Tensor:
        return conv(x, graph.edge_index, graph.node_type, graph.edge_type, edge)


class _FactoredHEATConv(HEATConv):
    r""":class:`~torch_geometric.nn.conv.HEATConv` with ``concat=False``,
    computed with per-node and per-relation terms where its per-edge
    products allow it. Both of its linear maps on concatenations split into
    parts: the attention logits :math:`\mathbf{a}^\top [\mathbf{x}_i \Vert
    \mathbf{x}_j \Vert \mathbf{t}_{ij} \Vert \mathbf{e}_{ij}]` are a sum of a
    receiver, a sender, a relation and an edge term, and the message
    :math:`\mathbf{W}[\mathbf{x}_j \Vert \mathbf{e}_{ij}]` of a sender and
    an edge term, so no ``[E, 4C]`` concatenation is built. The heads share
    one message, so the mean over heads of :math:`\sum_j \alpha^h_{ij}
    \mathbf{m}_{ij}` is :math:`\sum_j \bar{\alpha}_{ij} \mathbf{m}_{ij}` with
    the heads' mean attention: messages are ``channels`` wide, not
    ``heads x channels``. Same parameters and outputs as PyG's layer
    (``tests/models/test_baselines.py``), a fraction of its memory traffic."""

    # the arguments of propagate (PyG reads them here, or it would take HEATConv's)
    propagate_type = {
        "dst_logit": Tensor,
        "src_logit": Tensor,
        "src_message": Tensor,
        "type_logit": Tensor,
        "edge_attr": Tensor,
        "att_edge": Tensor,
        "lin_edge": Tensor,
    }

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self.concat:
            raise ValueError("_FactoredHEATConv averages the heads: it needs concat=False")

    def forward(self, x: Tensor, edge_index: Tensor, node_type: Tensor, edge_type: Tensor, edge_attr: Tensor) -> Tensor:
        x = self.hetero_lin(x, node_type)
        c = self.out_channels
        att_i, att_j, att_type, att_edge = self.att.weight.split(
            [c, c, self.edge_type_emb.embedding_dim, self.edge_attr_emb.out_channels], dim=1
        )
        lin_x, lin_edge = self.lin.weight.split([c, self.edge_attr_emb.out_channels], dim=1)
        type_logit = F.leaky_relu(self.edge_type_emb.weight, self.negative_slope) @ att_type.t()
        out = self.propagate(
            edge_index,
            dst_logit=x @ att_i.t(),
            src_logit=x @ att_j.t(),
            src_message=x @ lin_x.t(),
            type_logit=type_logit.index_select(0, edge_type),
            edge_attr=edge_attr,
            att_edge=att_edge,
            lin_edge=lin_edge,
        )
        return out + x if self.root_weight else out

    def message(
        self,
        dst_logit_i: Tensor,
        src_logit_j: Tensor,
        src_message_j: Tensor,
        type_logit: Tensor,
        edge_attr: Tensor,
        att_edge: Tensor,
        lin_edge: Tensor,
        index: Tensor,
        ptr: Optional[Tensor],
        size_i: Optional[int],
    ) -> Tensor:
        edge = F.leaky_relu(self.edge_attr_emb(edge_attr), self.negative_slope)
        alpha = F.leaky_relu(dst_logit_i + src_logit_j + type_logit + edge @ att_edge.t(), self.negative_slope)
        alpha = softmax(alpha, index, ptr, size_i)
        alpha = F.dropout(alpha, p=self.dropout, training=self.training)
        message = src_message_j + F.linear(edge, lin_edge, self.lin.bias)
        return message * alpha.mean(dim=-1, keepdim=True)


def parameter_count(module: Module) -> int:
    """Trainable parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
