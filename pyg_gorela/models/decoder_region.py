"""Which lane nodes each predicted agent's decoder copy holds: all of them (the
paper), those within a radius, or those it can reach within the horizon."""

from typing import Dict, Optional

import torch
from torch import Tensor
from torch_geometric.data import HeteroData
from torch_geometric.typing import EdgeType

from pyg_gorela.models.decoder_graph import copy_lane_edges, full_copy_nodes

#: Relations a vehicle can travel along: downstream (the dilated successors
#: make the search take few rounds) and lane changes.
REACH_RELATIONS = tuple([f"successor_{k}" for k in range(1, 6)] + ["left", "right"])


def current_speed(velocity: Tensor) -> Tensor:
    r"""``[A]`` speed (m/s) from the current velocity ``[A, 2]``
    (``data['agent'].velocity``)."""
    if velocity.dim() != 2 or velocity.size(-1) != 2:
        raise ValueError(f"'velocity' must be [A, 2] (data['agent'].velocity), got {list(velocity.shape)}")
    return velocity.norm(dim=-1)


def current_velocity(data: HeteroData) -> Tensor:
    r"""``[A, 2]`` current velocity of every agent, ``data['agent'].velocity``."""
    agent = data["agent"]
    if "velocity" not in agent:
        raise ValueError(
            "data['agent'] has no 'velocity' (decoder_reach needs it): build the scenes with build_scene_graph"
        )
    return agent.velocity


class DecoderRegion:
    r"""Which lane nodes each predicted agent's decoder copy holds: all of them (the paper's full copies,
    both limits :obj:`None`), those within ``radius`` metres, and/or those it can reach within ``reach``
    seconds (:func:`decoder_copy_mask`, with the budget :math:`v T + a T^2 / 2 + \text{margin}` of the
    agent's current speed :math:`v`).

    Args:
        radius (float, optional): Euclidean radius in metres.
        reach (float, optional): Horizon :math:`T` in seconds.
        accel (float): :math:`a` in m/s². (default: 3)
        margin (float): Metres around the agent always kept and where its travel starts. (default: 10)
    """

    def __init__(
        self,
        radius: Optional[float] = None,
        reach: Optional[float] = None,
        accel: float = 3.0,
        margin: float = 10.0,
    ):
        self.radius, self.reach, self.accel, self.margin = radius, reach, accel, margin

    @property
    def full_copies(self) -> bool:
        return self.radius is None and self.reach is None

    def keep(
        self,
        data: HeteroData,
        agent_index: Tensor,
        lane_ptr: Tensor,
        agent_scene: Tensor,
        lane_edge_index_dict: Dict[EdgeType, Tensor],
    ) -> Optional[Tensor]:
        r"""The ``keep`` mask of :func:`~pyg_gorela.models.decoder_graph.build_decoder_graph` for the
        predicted agents ``agent_index`` (:obj:`None`: full copies)."""
        if self.full_copies:
            return None
        budget = None
        if self.reach is not None:
            t = self.reach
            speed = current_speed(current_velocity(data)[agent_index])
            budget = speed * t + 0.5 * self.accel * t * t + self.margin
        agent_xy = data["agent"].pose[agent_index, :2]
        return decoder_copy_mask(
            data["lane"].pose[:, :2],
            lane_ptr,
            agent_xy,
            agent_scene,
            lane_edge_index_dict,
            self.radius,
            budget,
            self.margin,
        )

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(radius={self.radius}, reach={self.reach})"


