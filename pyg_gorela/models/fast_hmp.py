r"""GoRela's fast path through :class:`~pyg_gorela.nn.HeteroHMP`: the same
numbers as the layer's forward, computed with less work on GoRela's graphs.

The one entry point is :func:`fast_hmp` (and :func:`edge_terms` for the map
cache); :class:`~pyg_gorela.models.hmp_stack.HMPStack` calls it for
every HMP layer. Four properties of GoRela's graphs are used, each
optional:

* **copies** (``x_index_dict``): the goal decoder's map copies are copies
  of few distinct lane rows, so everything that depends on the features
  alone (source projections, the destination projection, the GRU's hidden
  side) is computed once per row and gathered;
* **row edges** (``row_edge_index_dict``): full copies hold every edge of
  their rows, so the lane-lane messages and their max are computed once per
  lane node;
* **shared geometry** (``edge_attr_index_dict``): copied edges gather their
  edge term from the scene's edge;
* **fixed geometry** (``edge_term_dict``): a map's edge terms
  :math:`\mathbf W^r_e \mathbf e + \mathbf b^r` are computed once
  (:class:`~pyg_gorela.models.MapCache`).

The messages of all relations are written once into one buffer and their
max is one autograd node (:func:`fused_message_max`) whose backward routes
each output gradient to one maximising edge, a single ``[N, C]``
scatter-add instead of ``[E, C]`` ones. With distinct messages this is the
layer's gradient; tests/models/test_fast_hmp.py checks values and gradients
against :meth:`HeteroHMP.forward <pyg_gorela.nn.HeteroHMP.forward>`.
"""

from typing import Dict, List, NamedTuple, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.nn import GRUCell
from torch_geometric.typing import EdgeType, NodeType

from pyg_gorela.compat import is_exporting
from pyg_gorela.nn import HeteroHMP, HMPUpdate
from pyg_gorela.nn.hmp import relation_key
from pyg_gorela.nn.scatter_max import max_with_argmax, scatter_max
from pyg_gorela.nn.validation import check_edge_attr, check_edge_indices, check_index


class RelationMessages(NamedTuple):
    r"""The messages of one relation:
    ``source[src] + edge`` (``edge`` given per edge) or
    ``source[src] + edge[edge_index]`` (``edge`` shared by several edges)
    or ``source[src]`` (no edge term). With ``source_weight`` the source
    term is ``source[src] @ source_weight.T`` instead.

    Attributes:
        source (Tensor): ``[N_src, C]`` projected source nodes, or
            ``[N_src, F]`` unprojected ones with ``source_weight``.
        src (Tensor): ``[E]`` source node of each edge.
        dst (Tensor): ``[E]`` destination node of each edge.
        edge (Tensor, optional): ``[E, C]``, or ``[U, C]`` with
            ``edge_index``.
        edge_index (Tensor, optional): ``[E]`` row of ``edge`` per edge.
        source_weight (Tensor, optional): ``[C, F]``: project the sending
            rows on the fly, for relations with fewer edges than source
            rows: the product is accumulated straight into the message
            buffer (no ``[E, C]`` intermediate), and its backward is that
            of the table ``source @ source_weight.T`` gathered by ``src``.
    """

    source: Tensor
    src: Tensor
    dst: Tensor
    edge: Optional[Tensor] = None
    edge_index: Optional[Tensor] = None
    source_weight: Optional[Tensor] = None


def _grad_of_gathered(grad_out: Tensor, argmax: Tensor, rows: Tensor, num_rows: int) -> Tensor:
    """Gradient of a table gathered by ``rows`` (global edge -> table row,
    ``-1`` = not used; index 0 is the 'no message' sentinel)."""
    row = rows.index_select(0, argmax.view(-1)).view_as(argmax)
    row = torch.where(row >= 0, row, num_rows)
    grad = grad_out.new_zeros(num_rows + 1, grad_out.size(1))
    return grad.scatter_add_(0, row, grad_out)[:-1]


class _Plan(NamedTuple):
    """One relation of :func:`fused_message_max` with its tables as ids into the tables of the call."""

    num: int
    src: Tensor
    source: int
    edge: Optional[int]
    edge_index: Optional[Tensor]
    dst: Tensor
    weight: Optional[int]


