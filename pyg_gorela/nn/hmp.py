"""Heterogeneous message passing (HMP), Sec. III of GoRela."""
from typing import Dict, List, Optional, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.nn import GRUCell, Identity, LayerNorm, Linear, Module, ModuleDict
from torch_geometric.nn.conv import MessagePassing
from torch_geometric.typing import EdgeType, NodeType

from pyg_gorela.nn.fused_max import RelationMessages, fused_message_max
from pyg_gorela.nn.scatter_max import scatter_max
from pyg_gorela.nn.validation import (check_edge_attr, check_edge_index,
                                      check_edge_indices, check_index)


class HMPUpdate(Module):
    r"""The node update shared by :class:`HMPConv` and :class:`HeteroHMP`:
    fuse the aggregated message with a projection of the node's features,
    then a GRU cell decides what to keep of the previous features.

    .. math::
        \mathbf{h}_j = \mathrm{ReLU}\big(\mathrm{LN}\big(\mathbf{W}_f
        [\mathbf{m}_j \oplus \mathbf{W}_d \mathbf{x}_j]\big)\big), \qquad
        \mathbf{x}'_j = \mathrm{GRUCell}(\mathbf{h}_j, \mathbf{x}_j)

    When the input width differs from ``out_channels`` the GRU's previous
    state is a learned linear projection of :math:`\mathbf{x}_j`.

    Args:
        in_channels (int): Width of the destination node features.
        out_channels (int): Width of messages and outputs.
        norm (bool, optional): Apply LayerNorm to the fused features.
            (default: :obj:`True`)
    """
    def __init__(self, in_channels: int, out_channels: int, norm: bool = True):
        super().__init__()
        self.lin_dst = Linear(in_channels, out_channels)
        self.lin_fuse = Linear(2 * out_channels, out_channels)
        self.norm = LayerNorm(out_channels) if norm else Identity()
        self.lin_state = (Identity() if in_channels == out_channels else
                          Linear(in_channels, out_channels, bias=False))
        self.gru = GRUCell(out_channels, out_channels)

    def reset_parameters(self):
        for module in self.children():
            if hasattr(module, "reset_parameters"):
                module.reset_parameters()

    def forward(self, aggr: Tensor, x: Tensor,
                index: Optional[Tensor] = None) -> Tensor:
        r"""``aggr`` ``[M, C]`` aggregated messages; ``x`` the previous
        features, ``[M, F]``, or with ``index`` ``[M]`` the nodes are the rows
        ``x[index]`` (copies of few distinct rows): everything that depends on
        ``x`` alone is then computed once per row of ``x`` and gathered."""
        c = self.lin_fuse.out_features
        w_aggr, w_x = self.lin_fuse.weight[:, :c], self.lin_fuse.weight[:, c:]
        # W_f [m || W_d x + b_d] + b_f = W_f,m m + (W_f,x W_d) x + const: the
        # destination projection folds into the fuse layer (one GEMM of the
        # nodes less) wherever the nodes outnumber the input width.
        if x.size(0) > x.size(1):
            x_term = F.linear(
                x, w_x @ self.lin_dst.weight,
                torch.addmv(self.lin_fuse.bias, w_x, self.lin_dst.bias))
        else:
            x_term = F.linear(self.lin_dst(x), w_x, self.lin_fuse.bias)
        state = self.lin_state(x)
        if index is None:
            fused = torch.addmm(x_term, aggr, w_aggr.t())
            return self.gru(torch.relu(self.norm(fused)), state)
        fused = torch.addmm(x_term.index_select(0, index), aggr, w_aggr.t())
        return _gru_cell_gathered_state(self.gru, torch.relu(self.norm(fused)),
                                        state, index)


def _gru_cell_gathered_state(cell: GRUCell, input: Tensor, state: Tensor,
                             index: Tensor) -> Tensor:
    r"""``cell(input, state[index])`` with the hidden-side projection
    computed once per row of ``state`` (PyTorch's GRUCell gate order r, z,
    n)."""
    gi = F.linear(input, cell.weight_ih, cell.bias_ih)
    gh = F.linear(state, cell.weight_hh, cell.bias_hh).index_select(0, index)
    i_r, i_z, i_n = gi.chunk(3, dim=1)
    h_r, h_z, h_n = gh.chunk(3, dim=1)
    r = torch.sigmoid(i_r + h_r)
    z = torch.sigmoid(i_z + h_z)
    n = torch.tanh(i_n + r * h_n)
    h = state.index_select(0, index)
    return n + z * (h - n)  # (1 - z) * n + z * h


