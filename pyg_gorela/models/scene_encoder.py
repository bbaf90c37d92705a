"""GoRela's scene encoder: a heterogeneous graph stack over agents and lanes."""

from typing import Dict, List, Optional, Union

from torch import Tensor
from torch.nn import Module
from torch_geometric.data import HeteroData
from torch_geometric.typing import EdgeType

from pyg_gorela.models.graph_layers import graph_stack
from pyg_gorela.models.input_frame import GlobalFrameInputs, RelativeInputs
from pyg_gorela.models.lane_encoder import LANE_EDGE_TYPES
from pyg_gorela.models.shared_inputs import SharedInputs

AGENT_EDGE_TYPES = [("agent", "to_agent", "agent"), ("agent", "to_lane", "lane"), ("lane", "to_agent", "agent")]
SCENE_EDGE_TYPES = LANE_EDGE_TYPES + AGENT_EDGE_TYPES

#: Per layer, the edge terms of fixed relations (:meth:`~pyg_gorela.models.hmp_stack.HMPStack.edge_terms`).
EdgeTerms = List[Dict[EdgeType, Tensor]]


def without_cached(edge_index_dict: Dict[EdgeType, Tensor], terms: Optional[EdgeTerms]) -> Dict[EdgeType, Tensor]:
    """The relations whose edge embeddings are not in the cached ``terms``."""
    if not terms:
        return edge_index_dict
    return {e: v for e, v in edge_index_dict.items() if e not in terms[0]}


def lane_edge_terms(pair_pose, stack: Module, lane_pose: Tensor, lane_edge_index_dict) -> Optional[EdgeTerms]:
    r"""Per layer of ``stack``, the edge terms of the lane-lane relations (what a
    :class:`~pyg_gorela.models.MapCache` keeps); :obj:`None` without PairPose or for a stack without an
    ``edge_terms`` method (every stack but HMP)."""
    if pair_pose is None or not hasattr(stack, "edge_terms"):
        return None
    return stack.edge_terms(pair_pose({"lane": lane_pose}, lane_edge_index_dict))


class SceneEncoder(Module):
    r"""Fuses the agents' and the map's embeddings (Sec. IV, "Heterogeneous scene encoder"): ``num_layers``
    graph layers over the scene's :obj:`SCENE_EDGE_TYPES` (map-map, agent-agent, agent-map and map-agent),
    each edge with its :class:`~pyg_gorela.nn.HeteroPairPose` attribute. Computed once per scene and shared
    by every predicted agent.

    Args:
        inputs (RelativeInputs or GlobalFrameInputs): The frame of the inputs (ablation M4: no edge
            attributes).
        layer (str): The graph layer (a name of :data:`~pyg_gorela.models.graph_layers.GRAPH_LAYERS`).
        channels (int): Node width.
        num_layers (int): Depth.

    Shapes:
        - **input:** a scene, ``x_dict`` ``{"agent": (A, F), "lane": (N, F)}`` and optionally the cached edge
          terms of the lane-lane relations
        - **output:** ``{"agent": (A, F), "lane": (N, F)}``
    """

    def __init__(self, inputs: Union[RelativeInputs, GlobalFrameInputs], layer: str, channels: int, num_layers: int):
        super().__init__()
        self.pair_pose = inputs.pair_pose(channels, SCENE_EDGE_TYPES)
        self.stack = graph_stack(layer, channels, SCENE_EDGE_TYPES, num_layers, inputs.edge_dim(channels))

    def reset_parameters(self):
        for module in (self.pair_pose, self.stack):
            if module is not None:
                module.reset_parameters()

    def forward(
        self, data: HeteroData, x_dict: Dict[str, Tensor], edge_terms: Optional[EdgeTerms] = None
    ) -> Dict[str, Tensor]:
        ei = {e: data[e].edge_index for e in SCENE_EDGE_TYPES if e in data.edge_types}
        edge_attr = None
        if self.pair_pose is not None:
            pose = {"agent": data["agent"].pose, "lane": data["lane"].pose}
            edge_attr = self.pair_pose(pose, without_cached(ei, edge_terms))
        return self.stack(x_dict, ei, edge_attr, SharedInputs(edge_terms=edge_terms))

    def map_edge_terms(self, lane_pose: Tensor, lane_edge_index_dict: Dict[EdgeType, Tensor]) -> Optional[EdgeTerms]:
        r""":func:`lane_edge_terms` of this stage's layers."""
        return lane_edge_terms(self.pair_pose, self.stack, lane_pose, lane_edge_index_dict)


class NoSceneEncoder(Module):
    r"""Ablation M1: no scene encoder; the history and lane-graph encoders' outputs go to the decoder as
    they are."""

    def forward(
        self, data: HeteroData, x_dict: Dict[str, Tensor], edge_terms: Optional[EdgeTerms] = None
    ) -> Dict[str, Tensor]:
        return x_dict

    def map_edge_terms(self, lane_pose: Tensor, lane_edge_index_dict: Dict[EdgeType, Tensor]) -> None:
        return None
