r"""GoRela's multi-task training objective (Section IV and the appendix).

Three terms, weighted 1.0 each by default:

* **goal classification**: focal loss (:math:`\gamma = 2`) over the lane-node
  candidates of each agent's decoder component (:func:`goal_focal_loss`);
* **goal regression**: Huber loss on the offset regressed at the target node
  only, in that node's frame (:func:`goal_offset_loss`);
* **trajectory completion**: Huber loss on each waypoint coordinate in the
  agent frame, teacher-forced on the ground-truth goal
  (:func:`trajectory_loss`).

Candidates of all agents of a batch are flat: ``logits [M]`` with
``agent_index [M]`` naming each candidate's agent in ``[0, P)``. The goal
target of agent ``a`` is a position in that flat list (``-1``: no target, the
agent is ignored). Every term averages over the agents it supervises, so all
agents weigh the same; with no supervised agent a term is an exact ``0`` that
still depends on the inputs (``backward()`` works and gives zero gradients).
"""

from __future__ import annotations

from typing import Dict, Optional

import torch
import torch.nn.functional as F
from torch import Tensor
from torch_geometric.utils import scatter, softmax

__all__ = [
    'goal_focal_loss',
    'goal_offset_loss',
    'trajectory_loss',
    'goal_softmax',
    'goal_candidate_index',
    'GoRelaLoss',
]


def _check_goal_target(agent_index: Tensor, target: Tensor, M: int, name: str = 'target') -> Tensor:
    """Validates a per-agent candidate index; returns the supervised mask."""
    if target.dim() != 1 or target.dtype != torch.long:
        raise TypeError(f"'{name}' must be a 1-D int64 tensor [P] (got {target.dtype} {list(target.shape)})")
    if agent_index.dim() != 1 or agent_index.numel() != M or agent_index.dtype != torch.long:
        raise ValueError(
            f"'agent_index' must be a 1-D int64 tensor [M] with "
            f"M = {M} (got {agent_index.dtype} "
            f"{list(agent_index.shape)})"
        )
    P = target.numel()
    if M > 0 and (agent_index.min() < 0 or agent_index.max() >= P):
        raise ValueError(f"'agent_index' must lie in [0, P) with P = {P} (the length of '{name}')")
    if (target < -1).any() or (target >= M).any():
        raise ValueError(f"'{name}' must be -1 or a candidate index in [0, {M})")
    supervised = target >= 0
    own = agent_index[target[supervised]]
    agents = torch.arange(P, device=target.device)[supervised]
    if not torch.equal(own, agents):
        bad = agents[own != agents][0].item()
        raise ValueError(
            f"'{name}[{bad}]' points to a candidate of another agent (agent_index[{name}[{bad}]] != {bad})"
        )
    return supervised


