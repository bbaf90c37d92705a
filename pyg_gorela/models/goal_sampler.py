r"""Goal samplers: pick :math:`K` goals per agent from its lane-node candidates.

Both samplers take the candidates of all agents flat (``prob [M]``,
``pos [M, 2]``, ``agent_index [M]`` in any order), work on a padded
``[P, N_max]`` layout (:func:`torch_geometric.utils.to_dense_batch`) and loop
over the :math:`K` goals only, never over agents.

Returned probabilities: the selected candidates' **original** probabilities,
renormalised to sum to one over the agent's :math:`K` goals. An agent that runs
out of candidates before :math:`K` goals (fewer than :math:`K` candidates, or
all of them removed) repeats its last goal in the remaining slots with
probability exactly 0. If the selected goals' original probabilities sum to 0
the real (non-repeated) goals share the mass uniformly.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor
from torch.nn import Module
from torch_geometric.utils import to_dense_batch

__all__ = [
    'greedy_goal_sample',
    'topk_goal_sample',
    'dense_layout',
    'greedy_goal_sample_on_layout',
    'GreedyGoalSampler',
    'TopKGoalSampler',
]


# Validation and the padded width read values back: compiled code calls this eagerly.
@torch.compiler.disable
def _dense(prob: Tensor, pos: Tensor, agent_index: Tensor, num_agents: Optional[int], num_goals: int):
    """Validates and pads the candidates to ``[P, N_max]``."""
    if prob.dim() != 1:
        raise ValueError(f"'prob' must have shape [M] (got {list(prob.shape)})")
    M = prob.numel()
    if pos.shape != (M, 2):
        raise ValueError(f"'pos' must have shape [M, 2] = {[M, 2]} (got {list(pos.shape)})")
    if agent_index.shape != (M,) or agent_index.dtype != torch.long:
        raise ValueError(
            f"'agent_index' must be an int64 tensor [M] = {[M]} (got {agent_index.dtype} {list(agent_index.shape)})"
        )
    if num_goals < 1:
        raise ValueError(f"'num_goals' must be >= 1 (got {num_goals})")
    if not torch.isfinite(prob).all() or (prob < 0).any():
        raise ValueError("'prob' must be finite and non-negative")
    if not torch.isfinite(pos).all():
        raise ValueError("'pos' contains NaN or infinite values")
    if M > 0 and agent_index.min() < 0:
        raise ValueError("'agent_index' must be non-negative")
    if num_agents is None:
        num_agents = int(agent_index.max()) + 1 if M > 0 else 0
    elif M > 0 and agent_index.max() >= num_agents:
        raise ValueError(f"'agent_index' must be < num_agents = {num_agents}")
    counts = torch.bincount(agent_index, minlength=num_agents)
    if (counts == 0).any():
        bad = (counts == 0).nonzero()[0].item()
        raise ValueError(f"agent {bad} has no goal candidates (every agent in [0, num_agents) needs at least one)")
    if num_agents == 0:  # nothing to sample (e.g. no agent to predict)
        return (
            prob.new_zeros(0, 1),
            pos.new_zeros(0, 1, 2),
            agent_index.new_zeros(0, 1),
            torch.zeros(0, 1, dtype=torch.bool, device=prob.device),
        )
    layout = dense_layout(agent_index, num_agents)
    return (*_on_layout(prob, pos, layout), layout, layout >= 0)


def _on_layout(prob: Tensor, pos: Tensor, layout: Tensor) -> Tuple[Tensor, Tensor]:
    """The candidates' probabilities ``[P, N_max]`` and positions ``[P, N_max, 2]`` in ``layout``, 0 in padding."""
    mask = layout >= 0
    slot = layout.clamp_min(0)
    dense_prob = torch.where(mask, prob.index_select(0, slot.view(-1)).view(slot.shape), 0.0)
    dense_pos = torch.where(mask[..., None], pos.index_select(0, slot.view(-1)).view(*slot.shape, 2), 0.0)
    return dense_prob, dense_pos


def _finish(
    dense_prob: Tensor, dense_pos: Tensor, dense_idx: Tensor, picks: Tensor, real: Tensor
) -> Tuple[Tensor, Tensor, Tensor]:
    """Gathers the picks ``[P, K]`` and forms the renormalised probabilities.

    ``real [P, K]`` marks goals actually selected; the others are filled with
    the agent's last real pick and probability 0.
    """
    P, K = picks.shape
    # Carry the last real pick forward into the empty slots. The real slots are a prefix (slot 0 always is):
    # the samplers stop picking when an agent's candidates run out. (A cumulative max would do the same but
    # has no ONNX translation.)
    slot = torch.arange(K, device=picks.device).expand(P, K)
    last_real = torch.minimum(slot, real.sum(dim=1, keepdim=True) - 1)
    picks = picks.gather(1, last_real)
    index = dense_idx.gather(1, picks)
    goal = dense_pos.gather(1, picks[..., None].expand(-1, -1, 2))
    raw = dense_prob.gather(1, picks) * real
    total = raw.sum(dim=1, keepdim=True)
    uniform = real / real.sum(dim=1, keepdim=True)
    prob = torch.where(total > 0, raw / total.clamp_min(1e-30), uniform.to(raw.dtype))
    return index, goal, prob