def decoder_copy_mask(
    lane_xy: Tensor,
    lane_ptr: Tensor,
    agent_xy: Tensor,
    agent_scene: Tensor,
    lane_edge_index_dict: Dict[EdgeType, Tensor],
    radius: Optional[float] = None,
    reach: Optional[Tensor] = None,
    margin: float = 10.0,
) -> Tensor:
    r"""``[M]`` bool mask over the full decoder copies (ordered by agent,
    then lane node, as
    :func:`~pyg_gorela.models.decoder_graph.build_decoder_graph` lays them out) keeping:

    * with ``radius``: the lane nodes within ``radius`` metres of the agent;
    * with ``reach`` ``[P]`` (metres, per agent): the lane nodes whose travel
      distance from the agent is at most ``reach``: the straight line from
      the agent to a lane node within ``margin``, then along the
      :obj:`REACH_RELATIONS` (downstream and lane changes), each edge costing
      its chord length (never more than the arc: the region errs on the
      large side);
    * both: the intersection.

    Each agent's nearest lane node is always kept, so no copy is empty (an
    agent off the map still decodes a goal).

    Args:
        lane_xy (Tensor): ``[N, 2]`` lane node positions of the scene batch.
        lane_ptr (Tensor): ``[B + 1]`` lane nodes per scene.
        agent_xy (Tensor): ``[P, 2]`` positions of the predicted agents.
        agent_scene (Tensor): ``[P]`` scene of each predicted agent.
        lane_edge_index_dict (dict): The batch's lane relations (those in
            :obj:`REACH_RELATIONS` are used).
        radius (float, optional): Euclidean radius in metres.
        reach (Tensor, optional): ``[P]`` travel budget in metres.
        margin (float, optional): Start region for ``reach``. (default: 10 m)
    """
    lane, owner = full_copy_nodes(lane_ptr, agent_scene)
    dist = (lane_xy.index_select(0, lane) - agent_xy.index_select(0, owner)).norm(dim=-1)
    nearest = dist == dist.new_full((agent_xy.size(0),), float("inf")).scatter_reduce(
        0, owner, dist, reduce="amin"
    ).index_select(0, owner)
    keep = torch.ones_like(nearest)
    if radius is not None:
        keep &= dist <= radius
    if reach is None:
        return keep | nearest
    # Travel is never shorter than the straight line: only nodes within
    # the reach as the crow flies can be reachable (exact pruning).
    limit = reach.index_select(0, owner)
    keep &= dist <= limit
    keep |= nearest
    relations = {e: v for e, v in lane_edge_index_dict.items() if e[1] in REACH_RELATIONS}
    kept = keep.nonzero().view(-1)
    near_kept, limit_kept = nearest[kept], limit[kept]
    travel = _travel_distance(
        lane_ptr, agent_scene, lane_xy, relations, keep, dist[kept], near_kept, limit_kept, margin
    )
    keep[kept] = (travel <= limit_kept) | near_kept
    return keep


def _travel_distance(lane_ptr, agent_scene, lane_xy, relations, keep, dist, nearest, limit, margin) -> Tensor:
    """Shortest travel distance of the copies in ``keep``, cut off at the
    agent's reach (Bellman-Ford rounds over all agents at once; inf beyond
    the reach)."""
    inf = float("inf")
    best = torch.where((dist <= margin) | nearest, dist, inf)
    best = torch.where(best <= limit, best, inf)
    if not relations:
        return best
    # the travel relations' edges between the candidate copies (the search's graph, not the decoder's)
    _, _, edge_index_dict, edge_id_dict = copy_lane_edges(lane_ptr, agent_scene, relations, keep)
    src = torch.cat([edge_index_dict[e][0] for e in relations])
    dst = torch.cat([edge_index_dict[e][1] for e in relations])
    cost = torch.cat(
        [
            (lane_xy.index_select(0, ei[0]) - lane_xy.index_select(0, ei[1]))
            .norm(dim=-1)
            .index_select(0, edge_id_dict[e])
            for e, ei in relations.items()
        ]
    )
    # travel to a node is at least its straight-line distance: an edge that
    # exceeds its target's reach even from there never helps
    useful = (dist.index_select(0, src) + cost <= limit.index_select(0, dst)).nonzero().view(-1)
    src, dst = src.index_select(0, useful), dst.index_select(0, useful)
    cost = cost.index_select(0, useful)
    limit_dst = limit.index_select(0, dst)
    for _ in range(best.numel()):  # converges in about reach / hop length
        cand = best.index_select(0, src) + cost
        cand = torch.where(cand <= limit_dst, cand, inf)
        new = best.scatter_reduce(0, dst, cand, reduce="amin")
        if torch.equal(new, best):
            break
        best = new
    return best