def _messages(plan: List[_Plan], tables, channels: int) -> Tuple[Tensor, Tensor]:
    """All messages written once into one ``[E, channels]`` buffer, and
    their destinations. A relation with a ``weight`` projects its sending
    rows straight into the buffer (the GEMM writes it; no ``[E, C]``
    table of projected rows)."""
    total = sum(p.num for p in plan)
    msgs = tables[0].new_empty(total, channels)
    dst = torch.cat([p.dst for p in plan])
    offset = 0
    for p in plan:
        view = msgs[offset : offset + p.num]
        offset += p.num
        edge = tables[p.edge] if p.edge is not None else None
        if p.weight is not None:
            rows = tables[p.source].index_select(0, p.src)
            if edge is None:
                torch.mm(rows, tables[p.weight].t(), out=view)
                continue
            if p.edge_index is None:
                view.copy_(edge)
            else:
                torch.index_select(edge, 0, p.edge_index, out=view)
            view.addmm_(rows, tables[p.weight].t())
            continue
        torch.index_select(tables[p.source], 0, p.src, out=view)
        if edge is not None:
            view.add_(edge if p.edge_index is None else edge.index_select(0, p.edge_index))
    return msgs, dst


def _messages_functional(plan: List[_Plan], tables) -> Tensor:
    """The messages of :func:`_messages` for ``torch.export``: one tensor per relation, then one
    concatenation, instead of ``out=`` writes into slices of one buffer (``out=`` kernels refuse to run
    where an exported program's weights require gradients)."""
    parts = []
    for p in plan:
        edge = tables[p.edge] if p.edge is not None else None
        if edge is not None and p.edge_index is not None:
            edge = edge.index_select(0, p.edge_index)
        if p.weight is not None:
            rows = tables[p.source].index_select(0, p.src)
            weight = tables[p.weight].t()
            parts.append(torch.mm(rows, weight) if edge is None else torch.addmm(edge, rows, weight))
        else:
            rows = tables[p.source].index_select(0, p.src)
            parts.append(rows if edge is None else rows + edge)
    return torch.cat(parts)


def _gathered_grads(grad_out: Tensor, argmax: Tensor, total: int, parts) -> List[Tensor]:
    """Gradients of the tables that the messages gather rows from, one
    ``[N, C]`` scatter-add over their virtual concatenation. ``parts``:
    per relation ``(key, offset, num, index, rows)``, the messages
    ``offset .. offset + num`` reading rows ``index`` (``None``: one row
    per message) of the table ``key`` of ``rows`` rows; returns
    ``{key: grad}``."""
    starts: Dict[object, int] = {}
    base = 0
    lookup = torch.full((total + 1,), -1, dtype=torch.long, device=grad_out.device)
    for key, offset, num, index, rows in parts:
        if key not in starts:
            starts[key] = base
            base += rows
        start = starts[key]
        window = lookup[1 + offset : 1 + offset + num]
        if index is None:
            torch.arange(start, start + num, out=window)
        else:
            torch.add(index, start, out=window)
    grad = _grad_of_gathered(grad_out, argmax, lookup, base)
    sizes = {key: rows for key, _, _, _, rows in parts}
    return {key: grad[start : start + sizes[key]] for key, start in starts.items()}