def greedy_goal_sample(
    prob: Tensor,
    pos: Tensor,
    agent_index: Tensor,
    num_goals: int = 6,
    remove_radius: float = 2.0,
    downweight_radius: float = 4.0,
    downweight_factor: float = 10.0,
    num_agents: Optional[int] = None,
) -> Tuple[Tensor, Tensor, Tensor]:
    r"""GoRela's greedy goal sampler (Section IV).

    For each agent, :math:`K` times: (1) take the remaining candidate with the
    highest (current) weight, initially its probability; (2) remove every
    remaining candidate closer than :math:`\gamma` = ``remove_radius`` to it
    (distance :math:`< \gamma`, the pick included); (3) divide the weight of
    every remaining candidate closer than :math:`\nu` = ``downweight_radius``
    by :math:`\tau` = ``downweight_factor``. Ties go to the candidate that
    comes first in the input. Selected goals are therefore pairwise at least
    :math:`\gamma` apart. The paper's values are :math:`\gamma = 2`,
    :math:`\nu = 4`, :math:`\tau = 10`.

    Returned probabilities are the picks' original probabilities renormalised
    over the :math:`K` goals; slots left when an agent runs out of candidates
    repeat its last goal with probability 0 (see the module docstring).

    Args:
        prob (torch.Tensor): Goal probability of every candidate ``[M]`` (e.g.
            the per-agent softmax of the goal logits).
        pos (torch.Tensor): Candidate goal positions ``[M, 2]`` in metres
            (node centroid plus its predicted offset).
        agent_index (torch.Tensor): Agent of each candidate ``[M]`` (int64, in
            ``[0, P)``, sorted or not).
        num_goals (int, optional): :math:`K`. (default: :obj:`6`)
        remove_radius (float, optional): :math:`\gamma` in metres.
            (default: :obj:`2.0`)
        downweight_radius (float, optional): :math:`\nu` in metres.
            (default: :obj:`4.0`)
        downweight_factor (float, optional): :math:`\tau`.
            (default: :obj:`10.0`)
        num_agents (int, optional): :math:`P`; inferred as
            ``agent_index.max() + 1`` when omitted. (default: :obj:`None`)

    Returns:
        ``(index [P, K] int64, goal [P, K, 2], prob [P, K])``: the picked
        candidates as indices into the inputs, their positions, and their
        renormalised probabilities (each row sums to 1).
    """
    if remove_radius < 0 or downweight_radius < 0:
        raise ValueError("'remove_radius' and 'downweight_radius' must be >= 0")
    if downweight_factor < 1:
        raise ValueError(f"'downweight_factor' must be >= 1 (got {downweight_factor})")
    dense_prob, dense_pos, dense_idx, mask = _dense(prob, pos, agent_index, num_agents, num_goals)
    rule = (remove_radius, downweight_radius, downweight_factor)
    picks, real = _greedy_picks(dense_prob, dense_pos, mask, num_goals, *rule)
    return _finish(dense_prob, dense_pos, dense_idx, picks, real)


def _greedy_picks(
    dense_prob: Tensor,
    dense_pos: Tensor,
    mask: Tensor,
    num_goals: int,
    remove_radius: float,
    downweight_radius: float,
    downweight_factor: float,
) -> Tuple[Tensor, Tensor]:
    """The greedy sampler's ``[P, K]`` picks (slots of the padded layout) and which of them are real."""
    P = dense_prob.size(0)
    weight = dense_prob.detach().clone()
    alive = mask.clone()
    arange = torch.arange(P, device=dense_prob.device)
    picks, real = [], []
    for _ in range(num_goals):
        any_alive = alive.any(dim=1)
        score = torch.where(alive, weight, -1.0)  # weights are >= 0
        pick = score.argmax(dim=1)  # first maximum on ties
        picks.append(pick)
        real.append(any_alive)
        centre = dense_pos[arange, pick].detach()
        dist = (dense_pos.detach() - centre[:, None]).norm(dim=-1)
        # Only agents that actually picked something update their state.
        alive = alive & ~((dist < remove_radius) & any_alive[:, None])
        alive[arange, pick] = False  # the pick itself, even when gamma = 0
        near = (dist < downweight_radius) & alive & any_alive[:, None]
        weight = torch.where(near, weight / downweight_factor, weight)
    return torch.stack(picks, 1), torch.stack(real, 1)