def _received(relations: List[RelationMessages], num_nodes: int,
              device: torch.device) -> Tensor:
    """``[num_nodes]`` bool: the nodes that receive a message."""
    out = torch.zeros(num_nodes, dtype=torch.bool, device=device)
    for rel in relations:
        out.index_fill_(0, rel.dst, True)
    return out


def _max_with_row_messages(aggr: Tensor, relations: List[RelationMessages],
                           row_relations: List[RelationMessages],
                           num_rows: int, index: Tensor) -> Tensor:
    r"""The maximum over the copies' own messages (``aggr``, 0 where none)
    and the messages of their rows (computed once per row, gathered by
    ``index``): where only one side has messages the other side's 0 adds
    nothing."""
    rows = fused_message_max(row_relations, num_rows).index_select(0, index)
    if not relations:
        return rows
    both = _received(row_relations, num_rows, aggr.device).index_select(
        0, index) & _received(relations, aggr.size(0), aggr.device)
    return torch.where(both.unsqueeze(1), torch.maximum(rows, aggr),
                       rows + aggr)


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

    The message's linear layer is split as shown, so source nodes are
    projected once and the concatenation is never built per edge. Inside a
    :class:`torch_geometric.nn.HeteroConv` (or a model converted with
    :func:`torch_geometric.nn.to_hetero`) each relation runs its own fuse and
    GRU and the results are combined afterwards; that is a per-relation
    variant, not the paper's layer. :class:`HeteroHMP` is the exact layer
    (one max over all relations, then one update).

    Args:
        in_channels (int or tuple): Size of each input sample, or a
            ``(source, destination)`` tuple for bipartite graphs.
        out_channels (int): Size of each output sample.
        edge_dim (int, optional): Edge feature width (e.g. the output of
            :class:`~pyg_gorela.nn.PairPose`); :obj:`None` for a relation
            without edge attributes. (default: :obj:`None`)
        norm (bool, optional): LayerNorm on the fused features.
            (default: :obj:`True`)
        **kwargs (optional): Additional arguments of
            :class:`torch_geometric.nn.conv.MessagePassing`.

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
    def __init__(self, in_channels: Union[int, Tuple[int, int]],
                 out_channels: int, edge_dim: Optional[int] = None,
                 norm: bool = True, **kwargs):
        kwargs.setdefault("aggr", "max")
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

    def forward(self, x: Union[Tensor, Tuple[Tensor, Tensor]],
                edge_index: Tensor,
                edge_attr: Optional[Tensor] = None) -> Tensor:
        if isinstance(x, Tensor):
            x = (x, x)
        x_src, x_dst = x
        check_edge_index(edge_index, x_src.size(0), x_dst.size(0))
        check_edge_attr(edge_attr, edge_index.size(1), self.edge_dim)
        # The message bias is folded into the source projection (per node,
        # not per edge).
        bias = self.bias if self.lin_edge is None else self.lin_edge.bias
        # propagate_type: (x: Tensor, edge_attr: OptTensor)
        aggr = self.propagate(edge_index,
                              x=F.linear(x_src, self.lin_src.weight, bias),
                              edge_attr=edge_attr,
                              size=(x_src.size(0), x_dst.size(0)))
        return self.update_fn(aggr, x_dst)

    def message(self, x_j: Tensor, edge_attr: Optional[Tensor]) -> Tensor:
        if self.lin_edge is None:
            return x_j
        return torch.addmm(x_j, edge_attr, self.lin_edge.weight.t())

    def aggregate(self, inputs: Tensor, index: Tensor,
                  ptr: Optional[Tensor] = None,
                  dim_size: Optional[int] = None) -> Tensor:
        return scatter_max(inputs, index, dim_size)

    def __repr__(self) -> str:
        return (f"{self.__class__.__name__}({self.in_channels}, "
                f"{self.out_channels}, edge_dim={self.edge_dim})")