def goal_focal_loss(
    logits: Tensor,
    agent_index: Tensor,
    target: Tensor,
    gamma: float = 2.0,
    mode: str = 'softmax',
    alpha: Optional[float] = None,
) -> Tensor:
    r"""Focal loss for goal classification over each agent's lane-node
    candidates (`Lin et al., 2017 <https://arxiv.org/abs/1708.02002>`_).

    ``mode='softmax'`` (default; the paper casts goal prediction as one
    multi-class problem per agent): with
    :math:`p_m = \mathrm{softmax}_{m' : a(m') = a}(z)_m` the probability of
    candidate :math:`m` within its agent's group and :math:`t_a` agent
    :math:`a`'s target candidate,

    .. math::
        \mathcal{L} = \frac{1}{|S|} \sum_{a \in S}
        -(1 - p_{t_a})^{\gamma} \log p_{t_a},

    over the supervised agents :math:`S = \{a : t_a \ne -1\}`.
    :math:`\log p` is computed as :math:`z - \mathrm{logsumexp}` within the
    group (no :math:`\log 0`).

    ``mode='sigmoid'``: the binary (RetinaNet) form on every candidate of a
    supervised agent, with :math:`q_m = \sigma(z_m)` if :math:`m = t_a` else
    :math:`1 - \sigma(z_m)`, summed over the agent's candidates and averaged
    over :math:`S`:
    :math:`\frac{1}{|S|}\sum_{a \in S}\sum_{m : a(m) = a}
    -\alpha_m (1 - q_m)^\gamma \log q_m`, with :math:`\alpha_m = \alpha` for the
    target and :math:`1 - \alpha` otherwise when ``alpha`` is given, else 1.

    Args:
        logits (torch.Tensor): Goal logits of all candidates ``[M]``.
        agent_index (torch.Tensor): Agent of each candidate ``[M]`` (int64,
            in ``[0, P)``, any order).
        target (torch.Tensor): Target candidate of each agent ``[P]`` (int64
            index into ``logits``, ``-1`` for none).
        gamma (float, optional): Focusing parameter. (default: :obj:`2.0`)
        mode (str, optional): ``'softmax'`` or ``'sigmoid'``.
            (default: :obj:`'softmax'`)
        alpha (float, optional): Class balance of the sigmoid form (ignored
            by the softmax form). (default: :obj:`None`)

    Returns:
        A scalar tensor.
    """
    if mode not in ('softmax', 'sigmoid'):
        raise ValueError(f"'mode' must be 'softmax' or 'sigmoid' (got {mode!r})")
    if gamma < 0:
        raise ValueError(f"'gamma' must be >= 0 (got {gamma})")
    if logits.dim() != 1:
        raise ValueError(f"'logits' must have shape [M] (got {list(logits.shape)})")
    if not torch.isfinite(logits).all():
        raise ValueError("'logits' contains NaN or infinite values")
    M, P = logits.numel(), target.numel()
    supervised = _check_goal_target(agent_index, target, M)
    num_sup = int(supervised.sum())
    if num_sup == 0:
        return logits.sum() * 0.0  # keeps a grad path for DDP / backward()
    if mode == 'softmax':
        group_max = scatter(logits.detach(), agent_index, 0, dim_size=P, reduce='max')
        shifted = logits - group_max[agent_index]
        log_norm = scatter(shifted.exp(), agent_index, 0, dim_size=P, reduce='sum').log()
        t = target[supervised]
        log_pt = shifted[t] - log_norm[supervised]
        pt = log_pt.exp()
        # clamp: rounding can push 1 - p slightly below 0 (NaN for gamma < 1).
        loss = -(1.0 - pt).clamp_min(0.0).pow(gamma) * log_pt
        return loss.sum() / num_sup
    # Sigmoid form, restricted to the candidates of supervised agents.
    keep = supervised[agent_index]
    labels = torch.zeros_like(logits)
    labels[target[supervised]] = 1.0
    z, y = logits[keep], labels[keep]
    log_q = -F.binary_cross_entropy_with_logits(z, y, reduction='none')
    q = log_q.exp()
    loss = -(1.0 - q).clamp_min(0.0).pow(gamma) * log_q
    if alpha is not None:
        loss = loss * torch.where(y > 0, alpha, 1.0 - alpha)
    return loss.sum() / num_sup


def goal_softmax(logits: Tensor, agent_index: Tensor, num_agents: Optional[int] = None) -> Tensor:
    r"""Per-agent softmax of the goal logits ``[M]`` (a thin wrapper of
    :func:`torch_geometric.utils.softmax`), the probabilities the greedy
    sampler consumes."""
    return softmax(logits, agent_index, num_nodes=num_agents)


def goal_offset_loss(offset: Tensor, target: Tensor, target_offset: Tensor, delta: float = 1.0) -> Tensor:
    r"""Huber loss on the goal offset of the target candidate only.

    .. math::
        \mathcal{L} = \frac{1}{2|S|} \sum_{a \in S} \sum_{c \in \{x, y\}}
        \mathrm{huber}_\delta(o_{t_a, c} - \bar o_{a, c})

    (the mean over the supervised agents' two coordinates), with
    :math:`o` the predicted offsets in each candidate node's frame and
    :math:`\bar o_a` agent :math:`a`'s ground-truth goal minus the target
    node's centroid, in that node's frame.

    Args:
        offset (torch.Tensor): Predicted offsets of all candidates ``[M, 2]``.
        target (torch.Tensor): Target candidate per agent ``[P]`` (int64,
            ``-1`` for none).
        target_offset (torch.Tensor): Ground-truth offsets ``[P, 2]`` (node
            frame; ignored where ``target == -1``).
        delta (float, optional): Huber threshold. (default: :obj:`1.0`)
    """
    if offset.dim() != 2 or offset.size(-1) != 2:
        raise ValueError(f"'offset' must have shape [M, 2] (got {list(offset.shape)})")
    P = target.numel()
    if target_offset.shape != (P, 2):
        raise ValueError(f"'target_offset' must have shape [P, 2] = {[P, 2]} (got {list(target_offset.shape)})")
    if target.dtype != torch.long or ((target < -1) | (target >= offset.size(0))).any():
        raise ValueError(f"'target' must be int64 with values in [-1, {offset.size(0)})")
    supervised = target >= 0
    if not supervised.any():
        return offset.sum() * 0.0
    pred = offset[target[supervised]]
    true = target_offset[supervised]
    if not torch.isfinite(pred).all() or not torch.isfinite(true).all():
        raise ValueError("'offset' or 'target_offset' contains NaN or infinite values at supervised agents")
    return F.huber_loss(pred, true.to(pred.dtype), delta=delta)