class _FusedMax(torch.autograd.Function):
    @staticmethod
    def forward(ctx, dim_size: int, plan: List[_Plan], *tables: Tensor) -> Tensor:
        channels = next((tables[p.weight].size(0) for p in plan if p.weight is not None), tables[0].size(1))
        msgs, dst = _messages(plan, tables, channels)
        out, argmax = max_with_argmax(msgs, dst, dim_size)
        ctx.save_for_backward(argmax, *tables)
        ctx.plan, ctx.total = plan, msgs.size(0)
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        argmax, *tables = ctx.saved_tensors
        plan = ctx.plan
        grads: List[Optional[Tensor]] = [None] * len(tables)

        def accumulate(table: int, grad: Tensor) -> None:
            grads[table] = grad if grads[table] is None else grads[table] + grad

        # Every message reads one source row and at most one edge-term row:
        # each kind is one [N, C] scatter-add into its tables. Relations
        # projected on the fly from one source have the virtual table
        # source @ [W_1; W_2; ...].T, laid out [N_src, R * C], so that its
        # backward is one GEMM for the source and one for all the weights.
        projected: Dict[int, List[int]] = {}
        for p in plan:
            if p.weight is not None and p.weight not in projected.setdefault(p.source, []):
                projected[p.source].append(p.weight)
        sources, edges, offset = [], [], 0
        for p in plan:
            rows = tables[p.source].size(0)
            if p.weight is None:
                sources.append((p.source, offset, p.num, p.src, rows))
            else:
                weights = projected[p.source]
                index = p.src * len(weights) + weights.index(p.weight)
                sources.append((("projected", p.source), offset, p.num, index, rows * len(weights)))
            if p.edge is not None:
                edges.append((p.edge, offset, p.num, p.edge_index, tables[p.edge].size(0)))
            offset += p.num
        for key, grad in _gathered_grads(grad_out, argmax, ctx.total, sources).items():
            if not isinstance(key, tuple):
                accumulate(key, grad)
                continue
            source, weights = key[1], projected[key[1]]
            grad = grad.view(tables[source].size(0), -1)  # [N_src, R * C]
            if ctx.needs_input_grad[2 + source]:
                accumulate(source, grad @ torch.cat([tables[w] for w in weights]))
            if any(ctx.needs_input_grad[2 + w] for w in weights):
                for w, part in zip(weights, (grad.t() @ tables[source]).split(tables[weights[0]].size(0))):
                    accumulate(w, part)
        if edges:
            for edge, grad in _gathered_grads(grad_out, argmax, ctx.total, edges).items():
                accumulate(edge, grad)
        return (None, None, *grads)


def fused_message_max(relations: List[RelationMessages], dim_size: int) -> Tensor:
    r"""``[dim_size, C]`` maximum over all messages of all ``relations``
    arriving at each destination node (0 where none arrive), where the
    messages of a relation are described by :class:`RelationMessages`.

    Equal to ``scatter(torch.cat(messages), torch.cat(dsts), reduce="max")``
    but without materialising autograd copies: messages are written once
    into one buffer, and the backward routes each output gradient to one
    maximising edge (ties: the highest edge id), so the gradients of the
    gathered tables are a single ``[dim_size, C]`` scatter-add instead of
    ``[E, C]`` ones.
    """
    if not relations:
        raise ValueError("fused_message_max needs at least one relation")
    tables: List[Tensor] = []

    def table_id(t: Tensor) -> int:
        # identity by `is`, not id(): torch.compile guards an id() on the
        # tensor object and recompiles for every new batch
        for i, known in enumerate(tables):
            if known is t:
                return i
        tables.append(t)
        return len(tables) - 1

    grad = torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for rel in relations for t in (rel.source, rel.edge, rel.source_weight)
    )
    if torch.is_autocast_enabled(relations[0].source.device.type):
        # Under autocast the on-the-fly projections become ordinary tables,
        # so that F.linear picks their precision.
        relations = [
            rel
            if rel.source_weight is None
            else rel._replace(
                source=F.linear(rel.source.index_select(0, rel.src), rel.source_weight),
                src=torch.arange(rel.src.numel(), device=rel.src.device),
                source_weight=None,
            )
            for rel in relations
        ]
    plan = []
    for rel in relations:
        edge_id = table_id(rel.edge) if rel.edge is not None else None
        weight_id = table_id(rel.source_weight) if rel.source_weight is not None else None
        plan.append(_Plan(rel.src.numel(), rel.src, table_id(rel.source), edge_id, rel.edge_index, rel.dst, weight_id))
    channels = next((rel.source_weight.size(0) for rel in relations if rel.source_weight is not None), None)
    channels = channels or tables[plan[0].source].size(1)
    if sum(p.num for p in plan) == 0:  # no message at all: the max is 0
        return tables[0].new_zeros(dim_size, channels)
    if not grad:
        # Inference: no winners to remember for a backward.
        if is_exporting():
            msgs, dst = _messages_functional(plan, tables), torch.cat([p.dst for p in plan])
        else:
            msgs, dst = _messages(plan, tables, channels)
        return scatter_max(msgs, dst, dim_size)
    return _FusedMax.apply(dim_size, plan, *tables)


