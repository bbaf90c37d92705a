r"""Training-time transforms of scene graphs: the paper's scale augmentation and agent sub-sampling.

Both work on one scene or on a batch of scenes (per-scene randomness through the ``batch`` vectors), so they
can run as a dataset ``transform`` or inside a training step on an already collated (and device-resident)
batch. Both take an optional :class:`torch.Generator`, so that a training loop can make them reproducible
from the step count (what :class:`pyg_gorela.training.ForecastingModule` does: a resumed run draws the same
augmentations as an uninterrupted one).
"""

from __future__ import annotations

import copy
import math
from typing import Optional, Tuple, Union

import torch
from torch import Tensor
from torch_geometric.data import HeteroData
from torch_geometric.transforms import BaseTransform

from pyg_gorela.data.lane_graph import LANE_FEATURE_NAMES
from pyg_gorela.data.scene_graph import agent_history_features, history_feature_columns, history_pair_pose_settings

__all__ = [
    "scale_scene",
    "RandomSceneScale",
    "sample_predicted_agents",
    "SamplePredictedAgents",
    "LANE_LENGTH_FEATURES",
    "LANE_INVERSE_LENGTH_FEATURES",
    "LANE_SPEED_FEATURES",
]

#: Columns of ``data['lane'].x`` measured in metres (multiplied by the scale factor).
LANE_LENGTH_FEATURES: Tuple[str, ...] = ("length", "width", "left_boundary_distance", "right_boundary_distance")
#: Columns in 1/m (divided by the factor).
LANE_INVERSE_LENGTH_FEATURES: Tuple[str, ...] = ("curvature",)
#: Columns in m/s (multiplied: time is not scaled, so speeds scale with distances).
LANE_SPEED_FEATURES: Tuple[str, ...] = ("speed_limit",)

_COL = {name: i for i, name in enumerate(LANE_FEATURE_NAMES)}


def _history_settings(data: HeteroData, freq_mode: Optional[str]) -> Tuple[int, str]:
    """``(num_freqs, freq_mode)`` the scene records for its history inputs, checked against ``freq_mode``."""
    recorded = history_pair_pose_settings(data)
    if freq_mode is not None and freq_mode != recorded[1]:
        raise ValueError(
            f"freq_mode={freq_mode!r} was given but the scene's history features were built with "
            f"freq_mode={recorded[1]!r}"
        )
    return recorded


def _per_node(factor: Tensor, store, num_graphs: int) -> Tensor:
    """The factor of each node of ``store`` (``[N]``)."""
    if factor.numel() == 1:
        return factor.reshape(1).expand(store.num_nodes)
    if "batch" not in store:
        raise ValueError(f"'factor' has {factor.numel()} values but the scene is not a batch")
    return factor[store.batch]