def trajectory_loss(
    pred: Tensor, target: Tensor, mask: Optional[Tensor] = None, valid: Optional[Tensor] = None, delta: float = 1.0
) -> Tensor:
    r"""Huber loss on every waypoint coordinate (agent frame), agents weighted
    equally.

    .. math::
        \mathcal{L} = \frac{1}{|S|} \sum_{a \in S} \frac{1}{2|V_a|}
        \sum_{t \in V_a} \sum_{c \in \{x, y\}}
        \mathrm{huber}_\delta(\hat y_{a,t,c} - y_{a,t,c})

    over the agents :math:`S` selected by ``mask`` that have at least one
    valid step, :math:`V_a` the valid steps of agent :math:`a`.

    Args:
        pred (torch.Tensor): Predicted waypoints ``[P, T, 2]`` (teacher-forced
            trajectory, agent frame).
        target (torch.Tensor): Ground truth ``[P, T, 2]`` (agent frame; may be
            NaN where invalid).
        mask (torch.Tensor, optional): Supervised agents ``[P]`` bool.
            (default: all)
        valid (torch.Tensor, optional): Valid steps ``[P, T]`` bool.
            (default: all)
        delta (float, optional): Huber threshold. (default: :obj:`1.0`)
    """
    if pred.dim() != 3 or pred.size(-1) != 2:
        raise ValueError(f"'pred' must have shape [P, T, 2] (got {list(pred.shape)})")
    P, T, _ = pred.shape
    if target.shape != pred.shape:
        raise ValueError(f"'target' must have the shape of 'pred' {list(pred.shape)} (got {list(target.shape)})")
    if mask is None:
        mask = torch.ones(P, dtype=torch.bool, device=pred.device)
    if mask.shape != (P,) or mask.dtype != torch.bool:
        raise ValueError(f"'mask' must be a bool tensor [P] = {[P]} (got {mask.dtype} {list(mask.shape)})")
    if valid is None:
        valid = torch.ones(P, T, dtype=torch.bool, device=pred.device)
    if valid.shape != (P, T) or valid.dtype != torch.bool:
        raise ValueError(f"'valid' must be a bool tensor [P, T] = {[P, T]} (got {valid.dtype} {list(valid.shape)})")
    step_ok = valid & mask[:, None]
    steps = step_ok.sum(dim=1)
    agents = steps > 0
    if not agents.any():
        return pred.sum() * 0.0
    if not torch.isfinite(pred[step_ok]).all() or not torch.isfinite(target[step_ok]).all():
        raise ValueError("'pred' or 'target' contains NaN or infinite values at supervised steps")
    # where(), not a product: NaN padding must not reach the gradient.
    safe_target = torch.where(step_ok[..., None], target.to(pred.dtype), pred.detach())
    err = F.huber_loss(pred, safe_target, delta=delta, reduction='none').sum(-1)
    err = torch.where(step_ok, err, torch.zeros_like(err))
    per_agent = err.sum(dim=1)[agents] / (2.0 * steps[agents])
    return per_agent.mean()


def goal_candidate_index(goal_node: Tensor, candidate_node: Tensor, agent_index: Tensor) -> Tensor:
    r"""Maps each agent's ground-truth goal lane node to its position in the
    flat candidate list.

    Args:
        goal_node (torch.Tensor): Lane-node index of each agent's goal ``[P]``
            (int64, ``-1`` for none), e.g. ``data['agent'].goal_node``.
        candidate_node (torch.Tensor): Lane-node index of each candidate
            ``[M]`` (int64).
        agent_index (torch.Tensor): Agent of each candidate ``[M]`` (int64).

    Returns:
        ``[P]`` int64: the candidate ``m`` with ``agent_index[m] == a`` and
        ``candidate_node[m] == goal_node[a]``, or ``-1`` where the goal is
        missing or not among the agent's candidates.
    """
    if candidate_node.shape != agent_index.shape:
        raise ValueError("'candidate_node' and 'agent_index' must have the same shape [M]")
    P = goal_node.numel()
    if agent_index.numel() and (agent_index.min() < 0 or agent_index.max() >= P):
        raise ValueError(f"'agent_index' must lie in [0, P) with P = {P}")
    hit = (goal_node[agent_index] == candidate_node) & (goal_node[agent_index] >= 0)
    out = torch.full((P,), -1, dtype=torch.long, device=goal_node.device)
    m = torch.arange(candidate_node.numel(), device=goal_node.device)
    # Several copies of the goal node: keep the first candidate.
    first = scatter(torch.where(hit, m, candidate_node.numel()), agent_index, 0, dim_size=P, reduce='min')
    found = first < candidate_node.numel()
    out[found] = first[found]
    return out


