r"""Motion forecasting metrics with Argoverse 2's definitions, as accumulators.

Every metric is a per-agent quantity averaged over the *evaluated* agents of
the whole dataset. :class:`ForecastMetrics` therefore keeps, as its whole
state, one ``float64`` vector of per-metric sums and one agent count. Summing
that state over batches or over processes (``all_reduce``) and dividing once
gives the exact dataset average, independent of batch size and world size.

Definitions, for one agent with ground truth :math:`y_{1..T}`, modes
:math:`\hat y^{(k)}_{1..T}` and probabilities :math:`p_k` (see
``docs/metrics.md``):

* **mode set at** :math:`K`: the :math:`K` most probable modes (stable sort,
  ties keep the lower mode index), their probabilities renormalised to sum to
  one. With :math:`K \ge` the number of predicted modes all modes are used.
  At :math:`K = 1` this is the most probable mode with probability 1.
* **best mode** :math:`k^\star = \arg\min_k \|\hat y^{(k)}_T - y_T\|` over the
  mode set (first index on ties), as on the AV2 leaderboard: "the best here
  refers to the trajectory that has the minimum endpoint error".
* ``minFDE_K`` :math:`= \|\hat y^{(k^\star)}_T - y_T\|`
  (``av2 ... compute_fde`` of the best mode).
* ``minADE_K`` :math:`= \frac{1}{|V|}\sum_{t \in V}\|\hat y^{(k^\star)}_t - y_t\|`
  over the valid steps :math:`V` (``compute_ade`` of the best mode).
* ``MR_K`` :math:`= [\min_k \mathrm{FDE}_k > 2\,\mathrm{m}]`
  (``compute_is_missed_prediction`` is true for every mode).
* ``brier_minFDE_K`` :math:`= \mathrm{minFDE}_K + (1 - p_{k^\star})^2`
  (``compute_brier_fde`` of the best mode). At :math:`K = 1` the single
  renormalised probability is 1, so it equals ``minFDE_1``.
* ``minATE_K`` / ``minCTE_K`` (``along_cross_track=True``): with
  :math:`e = \hat y^{(k^\star)}_T - y_T` and :math:`h` the unit ground-truth
  heading at the horizon, :math:`\mathrm{ATE} = |e \cdot h|`,
  :math:`\mathrm{CTE} = |e \times h| = |e \cdot h_\perp|` (so
  :math:`\mathrm{ATE}^2 + \mathrm{CTE}^2 = \mathrm{FDE}^2`); ``brier_minATE_K``
  and ``brier_minCTE_K`` add :math:`(1 - p_{k^\star})^2`. :math:`h` is the
  direction of the last ground-truth displacement
  :math:`y_t - y_{t-1}` (both steps valid) longer than ``min_motion`` metres;
  if the agent never moves that much it is the x-axis of the frame. Pass
  ``target_heading`` to override it.
* ``signed_ATE_K`` (``along_cross_track=True``): :math:`e \cdot h`, the
  along-track error with its sign (positive: the forecast ends ahead of the
  truth); its mean over the agents is the forecast's along-track bias.

An agent whose final target step is invalid is skipped by every metric (the
count only includes evaluated agents): FDE, MR and the Brier scores are
defined at the horizon only. For the others, ADE averages over the valid
steps.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence

import torch
from torch import Tensor

__all__ = ['ForecastMetrics', 'forecast_errors', 'select_modes', 'target_heading_from_trajectory']


def _check_finite(name: str, value: Tensor) -> None:
    if not torch.isfinite(value).all():
        raise ValueError(f"'{name}' contains NaN or infinite values")


def _validate(pred: Tensor, prob: Tensor, target: Tensor, valid: Optional[Tensor], prob_atol: float) -> Tensor:
    """Checks shapes and values; returns a boolean ``[P, T]`` valid mask."""
    for name, value in (('pred', pred), ('prob', prob), ('target', target)):
        if not isinstance(value, Tensor):
            raise TypeError(f"'{name}' must be a torch.Tensor (got {type(value).__name__})")
        if not value.is_floating_point():
            raise TypeError(f"'{name}' must be floating point (got {value.dtype})")
    if pred.dim() != 4 or pred.size(-1) != 2:
        raise ValueError(f"'pred' must have shape [P, K, T, 2] (got {list(pred.shape)})")
    P, K, T, _ = pred.shape
    if K < 1 or T < 1:
        raise ValueError(f"'pred' needs K >= 1 modes and T >= 1 steps (got {list(pred.shape)})")
    if prob.shape != (P, K):
        raise ValueError(f"'prob' must have shape [P, K] = {[P, K]} (got {list(prob.shape)})")
    if target.shape != (P, T, 2):
        raise ValueError(f"'target' must have shape [P, T, 2] = {[P, T, 2]} (got {list(target.shape)})")
    if valid is None:
        valid = torch.ones(P, T, dtype=torch.bool, device=pred.device)
    else:
        if not isinstance(valid, Tensor):
            raise TypeError(f"'valid' must be a torch.Tensor (got {type(valid).__name__})")
        if valid.shape != (P, T):
            raise ValueError(f"'valid' must have shape [P, T] = {[P, T]} (got {list(valid.shape)})")
        if valid.dtype != torch.bool:
            raise TypeError(f"'valid' must be a bool tensor (got {valid.dtype})")
    _check_finite('pred', pred)
    _check_finite('prob', prob)
    # Targets may hold anything (e.g. NaN padding) where they are invalid.
    _check_finite('target', target[valid])
    if P > 0:
        if (prob < 0).any() or (prob > 1).any():
            raise ValueError("'prob' must lie in [0, 1]")
        total = prob.sum(dim=-1, dtype=torch.float64)
        worst = (total - 1).abs().max().item()
        if worst > prob_atol:
            raise ValueError(
                f"'prob' must sum to 1 over the K modes of each "
                f"agent (largest deviation {worst:.3g} > "
                f"prob_atol={prob_atol:g})"
            )
    return valid


def select_modes(pred: Tensor, prob: Tensor, k: int) -> tuple[Tensor, Tensor]:
    r"""The ``k`` most probable modes of each agent and their probabilities
    renormalised to sum to one (all modes when ``k >= K``).

    Args:
        pred (torch.Tensor): Trajectories ``[P, K, T, 2]``.
        prob (torch.Tensor): Probabilities ``[P, K]``.
        k (int): Number of modes to keep.

    Returns:
        ``(pred_k [P, k', T, 2], prob_k [P, k'])`` with ``k' = min(k, K)``.
    """
    if k < 1:
        raise ValueError(f"'k' must be >= 1 (got {k})")
    K = prob.size(1)
    if k >= K:
        return pred, prob
    # Stable sort keeps the lower mode index first among equal probabilities.
    order = torch.sort(prob, dim=1, descending=True, stable=True).indices[:, :k]
    pred_k = pred.gather(1, order[:, :, None, None].expand(-1, -1, *pred.shape[2:]))
    prob_k = prob.gather(1, order)
    prob_k = prob_k / prob_k.sum(dim=1, keepdim=True).clamp_min(1e-12)
    return pred_k, prob_k


def target_heading_from_trajectory(target: Tensor, valid: Tensor, min_motion: float = 0.01) -> Tensor:
    r"""Ground-truth heading at the horizon, as unit vectors ``[P, 2]``.

    The direction of the last displacement :math:`y_t - y_{t-1}` whose two
    steps are valid and whose length exceeds ``min_motion`` metres; the x-axis
    ``(1, 0)`` for agents without such a displacement.

    Args:
        target (torch.Tensor): Ground truth ``[P, T, 2]``.
        valid (torch.Tensor): Valid steps ``[P, T]`` (bool).
        min_motion (float, optional): Shortest displacement (m) that defines a
            heading. (default: :obj:`0.01`)
    """
    P, T, _ = target.shape
    heading = target.new_zeros(P, 2)
    heading[:, 0] = 1.0
    if T < 2 or P == 0:
        return heading
    delta = target[:, 1:] - target[:, :-1]
    delta = torch.where((valid[:, 1:] & valid[:, :-1])[..., None], delta, torch.zeros_like(delta))
    length = delta.norm(dim=-1)
    ok = length > min_motion
    # Index of the last usable step: argmax over (index + 1) * ok.
    steps = torch.arange(1, T, device=target.device)
    last = (steps * ok).argmax(dim=1)
    has = ok.any(dim=1)
    chosen = delta[torch.arange(P, device=target.device), last]
    chosen = chosen / length[torch.arange(P, device=target.device), last, None].clamp_min(1e-12)
    return torch.where(has[:, None], chosen, heading)


def forecast_errors(
    pred: Tensor,
    prob: Tensor,
    target: Tensor,
    valid: Optional[Tensor] = None,
    ks: Sequence[int] = (1, 6),
    miss_threshold: float = 2.0,
    along_cross_track: bool = False,
    target_heading: Optional[Tensor] = None,
    min_motion: float = 0.01,
    prob_atol: float = 1e-4,
) -> tuple[Dict[str, Tensor], Tensor]:
    r"""Per-agent metric values (``float64``) and the mask of evaluated agents.

    See the module docstring for the definitions; :class:`ForecastMetrics`
    sums these values. Arguments are those of :meth:`ForecastMetrics.update`
    and of the constructor.

    Returns:
        ``(values, evaluated)``: a dict mapping each metric name to a
        ``[P_eval]`` float64 tensor over the evaluated agents, and the boolean
        ``[P]`` mask of the agents that were evaluated (final step valid).
    """
    valid = _validate(pred, prob, target, valid, prob_atol)
    P, K, T, _ = pred.shape
    evaluated = valid[:, -1].clone() if P > 0 else valid.new_zeros(0)
    pred = pred[evaluated].double()
    prob = prob[evaluated].double()
    target = target[evaluated].double()
    valid = valid[evaluated]
    if along_cross_track:
        if target_heading is None:
            heading = target_heading_from_trajectory(target, valid, min_motion)
        else:
            if target_heading.shape != (P,):
                raise ValueError(f"'target_heading' must have shape [P] = {[P]} (got {list(target_heading.shape)})")
            _check_finite('target_heading', target_heading)
            yaw = target_heading[evaluated].double()
            heading = torch.stack([yaw.cos(), yaw.sin()], dim=-1)
    arange = torch.arange(pred.size(0), device=pred.device)
    steps = valid.sum(dim=1).to(torch.float64)  # >= 1: the last step is valid
    values: Dict[str, Tensor] = {}
    for k in ks:
        pred_k, prob_k = select_modes(pred, prob, k)
        dist = (pred_k - target[:, None]).norm(dim=-1)  # [P, k, T]
        fde = dist[..., -1]
        # where(), not a product: invalid targets may be NaN padding.
        ade = torch.where(valid[:, None], dist, torch.zeros_like(dist))
        ade = ade.sum(dim=-1) / steps[:, None]
        best = fde.argmin(dim=1)  # first minimum on ties, like numpy
        min_fde = fde[arange, best]
        brier = (1.0 - prob_k[arange, best]).square()
        values[f'minADE_{k}'] = ade[arange, best]
        values[f'minFDE_{k}'] = min_fde
        values[f'MR_{k}'] = (min_fde > miss_threshold).double()
        values[f'brier_minFDE_{k}'] = min_fde + brier
        if along_cross_track:
            err = pred_k[arange, best, -1] - target[:, -1]
            along = (err * heading).sum(-1)
            ate = along.abs()
            cte = (err[:, 0] * heading[:, 1] - err[:, 1] * heading[:, 0]).abs()
            values[f'minATE_{k}'] = ate
            values[f'minCTE_{k}'] = cte
            values[f'brier_minATE_{k}'] = ate + brier
            values[f'brier_minCTE_{k}'] = cte + brier
            values[f'signed_ATE_{k}'] = along
    return values, evaluated


class ForecastMetrics:
    r"""Accumulates minADE, minFDE, miss rate and brier-minFDE at several
    :math:`K` (and optionally along-/cross-track errors), Argoverse 2 style.

    The definitions are in the module docstring of :mod:`pyg_gorela.metrics`
    and in ``docs/metrics.md``. The state is a ``float64`` vector of summed
    per-agent values plus the number of evaluated agents, so merging batches
    (:meth:`update`), accumulators (:meth:`merge`) or processes
    (:meth:`sync`, an ``all_reduce`` sum) gives the exact dataset average.

    .. code-block:: python

        metrics = ForecastMetrics(ks=(1, 6))
        for batch in loader:
            fc = model(batch)
            metrics.update(fc.trajectories, fc.probabilities,
                           batch['agent'].y[fc.agent_index],
                           batch['agent'].y_valid[fc.agent_index])
        print(metrics.compute())   # sums over processes when dist is initialised

    Args:
        ks (Sequence[int], optional): The :math:`K` to report. A :math:`K`
            larger than the number of predicted modes uses all modes.
            (default: :obj:`(1, 6)`)
        miss_threshold (float, optional): Miss distance in metres.
            (default: :obj:`2.0`)
        along_cross_track (bool, optional): Also report ``minATE_K``,
            ``minCTE_K``, their Brier versions and ``signed_ATE_K``
            (highway scenes).
            (default: :obj:`False`)
        min_motion (float, optional): Shortest ground-truth displacement (m)
            that defines the heading for ATE/CTE. (default: :obj:`0.01`)
        prob_atol (float, optional): Tolerance on the probabilities' sum.
            (default: :obj:`1e-4`)
        dist_sync (bool, optional): Whether :meth:`compute` sums the state
            over processes when :mod:`torch.distributed` is initialised.
            (default: :obj:`True`)

    Shapes (of :meth:`update`):
        - **pred:** :math:`(P, K, T, 2)`
        - **prob:** :math:`(P, K)`, each row sums to 1
        - **target:** :math:`(P, T, 2)`
        - **valid:** :math:`(P, T)` bool, optional
        - **target_heading:** :math:`(P,)` radians, optional
    """

    def __init__(
        self,
        ks: Sequence[int] = (1, 6),
        miss_threshold: float = 2.0,
        along_cross_track: bool = False,
        min_motion: float = 0.01,
        prob_atol: float = 1e-4,
        dist_sync: bool = True,
    ) -> None:
        ks = tuple(int(k) for k in ks)
        if len(ks) == 0 or any(k < 1 for k in ks) or len(set(ks)) != len(ks):
            raise ValueError(f"'ks' must be distinct integers >= 1 (got {ks})")
        if not miss_threshold > 0:
            raise ValueError(f"'miss_threshold' must be > 0 (got {miss_threshold})")
        self.ks = ks
        self.miss_threshold = float(miss_threshold)
        self.along_cross_track = bool(along_cross_track)
        self.min_motion = float(min_motion)
        self.prob_atol = float(prob_atol)
        self.dist_sync = bool(dist_sync)
        names: List[str] = []
        for k in ks:
            names += [f'minADE_{k}', f'minFDE_{k}', f'MR_{k}', f'brier_minFDE_{k}']
            if along_cross_track:
                names += [f'minATE_{k}', f'minCTE_{k}', f'brier_minATE_{k}', f'brier_minCTE_{k}', f'signed_ATE_{k}']
        self.names: List[str] = names
        self.reset()

    def reset(self) -> None:
        r"""Clears the state."""
        device = getattr(self, 'sums', torch.zeros(0)).device
        self.sums = torch.zeros(len(self.names), dtype=torch.float64, device=device)
        self.count = torch.zeros((), dtype=torch.float64, device=device)

    def to(self, device: torch.device | str) -> 'ForecastMetrics':
        r"""Moves the state (e.g. to the GPU for NCCL)."""
        self.sums = self.sums.to(device)
        self.count = self.count.to(device)
        return self

    @torch.no_grad()
    def update(
        self,
        pred: Tensor,
        prob: Tensor,
        target: Tensor,
        valid: Optional[Tensor] = None,
        target_heading: Optional[Tensor] = None,
    ) -> None:
        r"""Adds the agents of one batch (see the class's Shapes)."""
        values, evaluated = forecast_errors(
            pred.detach(),
            prob.detach(),
            target.detach(),
            valid,
            self.ks,
            self.miss_threshold,
            self.along_cross_track,
            None if target_heading is None else target_heading.detach(),
            self.min_motion,
            self.prob_atol,
        )
        device = self.sums.device
        batch_sums = torch.stack([values[n].sum() for n in self.names])
        self.sums += batch_sums.to(device)
        self.count += float(evaluated.sum().item())

    def state(self) -> Tensor:
        r"""The state as one ``float64`` vector ``[len(names) + 1]``
        (sums, then count); a copy."""
        return torch.cat([self.sums, self.count.view(1)])

    def load_state(self, state: Tensor) -> None:
        r"""Replaces the state by a vector from :meth:`state`."""
        if state.shape != (len(self.names) + 1,):
            raise ValueError(f"'state' must have shape [{len(self.names) + 1}] (got {list(state.shape)})")
        state = state.to(self.sums.device, torch.float64)
        self.sums = state[:-1].clone()
        self.count = state[-1].clone()

    def merge(self, other: 'ForecastMetrics') -> None:
        r"""Adds another accumulator's state (same configuration) to this one."""
        if other.names != self.names or other.miss_threshold != self.miss_threshold:
            raise ValueError("'other' must be a ForecastMetrics with the same configuration")
        self.sums += other.sums.to(self.sums.device)
        self.count += other.count.to(self.count.device)

    def sync(self, process_group=None) -> Tensor:
        r"""The state summed over the processes of ``process_group`` (an
        ``all_reduce``) when :mod:`torch.distributed` is initialised, else
        the local state. The local state is left unchanged, so
        :meth:`update` can go on and :meth:`sync` can be called again."""
        state = self.state()
        dist = torch.distributed
        if not (dist.is_available() and dist.is_initialized()):
            return state
        device = state.device
        if 'nccl' in str(dist.get_backend(process_group)) and device.type != 'cuda':
            # NCCL reduces CUDA tensors only; the state may live on the CPU.
            state = state.to(torch.device('cuda', torch.cuda.current_device()))
        dist.all_reduce(state, op=dist.ReduceOp.SUM, group=process_group)
        return state.to(device)

    def compute(self, process_group=None) -> Dict[str, float]:
        r"""Dataset averages ``{name: value}``; sums over processes first when
        ``dist_sync`` and :mod:`torch.distributed` is initialised. Raises
        :class:`RuntimeError` when no agent has been evaluated."""
        state = self.sync(process_group) if self.dist_sync else self.state()
        count = state[-1].item()
        if count == 0:
            raise RuntimeError("ForecastMetrics.compute() called before any agent with a valid final step was added")
        means = (state[:-1] / count).tolist()
        out = dict(zip(self.names, means))
        out['num_agents'] = float(count)
        return out

    def __repr__(self) -> str:
        return (
            f'{self.__class__.__name__}(ks={self.ks}, '
            f'miss_threshold={self.miss_threshold}, '
            f'along_cross_track={self.along_cross_track})'
        )