def _update(update: HMPUpdate, aggr: Tensor, x: Tensor, index: Optional[Tensor] = None) -> Tensor:
    r""":meth:`HMPUpdate.forward <pyg_gorela.nn.HMPUpdate.forward>`
    ``(aggr, x)``, or with ``index`` ``[M]`` of the nodes ``x[index]``
    (copies of few distinct rows): everything that depends on ``x`` alone is
    then computed once per row of ``x`` and gathered."""
    c = update.gru.hidden_size
    w_aggr, w_x = update.lin_fuse.weight[:, :c], update.lin_fuse.weight[:, c:]
    # W_f [m || W_d x + b_d] + b_f = W_f,m m + (W_f,x W_d) x + const: the
    # destination projection folds into the fuse layer (one GEMM of the
    # nodes less) wherever the nodes outnumber the input width.
    if is_exporting() or x.size(0) > x.size(1):  # one branch in an exported program
        x_term = F.linear(x, w_x @ update.lin_dst.weight, torch.addmv(update.lin_fuse.bias, w_x, update.lin_dst.bias))
    else:
        x_term = F.linear(update.lin_dst(x), w_x, update.lin_fuse.bias)
    state = update.lin_state(x)
    if index is None:
        fused = torch.addmm(x_term, aggr, w_aggr.t())
        return update.gru(torch.relu(update.norm(fused)), state)
    fused = torch.addmm(x_term.index_select(0, index), aggr, w_aggr.t())
    return _gru_cell_gathered_state(update.gru, torch.relu(update.norm(fused)), state, index)


def _gru_cell_gathered_state(cell: GRUCell, input: Tensor, state: Tensor, index: Tensor) -> Tensor:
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


def _received(relations: List[RelationMessages], num_nodes: int, device: torch.device) -> Tensor:
    """``[num_nodes]`` bool: the nodes that receive a message."""
    out = torch.zeros(num_nodes, dtype=torch.bool, device=device)
    for rel in relations:
        out.index_fill_(0, rel.dst, True)
    return out


def _max_with_row_messages(
    aggr: Tensor, relations: List[RelationMessages], row_relations: List[RelationMessages], num_rows: int, index: Tensor
) -> Tensor:
    r"""The maximum over the copies' own messages (``aggr``, 0 where none)
    and the messages of their rows (computed once per row, gathered by
    ``index``): where only one side has messages the other side's 0 adds
    nothing."""
    rows = fused_message_max(row_relations, num_rows).index_select(0, index)
    if not relations:
        return rows
    both = _received(row_relations, num_rows, aggr.device).index_select(0, index) & _received(
        relations, aggr.size(0), aggr.device
    )
    return torch.where(both.unsqueeze(1), torch.maximum(rows, aggr), rows + aggr)


