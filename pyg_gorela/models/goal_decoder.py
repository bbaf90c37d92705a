"""GoRela's goal decoder: a graph stack over one map copy per predicted agent, scoring goals."""

from typing import Dict, List, Optional, Union

import torch
from torch import Tensor
from torch.nn import Module
from torch_geometric.data import HeteroData
from torch_geometric.nn import MLP

from pyg_gorela.geometry import to_global
from pyg_gorela.models.decoder_graph import DecoderGraph, build_decoder_graph
from pyg_gorela.models.decoder_region import DecoderRegion
from pyg_gorela.models.graph_layers import graph_stack
from pyg_gorela.models.input_frame import GlobalFrameInputs, RelativeInputs
from pyg_gorela.models.lane_encoder import LANE_EDGE_TYPES
from pyg_gorela.models.scene_encoder import AGENT_EDGE_TYPES, EdgeTerms, lane_edge_terms, without_cached
from pyg_gorela.models.shared_inputs import SharedInputs

DECODER_EDGE_TYPES = LANE_EDGE_TYPES + AGENT_EDGE_TYPES[1:]


class GoalDecoder(Module):
    r"""Scores every lane node as each predicted agent's goal (Sec. IV, "Goal-based decoder"): the decoder
    graph (:func:`~pyg_gorela.models.decoder_graph.build_decoder_graph`) holds one component per predicted
    agent, the agent and a copy of the map (all of it, or the :class:`DecoderRegion` of the agent), with
    the map-map relations inside each copy and agent-copy links both ways, each edge with its
    :class:`~pyg_gorela.nn.HeteroPairPose` attribute. ``num_layers`` graph layers run over it, starting
    from the scene encoder's embeddings, and a head predicts per copy node a goal logit and an offset in
    the node's frame. The decoder graph is built once per call.

    Args:
        inputs (RelativeInputs or GlobalFrameInputs): The frame of the inputs (ablation M4: no edge
            attributes, axis-aligned node frames).
        layer (str): The graph layer (a name of :data:`~pyg_gorela.models.graph_layers.GRAPH_LAYERS`).
        channels (int): Node width.
        num_layers (int): Depth.
        region (DecoderRegion, optional): The lane nodes each copy holds. (default: full copies)

    Returns (of :meth:`forward`), per candidate (copy node): ``logits [M]``, ``offset [M, 2]`` (node
    frame), ``position [M, 2]`` (scene frame), ``owner [M]`` (predicted agent ``0..P-1``), ``lane [M]``
    (lane node), and the decoder's agent embeddings ``agent [P, hidden]``.
    """

    def __init__(
        self,
        inputs: Union[RelativeInputs, GlobalFrameInputs],
        layer: str,
        channels: int,
        num_layers: int,
        region: Optional[DecoderRegion] = None,
    ):
        super().__init__()
        self.inputs = inputs
        self.region = region or DecoderRegion()
        self.pair_pose = inputs.pair_pose(channels, DECODER_EDGE_TYPES)
        self.stack = graph_stack(layer, channels, DECODER_EDGE_TYPES, num_layers, inputs.edge_dim(channels))
        self.head = MLP([channels, channels, 3], norm=None)

    def reset_parameters(self):
        for module in (self.pair_pose, self.stack, self.head):
            if module is not None:
                module.reset_parameters()

    # Its sizes depend on the scene's values (regions, copies): compiled code calls it eagerly.
    @torch.compiler.disable
    def build_graph(self, data: HeteroData, agent_index: Tensor) -> DecoderGraph:
        r"""The decoder graph of the predicted agents ``agent_index`` of ``data``."""
        lane = data["lane"]
        lane_ptr = lane.ptr if "ptr" in lane else torch.tensor([0, lane.num_nodes], device=lane.pose.device)
        agent_scene = data["agent"].batch[agent_index] if "batch" in data["agent"] else torch.zeros_like(agent_index)
        lane_ei = {e: data[e].edge_index for e in LANE_EDGE_TYPES if e in data.edge_types}
        keep = self.region.keep(data, agent_index, lane_ptr, agent_scene, lane_ei)
        return build_decoder_graph(lane_ptr, agent_scene, lane_ei, keep)

    def forward(
        self,
        data: HeteroData,
        x_dict: Dict[str, Tensor],
        agent_index: Tensor,
        edge_terms: Optional[EdgeTerms] = None,
        graph: Optional[DecoderGraph] = None,
    ) -> Dict[str, Tensor]:
        # graph: built beforehand (an exported program takes it as an input)
        graph = self.build_graph(data, agent_index) if graph is None else graph
        lane_pose, agent_pose = data["lane"].pose, data["agent"].pose
        pred_pose = agent_pose[agent_index]
        edge_attr, attr_index = None, None
        # the scene's edges of the copied map-map relations
        lane_ei = {e: data[e].edge_index for e in graph.edge_id_dict}
        if self.pair_pose is not None:
            # Map-map geometry is the same in every copy: encode the scene's
            # edges once and let the layers gather it (edge_attr_index).
            edge_attr = self.pair_pose({"lane": lane_pose}, without_cached(lane_ei, edge_terms))
            cross = {e: graph.edge_index_dict[e] for e in DECODER_EDGE_TYPES[len(LANE_EDGE_TYPES) :]}
            edge_attr.update(self.pair_pose({"agent": pred_pose, "lane": lane_pose[graph.lane]}, cross))
            attr_index = graph.edge_id_dict
        # Every copy node starts as its lane node's scene embedding: the first
        # layer works on the scene's rows and gathers (x_index_dict). Full
        # copies hold all edges of their lane nodes, so its lane-lane
        # messages and their max are the scene's, once per lane node.
        x = {"agent": x_dict["agent"][agent_index], "lane": x_dict["lane"]}
        rows = lane_ei if graph.full_copies else None
        shared = SharedInputs(
            x_index={"lane": graph.lane}, edge_attr_index=attr_index or {}, row_edge_index=rows, edge_terms=edge_terms
        )
        out = self.stack(x, graph.edge_index_dict, edge_attr, shared)
        # Goal probabilities, offsets and the sampler at the geometry's
        # precision, also when the layers run in bfloat16 (cast weights or
        # autocast).
        head = self.head(out["lane"]).to(lane_pose.dtype)
        offset = head[:, 1:]
        node_frame = self.inputs.frames(lane_pose[graph.lane])
        return {
            "logits": head[:, 0],
            "offset": offset,
            "position": to_global(offset, node_frame),
            "owner": graph.owner,
            "lane": graph.lane,
            "agent": out["agent"],
        }

    def map_edge_terms(self, lane_pose: Tensor, lane_edge_index_dict) -> Optional[EdgeTerms]:
        r""":func:`~pyg_gorela.models.scene_encoder.lane_edge_terms` of this stage's layers."""
        return lane_edge_terms(self.pair_pose, self.stack, lane_pose, lane_edge_index_dict)

    def map_modules(self) -> List[Module]:
        r"""The modules the map cache's edge terms depend on (PairPose and the graph layers)."""
        return [module for module in (self.pair_pose, self.stack) if module is not None]