def scale_scene(data: HeteroData, factor: Union[float, Tensor], freq_mode: Optional[str] = None) -> HeteroData:
    r"""The scene with every metric quantity multiplied by ``factor`` (a uniform scaling of the world about
    the scene origin; time is not scaled, so speeds scale too).

    Scaled: ``lane.pose[:, :2]``, ``lane.length``, the metric columns of ``lane.x``
    (:obj:`LANE_LENGTH_FEATURES` and the speed limit; the curvature is divided), ``agent.pose[:, :2]``,
    ``agent.history_pose[..., :2]``, ``agent.size``, ``agent.velocity``, ``agent.y``,
    ``agent.goal_offset``, ``agent.lane_distance`` and ``data.origin``. The history inputs ``agent.x`` are
    recomputed with :func:`~pyg_gorela.data.agent_history_features`, with the PairPose settings the scene
    records (``data.history_num_freqs``, ``data.history_freq_mode``), from the scaled history poses, the
    scaled velocity (read back from ``agent.x``, where it is stored in each agent's own frame) and the
    scaled box. Yaws,
    graph topology, ``goal_node`` and the flags are unchanged: the result equals the scene built from the
    scaled map and tracks with every builder radius and spacing scaled alike (tested).

    Args:
        data (HeteroData): A scene or a batch of scenes.
        factor (float or torch.Tensor): One factor, or ``[num_graphs]`` factors (one per scene of a batch).
            Must be finite and > 0.
        freq_mode (str, optional): PairPose frequency mode the history inputs were built with, checked
            against the one the scene records (:obj:`None`: not checked). (default: :obj:`None`)

    Returns:
        A new :class:`~torch_geometric.data.HeteroData` (``data`` is not modified).
    """
    num_graphs = int(getattr(data, "num_graphs", 1) or 1)
    device = data["agent"].pose.device if "agent" in data.node_types else data["lane"].pose.device
    f = torch.as_tensor(factor, dtype=torch.float64, device=device).reshape(-1)
    if f.numel() not in (1, num_graphs):
        raise ValueError(f"'factor' must be one value or one per scene ({num_graphs}), got {f.numel()}")
    if not (torch.isfinite(f).all() and (f > 0).all()):
        raise ValueError(f"'factor' must be finite and > 0, got {f.tolist()}")
    out = copy.copy(data)

    if "lane" in data.node_types:
        lane, dst = data["lane"], out["lane"]
        fl = _per_node(f, lane, num_graphs)
        pose = lane.pose.clone()
        pose[:, :2] = (pose[:, :2].double() * fl[:, None]).to(pose.dtype)
        dst.pose = pose
        if "length" in lane:
            dst.length = (lane.length.double() * fl).to(lane.length.dtype)
        if "x" in lane:
            x = lane.x.double().clone()
            for name in LANE_LENGTH_FEATURES + LANE_SPEED_FEATURES:
                x[:, _COL[name]] *= fl
            for name in LANE_INVERSE_LENGTH_FEATURES:
                x[:, _COL[name]] /= fl
            dst.x = x.to(lane.x.dtype)

    if "agent" in data.node_types:
        agent, dst = data["agent"], out["agent"]
        fa = _per_node(f, agent, num_graphs)
        for key in ("y", "goal_offset", "size"):
            if key in agent:
                v = agent[key].double()
                shape = (-1,) + (1,) * (v.dim() - 1)
                dst[key] = (v * fa.view(shape)).to(agent[key].dtype)
        if "velocity" in agent:
            dst.velocity = (agent.velocity.double() * fa[:, None]).to(agent.velocity.dtype)
        if "lane_distance" in agent:
            dst.lane_distance = (agent.lane_distance.double() * fa).to(agent.lane_distance.dtype)
        pose = agent.pose.clone()
        pose[:, :2] = (pose[:, :2].double() * fa[:, None]).to(pose.dtype)
        dst.pose = pose
        hist = agent.history_pose.double().clone()
        hist[..., :2] *= fa[:, None, None]
        dst.history_pose = hist.to(agent.history_pose.dtype)
        if "x" in agent:
            x = agent.x
            n, mode = _history_settings(data, freq_mode)
            columns = history_feature_columns(n)
            observed = agent.history_observed.bool()
            v_local = x[..., columns["velocity"]].double()
            yaw = hist[..., 2]
            cos, sin = torch.cos(yaw), torch.sin(yaw)
            # back to the scene frame: v = R(yaw) v_local
            vel = torch.stack(
                [cos * v_local[..., 0] - sin * v_local[..., 1], sin * v_local[..., 0] + cos * v_local[..., 1]], dim=-1
            )
            size = dst.size.double() if "size" in agent else x[:, -1, columns["size"]].double()
            dst.x = agent_history_features(
                hist[..., :2], yaw, vel * fa[:, None, None], observed, size, num_freqs=n, freq_mode=mode
            ).to(x.dtype)

    if "origin" in data:
        origin = data.origin
        fo = f.expand(origin.size(0)) if f.numel() == 1 else f
        out.origin = (origin.double() * fo[:, None]).to(origin.dtype)
    return out


def _uniform(n: int, low: float, high: float, generator: Optional[torch.Generator]) -> Tensor:
    return low + (high - low) * torch.rand(n, generator=generator, dtype=torch.float64)


