r"""The output contract of every forecaster in :mod:`pyg_gorela.models`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

__all__ = ['Forecast']


@dataclass
class Forecast:
    r"""Multi-modal trajectories of the predicted agents of a (batched) scene.

    Attributes:
        trajectories (torch.Tensor): ``[P, K, T_f, 2]`` float, scene frame
            (the map frame translated by ``-data.origin`` of the agent's
            scene), future steps ``1..T_f`` (the current step is excluded).
        probabilities (torch.Tensor): ``[P, K]``, each row sums to 1.
        agent_index (torch.Tensor): ``[P]`` int64, indices into
            ``data['agent']`` of the predicted agents, in order (usually
            ``data['agent'].predict.nonzero()``).
        batch (torch.Tensor, optional): ``[P]`` int64 scene of each predicted
            agent within a batch (``data['agent'].batch[agent_index]``);
            ``None`` for a single scene. (default: :obj:`None`)
    """

    trajectories: Tensor
    probabilities: Tensor
    agent_index: Tensor
    batch: Optional[Tensor] = None

    def __post_init__(self) -> None:
        traj, prob = self.trajectories, self.probabilities
        if traj.dim() != 4 or traj.size(-1) != 2:
            raise ValueError(f"'trajectories' must have shape [P, K, T_f, 2] (got {list(traj.shape)})")
        P, K = traj.shape[:2]
        if prob.shape != (P, K):
            raise ValueError(f"'probabilities' must have shape [P, K] = {[P, K]} (got {list(prob.shape)})")
        if self.agent_index.shape != (P,) or self.agent_index.dtype != torch.long:
            raise ValueError(
                f"'agent_index' must be an int64 tensor [P] = "
                f"{[P]} (got {self.agent_index.dtype} "
                f"{list(self.agent_index.shape)})"
            )
        if self.batch is not None and (self.batch.shape != (P,) or self.batch.dtype != torch.long):
            raise ValueError(
                f"'batch' must be an int64 tensor [P] = {[P]} (got {self.batch.dtype} {list(self.batch.shape)})"
            )

    @property
    def num_agents(self) -> int:
        return self.trajectories.size(0)

    @property
    def num_modes(self) -> int:
        return self.trajectories.size(1)

    @property
    def num_steps(self) -> int:
        return self.trajectories.size(2)

    def to_city(self, origin: Tensor) -> Tensor:
        r"""Trajectories in the map (city) frame, ``[P, K, T_f, 2]`` float64.

        Adds each agent's scene origin in ``float64`` (AV2 coordinates are
        kilometres from the map origin; ``float32`` would lose centimetres).

        Args:
            origin (torch.Tensor): ``data.origin``, ``[B, 2]`` float64, one row
                per scene, indexed by :attr:`batch` (row 0 for all agents when
                :attr:`batch` is ``None``).
        """
        if origin.dim() != 2 or origin.size(-1) != 2:
            raise ValueError(f"'origin' must have shape [B, 2] (got {list(origin.shape)})")
        batch = self.batch
        if batch is None:
            if origin.size(0) != 1:
                raise ValueError(
                    f"'origin' has {origin.size(0)} rows but the forecast has no 'batch' vector (one scene)"
                )
            batch = torch.zeros(self.num_agents, dtype=torch.long, device=origin.device)
        elif self.num_agents and int(batch.max()) >= origin.size(0):
            raise ValueError(f"'origin' has {origin.size(0)} rows but 'batch' refers to scene {int(batch.max())}")
        shift = origin.to(torch.float64)[batch.to(origin.device)]
        traj = self.trajectories.to(origin.device, torch.float64)
        return traj + shift[:, None, None, :]

    def split(self, data: HeteroData) -> List['Forecast']:
        r"""One forecast per scene of ``data``, the scene or batch this
        forecast was computed on, in batch order: scene ``i``'s predicted
        agents with :attr:`agent_index` counted within that scene (indices
        into ``data.get_example(i)['agent']``, what
        :func:`~pyg_gorela.viz.plot_scene` takes) and :attr:`batch`
        :obj:`None`. A scene without predicted agents gets an empty forecast.

        Raises a :class:`ValueError` when the forecast does not belong to
        ``data`` (its :attr:`batch` is not ``data['agent'].batch`` at its
        agents, or an agent index is out of range).
        """
        agent = data["agent"]
        num_agents = agent.num_nodes
        if self.num_agents and int(self.agent_index.max()) >= num_agents:
            raise ValueError(
                f"'agent_index' refers to agent {int(self.agent_index.max())} but 'data' has {num_agents} agents: "
                f"pass the scene or batch the forecast was computed on"
            )
        if "batch" not in agent:
            if self.batch is not None and self.num_agents and int(self.batch.max()) > 0:
                raise ValueError(
                    f"the forecast is of a batch (scenes up to {int(self.batch.max())}) but 'data' is one scene: "
                    f"pass the batch it was computed on"
                )
            return [Forecast(self.trajectories, self.probabilities, self.agent_index, None)]
        scene = agent.batch.to(self.agent_index.device)[self.agent_index]
        if self.batch is None or not torch.equal(self.batch.to(scene.device), scene):
            raise ValueError(
                "the forecast's 'batch' is not data['agent'].batch at its agents: pass the batch it was computed on"
            )
        # index of the first agent of every scene
        per_scene = torch.bincount(agent.batch, minlength=getattr(data, "num_graphs", 0) or 0)
        num_scenes = per_scene.numel()
        offset = (per_scene.cumsum(0) - per_scene).to(scene.device)
        order = torch.argsort(scene, stable=True)
        counts = torch.bincount(scene, minlength=num_scenes).tolist()
        return [
            Forecast(self.trajectories[rows], self.probabilities[rows], self.agent_index[rows] - offset[i], None)
            for i, rows in enumerate(order.split(counts))
        ]

    def to(self, device: torch.device | str) -> 'Forecast':
        r"""A copy with every tensor on ``device``."""
        return Forecast(
            self.trajectories.to(device),
            self.probabilities.to(device),
            self.agent_index.to(device),
            None if self.batch is None else self.batch.to(device),
        )

    def __repr__(self) -> str:
        return f'{self.__class__.__name__}(agents={self.num_agents}, modes={self.num_modes}, steps={self.num_steps})'
