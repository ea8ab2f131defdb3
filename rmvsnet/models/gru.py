"""Convolutional GRU and R-MVSNet's recurrent cost regularizer.

The regularizer sweeps the cost maps along depth: a 3×3 convolution (32 → 16 channels) followed by
three stacked ConvGRU cells (16, 4, 1 hidden channels in the paper) and a final 3×3 convolution to
one score per pixel and depth. As in the authors' code the cost is negated first (low variance →
high score). Only the GRU hidden states, O(h·w), carry from one plane to the next.

Convention (standard ConvGRU, which the reference code implements; the paper's text swaps the two
activations): ``r, u = σ(conv([x, h]))``, ``c = tanh(conv([x, r ⊙ h]))``, ``h' = u ⊙ h + (1 − u) ⊙ c``,
with ``h = 0`` before the first plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from rmvsnet.models.regularizers import DepthRegularizer

__all__ = ["CellWeights", "ConvGRUCell", "ConvWeights", "GRURegularizer", "GRUWeights"]


@dataclass(frozen=True)
class ConvWeights:
    """A 2D convolution's parameters (detached): ``conv2d(x, weight, bias, stride, padding, dilation, groups)``."""

    weight: torch.Tensor  # (out, in / groups, kh, kw)
    bias: torch.Tensor | None
    stride: tuple[int, int]
    padding: tuple[int, int]
    dilation: tuple[int, int]
    groups: int

    @classmethod
    def of(cls, conv: nn.Conv2d) -> ConvWeights:
        return cls(conv.weight.detach(), None if conv.bias is None else conv.bias.detach(), tuple(conv.stride),
                   tuple(conv.padding), tuple(conv.dilation), conv.groups)

    @property
    def radius(self) -> int:
        """Spatial radius of one output pixel's inputs (pixels)."""
        return self.dilation[0] * (self.weight.shape[-1] - 1) // 2

    @property
    def is_plain_3x3(self) -> bool:
        """3×3, stride 1, padding 1, no dilation, one group."""
        return (tuple(self.weight.shape[2:]) == (3, 3) and self.padding == (1, 1) and self.stride == (1, 1)
                and self.dilation == (1, 1) and self.groups == 1)


@dataclass(frozen=True)
class CellWeights:
    """One ConvGRU cell: ``r, u = σ(gates([x, h]))``, ``c = tanh(candidate([x, r ⊙ h]))``."""

    gates: ConvWeights
    candidate: ConvWeights
    hidden_channels: int


@dataclass(frozen=True)
class GRUWeights:
    """The ConvGRU regularizer's convolutions in order: ``reduce`` (applied to the NEGATED cost), the cells,
    ``score``; what an inference backend needs to run the same equations its own way."""

    reduce: ConvWeights
    cells: tuple[CellWeights, ...]
    score: ConvWeights


class ConvGRUCell(nn.Module):
    """One convolutional GRU cell.

    Args:
        in_channels: channels of the input x. hidden_channels: channels of the state h.
        kernel_size: odd kernel of both convolutions ('same' padding).

    Example:
        >>> cell = ConvGRUCell(4, 2)
        >>> x = torch.rand(1, 4, 6, 6)
        >>> cell(x, cell.initial_state(x)).shape
        torch.Size([1, 2, 6, 6])
    """

    def __init__(self, in_channels: int, hidden_channels: int, kernel_size: int = 3):
        super().__init__()
        pad = kernel_size // 2
        self.hidden_channels = hidden_channels
        self.gates = nn.Conv2d(in_channels + hidden_channels, 2 * hidden_channels, kernel_size, padding=pad)
        self.candidate = nn.Conv2d(in_channels + hidden_channels, hidden_channels, kernel_size, padding=pad)

    def initial_state(self, x: torch.Tensor) -> torch.Tensor:
        """Zero state (B, hidden, h, w) matching ``x`` (B, C, h, w) in size, dtype and device."""
        return x.new_zeros(x.shape[0], self.hidden_channels, *x.shape[-2:])

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """x (B, in, h, w), h (B, hidden, h, w) → new state (B, hidden, h, w)."""
        r, u = torch.sigmoid(self.gates(torch.cat([x, h], 1))).chunk(2, dim=1)
        c = torch.tanh(self.candidate(torch.cat([x, r * h], 1)))
        return u * h + (1 - u) * c


