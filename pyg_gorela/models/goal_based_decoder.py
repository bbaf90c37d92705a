"""GoRela's decoder: goal decoder, goal sampler and trajectory completion in sequence."""

from typing import Dict, List, Optional, Tuple, Union

import torch
from torch import Tensor
from torch.nn import Module
from torch_geometric.data import HeteroData

from pyg_gorela.data.scene_graph import global_goal_node
from pyg_gorela.geometry import to_local
from pyg_gorela.losses import GoRelaLoss, goal_candidate_index, goal_softmax
from pyg_gorela.models.goal_decoder import GoalDecoder
from pyg_gorela.models.goal_sampler import GreedyGoalSampler, TopKGoalSampler, topk_goal_sample
from pyg_gorela.models.scene_encoder import EdgeTerms
from pyg_gorela.models.trajectory_completion import TrajectoryCompletion


class GoalBasedDecoder(Module):
    r"""GoRela's decoder (Sec. IV, "Goal-based decoder"): the :class:`GoalDecoder` scores every lane node
    as a goal of each predicted agent, the sampler picks :math:`K` goals (greedy, or top-k in ablation M3)
    and :class:`TrajectoryCompletion` draws the trajectory to each; in training the completion is teacher
    forced with the ground-truth goal.

    Args:
        goal_decoder (GoalDecoder): Goal scores and offsets per map copy node.
        sampler (GreedyGoalSampler or TopKGoalSampler): Picks the goals.
        completion (TrajectoryCompletion): Trajectories to the goals.
        num_modes (int): :math:`K`.
    """

    def __init__(
        self,
        goal_decoder: GoalDecoder,
        sampler: Union[GreedyGoalSampler, TopKGoalSampler],
        completion: TrajectoryCompletion,
        num_modes: int,
    ):
        super().__init__()
        self.goal_decoder = goal_decoder
        self.sampler = sampler
        self.completion = completion
        self.num_modes = num_modes

    def reset_parameters(self):
        self.goal_decoder.reset_parameters()
        self.completion.reset_parameters()

    def sample(self, goals: Dict[str, Tensor], num_agents: int) -> Tuple[Tensor, Tensor]:
        r"""``[P, K, 2]`` scene-frame goals and their ``[P, K]`` probabilities from the goal decoder's
        candidates."""
        prob = goal_softmax(goals["logits"], goals["owner"], num_agents)
        return self.sampler(prob, goals["position"], goals["owner"], self.num_modes, num_agents)

    def forecast(
        self,
        data: HeteroData,
        x_dict: Dict[str, Tensor],
        agent_index: Tensor,
        frame: Tensor,
        edge_terms: Optional[EdgeTerms] = None,
    ) -> Tuple[Tensor, Tensor]:
        r"""``[P, K, T_f, 2]`` trajectories in the prediction ``frame`` ``[P, 3]`` and their ``[P, K]``
        probabilities."""
        goals = self.goal_decoder(data, x_dict, agent_index, edge_terms)
        goal, prob = self.sample(goals, agent_index.numel())
        goal_local = to_local(goal, frame.unsqueeze(1))
        return self.completion(goals["agent"], goal_local), prob

    def loss(
        self,
        data: HeteroData,
        x_dict: Dict[str, Tensor],
        agent_index: Tensor,
        frame: Tensor,
        target: Tensor,
        valid: Tensor,
        supervise: Tensor,
        criterion: GoRelaLoss,
    ) -> Dict[str, Tensor]:
        r"""Focal goal classification, Huber goal offset (node frame) and Huber waypoints (``target`` in the
        prediction frame) with teacher forcing."""
        agent = data["agent"]
        goals = self.goal_decoder(data, x_dict, agent_index)
        goal_node = global_goal_node(data)[agent_index]
        goal_target = goal_candidate_index(goal_node, goals["lane"], goals["owner"])
        node_frame = self.goal_decoder.inputs.frames(data["lane"].pose[goal_node.clamp_min(0)])
        target_offset = to_local(agent.y[agent_index, -1], node_frame)
        # Teacher forcing with the ground-truth goal; where it is missing,
        # the most likely predicted goal is a weak teacher.
        has_goal = valid[:, -1]
        prob = goal_softmax(goals["logits"], goals["owner"], agent_index.numel()).detach()
        _, best, _ = topk_goal_sample(
            prob, goals["position"].detach(), goals["owner"], 1, num_agents=agent_index.numel()
        )
        teacher = torch.where(has_goal[:, None], target[:, -1], to_local(best[:, 0], frame))
        traj = self.completion(goals["agent"], teacher.unsqueeze(1))[:, 0]
        return criterion(
            goals["logits"], goals["offset"], goals["owner"], goal_target, target_offset, traj, target, supervise, valid
        )

    def map_edge_terms(self, lane_pose: Tensor, lane_edge_index_dict) -> Optional[EdgeTerms]:
        return self.goal_decoder.map_edge_terms(lane_pose, lane_edge_index_dict)

    def map_modules(self) -> List[Module]:
        return self.goal_decoder.map_modules()
