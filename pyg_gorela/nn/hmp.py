"""Heterogeneous message passing (HMP), Sec. III of GoRela."""

from typing import Dict, List, Optional, Tuple, Union

import torch
from torch import Tensor
from torch.nn import GRUCell, Identity, LayerNorm, Module, ModuleDict
from torch_geometric.nn.conv import MessagePassing
from torch_geometric.nn.dense.linear import Linear
from torch_geometric.typing import EdgeType, NodeType

from pyg_gorela.nn.scatter_max import scatter_max
from pyg_gorela.nn.validation import check_edge_attr, check_edge_index, check_edge_indices, check_relations


class HMPUpdate(Module):
    r"""The node update shared by :class:`HMPConv` and :class:`HeteroHMP`:
    fuse the aggregated message with a projection of the node's features,
    then a GRU cell decides what to keep of the previous features.

    .. math::
        \mathbf{h}_j = \mathrm{ReLU}\big(\mathrm{LN}\big(\mathbf{W}_f
        [\mathbf{m}_j \oplus \mathbf{W}_d \mathbf{x}_j]\big)\big), \qquad
        \mathbf{x}'_j = \mathrm{GRUCell}(\mathbf{h}_j, \mathbf{x}_j)

    When the input width differs from ``out_channels`` (or is not known yet,
    ``-1``) the GRU's previous state is a learned linear projection of
    :math:`\mathbf{x}_j`.

    Args:
        in_channels (int): Width of the destination node features, or ``-1``
            to infer it from the first input.
        out_channels (int): Width of messages and outputs.
        norm (bool, optional): Apply LayerNorm to the fused features.
            (default: :obj:`True`)
    """

    def __init__(self, in_channels: int, out_channels: int, norm: bool = True):
        super().__init__()
        self.lin_dst = Linear(in_channels, out_channels)
        self.lin_fuse = Linear(2 * out_channels, out_channels)
        self.norm = LayerNorm(out_channels) if norm else Identity()
        self.lin_state = Identity() if in_channels == out_channels else Linear(in_channels, out_channels, bias=False)
        self.gru = GRUCell(out_channels, out_channels)

    def reset_parameters(self):
        for module in self.children():
            if hasattr(module, "reset_parameters"):
                module.reset_parameters()

    def forward(self, aggr: Tensor, x: Tensor) -> Tensor:
        r"""``aggr`` ``[M, C]`` aggregated messages, ``x`` ``[M, F]`` the
        previous features; returns ``[M, C]``."""
        fused = self.lin_fuse(torch.cat([aggr, self.lin_dst(x)], dim=-1))
        return self.gru(torch.relu(self.norm(fused)), self.lin_state(x))


