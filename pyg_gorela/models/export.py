r"""GoRela as an exported inference program (:func:`torch.export.export`): a scene's tensors in,
trajectories and probabilities out, with any number of agents, lane nodes and edges.

What is exported is every layer of the model: the history, lane and scene encoders, the goal decoder, the
greedy goal sampler and the trajectory completion. Two steps have sizes that depend on the scene's values and
stay Python, in :func:`program_inputs`: which agents are predicted, and the decoder graph (the lane nodes each
agent's copy of the map holds, :class:`~pyg_gorela.models.DecoderRegion`) with the sampler's padded layout
of candidates. The program itself needs no class of this library to load and run:

.. code-block:: python

    program = export_gorela(model, example_scene)
    torch.export.save(program, "gorela.pt2")
    inputs = program_inputs(model, scene)  # a dict of tensors

    # elsewhere, with torch alone:
    trajectories, probabilities = torch.export.load("gorela.pt2").module()(inputs)

Sizes of 0 or 1 in the example are fixed in the program (``torch.export`` specialises them), so export on
a scene with at least two agents and at least two edges of every relation that other scenes may have; a scene
that differs there is refused by the program with the dimension it violates.
"""

import warnings
from typing import Dict, List, Optional, Tuple

import torch
from torch import Tensor
from torch.nn import Module
from torch_geometric.data import HeteroData

from pyg_gorela.compat import EXPORT_TORCH, require_torch
from pyg_gorela.geometry import to_global, to_local
from pyg_gorela.losses import goal_softmax
from pyg_gorela.models.decoder_graph import DecoderGraph
from pyg_gorela.models.goal_sampler import GreedyGoalSampler, dense_layout, greedy_goal_sample_on_layout
from pyg_gorela.nn.hmp import relation_key

__all__ = ["GoRelaProgram", "program_inputs", "export_gorela"]

#: Node attributes of a scene that are targets or batching, never inputs of the program.
_NOT_INPUTS = {"y", "y_valid", "goal_node", "goal_offset", "supervise", "batch", "ptr"}
_NODE_TYPES = ("agent", "lane")


def _edge_type(key: str) -> Tuple[str, str, str]:
    src, rel, dst = key.split("__")
    return src, rel, dst


def program_inputs(model: Module, data: HeteroData) -> Dict[str, Tensor]:
    r"""The tensors of one scene that :class:`GoRelaProgram` takes, in a flat dict: the agents' and lane
    nodes' attributes (``"agent.x"``, ``"lane.pose"``, ...; not the targets), every relation's edges
    (``"edge.lane__successor_1__lane"``), the predicted agents (``"agent_index"``), ``model``'s decoder graph
    of them (``"copy.lane"``, ``"copy.owner"``, ``"copy_edge.*"``, ``"copy_id.*"``) and the sampler's
    padded layout (``"layout"``).

    Raises:
        ValueError: ``data`` is a batch of several scenes (the program forecasts one scene).
    """
    agent = data["agent"]
    if "ptr" in agent and agent.ptr.numel() > 2:
        raise ValueError(f"program_inputs takes one scene, got a batch of {agent.ptr.numel() - 1}")
    inputs = {}
    for node_type in _NODE_TYPES:
        for name, value in data[node_type].items():
            if torch.is_tensor(value) and name not in _NOT_INPUTS:
                inputs[f"{node_type}.{name}"] = value
    for edge_type in data.edge_types:
        inputs["edge." + relation_key(edge_type)] = data[edge_type].edge_index
    agent_index = model.predicted_agents(data)
    decoder = model.decoder.goal_decoder
    # the one-scene graph: no batch vector, lane_ptr [0, N]
    graph = decoder.build_graph(data, agent_index)
    inputs["agent_index"] = agent_index
    inputs["copy.lane"], inputs["copy.owner"] = graph.lane, graph.owner
    for edge_type, edge_index in graph.edge_index_dict.items():
        inputs["copy_edge." + relation_key(edge_type)] = edge_index
    for edge_type, edge_id in graph.edge_id_dict.items():
        inputs["copy_id." + relation_key(edge_type)] = edge_id
    inputs["layout"] = dense_layout(graph.owner, agent_index.numel())
    # copies, not views (the decoder graph's relations are slices of one tensor): the program would
    # otherwise be traced with guards on the views' bases, which inputs from elsewhere do not have
    return {key: value.clone() for key, value in inputs.items()}