def fast_hmp(
    layer: HeteroHMP,
    x_dict: Dict[NodeType, Tensor],
    edge_index_dict: Dict[EdgeType, Tensor],
    edge_attr_dict: Optional[Dict[EdgeType, Tensor]] = None,
    edge_attr_index_dict: Optional[Dict[EdgeType, Tensor]] = None,
    validate: bool = True,
    x_index_dict: Optional[Dict[NodeType, Tensor]] = None,
    edge_term_dict: Optional[Dict[EdgeType, Tensor]] = None,
    row_edge_index_dict: Optional[Dict[EdgeType, Tensor]] = None,
) -> Dict[NodeType, Tensor]:
    r"""``layer(x_dict, edge_index_dict, edge_attr_dict)``, the
    :class:`~pyg_gorela.nn.HeteroHMP` forward, with GoRela's shortcuts
    (each optional; without them the inputs are the layer's).

    Args:
        layer (HeteroHMP): The layer whose weights are used.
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
            \mathbf b^r` from :func:`edge_terms`, given instead of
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
    for name, given in (
        ("edge_index_dict", edge_index_dict),
        ("edge_attr_dict", edge_attr_dict),
        ("edge_term_dict", edge_term_dict),
    ):
        layer.check_relations(given, name)
    missing = [t for t in layer.update_fn if t not in x_dict]
    if missing:
        raise ValueError(f"x_dict has no features for node types {missing}")
    num_nodes = {t: x.size(0) for t, x in x_dict.items()}
    for node_type, index in x_index_dict.items():
        if node_type not in x_dict:
            raise ValueError(f"x_index_dict has node type {node_type!r} that x_dict lacks")
        if validate:
            check_index(index, num_nodes[node_type], f"x_index_dict[{node_type!r}]")
        num_nodes[node_type] = index.numel()
    row_edge_index_dict = row_edge_index_dict or {}
    for edge_type in row_edge_index_dict:
        if tuple(edge_type) not in layer.edge_types or any(t not in x_index_dict for t in (edge_type[0], edge_type[2])):
            raise ValueError(
                f"row_edge_index_dict has relation "
                f"{edge_type}, which is not a relation of "
                f"this layer between node types of "
                f"x_index_dict"
            )
    shared = [e for e in layer.edge_types if e in row_edge_index_dict]
    # relations absent from this graph send nothing
    present = [e for e in layer.edge_types if e in edge_index_dict and e not in row_edge_index_dict]
    if validate:
        check_edge_indices(
            [(edge_index_dict[e], num_nodes[e[0]], num_nodes[e[2]], f"edge_index_dict[{e}]") for e in present]
            + [
                (row_edge_index_dict[e], x_dict[e[0]].size(0), x_dict[e[2]].size(0), f"row_edge_index_dict[{e}]")
                for e in shared
            ]
        )
    row_relations: Dict[NodeType, List[RelationMessages]] = {}
    relations: Dict[NodeType, List[RelationMessages]] = {}
    for edge_type in shared + present:
        src_type, _, dst_type = edge_type
        row = edge_type in row_edge_index_dict
        edge_index = (row_edge_index_dict if row else edge_index_dict)[edge_type]
        edge_attr = edge_attr_dict.get(edge_type)
        edge_term = edge_term_dict.get(edge_type)
        # row edges join rows directly: no attribute rows, no copies
        attr_index = None if row else edge_attr_index_dict.get(edge_type)
        src_index = None if row else x_index_dict.get(src_type)
        _check_edges(layer, edge_type, edge_index.size(1), edge_attr, edge_term, attr_index)
        (row_relations if row else relations).setdefault(dst_type, []).append(
            _relation(layer, edge_type, x_dict[src_type], edge_index, edge_attr, attr_index, src_index, edge_term)
        )

    out_dict: Dict[NodeType, Tensor] = {}
    for node_type, update in layer.update_fn.items():
        x, n = x_dict[node_type], num_nodes[node_type]
        index = x_index_dict.get(node_type)
        if node_type in relations:
            # The one max over all incoming relations.
            aggr = fused_message_max(relations[node_type], n)
        else:
            aggr = x.new_zeros(n, layer.out_channels)
        if node_type in row_relations:
            aggr = _max_with_row_messages(
                aggr, relations.get(node_type, []), row_relations[node_type], x.size(0), index
            )
        out_dict[node_type] = _update(update, aggr, x, index)
    return out_dict


def edge_terms(layer: HeteroHMP, edge_attr_dict: Dict[EdgeType, Tensor]) -> Dict[EdgeType, Tensor]:
    r"""The edge part of the messages, :math:`\mathbf W^r_e
    \mathbf e_{i \to j} + \mathbf b^r` ``[E_r, out_channels]``, of
    every relation in ``edge_attr_dict`` that has edge attributes. For a
    graph whose geometry is fixed (a map), compute them once and pass
    them as ``edge_term_dict`` to :func:`fast_hmp`: the result is the
    same, without the per-call edge projections."""
    layer.check_relations(edge_attr_dict, "edge_attr_dict")
    out = {}
    for edge_type, edge_attr in edge_attr_dict.items():
        edge_type = tuple(edge_type)
        if layer.edge_dim[edge_type] is None:
            continue  # a relation without edge attributes
        check_edge_attr(edge_attr, -1, layer.edge_dim[edge_type], f"edge_attr_dict[{edge_type}]")
        out[edge_type] = _edge_term(layer, edge_type, edge_attr)
    return out


def _edge_term(layer: HeteroHMP, edge_type: EdgeType, edge_attr: Tensor) -> Tensor:
    """``W_e e + b`` of one relation (unchecked)."""
    lin_edge = layer.lin_edge[relation_key(edge_type)]
    return F.linear(edge_attr, lin_edge.weight, lin_edge.bias)


def _check_edges(
    layer: HeteroHMP,
    edge_type: EdgeType,
    num_edges: int,
    edge_attr: Optional[Tensor],
    edge_term: Optional[Tensor],
    attr_index: Optional[Tensor],
) -> None:
    """Raises unless one relation's edge inputs fit its edges."""
    rows = num_edges
    if attr_index is not None:
        if attr_index.shape != (num_edges,):
            raise ValueError(
                f"edge_attr_index_dict[{edge_type}] must have shape [{num_edges}], got {list(attr_index.shape)}"
            )
        rows = -1  # any number of shared rows
    if edge_term is None:
        check_edge_attr(edge_attr, rows, layer.edge_dim[edge_type], f"edge_attr_dict[{edge_type}]")
        return
    if layer.edge_dim[edge_type] is None:
        raise ValueError(
            f"edge_term_dict[{edge_type}] was given but the relation has no edge attributes (edge_dim=None)"
        )
    if edge_attr is not None:
        raise ValueError(f"relation {edge_type} has both an edge_attr_dict and an edge_term_dict entry; give one")
    check_edge_attr(edge_term, rows, layer.out_channels, f"edge_term_dict[{edge_type}]")