class HMPConv(MessagePassing):
    r"""One relation of the heterogeneous message passing layer from
    `"GoRela: Go Relative for Viewpoint-Invariant Motion Forecasting"
    <https://arxiv.org/abs/2211.02545>`_:

    .. math::
        \mathbf{m}_{i \to j} &= \mathbf{W}_m [\mathbf{x}_i \oplus
        \mathbf{e}_{i \to j}] + \mathbf{b}_m = \mathbf{W}_x \mathbf{x}_i +
        \mathbf{W}_e \mathbf{e}_{i \to j} + \mathbf{b}_m

        \mathbf{m}_j &= \max_{i \in \mathcal{N}(j)} \mathbf{m}_{i \to j}
        \qquad (\mathbf{0} \text{ if } \mathcal{N}(j) = \emptyset)

        \mathbf{x}'_j &= \mathrm{GRUCell}\big(\mathrm{ReLU}(\mathrm{LN}(
        \mathbf{W}_f[\mathbf{m}_j \oplus \mathbf{W}_d \mathbf{x}_j])),
        \mathbf{x}_j\big)

    The message's linear layer is kept as its two blocks
    :math:`\mathbf{W}_x` (``lin_src``) and :math:`\mathbf{W}_e, \mathbf{b}_m`
    (``lin_edge``), so source nodes are projected once, not once per edge.
    Inside a :class:`torch_geometric.nn.HeteroConv` (or a model converted
    with :func:`torch_geometric.nn.to_hetero`) each relation runs its own
    fuse and GRU and the results are combined afterwards; that is a
    per-relation variant, not the paper's layer. :class:`HeteroHMP` is the
    exact layer (one max over all relations, then one update).

    Args:
        in_channels (int or tuple): Size of each input sample, or a
            ``(source, destination)`` tuple for bipartite graphs; ``-1``
            infers a size from the first input (lazy initialisation).
        out_channels (int): Size of each output sample.
        edge_dim (int, optional): Edge feature width (e.g. the output of
            :class:`~pyg_gorela.nn.PairPose`), ``-1`` to infer it;
            :obj:`None` for a relation without edge attributes.
            (default: :obj:`None`)
        norm (bool, optional): LayerNorm on the fused features.
            (default: :obj:`True`)
        **kwargs (optional): Additional arguments of
            :class:`torch_geometric.nn.conv.MessagePassing`; ``aggr`` can
            only be :obj:`"max"`, the paper's aggregation.

    Shapes:
        - **input:**
          node features :math:`(|\mathcal{V}|, F_{in})` or
          :math:`((|\mathcal{V_s}|, F_{s}), (|\mathcal{V_t}|, F_{t}))`
          if bipartite,
          edge indices :math:`(2, |\mathcal{E}|)`,
          edge features :math:`(|\mathcal{E}|, D)` *(optional)*
        - **output:** node features :math:`(|\mathcal{V}|, F_{out})` or
          :math:`(|\mathcal{V}_t|, F_{out})` if bipartite
    """

    def __init__(
        self,
        in_channels: Union[int, Tuple[int, int]],
        out_channels: int,
        edge_dim: Optional[int] = None,
        norm: bool = True,
        **kwargs,
    ):
        aggr = kwargs.setdefault("aggr", "max")
        if aggr != "max":
            raise ValueError(f"HMPConv aggregates its messages with the maximum (the paper's layer); got aggr={aggr!r}")
        super().__init__(**kwargs)
        if isinstance(in_channels, int):
            in_channels = (in_channels, in_channels)
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.edge_dim = edge_dim
        self.lin_src = Linear(in_channels[0], out_channels, bias=False)
        if edge_dim is not None:
            self.lin_edge = Linear(edge_dim, out_channels)
            self.register_parameter("bias", None)
        else:
            self.register_module("lin_edge", None)
            self.bias = torch.nn.Parameter(torch.zeros(out_channels))
        self.update_fn = HMPUpdate(in_channels[1], out_channels, norm)
        self.reset_parameters()

    def reset_parameters(self):
        super().reset_parameters()
        self.lin_src.reset_parameters()
        if self.lin_edge is not None:
            self.lin_edge.reset_parameters()
        else:
            torch.nn.init.zeros_(self.bias)
        self.update_fn.reset_parameters()

    def forward(
        self, x: Union[Tensor, Tuple[Tensor, Tensor]], edge_index: Tensor, edge_attr: Optional[Tensor] = None
    ) -> Tensor:
        if isinstance(x, Tensor):
            x = (x, x)
        x_src, x_dst = x
        check_edge_index(edge_index, x_src.size(0), x_dst.size(0))
        check_edge_attr(edge_attr, edge_index.size(1), self.edge_dim)
        # propagate_type: (x: Tensor, edge_attr: OptTensor)
        aggr = self.propagate(
            edge_index, x=self.lin_src(x_src), edge_attr=edge_attr, size=(x_src.size(0), x_dst.size(0))
        )
        return self.update_fn(aggr, x_dst)

    def message(self, x_j: Tensor, edge_attr: Optional[Tensor]) -> Tensor:
        if self.lin_edge is None:
            return x_j + self.bias
        return x_j + self.lin_edge(edge_attr)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({self.in_channels}, {self.out_channels}, edge_dim={self.edge_dim})"


def relation_key(edge_type: EdgeType) -> str:
    r"""The :class:`~torch.nn.ModuleDict` key of a relation: its three names joined by ``__``."""
    return "__".join(edge_type)


