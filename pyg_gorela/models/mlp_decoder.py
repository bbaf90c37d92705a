"""Ablation M2's decoder: an MLP from each agent's embedding to its K trajectories."""

from typing import Dict, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.nn import Module
from torch_geometric.data import HeteroData
from torch_geometric.nn import MLP

from pyg_gorela.losses import GoRelaLoss, trajectory_loss
from pyg_gorela.models.scene_encoder import EdgeTerms


class MLPDecoder(Module):
    r"""Ablation M2: no goals; an MLP maps each predicted agent's scene embedding to :math:`K` trajectories
    in its frame and a score each, trained winner-takes-all (Huber on the mode closest to the ground truth,
    cross-entropy on its score).

    Args:
        channels (int): Width of the agent embedding.
        num_future_steps (int): :math:`T_f`.
        num_modes (int): :math:`K`.

    Shapes:
        - **output** (of :meth:`forecast`): trajectories :math:`(P, K, T_f, 2)`, probabilities :math:`(P, K)`
    """

    def __init__(self, channels: int, num_future_steps: int, num_modes: int):
        super().__init__()
        self.num_future_steps = num_future_steps
        self.num_modes = num_modes
        self.mlp = MLP([channels, channels, channels, num_modes * (2 * num_future_steps + 1)], norm=None)

    def reset_parameters(self):
        self.mlp.reset_parameters()

    def _decode(self, agent: Tensor) -> Tuple[Tensor, Tensor]:
        # explicit widths: -1 is ambiguous for zero agents
        out = self.mlp(agent).view(agent.size(0), self.num_modes, 2 * self.num_future_steps + 1)
        traj = out[..., 1:].reshape(agent.size(0), self.num_modes, self.num_future_steps, 2)
        return traj, out[..., 0]

    def forecast(
        self,
        data: HeteroData,
        x_dict: Dict[str, Tensor],
        agent_index: Tensor,
        frame: Tensor,
        edge_terms: Optional[EdgeTerms] = None,
    ) -> Tuple[Tensor, Tensor]:
        r"""``[P, K, T_f, 2]`` trajectories in the prediction ``frame`` and their ``[P, K]`` probabilities."""
        traj_local, logits = self._decode(x_dict["agent"][agent_index])
        return traj_local.to(frame.dtype), torch.softmax(logits.to(frame.dtype), dim=-1)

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
        r"""Winner-takes-all Huber waypoints and cross-entropy on the winner's score (``goal_reg`` is 0)."""
        traj, logits = self._decode(x_dict["agent"][agent_index])
        mask = valid.unsqueeze(1).to(traj.dtype)
        ade = ((traj - target.unsqueeze(1)).norm(dim=-1) * mask).sum(-1)
        best = ade.argmin(dim=1)
        chosen = traj[torch.arange(traj.size(0), device=traj.device), best]
        traj_loss = criterion.traj_weight * trajectory_loss(chosen, target, supervise, valid)
        cls = F.cross_entropy(logits, best, reduction="none")
        weight = supervise.to(cls.dtype)
        cls = (cls * weight).sum() / weight.sum().clamp_min(1.0)
        zero = traj_loss * 0
        return {"goal_cls": cls, "goal_reg": zero, "traj": traj_loss, "total": cls + traj_loss}

    def map_edge_terms(self, lane_pose: Tensor, lane_edge_index_dict) -> None:
        return None

    def map_modules(self) -> List[Module]:
        return []

    def extra_repr(self) -> str:
        return f"num_future_steps={self.num_future_steps}, num_modes={self.num_modes}"
