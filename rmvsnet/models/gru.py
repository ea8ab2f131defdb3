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

import torch
from torch import nn

from rmvsnet.models.regularizers import DepthRegularizer

__all__ = ["ConvGRUCell", "GRURegularizer"]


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

    def initial_state(self, cost: torch.Tensor) -> list[torch.Tensor]:
        return [cell.initial_state(cost) for cell in self.cells]

    def step(self, cost: torch.Tensor, state: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        x = self.reduce(-cost)  # the reference code negates the variance: low cost → high score
        new_state = []
        for cell, h in zip(self.cells, state, strict=True):
            x = cell(x, h)
            new_state.append(x)
        return self.score(x)[:, 0], new_state
