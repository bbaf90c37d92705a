"""Pair-wise relative positional encoding (PairPose), Sec. III of GoRela."""

from typing import Literal, Optional, Tuple, Union, get_args

import torch
from torch import Tensor
from torch_geometric.nn import MLP

from pyg_gorela.nn.validation import check_edge_index, check_poses

FreqMode = Literal["inverse", "paper"]
Displacement = Literal["polar", "polar+cartesian"]
DISPLACEMENTS = get_args(Displacement)


def pair_pose_dim(num_freqs: int = 16, displacement: Displacement = "polar") -> int:
    r"""Width of :func:`pair_pose_features`: :math:`4 + 2N`, or :math:`4 + 6N`
    with ``displacement="polar+cartesian"``."""
    _check_displacement(displacement)
    return 4 + (6 if displacement == "polar+cartesian" else 2) * num_freqs


def _check_displacement(displacement: str) -> None:
    if displacement not in DISPLACEMENTS:
        raise ValueError(f"displacement must be one of {DISPLACEMENTS}, got {displacement!r}")


def pair_pose_frequencies(
    num_freqs: int = 16,
    freq_mode: FreqMode = "inverse",
    dtype: torch.dtype = torch.float32,
    device: Optional[torch.device] = None,
) -> Tensor:
    r"""Angular frequencies :math:`\omega_n`, :math:`n = 1, \dots, N`, of the
    distance encoding.

    * ``"inverse"`` (default): :math:`\omega_n = \exp(-4n/N)` rad/m, i.e.
      wavelengths from :math:`2\pi e^{4/N}` (8.1 m for :math:`N = 16`) up to
      :math:`2\pi e^4` (343 m), the "handful of metres to hundreds of metres"
      the paper aims at, with Vaswani et al.'s division.
    * ``"paper"``: the paper's literal :math:`\omega_n = \exp(4n/N)`, i.e.
      wavelengths from 4.9 m down to 0.11 m: every distance above 5 m
      aliases, and float32 rounding of :math:`d` is amplified up to 55 rad/m.
    """
    if num_freqs < 1:
        raise ValueError(f"num_freqs must be >= 1, got {num_freqs}")
    n = torch.arange(1, num_freqs + 1, dtype=dtype, device=device)
    if freq_mode == "inverse":
        return torch.exp(-4.0 * n / num_freqs)
    if freq_mode == "paper":
        return torch.exp(4.0 * n / num_freqs)
    raise ValueError(f"freq_mode must be 'inverse' or 'paper', got {freq_mode!r}")


def pair_pose_features(
    pose_src: Tensor,
    pose_dst: Tensor,
    num_freqs: int = 16,
    freq_mode: FreqMode = "inverse",
    displacement: Displacement = "polar",
) -> Tensor:
    r"""The viewpoint-invariant geometry :math:`\mathbf{g}_{i \to j}` of
    edges :math:`i \to j` from `"GoRela: Go Relative for Viewpoint-Invariant
    Motion Forecasting" <https://arxiv.org/abs/2211.02545>`_:

    .. math::
        \mathbf{g}_{i \to j} = [\sin\alpha, \cos\alpha, \sin\beta, \cos\beta]
        \oplus [\sin(d\,\omega_n)]_{n=1}^N \oplus [\cos(d\,\omega_n)]_{n=1}^N

    with :math:`\alpha = \psi_j - \psi_i` the heading difference
    (:math:`\sin\alpha = \mathbf{h}_i \times \mathbf{h}_j`),
    :math:`\mathbf{v} = \mathbf{c}_i - \mathbf{c}_j`, :math:`d = \|\mathbf{v}\|`
    and :math:`\beta` the angle from :math:`\mathbf{h}_j` to :math:`\mathbf{v}`
    (:math:`\sin\beta = \mathbf{v} \times \mathbf{h}_j / d`,
    :math:`\cos\beta = \mathbf{v} \cdot \mathbf{h}_j / d`). Coincident
    centroids (:math:`d = 0`) give :math:`\sin\beta = 0, \cos\beta = 1` with
    finite gradients. Frequencies :math:`\omega_n` are described in
    :func:`pair_pose_frequencies`.

    With ``displacement="polar+cartesian"`` (not in the paper) the
    displacement's components in :math:`j`'s frame, longitudinal
    :math:`u = \mathbf{v} \cdot \mathbf{h}_j` and lateral
    :math:`w = \mathbf{v} \times \mathbf{h}_j`, are appended with the same
    frequencies:

    .. math::
        \oplus [\sin(u\,\omega_n)]_n \oplus [\sin(w\,\omega_n)]_n
        \oplus [\cos(u\,\omega_n)]_n \oplus [\cos(w\,\omega_n)]_n

    The polar form sees a lane 3.7 m to the side and 100 m ahead only as
    :math:`\beta \approx 2^\circ`; the lateral term :math:`w` gives that offset
    in metres at any range. Both terms are in :math:`j`'s frame, so the
    features stay invariant to rotations and translations of the scene.

    Args:
        pose_src (torch.Tensor): Source poses :math:`(x, y, \psi)` per edge,
            shape :obj:`[E, 3]`.
        pose_dst (torch.Tensor): Target poses per edge, shape :obj:`[E, 3]`.
        num_freqs (int, optional): Number of frequencies :math:`N`.
            (default: :obj:`16`)
        freq_mode (str, optional): :obj:`"inverse"` or :obj:`"paper"`.
            (default: :obj:`"inverse"`)
        displacement (str, optional): :obj:`"polar"` (the paper's
            :math:`\beta` and :math:`d`) or :obj:`"polar+cartesian"`.
            (default: :obj:`"polar"`)

    Shapes:
        - **input:** :math:`(|\mathcal{E}|, 3)`, :math:`(|\mathcal{E}|, 3)`
        - **output:** :math:`(|\mathcal{E}|, 4 + 2N)`, or
          :math:`(|\mathcal{E}|, 4 + 6N)` with ``"polar+cartesian"``
    """
    _check_displacement(displacement)
    check_poses(pose_src, "pose_src")
    check_poses(pose_dst, "pose_dst")
    if pose_src.shape[0] != pose_dst.shape[0]:
        raise ValueError(
            f"pose_src and pose_dst must hold one pose per edge, got {pose_src.shape[0]} and {pose_dst.shape[0]} rows"
        )
    return _features_of_checked(pose_src, pose_dst, num_freqs, freq_mode, displacement)