class GoRelaLoss(torch.nn.Module):
    r"""GoRela's multi-task loss: a weighted sum of :func:`goal_focal_loss`,
    :func:`goal_offset_loss` and :func:`trajectory_loss`.

    Args:
        cls_weight (float, optional): Weight of goal classification.
            (default: :obj:`1.0`)
        reg_weight (float, optional): Weight of goal offset regression.
            (default: :obj:`1.0`)
        traj_weight (float, optional): Weight of trajectory completion.
            (default: :obj:`1.0`)
        gamma (float, optional): Focal loss :math:`\gamma`.
            (default: :obj:`2.0`)
        focal_mode (str, optional): ``'softmax'`` or ``'sigmoid'``.
            (default: :obj:`'softmax'`)
        delta (float, optional): Huber threshold of both regressions.
            (default: :obj:`1.0`)

    Returns (of :meth:`forward`):
        ``{'goal_cls', 'goal_reg', 'traj', 'total'}`` scalar tensors; ``total``
        is the weighted sum of the three others.
    """

    def __init__(
        self,
        cls_weight: float = 1.0,
        reg_weight: float = 1.0,
        traj_weight: float = 1.0,
        gamma: float = 2.0,
        focal_mode: str = 'softmax',
        delta: float = 1.0,
    ) -> None:
        super().__init__()
        if focal_mode not in ('softmax', 'sigmoid'):
            raise ValueError(f"'focal_mode' must be 'softmax' or 'sigmoid' (got {focal_mode!r})")
        self.cls_weight = float(cls_weight)
        self.reg_weight = float(reg_weight)
        self.traj_weight = float(traj_weight)
        self.gamma = float(gamma)
        self.focal_mode = focal_mode
        self.delta = float(delta)

    def forward(
        self,
        goal_logits: Tensor,
        goal_offset: Tensor,
        agent_index: Tensor,
        goal_target: Tensor,
        goal_target_offset: Tensor,
        traj_pred: Tensor,
        traj_target: Tensor,
        supervise: Optional[Tensor] = None,
        traj_valid: Optional[Tensor] = None,
    ) -> Dict[str, Tensor]:
        r"""
        Args:
            goal_logits (torch.Tensor): ``[M]``.
            goal_offset (torch.Tensor): ``[M, 2]`` (node frame).
            agent_index (torch.Tensor): ``[M]`` agent of each candidate.
            goal_target (torch.Tensor): ``[P]`` target candidate or ``-1``
                (e.g. from :func:`goal_candidate_index`); ``-1`` drops the
                agent from the two goal terms only.
            goal_target_offset (torch.Tensor): ``[P, 2]`` (node frame).
            traj_pred (torch.Tensor): ``[P, T, 2]`` (agent frame).
            traj_target (torch.Tensor): ``[P, T, 2]`` (agent frame).
            supervise (torch.Tensor, optional): ``[P]`` bool, agents that
                enter any term (``data['agent'].supervise``). (default: all)
            traj_valid (torch.Tensor, optional): ``[P, T]`` valid steps.
        """
        if supervise is not None:
            if supervise.shape != goal_target.shape or supervise.dtype != torch.bool:
                raise ValueError(
                    f"'supervise' must be a bool tensor of shape "
                    f"{list(goal_target.shape)} (got "
                    f"{supervise.dtype} {list(supervise.shape)})"
                )
            goal_target = torch.where(supervise, goal_target, -1)
        cls = goal_focal_loss(goal_logits, agent_index, goal_target, self.gamma, self.focal_mode)
        reg = goal_offset_loss(goal_offset, goal_target, goal_target_offset, self.delta)
        traj = trajectory_loss(traj_pred, traj_target, supervise, traj_valid, self.delta)
        total = self.cls_weight * cls + self.reg_weight * reg + self.traj_weight * traj
        return {'goal_cls': cls, 'goal_reg': reg, 'traj': traj, 'total': total}

    def __repr__(self) -> str:
        return (
            f'{self.__class__.__name__}(cls={self.cls_weight}, '
            f'reg={self.reg_weight}, traj={self.traj_weight}, '
            f'gamma={self.gamma}, focal_mode={self.focal_mode!r})'
        )
