"""HMP's messages and their max, fused: gather + add + max in one autograd
node whose backward touches O(nodes), not O(edges), where it can."""
from typing import List, NamedTuple, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from pyg_gorela.nn.scatter_max import max_with_argmax, scatter_max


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
            rows. Without autograd the product is accumulated straight into
            the message buffer (no ``[E, C]`` intermediate).
    """
    source: Tensor
    src: Tensor
    dst: Tensor
    edge: Optional[Tensor] = None
    edge_index: Optional[Tensor] = None
    source_weight: Optional[Tensor] = None


def _grad_of_gathered(grad_out: Tensor, argmax: Tensor, rows: Tensor,
                      num_rows: int) -> Tensor:
    """Gradient of a table gathered by ``rows`` (global edge -> table row,
    ``-1`` = not used; index 0 is the 'no message' sentinel)."""
    row = rows.index_select(0, argmax.view(-1)).view_as(argmax)
    row = torch.where(row >= 0, row, num_rows)
    grad = grad_out.new_zeros(num_rows + 1, grad_out.size(1))
    return grad.scatter_add_(0, row, grad_out)[:-1]


def _messages(plan: list, tables, channels: int,
              weights=None) -> Tuple[Tensor, Tensor]:
    """All messages written once into one ``[E, channels]`` buffer, and
    their destinations. ``weights[r]`` (inference only) is relation ``r``'s
    ``source_weight``."""
    weights = weights or [None] * len(plan)
    total = sum(p[0] for p in plan)
    msgs = tables[0].new_empty(total, channels)
    dst = torch.cat([p[5] for p in plan])
    offset = 0
    for r, (num, src, source_id, edge_id, edge_index, _) in enumerate(plan):
        view = msgs[offset:offset + num]
        offset += num
        edge = tables[edge_id] if edge_id is not None else None
        weight = weights[r]
        if weight is not None:
            # The source product lands in the buffer by the GEMM itself.
            rows = tables[source_id].index_select(0, src)
            if edge is None:
                torch.mm(rows, weight.t(), out=view)
                continue
            if edge_index is None:
                view.copy_(edge)
            else:
                torch.index_select(edge, 0, edge_index, out=view)
            view.addmm_(rows, weight.t())
            continue
        torch.index_select(tables[source_id], 0, src, out=view)
        if edge is not None:
            view.add_(edge if edge_index is None else edge.index_select(
                0, edge_index))
    return msgs, dst


class _FusedMax(torch.autograd.Function):
    @staticmethod
    def forward(ctx, dim_size: int, plan: list, *tables: Tensor) -> Tensor:
        # plan[r] = (num_edges, src, source_table, edge_table, edge_index,
        #            dst)
        msgs, dst = _messages(plan, tables, tables[0].size(1))
        out, argmax = max_with_argmax(msgs, dst, dim_size)
        ctx.save_for_backward(argmax)
        ctx.plan, ctx.num_tables = plan, len(tables)
        ctx.total = msgs.size(0)
        ctx.table_rows = [t.size(0) for t in tables]
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        (argmax, ) = ctx.saved_tensors
        plan, rows = ctx.plan, ctx.table_rows
        grads: List[Optional[Tensor]] = [None] * ctx.num_tables
        device = grad_out.device
        # Gathered tables (source projections and shared edge terms): one
        # [N, C] scatter-add over a virtual concatenation of each kind.
        for slot in ("source", "shared"):
            ids, starts, global_rows = [], [], []
            base, offset = 0, 0
            lookup = torch.full((ctx.total + 1, ), -1, dtype=torch.long,
                                device=device)
            for num, src, source_id, edge_id, edge_index, _ in plan:
                table, index = ((source_id, src) if slot == "source" else
                                (edge_id, edge_index))
                if table is not None and index is not None:
                    if table not in ids:
                        ids.append(table)
                        starts.append(base)
                        base += rows[table]
                    start = starts[ids.index(table)]
                    lookup[1 + offset:1 + offset + num] = index + start
                offset += num
            if not ids:
                continue
            grad = _grad_of_gathered(grad_out, argmax, lookup, base)
            for table, start in zip(ids, starts):
                part = grad[start:start + rows[table]]
                grads[table] = part if grads[table] is None else \
                    grads[table] + part
        # Edge terms given per edge: the dense message gradient, sliced.
        if any(p[3] is not None and p[4] is None for p in plan):
            dense = grad_out.new_zeros(ctx.total + 1, grad_out.size(1))
            dense.scatter_(0, argmax, grad_out)
            offset = 1
            for num, _, _, edge_id, edge_index, _ in plan:
                if edge_id is not None and edge_index is None:
                    part = dense[offset:offset + num]
                    grads[edge_id] = part if grads[edge_id] is None else \
                        grads[edge_id] + part
                offset += num
        return (None, None, *grads)


def fused_message_max(relations: List[RelationMessages],
                      dim_size: int) -> Tensor:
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
    ids = {}

    def table_id(t: Tensor) -> int:
        key = id(t)
        if key not in ids:
            ids[key] = len(tables)
            tables.append(t)
        return ids[key]

    weights = [rel.source_weight for rel in relations]
    grad = torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for rel in relations
        for t in (rel.source, rel.edge, rel.source_weight))
    autocast = torch.is_autocast_enabled(relations[0].source.device.type)
    if (grad or autocast) and any(w is not None for w in weights):
        # Under autograd the on-the-fly projections become ordinary tables;
        # under autocast too, so that F.linear picks their precision.
        relations = [rel if rel.source_weight is None else rel._replace(
            source=F.linear(rel.source.index_select(0, rel.src),
                            rel.source_weight),
            src=torch.arange(rel.src.numel(), device=rel.src.device),
            source_weight=None) for rel in relations]
        weights = [None] * len(relations)
    plan = []
    for rel in relations:
        edge_id = table_id(rel.edge) if rel.edge is not None else None
        plan.append((rel.src.numel(), rel.src, table_id(rel.source), edge_id,
                     rel.edge_index, rel.dst))
    channels = next((w.size(0) for w in weights if w is not None),
                    tables[0].size(1))
    if sum(p[0] for p in plan) == 0:  # no message at all: the max is 0
        return tables[0].new_zeros(dim_size, channels)
    if not grad:
        # Inference: no winners to remember for a backward.
        msgs, dst = _messages(plan, tables, channels, weights)
        return scatter_max(msgs, dst, dim_size)
    return _FusedMax.apply(dim_size, plan, *tables)