def dense_layout(agent_index: Tensor, num_agents: int) -> Tensor:
    r"""The samplers' padded layout of candidates owned by ``agent_index`` ``[M]``: ``[P, N_max]`` candidate
    index of each slot, ``-1`` for padding (each agent's candidates in input order). It depends on the
    candidates' owners only, so an exported program (:mod:`pyg_gorela.models.export`) takes it as an input."""
    # a stable sort: an agent's candidates keep their input order, so ties go to the lower input index
    order = torch.sort(agent_index, stable=True).indices
    return to_dense_batch(order, agent_index[order], fill_value=-1, batch_size=num_agents)[0]


def greedy_goal_sample_on_layout(
    prob: Tensor,
    pos: Tensor,
    layout: Tensor,
    num_goals: int = 6,
    remove_radius: float = 2.0,
    downweight_radius: float = 4.0,
    downweight_factor: float = 10.0,
) -> Tuple[Tensor, Tensor, Tensor]:
    r""":func:`greedy_goal_sample` on a :func:`dense_layout` computed beforehand: no value is read back,
    so it traces into one graph (``torch.export``). Inputs are not checked."""
    dense_prob, dense_pos = _on_layout(prob, pos, layout)
    rule = (remove_radius, downweight_radius, downweight_factor)
    picks, real = _greedy_picks(dense_prob, dense_pos, layout >= 0, num_goals, *rule)
    return _finish(dense_prob, dense_pos, layout, picks, real)


def topk_goal_sample(
    prob: Tensor,
    pos: Tensor,
    agent_index: Tensor,
    num_goals: int = 6,
    remove_radius: float = 2.0,
    downweight_radius: float = 4.0,
    downweight_factor: float = 10.0,
    num_agents: Optional[int] = None,
) -> Tuple[Tensor, Tensor, Tensor]:
    r"""Top-:math:`K` goal sampling (the paper's :math:`M_3` ablation, as in
    LaneRCNN): each agent's :math:`K` most probable candidates, ties to the
    candidate that comes first in the input.

    Same signature and outputs as :func:`greedy_goal_sample`;
    ``remove_radius``, ``downweight_radius`` and ``downweight_factor`` are
    accepted for interchangeability and ignored. An agent with fewer than
    :math:`K` candidates repeats its last goal with probability 0.
    """
    dense_prob, dense_pos, dense_idx, mask = _dense(prob, pos, agent_index, num_agents, num_goals)
    P, N = dense_prob.shape
    score = torch.where(mask, dense_prob.detach(), -1.0)
    K = min(num_goals, N)
    picks = torch.sort(score, dim=1, descending=True, stable=True).indices[:, :K]
    real = mask.gather(1, picks)
    if K < num_goals:
        pad = num_goals - K
        picks = torch.cat([picks, picks.new_zeros(P, pad)], dim=1)
        real = torch.cat([real, real.new_zeros(P, pad)], dim=1)
    return _finish(dense_prob, dense_pos, dense_idx, picks, real)


class GreedyGoalSampler(Module):
    r"""GoRela's goal sampler as a module (:func:`greedy_goal_sample`): the :math:`K` goals of each agent
    picked greedily, removing the candidates within ``remove_radius`` of a pick and down-weighting those
    within ``downweight_radius`` by ``downweight_factor``.

    Args:
        remove_radius (float): :math:`\gamma` in metres. (default: 2)
        downweight_radius (float): :math:`\nu` in metres. (default: 4)
        downweight_factor (float): :math:`\tau`. (default: 10)

    Returns (of :meth:`forward`): ``[P, K, 2]`` goals and their ``[P, K]`` probabilities.
    """

    def __init__(self, remove_radius: float = 2.0, downweight_radius: float = 4.0, downweight_factor: float = 10.0):
        super().__init__()
        self.remove_radius = remove_radius
        self.downweight_radius = downweight_radius
        self.downweight_factor = downweight_factor

    def forward(
        self, prob: Tensor, pos: Tensor, agent_index: Tensor, num_goals: int, num_agents: Optional[int] = None
    ) -> Tuple[Tensor, Tensor]:
        _, goal, goal_prob = greedy_goal_sample(
            prob,
            pos,
            agent_index,
            num_goals,
            self.remove_radius,
            self.downweight_radius,
            self.downweight_factor,
            num_agents=num_agents,
        )
        return goal, goal_prob

    def extra_repr(self) -> str:
        return (
            f"remove_radius={self.remove_radius}, downweight_radius={self.downweight_radius}, "
            f"downweight_factor={self.downweight_factor}"
        )


class TopKGoalSampler(Module):
    r"""Ablation M3's goal sampler as a module (:func:`topk_goal_sample`): each agent's :math:`K` most
    likely candidates.

    Returns (of :meth:`forward`): ``[P, K, 2]`` goals and their ``[P, K]`` probabilities.
    """

    def forward(
        self, prob: Tensor, pos: Tensor, agent_index: Tensor, num_goals: int, num_agents: Optional[int] = None
    ) -> Tuple[Tensor, Tensor]:
        _, goal, goal_prob = topk_goal_sample(prob, pos, agent_index, num_goals, num_agents=num_agents)
        return goal, goal_prob
