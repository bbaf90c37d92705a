"""GoRela's decoder graph: one connected component per predicted agent."""

from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import torch
from torch import Tensor
from torch_geometric.typing import EdgeType


@dataclass
class DecoderGraph:
    r"""Index arrays of the decoder graph (Sec. IV, "Goal-based decoder").

    Component :math:`p` holds predicted agent :math:`p` and a copy of the
    lane nodes of its scene; map-map relations are preserved inside each
    copy and every (agent, copy node) pair is linked both ways. Nothing is
    materialised but indices: node features of a copy are gathered with
    :attr:`lane`, and the geometry of copied map-map edges is gathered from
    the scene's edges with :attr:`edge_id` (it is the same in every copy).

    Attributes:
        lane (Tensor): ``[M]`` lane node (in the scene batch) of each copy
            node.
        owner (Tensor): ``[M]`` predicted agent ``0..P-1`` of each copy node.
        edge_index_dict (dict): Relations between copy nodes (``'lane'``)
            and predicted agents (``'agent'``, indexed ``0..P-1``).
        edge_id_dict (dict): For each copied map-map relation, ``[E']``
            index of the scene edge each copy edge comes from.
        full_copies (bool): Every copy holds all lane nodes of its scene and
            so every edge into each of them (no ``keep`` mask).
    """

    lane: Tensor
    owner: Tensor
    edge_index_dict: Dict[EdgeType, Tensor]
    edge_id_dict: Dict[EdgeType, Tensor]
    full_copies: bool

    @property
    def num_copies(self) -> int:
        return self.lane.numel()


def _segments(starts: Tensor, counts: Tensor, total: Optional[int] = None) -> Tuple[Tensor, Tensor]:
    """Concatenation of ``arange(starts[i], starts[i] + counts[i])``, and
    the segment ``i`` of each entry (``total``: ``counts.sum()`` if known,
    else read back)."""
    total = int(counts.sum()) if total is None else total
    offsets = torch.cumsum(counts, 0) - counts
    group = torch.repeat_interleave(torch.arange(counts.numel(), device=counts.device), counts, output_size=total)
    # index_select, not advanced indexing: several times faster on CPU
    return (starts - offsets).index_select(0, group) + torch.arange(total, device=counts.device), group


def build_decoder_graph(
    lane_ptr: Tensor, agent_scene: Tensor, lane_edge_index_dict: Dict[EdgeType, Tensor], keep: Optional[Tensor] = None
) -> DecoderGraph:
    r"""Builds :class:`DecoderGraph` for a batch of scenes.

    Args:
        lane_ptr (Tensor): ``[B + 1]`` CSR pointer of lane nodes per scene
            (``data['lane'].ptr``; ``[0, N]`` for a single scene).
        agent_scene (Tensor): ``[P]`` scene of each predicted agent.
        lane_edge_index_dict (dict): The scene batch's map-map relations;
            edges of scene :math:`b` must connect lane nodes of scene
            :math:`b` (as PyG batching guarantees).
        keep (Tensor, optional): ``[M]`` bool mask over the full copies
            (ordered by agent, then by lane node) restricting each agent's
            copy, e.g. to nodes it can reach within the horizon.
            (default: :obj:`None`, the paper's full copies)

    Copied edges are ordered by agent, then scene edge (full copies) or by
    agent, destination lane node, scene edge (with ``keep``): destinations
    ascend within each relation, so the scatter of the max over the
    messages reads them in order (about 2x faster on CPU).
    """
    lane, owner, edge_index_dict, edge_id_dict = copy_lane_edges(lane_ptr, agent_scene, lane_edge_index_dict, keep)
    nodes = torch.arange(lane.numel(), device=lane.device)
    edge_index_dict[("agent", "to_lane", "lane")] = torch.stack([owner, nodes])
    edge_index_dict[("lane", "to_agent", "agent")] = torch.stack([nodes, owner])
    return DecoderGraph(lane, owner, edge_index_dict, edge_id_dict, keep is None)


def full_copy_nodes(lane_ptr: Tensor, agent_scene: Tensor) -> Tuple[Tensor, Tensor]:
    r"""The nodes of the full copies, ordered by agent, then lane node: ``[M]`` lane node and ``[M]``
    predicted agent of each (what a ``keep`` mask of :func:`build_decoder_graph` is laid over)."""
    counts = (lane_ptr[1:] - lane_ptr[:-1])[agent_scene]
    return _segments(lane_ptr[agent_scene], counts)