class RandomSceneScale(BaseTransform):
    r"""The scale augmentation of the GoRela paper's appendix: every scene is scaled by a factor drawn
    uniformly from ``[low, high]`` (see :func:`scale_scene`). A batch gets one factor per scene.

    Args:
        low (float, optional): Smallest factor. (default: :obj:`0.8`)
        high (float, optional): Largest factor. (default: :obj:`1.2`)
        freq_mode (str, optional): PairPose frequency mode of the history inputs (see
            :func:`scale_scene`: the scene's own record wins, a different one raises). (default: :obj:`None`)
        generator (torch.Generator, optional): Random source (CPU). (default: the global one)
    """

    def __init__(
        self,
        low: float = 0.8,
        high: float = 1.2,
        freq_mode: Optional[str] = None,
        generator: Optional[torch.Generator] = None,
    ) -> None:
        if not (math.isfinite(low) and math.isfinite(high) and 0 < low <= high):
            raise ValueError(f"'low' and 'high' must satisfy 0 < low <= high, got low={low}, high={high}")
        self.low, self.high, self.freq_mode, self.generator = float(low), float(high), freq_mode, generator

    def forward(self, data: HeteroData, generator: Optional[torch.Generator] = None) -> HeteroData:
        n = int(getattr(data, "num_graphs", 1) or 1)
        factor = _uniform(n, self.low, self.high, generator or self.generator)
        return scale_scene(data, factor, self.freq_mode)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(low={self.low}, high={self.high})"


def sample_predicted_agents(
    data: HeteroData, max_agents: int, generator: Optional[torch.Generator] = None
) -> HeteroData:
    r"""Keeps ``predict`` (and ``supervise``) on at most ``max_agents`` randomly chosen predicted agents of
    each scene. The graph is unchanged, every agent still takes part in the message passing; only the
    per-agent goal decoder, whose cost grows with (predicted agents x map nodes), runs for fewer agents.
    The loss over the kept agents is an unbiased estimate of the loss over all of them. A training-budget
    device, not in the paper (which decodes every agent).

    Args:
        data (HeteroData): A scene or a batch with ``data['agent'].predict``.
        max_agents (int): Predicted agents kept per scene (>= 1).
        generator (torch.Generator, optional): Random source (CPU). (default: the global one)
    """
    if isinstance(max_agents, bool) or not isinstance(max_agents, int) or max_agents < 1:
        raise ValueError(f"'max_agents' must be an integer >= 1, got {max_agents!r}")
    agent = data["agent"]
    predict = agent.predict.bool()
    num = predict.numel()
    batch = agent.batch if "batch" in agent else torch.zeros(num, dtype=torch.long, device=predict.device)
    key = torch.rand(num, generator=generator, dtype=torch.float64).to(predict.device)
    key = torch.where(predict, key, torch.full_like(key, 2.0))
    # sort by (scene, key): rank of each agent inside its scene
    order = torch.argsort(key, stable=True)
    order = order[torch.argsort(batch[order], stable=True)]
    counts = torch.bincount(batch, minlength=int(batch.max()) + 1 if num else 0)
    start = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(order)
    rank[order] = torch.arange(num, device=order.device) - start[batch[order]]
    keep = predict & (rank < max_agents)
    out = copy.copy(data)
    out["agent"].predict = keep
    if "supervise" in agent:
        out["agent"].supervise = agent.supervise & keep
    return out


class SamplePredictedAgents(BaseTransform):
    r"""Transform form of :func:`sample_predicted_agents`.

    Args:
        max_agents (int): Predicted agents kept per scene.
        generator (torch.Generator, optional): Random source. (default: the global one)
    """

    def __init__(self, max_agents: int, generator: Optional[torch.Generator] = None) -> None:
        if isinstance(max_agents, bool) or not isinstance(max_agents, int) or max_agents < 1:
            raise ValueError(f"'max_agents' must be an integer >= 1, got {max_agents!r}")
        self.max_agents, self.generator = max_agents, generator

    def forward(self, data: HeteroData, generator: Optional[torch.Generator] = None) -> HeteroData:
        return sample_predicted_agents(data, self.max_agents, generator or self.generator)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(max_agents={self.max_agents})"