class HeteroHMP(Module):
    r"""The exact heterogeneous message passing layer of `"GoRela: Go
    Relative for Viewpoint-Invariant Motion Forecasting"
    <https://arxiv.org/abs/2211.02545>`_ over a whole heterogeneous graph.

    Every relation (edge class) :math:`r` has its own message weights, sized
    for its source node type; every destination node takes ONE maximum over
    the messages of all its incoming relations, then each node type runs its
    own fuse and GRU update:

    .. math::
        \mathbf{m}_{i \to j} &= \mathbf{W}^{r}_x \mathbf{x}_i +
        \mathbf{W}^{r}_e \mathbf{e}_{i \to j} + \mathbf{b}^r,
        \quad r = \mathrm{class}(i \to j)

        \mathbf{m}_j &= \max_{r} \max_{i \in \mathcal{N}_r(j)}
        \mathbf{m}_{i \to j}

        \mathbf{x}'_j &= \mathrm{GRUCell}^{t}\big(\mathrm{ReLU}(
        \mathrm{LN}^t(\mathbf{W}^t_f[\mathbf{m}_j \oplus \mathbf{W}^t_d
        \mathbf{x}_j])), \mathbf{x}_j\big), \quad t = \mathrm{type}(j)

    :class:`torch_geometric.nn.HeteroConv` with ``aggr="max"`` over
    per-relation layers is *not* this layer: its per-relation outputs are 0
    for nodes without edges of that relation, and those zeros enter the
    cross-relation max. Nodes with no incoming edges at all get
    :math:`\mathbf{m}_j = \mathbf{0}` and are still updated, so every node type
    in ``in_channels`` always has an output. The max is
    :func:`~pyg_gorela.nn.scatter_max`, whose backward gives each output's
    gradient to one maximising message. Relations of ``edge_types``
    missing from the input send nothing (an empty graph is legitimate); a
    relation the layer has no weights for is an error.

    Args:
        in_channels (int or dict): Input width per node type (an :obj:`int`
            applies to every node type of ``edge_types``).
        out_channels (int): Width of messages and outputs.
        edge_types (list): The relations ``(src, rel, dst)`` to learn.
        edge_dim (int or dict, optional): Edge attribute width, one for all
            relations or per relation; :obj:`None` for no edge attributes.
            (default: :obj:`None`)
        norm (bool, optional): LayerNorm on the fused features.
            (default: :obj:`True`)

    Shapes:
        - **input:** ``x_dict`` ``{type: (|V_t|, F_t)}``, ``edge_index_dict``
          ``{rel: (2, |E_r|)}``, ``edge_attr_dict`` ``{rel: (|E_r|, D_r)}``
          *(optional)*
        - **output:** ``{type: (|V_t|, F_out)}`` for every node type
    """

    def __init__(
        self,
        in_channels: Union[int, Dict[NodeType, int]],
        out_channels: int,
        edge_types: List[EdgeType],
        edge_dim: Union[None, int, Dict[EdgeType, Optional[int]]] = None,
        norm: bool = True,
    ):
        super().__init__()
        edge_types = [tuple(edge_type) for edge_type in edge_types]
        node_types = sorted({t for e in edge_types for t in (e[0], e[-1])})
        if isinstance(in_channels, int):
            in_channels = {t: in_channels for t in node_types}
        missing = [t for t in node_types if t not in in_channels]
        if missing:
            raise ValueError(f"in_channels has no width for node types {missing}")
        if not isinstance(edge_dim, dict):
            edge_dim = {e: edge_dim for e in edge_types}
        self.in_channels = dict(in_channels)
        self.out_channels = out_channels
        self.edge_types = edge_types
        self.edge_dim = {e: edge_dim.get(e) for e in edge_types}
        self.lin_src = ModuleDict(
            {relation_key(e): Linear(in_channels[e[0]], out_channels, bias=False) for e in edge_types}
        )
        self.lin_edge = ModuleDict(
            {
                relation_key(e): Linear(self.edge_dim[e], out_channels)
                for e in edge_types
                if self.edge_dim[e] is not None
            }
        )
        self.bias = torch.nn.ParameterDict(
            {
                relation_key(e): torch.nn.Parameter(torch.zeros(out_channels))
                for e in edge_types
                if self.edge_dim[e] is None
            }
        )
        self.update_fn = ModuleDict({t: HMPUpdate(c, out_channels, norm) for t, c in in_channels.items()})
        self.reset_parameters()

    def reset_parameters(self):
        for module in [*self.lin_src.values(), *self.lin_edge.values(), *self.update_fn.values()]:
            module.reset_parameters()
        for bias in self.bias.values():
            torch.nn.init.zeros_(bias)

    def message(self, edge_type: EdgeType, x_src: Tensor, src: Tensor, edge_attr: Optional[Tensor]) -> Tensor:
        r"""The messages ``[E_r, out_channels]`` of one relation with source
        nodes ``src`` ``[E_r]``: :math:`\mathbf{W}^{r}_x \mathbf{x}_i +
        \mathbf{W}^{r}_e \mathbf{e}_{i \to j} + \mathbf{b}^r`, the sources
        projected once per node (or per edge, where that is fewer)."""
        key = relation_key(edge_type)
        if src.numel() < x_src.size(0):  # project only the rows that send
            out = self.lin_src[key](x_src.index_select(0, src))
        else:
            out = self.lin_src[key](x_src).index_select(0, src)
        if self.edge_dim[edge_type] is None:
            return out + self.bias[key]
        return out + self.lin_edge[key](edge_attr)

    def forward(
        self,
        x_dict: Dict[NodeType, Tensor],
        edge_index_dict: Dict[EdgeType, Tensor],
        edge_attr_dict: Optional[Dict[EdgeType, Tensor]] = None,
    ) -> Dict[NodeType, Tensor]:
        r"""
        Args:
            x_dict (dict): Node features per node type.
            edge_index_dict (dict): Edge indices per relation.
            edge_attr_dict (dict, optional): Edge attributes per relation.
        """
        edge_attr_dict = edge_attr_dict or {}
        present = self.check_inputs(x_dict, edge_index_dict, edge_attr_dict)
        messages: Dict[NodeType, List[Tensor]] = {}
        targets: Dict[NodeType, List[Tensor]] = {}
        for edge_type in present:
            src, dst = edge_index_dict[edge_type]
            messages.setdefault(edge_type[-1], []).append(
                self.message(edge_type, x_dict[edge_type[0]], src, edge_attr_dict.get(edge_type))
            )
            targets.setdefault(edge_type[-1], []).append(dst)

        out_dict: Dict[NodeType, Tensor] = {}
        for node_type, update in self.update_fn.items():
            x = x_dict[node_type]
            if node_type in messages:
                # The one max over the messages of all incoming relations
                # (0 where none arrives).
                aggr = scatter_max(torch.cat(messages[node_type]), torch.cat(targets[node_type]), x.size(0))
            else:
                aggr = x.new_zeros(x.size(0), self.out_channels)
            out_dict[node_type] = update(aggr, x)
        return out_dict

    def check_inputs(
        self,
        x_dict: Dict[NodeType, Tensor],
        edge_index_dict: Dict[EdgeType, Tensor],
        edge_attr_dict: Dict[EdgeType, Tensor],
    ) -> List[EdgeType]:
        r"""Raises unless the inputs fit the layer (node types with
        features, known relations, edge indices in range, edge attributes
        of the right shape); returns the layer's relations present in
        ``edge_index_dict``, in the layer's order."""
        self.check_relations(edge_index_dict, "edge_index_dict")
        self.check_relations(edge_attr_dict, "edge_attr_dict")
        missing = [t for t in self.update_fn if t not in x_dict]
        if missing:
            raise ValueError(f"x_dict has no features for node types {missing}")
        num_nodes = {t: x.size(0) for t, x in x_dict.items()}
        present = [e for e in self.edge_types if e in edge_index_dict]
        check_edge_indices(
            [(edge_index_dict[e], num_nodes[e[0]], num_nodes[e[2]], f"edge_index_dict[{e}]") for e in present]
        )
        for e in present:
            check_edge_attr(edge_attr_dict.get(e), edge_index_dict[e].size(1), self.edge_dim[e], f"edge_attr_dict[{e}]")
        return present

    def check_relations(self, dict_of_relations: Dict[EdgeType, object], name: str) -> None:
        r"""Raises a :class:`ValueError` naming the keys of
        ``dict_of_relations`` that are not relations of this layer."""
        check_relations(dict_of_relations, self.edge_types, name)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({self.out_channels}, num_relations={len(self.edge_types)})"
