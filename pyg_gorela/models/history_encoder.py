"""GoRela's agent history encoder: a residual 1D CNN followed by a GRU."""

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.nn import GRU, Conv1d, GroupNorm, Module, ModuleList


def _conv(x: Tensor, conv: Conv1d) -> Tensor:
    r"""``conv`` over the time axis of ``x`` ``[A, C, 1, T]`` in channels-last
    memory (time-major, ``[A, T, C]`` underneath). A 1D convolution would
    copy its input to ``[A, C, T]`` first; this way oneDNN, GroupNorm and the
    GRU all read the layout the previous op wrote."""
    return F.conv2d(x, conv.weight.unsqueeze(2), conv.bias, stride=(1, conv.stride[0]), padding=(0, conv.padding[0]))


def _strided_pointwise(x: Tensor, conv: Conv1d) -> Tensor:
    r"""A 1x1 ``conv`` with a stride, on ``x`` ``[A, C, 1, T]`` in
    channels-last memory: every ``stride``-th step times the weight, one
    GEMM. Not oneDNN: its weight gradient of this case (2 threads, odd batch,
    4 or 8 channels, e.g. 7 x 8 x 1 x 50) writes outside its buffer and
    corrupts the heap (torch 2.13.0), which
    ``tests/models/test_history_encoder.py`` would catch."""
    steps = x.permute(0, 2, 3, 1)[:, :, :: conv.stride[0]]  # [A, 1, T', C]
    out = F.linear(steps, conv.weight[:, :, 0], conv.bias)
    return out.permute(0, 3, 1, 2)  # [A, C, 1, T'], channels-last


class ResidualConvBlock(Module):
    r"""Two 1D convolutions over time with GroupNorm, ReLU and a skip; with
    ``stride=2`` the block also halves the time axis (its skip is a strided
    1x1 convolution). Inputs and outputs are ``[A, C, 1, T]`` in
    channels-last memory (see :func:`_conv`)."""

    def __init__(self, channels: int, kernel_size: int = 3, stride: int = 1):
        super().__init__()
        pad = kernel_size // 2
        self.conv1 = Conv1d(channels, channels, kernel_size, stride=stride, padding=pad)
        self.conv2 = Conv1d(channels, channels, kernel_size, padding=pad)
        self.norm1 = GroupNorm(1, channels)
        self.norm2 = GroupNorm(1, channels)
        self.skip = Conv1d(channels, channels, 1, stride=stride) if stride > 1 else None

    def reset_parameters(self):
        for module in self.children():
            module.reset_parameters()

    def forward(self, x: Tensor) -> Tensor:
        # ReLU and the skip in place on GroupNorm's fresh outputs (its
        # backward needs its input, not its output): fewer activations
        h = torch.relu_(self.norm1(_conv(x, self.conv1)))
        skip = x if self.skip is None else _strided_pointwise(x, self.skip)
        return torch.relu_(self.norm2(_conv(h, self.conv2)).add_(skip))


class AgentHistoryEncoder(Module):
    r"""Embeds each agent's past (Sec. IV, "Agent history encoder"): per
    timestep inputs (e.g. PairPose of the pose at :math:`t` against the
    current pose) go through a 1D CNN with residual connections over time,
    then a GRU; the GRU's final hidden state is the agent embedding. Every
    block halves the time axis (AV2's 50 steps reach the GRU as 13), so the
    sequential GRU, which dominated the cost of crowded scenes, runs over
    fewer steps. All agents of all scenes are encoded in one batched
    call.

    Args:
        in_channels (int): Width of the per-step inputs.
        hidden_channels (int): Width of the embedding.
        num_blocks (int, optional): Residual CNN blocks. (default: :obj:`2`)
        num_types (int, optional): Object types; each gets a learned vector
            added to the embedding. (default: :obj:`10`)
        conv_channels (int, optional): Width of the CNN; :obj:`None` uses
            ``hidden_channels // 2`` (the CNN runs at every time step and
            dominates the cost of crowded scenes; the GRU state keeps the
            full width). (default: :obj:`None`)

    Shapes:
        - **input:** history :math:`(A, T_h, F_{in})`, types :math:`(A)`
        - **output:** :math:`(A, F_{hidden})`
    """

    def __init__(
        self,
        in_channels: int,
        hidden_channels: int,
        num_blocks: int = 2,
        num_types: int = 10,
        conv_channels: Optional[int] = None,
    ):
        super().__init__()
        self.in_channels = in_channels
        self.hidden_channels = hidden_channels
        conv_channels = conv_channels or max(1, hidden_channels // 2)
        self.input = Conv1d(in_channels, conv_channels, 1)
        self.blocks = ModuleList(ResidualConvBlock(conv_channels, stride=2) for _ in range(num_blocks))
        self.gru = GRU(conv_channels, hidden_channels, batch_first=True)
        self.type_embedding = torch.nn.Embedding(num_types, hidden_channels)

    def reset_parameters(self):
        self.input.reset_parameters()
        for block in self.blocks:
            block.reset_parameters()
        self.gru.reset_parameters()
        self.type_embedding.reset_parameters()

    def forward(self, history: Tensor, object_type: Tensor) -> Tensor:
        if history.dim() != 3 or history.size(-1) != self.in_channels:
            raise ValueError(f"history must have shape [A, T_h, {self.in_channels}], got {list(history.shape)}")
        # inputs in the encoder's dtype (it may run in lower precision)
        history = history.to(self.input.weight.dtype)
        # the 1x1 input convolution is one GEMM over all steps; its [A, T, C]
        # output is [A, C, 1, T] in channels-last memory without a copy
        h = F.linear(history, self.input.weight[:, :, 0], self.input.bias)
        h = h.unsqueeze(1).permute(0, 3, 1, 2)
        for block in self.blocks:
            h = block(h)
        _, last = self.gru(h.squeeze(2).transpose(1, 2))  # [A, T', C]
        return last[0] + self.type_embedding(object_type)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({self.in_channels}, {self.hidden_channels}, num_blocks={len(self.blocks)})"
