"""GoRela's trajectory completion: the waypoints to each sampled goal."""

import torch
from torch import Tensor
from torch.nn import Module
from torch_geometric.nn import MLP

GOAL_SCALE = 10.0  # goal coordinates enter the completion MLP in 10 m units


class TrajectoryCompletion(Module):
    r"""Completes a trajectory per goal (Sec. IV, "Goal-based decoder"): an MLP over the agent's decoder
    embedding and a goal in the agent's frame predicts the waypoints in the agent's frame, for all goals in
    parallel. With ``goal_interpolation`` it predicts the residual from the straight line to the goal,
    :math:`\mathbf{w}_t = \mathrm{MLP}(\mathbf{h}, \mathbf{g})_t + \frac{t}{T_f} \mathbf{g}`, so that the
    trajectory starts out ending at its goal.

    Args:
        channels (int): Width of the agent embedding.
        num_future_steps (int): :math:`T_f`.
        goal_interpolation (bool): Predict the residual from the straight line. (default: :obj:`True`)

    Shapes:
        - **input:** agent embeddings :math:`(P, F)`, goals :math:`(P, K, 2)` (agent frame)
        - **output:** waypoints :math:`(P, K, T_f, 2)` (agent frame)
    """

    def __init__(self, channels: int, num_future_steps: int, goal_interpolation: bool = True):
        super().__init__()
        self.num_future_steps = num_future_steps
        self.goal_interpolation = goal_interpolation
        self.mlp = MLP([channels + 2, channels, channels, 2 * num_future_steps], norm=None)

    def reset_parameters(self):
        self.mlp.reset_parameters()

    def forward(self, agent: Tensor, goal_local: Tensor) -> Tensor:
        num_modes, steps = goal_local.size(1), self.num_future_steps
        inputs = torch.cat(
            [agent.unsqueeze(1).expand(-1, num_modes, -1), (goal_local / GOAL_SCALE).to(agent.dtype)], dim=-1
        )
        # waypoints at the goals' precision whatever the layers' dtype
        out = self.mlp(inputs).to(goal_local.dtype).view(agent.size(0), num_modes, steps, 2)
        if not self.goal_interpolation:
            return out
        # Residual from the straight line to the goal: a 100-m waypoint is
        # not something an MLP should have to learn to reach in small steps.
        frac = torch.arange(1, steps + 1, dtype=out.dtype, device=out.device) / steps
        return out + frac.view(1, 1, -1, 1) * goal_local.unsqueeze(2)

    def extra_repr(self) -> str:
        return f"num_future_steps={self.num_future_steps}, goal_interpolation={self.goal_interpolation}"
