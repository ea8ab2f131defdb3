"""Per-view 2D feature extractor of R-MVSNet (paper, supplementary Table 1).

Eight 2D convolutions, two of them stride 2, map an image (B, 3, H, W) to 32-channel features at
(H/4, W/4). The weights are shared across views: the N views of a sample are folded into the batch.

Convention: images enter in [0, 1]; each image is standardised by its own mean and standard deviation
(over all pixels and channels) inside the model, as MVSNet does, so exposure changes cancel.
H and W must be multiples of 4 ('same' padding then gives exactly H/4 × W/4).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from rmvsnet.errors import InputError

__all__ = ["ConvBR", "FeatureNet", "FoldedConv", "standardize_images"]

#: Down-sampling factor of the feature maps w.r.t. the input images.
FEATURE_STRIDE = 4


def standardize_images(images: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """Subtract each image's mean and divide by its standard deviation.

    Args:
        images: (*, C, H, W). eps: added to the variance (flat images stay finite).

    Returns:
        (*, C, H, W) with zero mean and unit variance per image.

    Example:
        >>> x = standardize_images(torch.rand(2, 3, 8, 8) * 0.5 + 0.2)
        >>> bool(x.mean(dim=(-3, -2, -1)).abs().max() < 1e-5)
        True
    """
    mean = images.mean(dim=(-3, -2, -1), keepdim=True)
    var = images.var(dim=(-3, -2, -1), keepdim=True, unbiased=False)
    return (images - mean) / torch.sqrt(var + eps)


@dataclass(frozen=True)
class FoldedConv:
    """One layer of an eval-mode feature net as a single convolution: ``relu(conv(x, weight) + bias)`` (no
    ReLU when ``relu`` is False), its BatchNorm folded into ``weight`` and ``bias`` (detached copies)."""

    weight: torch.Tensor  # (out, in, k, k)
    bias: torch.Tensor | None  # (out,)
    stride: tuple[int, int]
    padding: tuple[int, int]
    relu: bool


class ConvBR(nn.Sequential):
    """Conv2d ('same' padding, no bias) + BatchNorm + ReLU.

    Example:
        >>> ConvBR(3, 8, kernel_size=5, stride=2)(torch.rand(1, 3, 16, 20)).shape
        torch.Size([1, 8, 8, 10])
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1):
        super().__init__(
            nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding=kernel_size // 2, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )


class FeatureNet(nn.Module):
    """The paper's feature extractor: 3 → 32 channels at 1/4 resolution.

    Layers (kernel, stride, channels): (3,1,8) (3,1,8) (5,2,16) (3,1,16) (3,1,16) (5,2,32) (3,1,32),
    all Conv+BN+ReLU, then a plain 3×3 convolution to ``out_channels``.

    Args:
        base_channels: channels of the first stage (8 in the paper; doubled at each stride-2 stage).
        out_channels: feature channels (32 in the paper).
        normalize_input: standardise each image by its own mean/std first.

    Example:
        >>> net = FeatureNet()
        >>> net(torch.rand(2, 3, 16, 20)).shape
        torch.Size([2, 32, 4, 5])
    """

    def __init__(self, base_channels: int = 8, out_channels: int = 32, normalize_input: bool = True):
        super().__init__()
        c0, c1, c2 = base_channels, 2 * base_channels, 4 * base_channels
        self.normalize_input = normalize_input
        self.layers = nn.Sequential(
            ConvBR(3, c0, 3),
            ConvBR(c0, c0, 3),
            ConvBR(c0, c1, 5, stride=2),
            ConvBR(c1, c1, 3),
            ConvBR(c1, c1, 3),
            ConvBR(c1, c2, 5, stride=2),
            ConvBR(c2, c2, 3),
            nn.Conv2d(c2, out_channels, 3, padding=1),
        )
        self.out_channels = out_channels

    def input_statistics(self, image: torch.Tensor, eps: float = 1e-5) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(mean, 1/std) of one whole image (3, H, W), as :func:`standardize_images` uses them (None when the
        net does not standardise): a crop standardised with these equals the crop of the standardised image."""
        if not self.normalize_input:
            return None
        var, mean = torch.var_mean(image, dim=(-3, -2, -1), correction=0, keepdim=True)
        return mean, torch.rsqrt(var + eps)

    def forward_standardized(self, x: torch.Tensor) -> torch.Tensor:
        """The convolutions alone on standardised input (B, 3, H, W) → (B, out_channels, H/4, W/4)
        (any size: a crop of an image, for tiled features)."""
        return self.layers(x)

    def folded_layers(self) -> list[FoldedConv] | None:
        """The layers as single convolutions with each eval-mode BatchNorm folded in (running statistics),
        for a one-call-per-layer inference path; None for layers of another kind than ConvBR / Conv2d."""
        out = []
        for layer in self.layers:
            if isinstance(layer, nn.Conv2d):
                conv, bn, relu = layer, None, False
            elif (isinstance(layer, nn.Sequential) and len(layer) == 3 and isinstance(layer[0], nn.Conv2d)
                  and isinstance(layer[1], nn.BatchNorm2d) and isinstance(layer[2], nn.ReLU)):
                conv, bn, relu = layer[0], layer[1], True
            else:
                return None
            weight = conv.weight.detach()
            bias = None if conv.bias is None else conv.bias.detach()
            if bn is not None:
                scale = bn.weight.detach() * torch.rsqrt(bn.running_var + bn.eps)
                weight = weight * scale[:, None, None, None]
                bias = bn.bias.detach() - bn.running_mean * scale + (0 if bias is None else bias * scale)
            out.append(FoldedConv(weight, bias, tuple(conv.stride), tuple(conv.padding), relu))
        return out

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) images in [0, 1], H and W multiples of 4 → (B, out_channels, H/4, W/4)."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise InputError(f"images must have shape (B, 3, H, W), got {tuple(images.shape)}")
        H, W = images.shape[-2:]
        if H % FEATURE_STRIDE or W % FEATURE_STRIDE:
            raise InputError(f"image height and width must be multiples of {FEATURE_STRIDE}, got {H}x{W}")
        x = standardize_images(images) if self.normalize_input else images
        return self.layers(x)