class GoRelaProgram(Module):
    r"""GoRela's inference on the tensors of :func:`program_inputs`, in a form :func:`torch.export.export`
    traces into one graph: ``forward(inputs)`` returns ``(trajectories [P, K, T_f, 2], probabilities [P, K])``,
    as :meth:`GoRela.forward <pyg_gorela.models.GoRela.forward>` does (scene frame).

    Args:
        model (GoRela): A GoRela with the paper's greedy sampler (ablation M3's top-k is not exported).
        example (HeteroData): A scene built like those to come: it gives the history PairPose settings
            recorded in the scene (``data.history_num_freqs``, ``data.history_freq_mode``).
    """

    def __init__(self, model: Module, example: HeteroData):
        super().__init__()
        sampler = model.decoder.sampler
        if not isinstance(sampler, GreedyGoalSampler):
            raise ValueError(f"only the greedy goal sampler is exported, this GoRela has {type(sampler).__name__}")
        self.model = model
        self.history_settings = (int(example.history_num_freqs), str(example.history_freq_mode))
        self.full_copies = model.decoder.goal_decoder.region.full_copies

    def _scene(self, inputs: Dict[str, Tensor]) -> HeteroData:
        data = HeteroData()
        for key, value in inputs.items():
            node_type, _, name = key.partition(".")
            if node_type in _NODE_TYPES:
                data[node_type][name] = value
            elif node_type == "edge":
                data[_edge_type(name)].edge_index = value
        data.history_num_freqs, data.history_freq_mode = self.history_settings
        return data

    def _graph(self, inputs: Dict[str, Tensor]) -> DecoderGraph:
        def relations(prefix: str) -> Dict[Tuple[str, str, str], Tensor]:
            return {_edge_type(k[len(prefix) :]): v for k, v in inputs.items() if k.startswith(prefix)}

        return DecoderGraph(
            inputs["copy.lane"], inputs["copy.owner"], relations("copy_edge."), relations("copy_id."), self.full_copies
        )

    def forward(self, inputs: Dict[str, Tensor]) -> Tuple[Tensor, Tensor]:
        model, decoder = self.model, self.model.decoder
        data, agent_index = self._scene(inputs), inputs["agent_index"]
        x_dict = model._encode_scene(data, None, None)
        frame = model.inputs.frames(data["agent"].pose[agent_index])
        goals = decoder.goal_decoder(data, x_dict, agent_index, graph=self._graph(inputs))
        sampler = decoder.sampler
        prob = goal_softmax(goals["logits"], goals["owner"], agent_index.numel())
        _, goal, goal_prob = greedy_goal_sample_on_layout(
            prob,
            goals["position"],
            inputs["layout"],
            decoder.num_modes,
            sampler.remove_radius,
            sampler.downweight_radius,
            sampler.downweight_factor,
        )
        traj = decoder.completion(goals["agent"], to_local(goal, frame.unsqueeze(1)))
        return to_global(traj, frame[:, None, None]), goal_prob


def export_gorela(
    model: Module, example: HeteroData, inputs: Optional[Dict[str, Tensor]] = None
) -> torch.export.ExportedProgram:
    r"""``torch.export`` of ``model``'s inference (:class:`GoRelaProgram`, in eval mode, without gradients)
    on the scene ``example`` (or its :func:`program_inputs` ``inputs``), every dimension dynamic (but the
    sizes 0 and 1 of the example, see the module docstring). Needs torch 2.7 or later."""
    require_torch(EXPORT_TORCH, "export_gorela")
    model = model.eval()
    program = GoRelaProgram(model, example)
    inputs = program_inputs(model, example) if inputs is None else inputs
    dims: List[Dict[int, object]] = [{i: torch.export.Dim.AUTO for i in range(v.dim())} for v in inputs.values()]
    with torch.no_grad(), warnings.catch_warnings():
        # nn.GRU re-assigns its flat weight list while traced: torch's own noise, the weights are exported
        warnings.filterwarnings("ignore", message="The tensor attributes .*_flat_weights")
        return torch.export.export(program, (inputs,), dynamic_shapes=(dict(zip(inputs, dims)),), strict=False)
