"""Cost-volume regularizers behind one interface, and the per-depth ablation variants of the paper
(Fig. 6): ``spatial`` (a small 2D CNN applied to each depth's cost map) and ``wta`` (one 2D
convolution per depth, i.e. winner-take-all on a learned linear cost).

Interface (:class:`DepthRegularizer`): a regularizer maps a cost volume (B, C, D, h, w) to one
score ("logit", higher = more likely) per depth (B, D, h, w). Streaming regularizers can also be
fed one plane or a chunk of planes at a time through :meth:`DepthRegularizer.step_chunk`, carrying
a state of size O(h·w) (None when they are not recurrent), so inference memory does not grow with D.
A step returns the scores of the earliest planes not yet scored, in sweep order: as many as it was fed,
or fewer for a regularizer that needs later planes first (the sliding-window 3D U-Net); such a
regularizer's :meth:`DepthRegularizer.finish` scores the planes it still holds after the last step.

Convention: the sweep order is the order in which planes are fed; only recurrent regularizers
(the ConvGRU) depend on it, so the engine feeds the others in ascending depth order.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

__all__ = ["DepthRegularizer", "SpatialRegularizer", "WTARegularizer"]


class DepthRegularizer(nn.Module):
    """Base class: cost volume (B, C, D, h, w) → scores (B, D, h, w), in the volume's plane order."""

    #: can be fed plane by plane (memory independent of D)
    streaming: bool = True
    #: the output depends on the sweep order (forward/backward differ)
    recurrent: bool = False
    #: a pixel's scores depend only on costs within a fixed radius, wherever a crop starts (the engine may tile)
    tileable: bool = True

    @property
    def score_conv(self) -> nn.Module:
        """The last layer: the convolution whose one output channel is the score, with nothing after it, so
        scaling its weight and bias by k scales every score by exactly k (:func:`rmvsnet.weights.scale_scores`)."""
        raise NotImplementedError

    def initial_state(self, cost: torch.Tensor) -> Any:
        """State before the first plane; ``cost`` (B, C, h, w) gives batch, size, dtype and device."""
        return None

    def step(self, cost: torch.Tensor, state: Any) -> tuple[torch.Tensor, Any]:
        """One plane: cost (B, C, h, w) → score (B, h, w) and the next state."""
        raise NotImplementedError

    def step_chunk(self, cost: torch.Tensor, state: Any) -> tuple[torch.Tensor, Any]:
        """Consecutive planes in sweep order: cost (B, C, c, h, w) → scores (B, c, h, w), next state.
        (A regularizer that lags returns the scores (B, k, h, w) of the next k planes not yet scored.)"""
        scores = []
        for j in range(cost.shape[2]):
            score, state = self.step(cost[:, :, j], state)
            scores.append(score)
        return torch.stack(scores, 1), state

    def finish(self, state: Any) -> torch.Tensor | None:
        """After the last step: the scores (B, r, h, w) of the r planes the steps held back (None: none)."""
        return None

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """(B, C, D, h, w) → (B, D, h, w), sweeping index 0 → D−1."""
        scores, state = self.step_chunk(volume, self.initial_state(volume[:, :, 0]))
        rest = self.finish(state)
        return scores if rest is None else torch.cat([scores, rest], 1)


class _PerDepth2D(DepthRegularizer):
    """A stateless 2D network applied to every plane independently (planes folded into the batch)."""

    net: nn.Module

    def step(self, cost: torch.Tensor, state: Any) -> tuple[torch.Tensor, Any]:
        return self.net(cost)[:, 0], state

    def step_chunk(self, cost: torch.Tensor, state: Any) -> tuple[torch.Tensor, Any]:
        B, C, c, h, w = cost.shape
        planes = cost.transpose(1, 2).reshape(B * c, C, h, w)
        return self.net(planes).reshape(B, c, h, w), state


class SpatialRegularizer(_PerDepth2D):
    """Paper ablation "2D CNN": ``num_layers`` 3×3 convolutions per depth, ``channels`` wide with
    ReLU between them, the last one to a single score channel.

    Example:
        >>> SpatialRegularizer()(torch.rand(1, 32, 5, 8, 8)).shape
        torch.Size([1, 5, 8, 8])
    """

    def __init__(self, in_channels: int = 32, channels: int = 32, num_layers: int = 3, kernel_size: int = 3):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = in_channels
        for _ in range(num_layers - 1):
            layers += [nn.Conv2d(c_in, channels, kernel_size, padding=kernel_size // 2), nn.ReLU(inplace=True)]
            c_in = channels
        layers.append(nn.Conv2d(c_in, 1, kernel_size, padding=kernel_size // 2))
        self.net = nn.Sequential(*layers)

    @property
    def score_conv(self) -> nn.Module:
        return self.net[-1]


class WTARegularizer(_PerDepth2D):
    """Paper ablation "WTA": a single 3×3 convolution to one channel per depth (no regularization
    across depth or beyond the kernel), then winner-take-all.

    Example:
        >>> WTARegularizer()(torch.rand(1, 32, 5, 8, 8)).shape
        torch.Size([1, 5, 8, 8])
    """

    def __init__(self, in_channels: int = 32, kernel_size: int = 3):
        super().__init__()
        self.net = nn.Conv2d(in_channels, 1, kernel_size, padding=kernel_size // 2)

    @property
    def score_conv(self) -> nn.Module:
        return self.net
