"""Max aggregation with a backward that costs O(nodes), not O(edges)."""

from typing import Tuple

import torch
from torch import Tensor


def max_with_argmax(src: Tensor, index: Tensor, dim_size: int) -> Tuple[Tensor, Tensor]:
    r"""Row-wise maximum ``[dim_size, C]`` of ``src`` ``[E, C]`` grouped by
    ``index``, and the 1-based id of one maximising edge per (node, channel)
    (``0`` where no message arrives; ties: the highest edge id)."""
    num_edges, channels = src.shape
    expanded = index.view(-1, 1).expand(num_edges, channels)
    # include_self=False leaves rows without any message at 0.
    out = src.new_zeros(dim_size, channels).scatter_reduce_(0, expanded, src, "amax", include_self=False)
    # Ids travel as floats (the float amax scatter is much faster than the
    # integer ones on CPU); float32 holds ids exactly up to 2**24 edges.
    id_dtype = torch.float32 if num_edges < 2**24 and src.dtype != torch.float64 else torch.float64
    edge_id = torch.arange(1, num_edges + 1, dtype=id_dtype, device=src.device).view(-1, 1)
    # the comparison written as 0/1 into the gathered maxima themselves
    winner = out.index_select(0, index)
    winner = torch.eq(src, winner, out=winner).to(id_dtype).mul_(edge_id)
    argmax = torch.zeros(dim_size, channels, dtype=id_dtype, device=src.device)
    argmax = argmax.scatter_reduce_(0, expanded, winner, "amax").long()
    return out, argmax


class _ScatterMax(torch.autograd.Function):
    @staticmethod
    def forward(ctx, src: Tensor, index: Tensor, dim_size: int) -> Tensor:
        out, argmax = max_with_argmax(src, index, dim_size)
        ctx.save_for_backward(argmax)
        ctx.num_edges = src.size(0)
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        (argmax,) = ctx.saved_tensors
        grad_src = grad_out.new_zeros(ctx.num_edges + 1, grad_out.size(1))
        grad_src.scatter_(0, argmax, grad_out)
        return grad_src[1:], None, None


def scatter_max(src: Tensor, index: Tensor, dim_size: int) -> Tensor:
    r"""Row-wise maximum of ``src`` ``[E, C]`` grouped by ``index`` ``[E]``
    into ``[dim_size, C]``; rows that receive nothing are :obj:`0`.

    The result equals :obj:`torch_geometric.utils.scatter(..., reduce="max")`.
    The backward routes each output gradient to one maximising edge (a valid
    subgradient; ties go to the highest edge id) instead of splitting it among
    tied edges, which makes it a single ``[dim_size, C]`` scatter (on CPU the
    stock ``amax`` backward costs several times its forward).
    """
    if src.dim() != 2:
        raise ValueError(f"src must have shape [E, C], got {list(src.shape)}")
    if index.dim() != 1 or index.numel() != src.size(0):
        raise ValueError(f"index must have shape [{src.size(0)}], got {list(index.shape)}")
    if src.requires_grad and torch.is_grad_enabled():
        return _ScatterMax.apply(src, index, dim_size)
    expanded = index.view(-1, 1).expand_as(src)
    return src.new_zeros(dim_size, src.size(1)).scatter_reduce_(0, expanded, src, "amax", include_self=False)
