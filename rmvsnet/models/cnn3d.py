"""MVSNet's multi-scale 3D U-Net regularizer (the paper's "3D CNN" ablation; memory ∝ D).

Structure as in MVSNet: 3×3×3 Conv3d+BN+ReLU blocks at four scales (``c, 2c, 4c, 8c`` channels,
stride-2 convolutions going down), stride-2 transposed convolutions going up with additive skip
connections, and a final Conv3d to one score per voxel. ``base_channels=8`` is MVSNet's width.

Convention: D, h and w are padded (replicating the border) to multiples of 8 for the three
stride-2 levels and the output is cropped back, so any size works. :class:`CostVolumeUNet3D` needs the
whole volume at once (it cannot stream); :class:`SlidingWindowUNet3D` runs the same network on
sub-volumes of a fixed number of planes (the paper's sliding window), so its memory is bounded by the
window instead of D and it streams through the depth engine.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from rmvsnet.errors import InputError
from rmvsnet.models.regularizers import DepthRegularizer

__all__ = ["ConvBR3d", "CostVolumeUNet3D", "SlidingWindowUNet3D", "window_boundary", "window_starts"]

#: the product of the U-Net's down-sampling strides
_LEVELS_FACTOR = 8


class ConvBR3d(nn.Sequential):
    """Conv3d (3×3×3, no bias) + BatchNorm3d + ReLU."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__(
            nn.Conv3d(in_channels, out_channels, 3, stride, padding=1, bias=False),
            nn.BatchNorm3d(out_channels),
            nn.ReLU(inplace=True),
        )


