r"""The reusable layers: :class:`PairPose` and the HMP layers."""

from pyg_gorela.nn.hetero_pair_pose import HeteroPairPose
from pyg_gorela.nn.hmp import HeteroHMP, HMPConv, HMPUpdate
from pyg_gorela.nn.pair_pose import (
    PairPose,
    pair_pose_dim,
    pair_pose_features,
    pair_pose_frequencies,
)
from pyg_gorela.nn.scatter_max import scatter_max

__all__ = [
    "PairPose",
    "HeteroPairPose",
    "pair_pose_features",
    "pair_pose_dim",
    "pair_pose_frequencies",
    "HMPConv",
    "HeteroHMP",
    "HMPUpdate",
    "scatter_max",
]
