"""The frame of GoRela's inputs: relative to each node (the paper) or global (ablation M4)."""

import weakref
from typing import Optional, Tuple

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

from pyg_gorela.data.lane_graph import LANE_FEATURE_DIM
from pyg_gorela.data.scene_graph import history_feature_dim, history_pair_pose_settings
from pyg_gorela.nn import HeteroPairPose

# Global-frame inputs of the non-invariant M4 ablation (positions in units of
# GLOBAL_SCALE metres).
GLOBAL_SCALE = 100.0
GLOBAL_POSE_DIM = 4  # x, y, cos(yaw), sin(yaw)
GLOBAL_HISTORY_DIM = GLOBAL_POSE_DIM + 2 + 2 + 1  # + step, box, observed


def history_width_matches(history: Tensor, num_freqs: int) -> bool:
    r"""Whether ``history`` (``data['agent'].x``) is ``[A, T_h, history_feature_dim(num_freqs)]``."""
    return history.dim() == 3 and history.size(-1) == history_feature_dim(num_freqs)


def check_history_settings(
    data: HeteroData, num_freqs: int, freq_mode: str, recorded: Optional[Tuple[int, str]] = None
) -> None:
    r"""Checks the history inputs ``data['agent'].x`` against a model's ``num_freqs`` and ``freq_mode``.

    Args:
        data (HeteroData): A scene or a batch of scenes.
        num_freqs (int): The model's PairPose frequencies.
        freq_mode (str): The model's PairPose frequency mode.
        recorded (tuple, optional): The scene's recorded settings, if already read
            (:func:`~pyg_gorela.data.history_pair_pose_settings`).

    Raises:
        ValueError: the scene records history PairPose settings (``data.history_num_freqs``,
            ``data.history_freq_mode``) other than the model's (the message names both) or none, or ``x`` is
            not ``[A, T_h, history_feature_dim(num_freqs)]``.
    """
    if recorded is None:
        recorded = history_pair_pose_settings(data)
    history = data["agent"].x
    shape_error = None
    if not history_width_matches(history, num_freqs):
        shape_error = (
            f"data['agent'].x has shape {list(history.shape)} but "
            f"this GoRela (num_freqs={num_freqs}) expects "
            f"[A, T_h, {history_feature_dim(num_freqs)}]"
        )
    if recorded != (num_freqs, freq_mode):
        detail = f" ({shape_error})" if shape_error else ""
        raise ValueError(
            f"the scene's history features were built with "
            f"num_freqs={recorded[0]}, freq_mode={recorded[1]!r} but "
            f"this GoRela has num_freqs={num_freqs}, freq_mode={freq_mode!r}"
            f"{detail}: build the scenes with the model's settings"
        )
    if shape_error:
        raise ValueError(f"{shape_error}: build the scenes with the model's num_freqs")


class RelativeInputs:
    r"""GoRela's viewpoint-invariant inputs (Sec. IV): the lane features and the history PairPose inputs
    ``data['agent'].x`` as :func:`~pyg_gorela.data.build_scene_graph` stores them, every relation's geometry as
    :class:`~pyg_gorela.nn.HeteroPairPose` edge attributes, and predictions in each agent's (and goals in each
    lane node's) own frame.

    Args:
        num_freqs (int): PairPose frequencies (of the edges and of ``data['agent'].x``).
        freq_mode (str): PairPose frequency mode.
        displacement (str): The edges' PairPose displacement terms, ``"polar"`` (the paper) or
            ``"polar+cartesian"`` (see :func:`~pyg_gorela.nn.pair_pose_features`); the history inputs are
            always the paper's. (default: ``"polar"``)
    """

    def __init__(self, num_freqs: int, freq_mode: str, displacement: str = "polar"):
        self.num_freqs = num_freqs
        self.freq_mode = freq_mode
        self.displacement = displacement
        self.lane_channels = LANE_FEATURE_DIM
        self.history_channels = history_feature_dim(num_freqs)
        # the recorded settings of the last batch checked: a batch stores them as a tensor, whose read-back
        # is done once per batch object
        self._last_recorded = None

    def edge_dim(self, channels: int) -> Optional[int]:
        return channels

    def pair_pose(self, channels: int, edge_types) -> Optional[HeteroPairPose]:
        return HeteroPairPose(
            channels, edge_types, self.num_freqs, freq_mode=self.freq_mode, displacement=self.displacement
        )

    def lane_features(self, lane, dtype: torch.dtype) -> Tensor:
        return lane.x.to(dtype)

    def history_features(self, data: HeteroData) -> Tensor:
        self._check_history(data)
        return data["agent"].x

    # reads the scene's recorded settings back: compiled code calls it eagerly
    @torch.compiler.disable
    def _check_history(self, data: HeteroData) -> None:
        check_history_settings(data, self.num_freqs, self.freq_mode, self._recorded_settings(data))

    def frames(self, pose: Tensor) -> Tensor:
        """Prediction frames: the poses themselves."""
        return pose

    def _recorded_settings(self, data: HeteroData) -> Tuple[int, str]:
        value = data["history_num_freqs"] if "history_num_freqs" in data else None
        if not torch.is_tensor(value):
            return history_pair_pose_settings(data)
        last = self._last_recorded
        if last is not None and last[0]() is value:
            return last[1]
        recorded = history_pair_pose_settings(data)
        self._last_recorded = (weakref.ref(value), recorded)
        return recorded

    def __getstate__(self):
        return {**self.__dict__, "_last_recorded": None}  # a weak reference does not pickle

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(num_freqs={self.num_freqs}, freq_mode={self.freq_mode!r}, "
            f"displacement={self.displacement!r})"
        )


class GlobalFrameInputs:
    r"""The inputs of ablation M4 (not viewpoint invariant): lane and history poses as node features in the
    scene's frame (positions in units of :obj:`GLOBAL_SCALE` metres, yaw as cosine and sine), no edge
    attributes, and predictions in axis-aligned frames at the agents' (and lane nodes') positions."""

    lane_channels = LANE_FEATURE_DIM + GLOBAL_POSE_DIM
    history_channels = GLOBAL_HISTORY_DIM

    def edge_dim(self, channels: int) -> Optional[int]:
        return None

    def pair_pose(self, channels: int, edge_types) -> Optional[HeteroPairPose]:
        return None

    def lane_features(self, lane, dtype: torch.dtype) -> Tensor:
        x = lane.x.to(dtype)
        return torch.cat([x, _global_pose_features(lane.pose.to(x.dtype))], -1)

    def history_features(self, data: HeteroData) -> Tensor:
        agent = data["agent"]
        pose = agent.history_pose
        step = torch.diff(pose[..., :2], dim=1, prepend=pose[:, :1, :2])
        observed = agent.history_observed.to(pose.dtype).unsqueeze(-1)
        size = agent.size.unsqueeze(1).expand(-1, pose.size(1), -1)
        return torch.cat([_global_pose_features(pose), step, size, observed], -1) * observed

    def frames(self, pose: Tensor) -> Tensor:
        """Prediction frames: axis-aligned at the poses' positions."""
        return torch.cat([pose[:, :2], torch.zeros_like(pose[:, 2:])], -1)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}()"


def _global_pose_features(pose: Tensor) -> Tensor:
    return torch.cat([pose[..., :2] / GLOBAL_SCALE, torch.cos(pose[..., 2:]), torch.sin(pose[..., 2:])], dim=-1)