class _UpBR3d(nn.Sequential):
    """Stride-2 ConvTranspose3d (doubles every size exactly) + BatchNorm3d + ReLU."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__(
            nn.ConvTranspose3d(in_channels, out_channels, 3, 2, padding=1, output_padding=1, bias=False),
            nn.BatchNorm3d(out_channels),
            nn.ReLU(inplace=True),
        )


class CostVolumeUNet3D(DepthRegularizer):
    """Cost volume (B, C, D, h, w) → scores (B, D, h, w) with a 3-level 3D U-Net.

    Args:
        in_channels: cost channels (32). base_channels: width of the first level (MVSNet: 8).

    Example:
        >>> CostVolumeUNet3D(base_channels=2)(torch.rand(1, 32, 5, 6, 10)).shape
        torch.Size([1, 5, 6, 10])
    """

    streaming = False

    def __init__(self, in_channels: int = 32, base_channels: int = 8):
        super().__init__()
        c = base_channels
        self.conv0 = ConvBR3d(in_channels, c)
        self.conv1 = ConvBR3d(c, 2 * c, stride=2)
        self.conv2 = ConvBR3d(2 * c, 2 * c)
        self.conv3 = ConvBR3d(2 * c, 4 * c, stride=2)
        self.conv4 = ConvBR3d(4 * c, 4 * c)
        self.conv5 = ConvBR3d(4 * c, 8 * c, stride=2)
        self.conv6 = ConvBR3d(8 * c, 8 * c)
        self.up7 = _UpBR3d(8 * c, 4 * c)
        self.up8 = _UpBR3d(4 * c, 2 * c)
        self.up9 = _UpBR3d(2 * c, c)
        self.score = nn.Conv3d(c, 1, 3, padding=1)

    @property
    def score_conv(self) -> nn.Module:
        return self.score

    def step(self, cost: torch.Tensor, state: object) -> tuple[torch.Tensor, object]:
        raise NotImplementedError("the 3D U-Net needs the whole cost volume; it cannot stream over depth")

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        return self.unet(volume)

    def unet(self, volume: torch.Tensor) -> torch.Tensor:
        """The U-Net on one whole volume: (B, C, D, h, w) → scores (B, D, h, w)."""
        D, h, w = volume.shape[-3:]
        pads = [(-n) % _LEVELS_FACTOR for n in (D, h, w)]
        x = volume
        if any(pads):
            x = F.pad(x, (0, pads[2], 0, pads[1], 0, pads[0]), mode="replicate")
        x0 = self.conv0(x)
        del x  # under no_grad this frees a padded copy of the volume
        x2 = self.conv2(self.conv1(x0))
        x4 = self.conv4(self.conv3(x2))
        x = self.conv6(self.conv5(x4))
        x = self.up7(x) + x4
        del x4
        x = self.up8(x) + x2
        del x2
        x = self.up9(x) + x0
        del x0
        return self.score(x)[:, 0, :D, :h, :w]


#: the sliding window's defaults: 64 planes (the paper's sub-volume) stepped by 32, the middle 32 kept
DEFAULT_WINDOW = 64
DEFAULT_WINDOW_STRIDE = 32


def window_starts(num_depth: int, window: int, stride: int) -> list[int]:
    """First planes of the sub-volumes that cover ``num_depth`` planes: ``0, stride, 2·stride, …`` while a
    whole window fits, then one window ending at the last plane when the regular ones stop short of it;
    ``[0]`` (one window of all the planes) when ``num_depth <= window``.

    Example:
        >>> window_starts(192, 64, 32), window_starts(200, 64, 32), window_starts(40, 64, 32)
        ([0, 32, 64, 96, 128], [0, 32, 64, 96, 128, 136], [0])
    """
    if num_depth <= window:
        return [0]
    starts = list(range(0, num_depth - window + 1, stride))
    if starts[-1] + window < num_depth:
        starts.append(num_depth - window)
    return starts


def window_boundary(start: int, next_start: int, window: int) -> int:
    """The last plane scored by the window at ``start`` when the next one starts at ``next_start``: each plane
    goes to the window whose centre is nearest (ties to the earlier window), i.e. every plane
    ``p <= (start + next_start + window − 1) / 2``.

    Example:
        >>> window_boundary(0, 32, 64), window_boundary(0, 16, 64)  # keeps planes 16–47 / 24–39 of a middle window
        (47, 39)
    """
    return (start + next_start + window - 1) // 2


@dataclass
class _WindowState:
    """What the sliding window carries between chunks (plane indices count the planes fed, from 0)."""

    planes: torch.Tensor | None = None  # (B, C, n, h, w) the last fed cost planes, at most window + a chunk
    first: int = 0  # index of planes[:, :, 0]
    fed: int = 0  # planes fed so far
    next_start: int = 0  # first plane of the next regular window
    pending: torch.Tensor | None = None  # (B, window, h, w) scores of the last window computed
    pending_start: int = 0  # its first plane
    scored: int = 0  # planes whose scores were returned


class SlidingWindowUNet3D(CostVolumeUNet3D):
    """MVSNet's 3D U-Net run on sliding sub-volumes of ``window`` planes (paper supplementary: the 3D CNN
    applied to a D = 512 volume in windows at test time): memory bounded by the window, not D.

    Windows start at ``0, stride, 2·stride, …`` (:func:`window_starts`), plus one ending at the last plane;
    every plane is scored exactly once, by the window whose centre it is nearest (:func:`window_boundary`;
    planes near the ends of the sweep by the first / last window). With D ≤ ``window`` it is the
    whole-volume U-Net. The weights are :class:`CostVolumeUNet3D`'s (same names): the window is applied at
    test time to the network trained on whole volumes, as in the paper.

    Defaults: the issue's "windows of 64 planes overlapping by 32, the middle 16 kept" does not tile (64
    planes stepped by 32 have 32 new planes per window, not 16), so ``window = 64, stride = 32`` keeps
    the middle 32 planes of each window (every kept plane has ≥ 16 planes of context on both sides);
    ``stride = 16`` keeps the middle 16 (≥ 24 of context) at twice the work. ``window`` should be a multiple
    of 8, or the U-Net pads each window along D.

    Streaming: :meth:`step_chunk` buffers the last ``window`` (plus a chunk of) cost planes and returns the
    scores of the planes whose window is decided, so a step returns fewer planes than it was fed (the
    scores lag by up to ``window`` planes); :meth:`finish` scores the rest. The buffer and one window's
    U-Net are all that grow: O(window · h · w), independent of D.

    Convention: planes are fed in ascending depth order (the engine sweeps non-recurrent regularizers
    d_min → d_max), as the U-Net saw them in training.

    Example:
        >>> net = SlidingWindowUNet3D(base_channels=2, window=8, stride=4).eval()
        >>> volume = torch.rand(1, 32, 20, 6, 10)
        >>> net(volume).shape
        torch.Size([1, 20, 6, 10])
        >>> scores, state = net.step_chunk(volume[:, :, :12], net.initial_state(volume[:, :, 0]))
        >>> rest, state = net.step_chunk(volume[:, :, 12:], state)
        >>> streamed = torch.cat([scores, rest, net.finish(state)], 1)
        >>> scores.shape[1], bool(torch.allclose(streamed, net(volume), atol=1e-6))
        (6, True)
    """

    streaming = True
    tileable = False  # the U-Net's stride-2 grids and border padding depend on the crop's position

    def __init__(self, in_channels: int = 32, base_channels: int = 8, window: int = DEFAULT_WINDOW,
                 stride: int = DEFAULT_WINDOW_STRIDE):
        super().__init__(in_channels, base_channels)
        if window < 1 or not 1 <= stride <= window:
            raise InputError(f"the sliding window needs 1 <= stride <= window, got window={window}, stride={stride}")
        self.window, self.stride = window, stride

    def extra_repr(self) -> str:
        return f"window={self.window}, stride={self.stride}"

    def step(self, cost: torch.Tensor, state: object) -> tuple[torch.Tensor, object]:
        raise NotImplementedError("the sliding-window U-Net scores planes with a delay; feed it with step_chunk")

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        return DepthRegularizer.forward(self, volume)

    def initial_state(self, cost: torch.Tensor) -> _WindowState:
        return _WindowState()

    def _take(self, st: _WindowState, last: int) -> torch.Tensor:
        """The pending window's scores of planes ``st.scored … last`` (B, k, h, w); advances ``st.scored``."""
        lo = st.scored - st.pending_start
        out = st.pending[:, lo : last + 1 - st.pending_start]
        st.scored = last + 1
        return out

    def _window(self, st: _WindowState, start: int) -> torch.Tensor:
        """The U-Net on the buffered planes ``start … start + window − 1`` (fewer at the end of a short sweep)."""
        return self.unet(st.planes[:, :, start - st.first : start - st.first + self.window])

    def step_chunk(self, cost: torch.Tensor, state: _WindowState) -> tuple[torch.Tensor, _WindowState]:
        """Feed planes (B, C, c, h, w); returns the scores (B, k, h, w) of the next k ≤ c + window planes not yet
        scored (k may be 0) and the state, updated in place: the previous buffer is freed before a window's
        U-Net runs (a copy of the state would keep it alive through the caller's reference)."""
        st = state
        st.planes = cost if st.planes is None else torch.cat([st.planes, cost], 2)
        st.fed += cost.shape[2]
        out = []
        while st.next_start + self.window <= st.fed:
            scores = self._window(st, st.next_start)
            if st.pending is not None:
                out.append(self._take(st, window_boundary(st.pending_start, st.next_start, self.window)))
            st.pending, st.pending_start = scores, st.next_start
            st.next_start += self.stride
        # keep the last `window` planes: the next regular window starts after fed − window, an end window at it
        keep = max(st.first, st.fed - self.window)
        st.planes, st.first = st.planes[:, :, keep - st.first :], keep
        return (torch.cat(out, 1) if out else cost.new_empty(cost.shape[0], 0, *cost.shape[3:])), st

    def finish(self, state: _WindowState) -> torch.Tensor | None:
        st = state  # consumed: the state is left past its last plane
        if st.fed == 0:
            return None
        if st.pending is None:  # fewer planes than a window: one window of them all
            st.pending, st.pending_start = self._window(st, 0), 0
            return self._take(st, st.fed - 1)
        out = []
        if st.pending_start + self.window < st.fed:  # the regular windows stop short: one more ends at the last
            end = st.fed - self.window
            scores = self._window(st, end)
            out.append(self._take(st, window_boundary(st.pending_start, end, self.window)))
            st.pending, st.pending_start = scores, end
        out.append(self._take(st, st.fed - 1))
        return torch.cat(out, 1)