class GRURegularizer(DepthRegularizer):
    """R-MVSNet's recurrent regularizer (paper supplementary Table 1).

    Args:
        in_channels: cost channels (32). input_channels: output of the first 2D convolution (16).
        hidden_channels: hidden channels of the stacked ConvGRU cells ((16, 4, 1)).
        kernel_size: 3.

    Example:
        >>> reg = GRURegularizer()
        >>> reg(torch.rand(1, 32, 5, 8, 8)).shape
        torch.Size([1, 5, 8, 8])
    """

    recurrent = True

    def __init__(
        self,
        in_channels: int = 32,
        input_channels: int = 16,
        hidden_channels: tuple[int, ...] = (16, 4, 1),
        kernel_size: int = 3,
    ):
        super().__init__()
        pad = kernel_size // 2
        self.reduce = nn.Conv2d(in_channels, input_channels, kernel_size, padding=pad)
        cells, c_in = [], input_channels
        for c_h in hidden_channels:
            cells.append(ConvGRUCell(c_in, c_h, kernel_size))
            c_in = c_h
        self.cells = nn.ModuleList(cells)
        self.score = nn.Conv2d(c_in, 1, kernel_size, padding=pad)

    @property
    def score_conv(self) -> nn.Module:
        return self.score

    def initial_state(self, cost: torch.Tensor) -> list[torch.Tensor]:
        return [cell.initial_state(cost) for cell in self.cells]

    def step(self, cost: torch.Tensor, state: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        x = self.reduce(-cost)  # the reference code negates the variance: low cost → high score
        return self.advance(x, state)

    def advance(self, x: torch.Tensor, state: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The recurrent part of one plane: the reduced cost x (B, input_channels, h, w) through the cells and
        the score conv → score (B, h, w) and the new state."""
        new_state = []
        for cell, h in zip(self.cells, state, strict=True):
            x = cell(x, h)
            new_state.append(x)
        return self.score(x)[:, 0], new_state

    def reduce_planes(self, cost: torch.Tensor) -> torch.Tensor:
        """The reduce conv of c planes at once (it does not depend on the state): cost (B, C, c, h, w) →
        (B, c, input_channels, h, w), channels_last, the negation folded into the weights
        (``conv(−x, W) + b = conv(x, −W) + b``: no negated copy)."""
        B, C, c, h, w = cost.shape
        planes = cost.transpose(1, 2).reshape(B * c, C, h, w).contiguous(memory_format=torch.channels_last)
        r = self.reduce
        x = F.conv2d(planes, -r.weight, r.bias, r.stride, r.padding, r.dilation, r.groups)
        return x.reshape(B, c, *x.shape[1:])

    def step_chunk(self, cost: torch.Tensor, state: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """c planes in sweep order, same equations as :meth:`step` plane by plane: the reduce conv batched over
        the chunk (:meth:`reduce_planes`) and every conv channels_last (oneDNN's layout on a CPU: no reorders)."""
        x_all = self.reduce_planes(cost)
        state = [s.contiguous(memory_format=torch.channels_last) for s in state]
        scores = []
        for j in range(cost.shape[2]):
            score, state = self.advance(x_all[:, j], state)
            scores.append(score)
        return torch.stack(scores, 1), state

    def conv_weights(self) -> GRUWeights:
        """The convolutions' parameters (detached), for inference backends that run the cells their own way."""
        cells = tuple(CellWeights(ConvWeights.of(c.gates), ConvWeights.of(c.candidate), c.hidden_channels)
                      for c in self.cells)
        return GRUWeights(ConvWeights.of(self.reduce), cells, ConvWeights.of(self.score))