def _features_of_checked(
    pose_src: Tensor, pose_dst: Tensor, num_freqs: int, freq_mode: FreqMode, displacement: Displacement = "polar"
) -> Tensor:
    """:func:`pair_pose_features` of poses gathered from checked node poses
    (the layers check those once, not the per-edge copies)."""
    # Differences first: heading terms stay exact for yaws far outside
    # [-pi, pi] and for large absolute coordinates.
    alpha = pose_dst[:, 2] - pose_src[:, 2]
    v = pose_src[:, :2] - pose_dst[:, :2]
    cos_j, sin_j = torch.cos(pose_dst[:, 2]), torch.sin(pose_dst[:, 2])
    cross = v[:, 0] * sin_j - v[:, 1] * cos_j
    dot = v[:, 0] * cos_j + v[:, 1] * sin_j
    sq = v.pow(2).sum(dim=-1)
    nonzero = sq > 0
    # sqrt has an infinite derivative at 0: only take it where d > 0.
    dist = torch.where(nonzero, torch.sqrt(torch.where(nonzero, sq, 1.0)), 0.0)
    safe = torch.where(nonzero, dist, 1.0)
    sin_beta = torch.where(nonzero, cross / safe, 0.0)
    cos_beta = torch.where(nonzero, dot / safe, 1.0)
    freqs = pair_pose_frequencies(num_freqs, freq_mode, pose_src.dtype, pose_src.device)
    phase = dist.unsqueeze(-1) * freqs
    parts = [
        torch.stack([torch.sin(alpha), torch.cos(alpha), sin_beta, cos_beta], dim=-1),
        torch.sin(phase),
        torch.cos(phase),
    ]
    if displacement == "polar+cartesian":
        # [E, 2, N] of (dot, cross) x frequencies, flattened as [u terms, w terms]
        frame_phase = torch.stack([dot, cross], dim=-1).unsqueeze(-1) * freqs
        parts += [torch.sin(frame_phase).flatten(1), torch.cos(frame_phase).flatten(1)]
    return torch.cat(parts, dim=-1)