def _key(edge_type: EdgeType) -> str:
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
    in ``in_channels`` always has an output; relations missing from the input
    are skipped.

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
          *(optional)*, ``edge_term_dict`` ``{rel: (|E_r|, F_out)}``
          *(optional)*
        - **output:** ``{type: (|V_t|, F_out)}`` for every node type
    """
    def __init__(self, in_channels: Union[int, Dict[NodeType, int]],
                 out_channels: int, edge_types: List[EdgeType],
                 edge_dim: Union[None, int, Dict[EdgeType,
                                                 Optional[int]]] = None,
                 norm: bool = True):
        super().__init__()
        edge_types = [tuple(edge_type) for edge_type in edge_types]
        node_types = sorted({t for e in edge_types for t in (e[0], e[-1])})
        if isinstance(in_channels, int):
            in_channels = {t: in_channels for t in node_types}
        missing = [t for t in node_types if t not in in_channels]
        if missing:
            raise ValueError(f"in_channels has no width for node types "
                             f"{missing}")
        if not isinstance(edge_dim, dict):
            edge_dim = {e: edge_dim for e in edge_types}
        self.in_channels = dict(in_channels)
        self.out_channels = out_channels
        self.edge_types = edge_types
        self.edge_dim = {e: edge_dim.get(e) for e in edge_types}
        self.lin_src = ModuleDict({
            _key(e): Linear(in_channels[e[0]], out_channels, bias=False)
            for e in edge_types
        })
        self.lin_edge = ModuleDict({
            _key(e): Linear(self.edge_dim[e], out_channels)
            for e in edge_types if self.edge_dim[e] is not None
        })
        self.bias = torch.nn.ParameterDict({
            _key(e): torch.nn.Parameter(torch.zeros(out_channels))
            for e in edge_types if self.edge_dim[e] is None
        })
        self.update_fn = ModuleDict({
            t: HMPUpdate(c, out_channels, norm)
            for t, c in in_channels.items()
        })
        self.reset_parameters()

    def reset_parameters(self):
        for module in [*self.lin_src.values(), *self.lin_edge.values(),
                       *self.update_fn.values()]:
            module.reset_parameters()
        for bias in self.bias.values():
            torch.nn.init.zeros_(bias)

    def message(self, edge_type: EdgeType, x_src: Tensor, src: Tensor,
                edge_attr: Optional[Tensor],
                edge_attr_index: Optional[Tensor] = None) -> Tensor:
        r"""Messages ``[E_r, out_channels]`` of one relation, materialised
        (the forward never builds them per relation: see
        :func:`~pyg_gorela.nn.fused_max.fused_message_max`)."""
        source, src, edge = self._projections(edge_type, x_src, src,
                                              edge_attr)
        out = source.index_select(0, src)
        if edge is None:
            return out
        return out + (edge if edge_attr_index is None else
                      edge.index_select(0, edge_attr_index))

    def forward(
        self,
        x_dict: Dict[NodeType, Tensor],
        edge_index_dict: Dict[EdgeType, Tensor],
        edge_attr_dict: Optional[Dict[EdgeType, Tensor]] = None,
        edge_attr_index_dict: Optional[Dict[EdgeType, Tensor]] = None,
        validate: bool = True,
        x_index_dict: Optional[Dict[NodeType, Tensor]] = None,
        edge_term_dict: Optional[Dict[EdgeType, Tensor]] = None,
        row_edge_index_dict: Optional[Dict[EdgeType, Tensor]] = None,
    ) -> Dict[NodeType, Tensor]:
        r"""
        Args:
            x_dict (dict): Node features per node type.
            edge_index_dict (dict): Edge indices per relation.
            edge_attr_dict (dict, optional): Edge attributes per relation.
            edge_attr_index_dict (dict, optional): For relations whose edges
                share geometry (e.g. the map copies of GoRela's decoder):
                edge ``k`` uses row ``edge_attr_index[k]`` of
                ``edge_attr_dict[rel]``, which is projected once per row.
            validate (bool, optional): Check edge indices against the node
                counts (one reduction per relation); a stack can check in
                its first layer only. (default: :obj:`True`)
            x_index_dict (dict, optional): For node types whose nodes are
                copies of a few distinct feature rows (e.g. the map copies
                of GoRela's decoder): node ``k`` of type ``t`` has features
                ``x_dict[t][x_index_dict[t][k]]``. The result equals passing
                the gathered features, but the source projections and every
                part of the update that depends on the features alone are
                computed once per distinct row. The output has one row per
                node (``x_index_dict[t].numel()`` rows).
            edge_term_dict (dict, optional): For relations whose geometry
                does not change between calls (a map): the edge part of
                their messages, :math:`\mathbf W^r_e \mathbf e_{i \to j} +
                \mathbf b^r` from :meth:`edge_terms`, given instead of
                their ``edge_attr_dict`` entry (one row per edge, or per
                attribute row with ``edge_attr_index_dict``). Terms computed
                under :func:`torch.no_grad` are constants: no gradient
                reaches the edge weights through them.
            row_edge_index_dict (dict, optional): For relations between node
                types of ``x_index_dict`` whose copies hold every edge of
                their rows (each copy of row :math:`n` receives, from its own
                group of copies, one copy of every edge into :math:`n`, as in
                the full map copies of GoRela's decoder): the edges among the
                rows. Their messages and maximum are then computed once per
                row and gathered to the copies (the result is the same); their
                ``edge_index_dict`` and ``edge_attr_index_dict`` entries are
                not used, and their edge attributes or terms are given per
                row edge.
        """
        edge_attr_dict = edge_attr_dict or {}
        edge_attr_index_dict = edge_attr_index_dict or {}
        x_index_dict = x_index_dict or {}
        edge_term_dict = edge_term_dict or {}
        missing = [t for t in self.update_fn if t not in x_dict]
        if missing:
            raise ValueError(f"x_dict has no features for node types "
                             f"{missing}")
        num_nodes = {t: x.size(0) for t, x in x_dict.items()}
        for node_type, index in x_index_dict.items():
            if node_type not in x_dict:
                raise ValueError(f"x_index_dict has node type {node_type!r} "
                                 f"that x_dict lacks")
            if validate:
                check_index(index, num_nodes[node_type],
                            f"x_index_dict[{node_type!r}]")
            num_nodes[node_type] = index.numel()
        row_edge_index_dict = row_edge_index_dict or {}
        for edge_type in row_edge_index_dict:
            if tuple(edge_type) not in self.edge_types or any(
                    t not in x_index_dict for t in (edge_type[0],
                                                    edge_type[2])):
                raise ValueError(f"row_edge_index_dict has relation "
                                 f"{edge_type}, which is not a relation of "
                                 f"this layer between node types of "
                                 f"x_index_dict")
        shared = [e for e in self.edge_types if e in row_edge_index_dict]
        # relations absent from this graph send nothing
        present = [e for e in self.edge_types
                   if e in edge_index_dict and e not in row_edge_index_dict]
        if validate:
            check_edge_indices(
                [(edge_index_dict[e], num_nodes[e[0]], num_nodes[e[2]],
                  f"edge_index_dict[{e}]") for e in present] +
                [(row_edge_index_dict[e], x_dict[e[0]].size(0),
                  x_dict[e[2]].size(0), f"row_edge_index_dict[{e}]")
                 for e in shared])
        row_relations: Dict[NodeType, List[RelationMessages]] = {}
        relations: Dict[NodeType, List[RelationMessages]] = {}
        for edge_type in shared + present:
            src_type, _, dst_type = edge_type
            row = edge_type in row_edge_index_dict
            edge_index = (row_edge_index_dict if row else
                          edge_index_dict)[edge_type]
            edge_attr = edge_attr_dict.get(edge_type)
            edge_term = edge_term_dict.get(edge_type)
            # row edges join rows directly: no attribute rows, no copies
            attr_index = None if row else edge_attr_index_dict.get(edge_type)
            src_index = None if row else x_index_dict.get(src_type)
            self._check_edges(edge_type, edge_index.size(1), edge_attr,
                              edge_term, attr_index)
            (row_relations if row else relations).setdefault(
                dst_type, []).append(self._relation(
                    edge_type, x_dict[src_type], edge_index, edge_attr,
                    attr_index, src_index, edge_term))

        out_dict: Dict[NodeType, Tensor] = {}
        for node_type, update in self.update_fn.items():
            x, n = x_dict[node_type], num_nodes[node_type]
            index = x_index_dict.get(node_type)
            if node_type in relations:
                # The one max over all incoming relations.
                aggr = fused_message_max(relations[node_type], n)
            else:
                aggr = x.new_zeros(n, self.out_channels)
            if node_type in row_relations:
                aggr = _max_with_row_messages(
                    aggr, relations.get(node_type, []),
                    row_relations[node_type], x.size(0), index)
            out_dict[node_type] = update(aggr, x, index)
        return out_dict

    def edge_terms(self, edge_attr_dict: Dict[EdgeType, Tensor]
                   ) -> Dict[EdgeType, Tensor]:
        r"""The edge part of the messages, :math:`\mathbf W^r_e
        \mathbf e_{i \to j} + \mathbf b^r` ``[E_r, out_channels]``, of
        every relation in ``edge_attr_dict`` that has edge attributes. For a
        graph whose geometry is fixed (a map), compute them once and pass
        them as ``edge_term_dict`` to :meth:`forward`: the result is the
        same, without the per-call edge projections."""
        out = {}
        for edge_type, edge_attr in edge_attr_dict.items():
            edge_type = tuple(edge_type)
            if self.edge_dim.get(edge_type) is None:
                continue  # unknown relation, or one without edge attributes
            check_edge_attr(edge_attr, -1, self.edge_dim[edge_type],
                            f"edge_attr_dict[{edge_type}]")
            out[edge_type] = self._edge_term(edge_type, edge_attr)
        return out

    def _edge_term(self, edge_type: EdgeType, edge_attr: Tensor) -> Tensor:
        """``W_e e + b`` of one relation (unchecked)."""
        lin_edge = self.lin_edge[_key(edge_type)]
        return F.linear(edge_attr, lin_edge.weight, lin_edge.bias)

    def _check_edges(self, edge_type: EdgeType, num_edges: int,
                     edge_attr: Optional[Tensor], edge_term: Optional[Tensor],
                     attr_index: Optional[Tensor]) -> None:
        """Raises unless one relation's edge inputs fit its edges."""
        rows = num_edges
        if attr_index is not None:
            if attr_index.shape != (num_edges, ):
                raise ValueError(
                    f"edge_attr_index_dict[{edge_type}] must have shape "
                    f"[{num_edges}], got {list(attr_index.shape)}")
            rows = -1  # any number of shared rows
        if edge_term is None:
            check_edge_attr(edge_attr, rows, self.edge_dim[edge_type],
                            f"edge_attr_dict[{edge_type}]")
            return
        if self.edge_dim[edge_type] is None:
            raise ValueError(f"edge_term_dict[{edge_type}] was given but the "
                             f"relation has no edge attributes (edge_dim="
                             f"None)")
        if edge_attr is not None:
            raise ValueError(f"relation {edge_type} has both an "
                             f"edge_attr_dict and an edge_term_dict entry; "
                             f"give one")
        check_edge_attr(edge_term, rows, self.out_channels,
                        f"edge_term_dict[{edge_type}]")

    def _relation(self, edge_type: EdgeType, x_src: Tensor,
                  edge_index: Tensor, edge_attr: Optional[Tensor],
                  edge_attr_index: Optional[Tensor],
                  src_index: Optional[Tensor] = None,
                  edge_term: Optional[Tensor] = None) -> RelationMessages:
        src = edge_index[0]
        if src_index is not None:
            src = src_index.index_select(0, src)
        key = _key(edge_type)
        if (not torch.is_grad_enabled() and src.numel() < x_src.size(0)
                and self.edge_dim[edge_type] is not None):
            # Inference on a relation with fewer edges than source rows: the
            # bias rides in the edge term and fused_message_max multiplies
            # the sending rows straight into the message buffer.
            if edge_term is None:
                edge_term = self._edge_term(edge_type, edge_attr)
            return RelationMessages(x_src, src, edge_index[1], edge_term,
                                    edge_attr_index, self.lin_src[key].weight)
        source, src, edge = self._projections(edge_type, x_src, src,
                                              edge_attr, edge_term)
        return RelationMessages(source, src, edge_index[1], edge,
                                edge_attr_index if edge is not None else None)

    def _projections(self, edge_type: EdgeType, x_src: Tensor, src: Tensor,
                     edge_attr: Optional[Tensor],
                     edge_term: Optional[Tensor] = None
                     ) -> Tuple[Tensor, Tensor, Optional[Tensor]]:
        r"""The message's linear layer on :math:`[\mathbf x_i \oplus
        \mathbf e_{ij}]` split in two: ``(source, src, edge)`` with the
        messages ``source[src] + edge`` (``edge`` per attribute row, or
        :obj:`None`). Sources are projected once per distinct feature row
        with the bias folded in (unless a precomputed ``edge_term`` carries
        it), edges once per attribute row; neither
        :math:`[\mathbf x_i \oplus \mathbf e_{ij}]` nor a per-edge product
        is built here."""
        key = _key(edge_type)
        bias = (self.bias[key] if self.edge_dim[edge_type] is None else
                self.lin_edge[key].bias if edge_term is None else None)
        if src.numel() < x_src.size(0):
            # Fewer edges than source rows (lateral, cross-type relations):
            # project only the rows that send.
            source = F.linear(x_src.index_select(0, src),
                              self.lin_src[key].weight, bias)
            src = torch.arange(src.numel(), device=src.device)
        else:
            source = F.linear(x_src, self.lin_src[key].weight, bias)
        if self.edge_dim[edge_type] is None:
            return source, src, None
        if edge_term is not None:
            return source, src, edge_term
        return source, src, F.linear(edge_attr, self.lin_edge[key].weight)

    def __repr__(self) -> str:
        return (f"{self.__class__.__name__}({self.out_channels}, "
                f"num_relations={len(self.edge_types)})")