def _relation(
    layer: HeteroHMP,
    edge_type: EdgeType,
    x_src: Tensor,
    edge_index: Tensor,
    edge_attr: Optional[Tensor],
    edge_attr_index: Optional[Tensor],
    src_index: Optional[Tensor] = None,
    edge_term: Optional[Tensor] = None,
) -> RelationMessages:
    src = edge_index[0]
    if src_index is not None:
        src = src_index.index_select(0, src)
    key = relation_key(edge_type)
    # (size-dependent choices between exact equivalents take one branch under torch.export: a program
    # must not be specialised to the example's sizes)
    if not is_exporting() and src.numel() < x_src.size(0) and layer.edge_dim[edge_type] is not None:
        # A relation with fewer edges than source rows: the bias rides in
        # the edge term and fused_message_max multiplies the sending rows
        # straight into the message buffer.
        if edge_term is None:
            edge_term = _edge_term(layer, edge_type, edge_attr)
        return RelationMessages(x_src, src, edge_index[1], edge_term, edge_attr_index, layer.lin_src[key].weight)
    source, src, edge = _projections(layer, edge_type, x_src, src, edge_attr, edge_term)
    return RelationMessages(source, src, edge_index[1], edge, edge_attr_index if edge is not None else None)


def _projections(
    layer: HeteroHMP,
    edge_type: EdgeType,
    x_src: Tensor,
    src: Tensor,
    edge_attr: Optional[Tensor],
    edge_term: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Optional[Tensor]]:
    r"""The message's linear layer on :math:`[\mathbf x_i \oplus
    \mathbf e_{ij}]` split in two: ``(source, src, edge)`` with the
    messages ``source[src] + edge`` (``edge`` per attribute row, or
    :obj:`None`). Sources are projected once per distinct feature row
    with the bias folded in (unless a precomputed ``edge_term`` carries
    it), edges once per attribute row; neither
    :math:`[\mathbf x_i \oplus \mathbf e_{ij}]` nor a per-edge product
    is built here."""
    key = relation_key(edge_type)
    bias = (
        layer.bias[key]
        if layer.edge_dim[edge_type] is None
        else layer.lin_edge[key].bias
        if edge_term is None
        else None
    )
    if not is_exporting() and src.numel() < x_src.size(0):
        # Fewer edges than source rows (lateral, cross-type relations):
        # project only the rows that send.
        source = F.linear(x_src.index_select(0, src), layer.lin_src[key].weight, bias)
        src = torch.arange(src.numel(), device=src.device)
    else:
        source = F.linear(x_src, layer.lin_src[key].weight, bias)
    if layer.edge_dim[edge_type] is None:
        return source, src, None
    if edge_term is not None:
        return source, src, edge_term
    return source, src, F.linear(edge_attr, layer.lin_edge[key].weight)