def copy_lane_edges(
    lane_ptr: Tensor, agent_scene: Tensor, lane_edge_index_dict: Dict[EdgeType, Tensor], keep: Optional[Tensor] = None
) -> Tuple[Tensor, Tensor, Dict[EdgeType, Tensor], Dict[EdgeType, Tensor]]:
    r"""The map part of :func:`build_decoder_graph` (same arguments): ``lane [M]``, ``owner [M]`` and, per
    copied relation, the copy edges ``[2, E']`` and their scene edge ids ``[E']``."""
    device = lane_ptr.device
    num_lanes = lane_ptr[1:] - lane_ptr[:-1]  # [B]
    counts = num_lanes[agent_scene]  # [P]
    lane, owner = _segments(lane_ptr[agent_scene], counts)
    # Copy node of (agent p, lane n) = copy_start[p] + n - lane_ptr[b(p)].
    copy_start = torch.cumsum(counts, 0) - counts
    if keep is not None:
        if keep.shape != lane.shape:
            raise ValueError(f"keep must have shape [{lane.numel()}], got {list(keep.shape)}")
        new_id = torch.cumsum(keep.long(), 0) - 1
        new_id[~keep] = -1
        kept = keep.nonzero().view(-1)
        lane, owner = lane.index_select(0, kept), owner.index_select(0, kept)

    # full copy index of lane node n of agent p's scene: shift[p] + n
    shift = copy_start - lane_ptr.index_select(0, agent_scene)
    edge_index_dict, edge_id_dict = {}, {}
    if keep is None:
        scene_of_lane = torch.repeat_interleave(torch.arange(num_lanes.numel(), device=device), num_lanes)
        # every relation's edges per scene, and their copies' totals read
        # back together
        edge_counts = [
            torch.bincount(scene_of_lane.index_select(0, edge_index[0]), minlength=num_lanes.numel())
            for edge_index in lane_edge_index_dict.values()
        ]
        totals = torch.stack(edge_counts).index_select(1, agent_scene).sum(1).tolist() if edge_counts else []
        for (edge_type, edge_index), count, total in zip(lane_edge_index_dict.items(), edge_counts, totals):
            edge_index_dict[edge_type], edge_id_dict[edge_type] = _full_copy_edges(
                edge_index, count, total, agent_scene, shift
            )
    elif lane_edge_index_dict:
        edge_index_dict, edge_id_dict = _kept_copy_edges(
            lane_edge_index_dict, int(lane_ptr[-1]), lane, owner, shift, new_id
        )
    return lane, owner, edge_index_dict, edge_id_dict


def _kept_copy_edges(
    edge_index_dict: Dict[EdgeType, Tensor], num_lanes: int, lane: Tensor, owner: Tensor, shift: Tensor, new_id: Tensor
) -> Tuple[Dict[EdgeType, Tensor], Dict[EdgeType, Tensor]]:
    r"""Every relation's edges between kept copies, ``[2, E']`` copy indices
    and ``[E']`` scene edge ids per relation, each ordered by agent, then
    destination lane node, then scene edge. ``shift[p]`` maps a lane node of
    agent ``p``'s scene to its full copy index, ``new_id`` full copies to
    kept ones (``-1``). All relations go through one pass, generated in
    that order (no sort of the copied edges): per relation, the small ops
    and the sorts were most of the decoder graph's cost."""
    types = list(edge_index_dict)
    num_rel, device = len(types), lane.device
    sizes = torch.tensor([edge_index_dict[e].size(1) for e in types], device=device)
    first = torch.cumsum(sizes, 0) - sizes  # global id of each relation's 0
    src, dst = torch.cat([edge_index_dict[e] for e in types], dim=1)
    relation = torch.repeat_interleave(torch.arange(num_rel, device=device), sizes, output_size=src.numel())
    # CSC by (relation, destination node), scene edge order within each
    slot = relation * num_lanes + dst
    by_slot = torch.sort(slot, stable=True).indices
    degree = torch.bincount(slot, minlength=num_rel * num_lanes)
    start = torch.cumsum(degree, 0) - degree
    # (relation, copy) pairs, relation-major: copies stay in agent order
    pair_slot = (torch.arange(num_rel, device=device).view(-1, 1) * num_lanes + lane.view(1, -1)).view(-1)
    count = degree.index_select(0, pair_slot)
    in_slot, pair = _segments(start.index_select(0, pair_slot), count)
    copy = pair.remainder(lane.numel())
    edge_id = by_slot.index_select(0, in_slot)
    origin = new_id.index_select(0, src.index_select(0, edge_id) + shift.index_select(0, owner.index_select(0, copy)))
    valid = (origin >= 0).nonzero().view(-1)
    copied = torch.stack([origin.index_select(0, valid), copy.index_select(0, valid)])
    edge_id = edge_id.index_select(0, valid)
    edge_rel = relation.index_select(0, edge_id)
    split = torch.bincount(edge_rel, minlength=num_rel).tolist()
    local_id = edge_id - first.index_select(0, edge_rel)
    return (dict(zip(types, copied.split(split, dim=1))), dict(zip(types, local_id.split(split))))


def _full_copy_edges(
    edge_index: Tensor, edge_counts: Tensor, total: int, agent_scene: Tensor, shift: Tensor
) -> Tuple[Tensor, Tensor]:
    r"""One relation's edges in every agent's full copy of its scene,
    ``([2, E'], [E'])``, ordered by agent then scene edge; ``edge_counts``
    ``[B]`` are the relation's edges per scene, ``total`` is ``E'``."""
    edge_ptr = torch.cumsum(edge_counts, 0) - edge_counts
    per_agent = edge_counts.index_select(0, agent_scene)
    edge_id, edge_owner = _segments(edge_ptr.index_select(0, agent_scene), per_agent, total)
    return (edge_index.index_select(1, edge_id) + shift.index_select(0, edge_owner)), edge_id