class PairPose(torch.nn.Module):
    r"""The learned pair-wise relative positional encoding (Eq. 1) from
    `"GoRela: Go Relative for Viewpoint-Invariant Motion Forecasting"
    <https://arxiv.org/abs/2211.02545>`_:

    .. math::
        \mathbf{e}_{i \to j} = \mathrm{MLP}(\mathbf{g}_{i \to j})

    where :math:`\mathbf{g}_{i \to j}` are the invariant features of
    :func:`pair_pose_features`, computed per edge from the poses of its two
    ends: the layer works on homogeneous graphs and on bipartite
    ``(pose_src, pose_dst)`` pairs alike. Its output is invariant to any
    rotation and translation applied to all poses.

    The geometry is computed in the dtype of the poses (float64 poses, as
    :func:`~pyg_gorela.data.build_lane_graph` gives in the map frame, keep
    their precision; a float32 and a float64 side are promoted to float64)
    and the MLP in the layer's own dtype, which is the output's.

    The layer maps node poses to edge embeddings, so it is a plain module,
    not a :class:`~torch_geometric.nn.conv.MessagePassing` layer:
    :func:`torch_geometric.nn.to_hetero` then treats it as an edge-level
    operation and gives each relation its own copy, whose output is that
    relation's edge attributes (a message passing layer's outputs would be
    combined per destination node type instead).

    Args:
        out_channels (int): Size of each output edge embedding.
        num_freqs (int, optional): Number of distance frequencies :math:`N`.
            (default: :obj:`16`)
        hidden_channels (int, optional): Width of the MLP's hidden layers;
            :obj:`None` uses :obj:`out_channels`. (default: :obj:`None`)
        num_layers (int, optional): Number of MLP layers. (default: :obj:`2`)
        freq_mode (str, optional): :obj:`"inverse"` (wavelengths 8 m to
            343 m) or the literal :obj:`"paper"` form, see
            :func:`pair_pose_frequencies`. (default: :obj:`"inverse"`)
        act (str, optional): MLP activation. (default: :obj:`"relu"`)
        displacement (str, optional): :obj:`"polar"` (the paper) or
            :obj:`"polar+cartesian"`, which adds Fourier terms of the
            displacement's longitudinal and lateral components in the
            target's frame, see :func:`pair_pose_features`.
            (default: :obj:`"polar"`)

    Shapes:
        - **input:**
          poses :math:`(|\mathcal{V}|, 3)` or
          :math:`((|\mathcal{V}_s|, 3), (|\mathcal{V}_t|, 3))` if bipartite,
          edge indices :math:`(2, |\mathcal{E}|)`
        - **output:** edge embeddings :math:`(|\mathcal{E}|, F_{out})`
    """

    def __init__(
        self,
        out_channels: int,
        num_freqs: int = 16,
        hidden_channels: Optional[int] = None,
        num_layers: int = 2,
        freq_mode: FreqMode = "inverse",
        act: str = "relu",
        displacement: Displacement = "polar",
    ):
        super().__init__()
        pair_pose_frequencies(num_freqs, freq_mode)  # validates both
        _check_displacement(displacement)
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        self.out_channels = out_channels
        self.num_freqs = num_freqs
        self.freq_mode = freq_mode
        self.displacement = displacement
        hidden = hidden_channels or out_channels
        channels = [pair_pose_dim(num_freqs, displacement)]
        channels += [hidden] * (num_layers - 1) + [out_channels]
        self.mlp = MLP(channels, act=act, norm=None, plain_last=True)
        if isinstance(self.mlp.act, torch.nn.ReLU):
            # in place on the linear layer's fresh output (its backward does
            # not need it): one [E, hidden] buffer less per call
            self.mlp.act.inplace = True

    def reset_parameters(self):
        self.mlp.reset_parameters()

    def forward(self, pose: Union[Tensor, Tuple[Tensor, Tensor]], edge_index: Tensor) -> Tensor:
        if isinstance(pose, Tensor):
            pose = (pose, pose)
        pose_src, pose_dst = pose
        check_poses(pose_src, "pose_src")
        check_poses(pose_dst, "pose_dst")
        check_edge_index(edge_index, pose_src.size(0), pose_dst.size(0))
        dtype = torch.promote_types(pose_src.dtype, pose_dst.dtype)
        # PyG's x_j (row 0) is the source node i of the paper, x_i the target j.
        feats = _features_of_checked(
            pose_src.to(dtype).index_select(0, edge_index[0]),
            pose_dst.to(dtype).index_select(0, edge_index[1]),
            self.num_freqs,
            self.freq_mode,
            self.displacement,
        )
        return self.mlp(feats.to(self.mlp.lins[0].weight.dtype))

    def __repr__(self) -> str:
        extra = f", displacement='{self.displacement}'" if self.displacement != "polar" else ""
        return (
            f"{self.__class__.__name__}({self.out_channels}, num_freqs={self.num_freqs}, "
            f"freq_mode='{self.freq_mode}'{extra})"
        )
