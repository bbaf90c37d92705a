r"""Constant-velocity (and constant-yaw-rate) kinematic baselines."""

from __future__ import annotations

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

from pyg_gorela.geometry import wrap_angle
from pyg_gorela.models.forecast import Forecast

__all__ = ['ConstantVelocity', 'last_two_observed', 'finite_difference_velocity']


def last_two_observed(observed: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    r"""Indices of the last and second-to-last observed history steps.

    Args:
        observed (torch.Tensor): ``[A, T_h]`` bool.

    Returns:
        ``(last [A], prev [A], has_two [A] bool)``; ``prev == last`` where an
        agent has fewer than two observed steps (``last`` is the final step
        when none is observed).
    """
    A, T = observed.shape
    steps = torch.arange(1, T + 1, device=observed.device)
    ranked = steps * observed  # 0 where unobserved
    last = ranked.argmax(dim=1)
    earlier = ranked.masked_fill(steps - 1 >= last[:, None], 0)
    prev = earlier.argmax(dim=1)
    has_last = observed.any(dim=1)
    has_two = has_last & (earlier.max(dim=1).values > 0)
    last = torch.where(has_last, last, torch.full_like(last, T - 1))
    prev = torch.where(has_two, prev, last)
    return last, prev, has_two


def finite_difference_velocity(hist: Tensor, observed: Tensor, history_dt: float) -> Tensor:
    r"""The velocity of the last two observed history poses,
    :math:`v = (c_{t_1} - c_{t_0}) / ((t_1 - t_0)\,\Delta t_h)` (zero where
    fewer than two steps are observed).

    Args:
        hist (torch.Tensor): History poses ``[A, T_h, 3]``.
        observed (torch.Tensor): ``[A, T_h]`` bool.
        history_dt (float): :math:`\Delta t_h` in seconds.

    Returns:
        ``[A, 2]`` in the dtype of ``hist``.
    """
    last, prev, has_two = last_two_observed(observed)
    arange = torch.arange(hist.size(0), device=hist.device)
    gap = ((last - prev).clamp_min(1) * history_dt).to(hist.dtype)
    vel = (hist[arange, last, :2] - hist[arange, prev, :2]) / gap[:, None]
    return torch.where(has_two[:, None], vel, torch.zeros_like(vel))


class ConstantVelocity(torch.nn.Module):
    r"""Extrapolates each predicted agent's current pose at its last observed
    velocity (one mode, probability 1).

    The velocity is the finite difference of the last two observed history
    poses, :math:`v = (c_{t_1} - c_{t_0}) / ((t_1 - t_0)\,\Delta t_h)`; zero when
    fewer than two history steps are observed. Waypoint :math:`n = 1..T_f` is
    :math:`c_0 + v\, n\, \Delta t_f` from the current position
    :math:`c_0` = ``data['agent'].pose[:, :2]``.

    With ``yaw_rate=True`` (constant turn rate and velocity, CTRV) the agent
    turns at the yaw rate of the same two poses,
    :math:`\omega = \mathrm{wrap}(\psi_{t_1} - \psi_{t_0}) / \Delta` with
    :math:`\Delta = (t_1 - t_0)\,\Delta t_h`, and moves along the arc
    :math:`c_0 + \frac{s}{\omega}(\sin(\theta + \omega t) - \sin\theta,\;
    \cos\theta - \cos(\theta + \omega t))`. The finite difference
    :math:`v` is a chord of that arc, so the motion heading is
    :math:`\theta = \mathrm{atan2}(v) + h` and the speed
    :math:`s = |v|\, h / \sin h` with :math:`h = \omega\Delta / 2` (exact
    when the history itself is a CTRV arc). The heading comes from the
    motion, not from :math:`\psi`, so pedestrians whose box yaw differs from
    their walking direction keep walking; only the *change* of :math:`\psi`
    is used. For :math:`|\omega| < 10^{-6}` this is the straight line.

    Args:
        num_future_steps (int, optional): :math:`T_f`. (default: :obj:`60`)
        future_dt (float, optional): :math:`\Delta t_f` in seconds.
            (default: :obj:`0.1`)
        history_dt (float, optional): :math:`\Delta t_h` in seconds.
            (default: :obj:`0.1`)
        yaw_rate (bool, optional): Constant yaw rate instead of a straight
            line. (default: :obj:`False`)
    """

    def __init__(
        self, num_future_steps: int = 60, future_dt: float = 0.1, history_dt: float = 0.1, yaw_rate: bool = False
    ) -> None:
        super().__init__()
        if num_future_steps < 1:
            raise ValueError(f"'num_future_steps' must be >= 1 (got {num_future_steps})")
        if not future_dt > 0 or not history_dt > 0:
            raise ValueError(f"'future_dt' and 'history_dt' must be > 0 (got {future_dt}, {history_dt})")
        self.num_future_steps = int(num_future_steps)
        self.future_dt = float(future_dt)
        self.history_dt = float(history_dt)
        self.yaw_rate = bool(yaw_rate)

    def forward(self, data: HeteroData) -> Forecast:
        r"""
        Args:
            data (torch_geometric.data.HeteroData): A scene or a batch with
                ``data['agent'].history_pose [A, T_h, 3]``,
                ``history_observed [A, T_h]``, ``pose [A, 3]``,
                ``predict [A]`` and, for a batch, ``batch [A]``.

        Returns:
            The trajectories ``[P, 1, T_f, 2]`` (scene frame, probability 1)
            of the ``P`` predicted agents.
        """
        agent = data['agent']
        for key in ('history_pose', 'history_observed', 'pose', 'predict'):
            if key not in agent:
                raise ValueError(f"data['agent'] has no '{key}' (needed by {self.__class__.__name__})")
        hist, observed = agent.history_pose, agent.history_observed
        if hist.dim() != 3 or hist.size(-1) != 3 or observed.shape != hist.shape[:2]:
            raise ValueError(
                f"'history_pose' must be [A, T_h, 3] and "
                f"'history_observed' [A, T_h] (got "
                f"{list(hist.shape)}, {list(observed.shape)})"
            )
        agent_index = agent.predict.nonzero().view(-1)
        hist = hist[agent_index]
        observed = observed[agent_index].bool()
        pose = agent.pose[agent_index]
        P = agent_index.numel()

        last, prev, has_two = last_two_observed(observed)
        arange = torch.arange(P, device=hist.device)
        gap = ((last - prev).clamp_min(1) * self.history_dt).to(hist.dtype)
        p1, p0 = hist[arange, last], hist[arange, prev]
        vel = finite_difference_velocity(hist, observed, self.history_dt)

        t = torch.arange(1, self.num_future_steps + 1, device=hist.device, dtype=hist.dtype) * self.future_dt  # [T_f]
        if not self.yaw_rate:
            traj = pose[:, None, :2] + vel[:, None] * t[None, :, None]
        else:
            omega = wrap_angle(p1[:, 2] - p0[:, 2]) / gap
            omega = torch.where(has_two, omega, torch.zeros_like(omega))
            # The finite difference is a chord of the arc: its direction lags
            # the current heading by half the turned angle and it is shorter
            # than the arc by sin(h) / h. Undo both (exact on a CTRV history).
            half = 0.5 * omega * gap
            chord = torch.where(half.abs() >= 1e-6, half / half.sin(), torch.ones_like(half))
            speed = vel.norm(dim=-1) * chord
            theta = torch.atan2(vel[:, 1], vel[:, 0]) + half
            turning = omega.abs() >= 1e-6
            safe = torch.where(turning, omega, torch.ones_like(omega))
            angle = theta[:, None] + omega[:, None] * t[None]
            arc = torch.stack(
                [
                    (angle.sin() - theta.sin()[:, None]) / safe[:, None],
                    (theta.cos()[:, None] - angle.cos()) / safe[:, None],
                ],
                dim=-1,
            )
            line = torch.stack([theta.cos(), theta.sin()], dim=-1)[:, None] * t[None, :, None]
            unit = torch.where(turning[:, None, None], arc, line)
            traj = pose[:, None, :2] + speed[:, None, None] * unit

        batch = agent.batch[agent_index] if 'batch' in agent else None
        return Forecast(
            trajectories=traj[:, None], probabilities=traj.new_ones(P, 1), agent_index=agent_index, batch=batch
        )

    def __repr__(self) -> str:
        return (
            f'{self.__class__.__name__}(num_future_steps='
            f'{self.num_future_steps}, future_dt={self.future_dt}, '
            f'yaw_rate={self.yaw_rate})'
        )
