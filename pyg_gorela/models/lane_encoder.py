"""GoRela's lane-graph encoder: an HMP stack over the map's relations."""

from typing import Union

from torch import Tensor
from torch.nn import Linear, Module
from torch_geometric.data import HeteroData

from pyg_gorela.data.lane_graph import LANE_FEATURE_DIM, LANE_RELATIONS
from pyg_gorela.models.hmp_stack import HMPStack
from pyg_gorela.models.input_frame import GlobalFrameInputs, RelativeInputs
from pyg_gorela.nn.validation import check_features, checking_values

LANE_EDGE_TYPES = [("lane", r, "lane") for r in LANE_RELATIONS]


class LaneGraphEncoder(Module):
    r"""Embeds the lane graph (Sec. IV, "Lane graph encoder"): a linear layer over each lane node's features,
    then ``num_layers`` :class:`~pyg_gorela.nn.HeteroHMP` layers over the map relations
    :obj:`LANE_EDGE_TYPES`, with the relative pose of every edge as its
    :class:`~pyg_gorela.nn.HeteroPairPose` attribute. The output depends on the map alone and not on the
    frame it is given in, so it can be computed once per map
    (:meth:`GoRela.cache_map <pyg_gorela.models.GoRela.cache_map>`). HMP in every graph-layer variant: the
    paper swaps the layer of the scene encoder and the goal decoder only.

    Args:
        inputs (RelativeInputs or GlobalFrameInputs): The frame of the inputs (ablation M4: global).
        channels (int): Width of the embedding.
        num_layers (int): HMP layers.

    Shapes:
        - **input:** a lane graph (or scene) with ``data['lane'].x`` :math:`(N, F_{lane})` and
          ``data['lane'].pose`` :math:`(N, 3)`
        - **output:** :math:`(N, F_{hidden})`
    """

    def __init__(self, inputs: Union[RelativeInputs, GlobalFrameInputs], channels: int, num_layers: int):
        super().__init__()
        self.inputs = inputs
        self.input = Linear(inputs.lane_channels, channels)
        self.pair_pose = inputs.pair_pose(channels, LANE_EDGE_TYPES)
        edge_dim = inputs.edge_dim(channels)
        self.stack = HMPStack(channels, LANE_EDGE_TYPES, num_layers, edge_dim, node_types=["lane"])

    def reset_parameters(self):
        for module in (self.input, self.pair_pose, self.stack):
            if module is not None:
                module.reset_parameters()

    def forward(self, lane_graph: HeteroData) -> Tensor:
        lane = lane_graph["lane"]
        ei = {e: lane_graph[e].edge_index for e in LANE_EDGE_TYPES if e in lane_graph.edge_types}
        if lane.x.dim() != 2 or lane.x.size(-1) != LANE_FEATURE_DIM:
            raise ValueError(
                f"data['lane'].x has shape {list(lane.x.shape)} but this "
                f"GoRela expects [N, {LANE_FEATURE_DIM}] (LANE_FEATURE_DIM lane features "
                f"of build_lane_graph)"
            )
        if checking_values():  # its scene ids would be guarded by torch.compile
            check_features(lane.x, "data['lane'].x", lane.get("batch"), getattr(lane_graph, "scenario_id", None))
        x = self.inputs.lane_features(lane, self.input.weight.dtype)
        edge_attr = self.pair_pose({"lane": lane.pose}, ei) if self.pair_pose is not None else None
        return self.stack({"lane": self.input(x)}, ei, edge_attr)["lane"]
