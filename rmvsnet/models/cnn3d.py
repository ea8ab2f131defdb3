"""MVSNet's multi-scale 3D U-Net regularizer (the paper's "3D CNN" ablation; memory ∝ D).

Structure as in MVSNet: 3×3×3 Conv3d+BN+ReLU blocks at four scales (``c, 2c, 4c, 8c`` channels,
stride-2 convolutions going down), stride-2 transposed convolutions going up with additive skip
connections, and a final Conv3d to one score per voxel. ``base_channels=8`` is MVSNet's width.

Convention: D, h and w are padded (replicating the border) to multiples of 8 for the three
stride-2 levels and the output is cropped back, so any size works. The whole volume is needed at
once: this regularizer cannot stream.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rmvsnet.models.regularizers import DepthRegularizer

__all__ = ["ConvBR3d", "CostVolumeUNet3D"]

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
