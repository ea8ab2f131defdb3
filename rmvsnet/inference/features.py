"""Features of every view, computed in tiles of the input image, exactly equal to the untiled features.

Each input tile is extended by the feature net's exact receptive radius (20 px for the paper's layers),
so the kept centre equals the untiled features; each image is standardised with the mean/std of the
WHOLE image (:meth:`rmvsnet.models.features.FeatureNet.input_statistics`: a per-tile standardisation
would change every feature). In ``channels_last`` mode (the native backend's layout) the BatchNorms are
folded into the convolutions (:meth:`~rmvsnet.models.features.FeatureNet.folded_layers`), one oneDNN call
per layer, the ReLU fused in float32.

Convention: images (B, N, 3, H, W), H and W multiples of the feature stride (4); the model in eval mode.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rmvsnet.errors import InputError
from rmvsnet.inference.tiles import feature_receptive_field, round_up, tile_grid
from rmvsnet.models.features import FoldedConv

__all__ = ["tiled_features"]


def tiled_features(
    model: nn.Module, images: torch.Tensor, feature_tile: int | None = None, channels_last: bool = False
) -> torch.Tensor:
    """Features of every view, computed in input tiles, equal to ``model.features(images)`` (eval mode).

    Args:
        model: an :class:`~rmvsnet.models.RMVSNet` (its ``feature_net``) in eval mode.
        images: (B, N, 3, H, W), H and W multiples of 4.
        feature_tile: side of the input tiles (full-resolution pixels, rounded up to a multiple of 4;
            None = the whole image); each tile is extended by the feature net's receptive radius.
        channels_last: run the feature net in channels_last (2× faster on a CPU) and store the features
            channels-last (what the native backend reads); the values are the same to rounding.

    Returns:
        (B, N, C, H/4, W/4), planar or (``channels_last``) with channels-last strides.

    Example:
        >>> from rmvsnet.models import RMVSNet
        >>> net = RMVSNet().eval()
        >>> x = torch.rand(1, 2, 3, 32, 48)
        >>> torch.allclose(tiled_features(net, x, feature_tile=16), net.features(x), atol=1e-5)
        True
    """
    fnet = model.feature_net
    if images.dim() != 5 or images.shape[2] != 3:
        raise InputError(f"images must have shape (B, N, 3, H, W), got {tuple(images.shape)}")
    B, N, _, H, W = images.shape
    radius, stride = feature_receptive_field(fnet)
    if H % stride or W % stride:
        raise InputError(f"image height and width must be multiples of {stride}, got {H}x{W}")
    tile = max(H, W) if feature_tile is None else round_up(max(1, feature_tile), stride)
    margin = round_up(radius, stride)  # crops start on the stride grid so features align exactly
    h, w = H // stride, W // stride
    folded = fnet.folded_layers() if channels_last else None
    if folded is not None:
        folded = [FoldedConv(f.weight.contiguous(memory_format=torch.channels_last), f.bias, f.stride, f.padding,
                             f.relu) for f in folded]
    if channels_last:
        out = images.new_empty(B, N, h, w, fnet.out_channels).permute(0, 1, 4, 2, 3)
    else:
        out = images.new_empty(B, N, fnet.out_channels, h, w)
    for b in range(B):
        for v in range(N):
            img = images[b, v]
            stats = fnet.input_statistics(img)  # of the whole image, as the untiled model uses
            for t in tile_grid(h, w, tile // stride, margin // stride):
                crop = img[:, t.cy0 * stride : t.cy1 * stride, t.cx0 * stride : t.cx1 * stride]
                x = (crop if stats is None else (crop - stats[0]) * stats[1])[None]
                if channels_last:
                    x = x.contiguous(memory_format=torch.channels_last)
                    f = (fnet.forward_standardized(x) if folded is None else _run_folded(folded, x))[0]
                else:
                    f = fnet.forward_standardized(x)[0]  # (C, crop h, crop w)
                out[b, v, :, t.y0 : t.y1, t.x0 : t.x1] = f[:, t.y0 - t.cy0 : t.y1 - t.cy0, t.x0 - t.cx0 : t.x1 - t.cx0]
    return out


def _conv_relu(x: torch.Tensor, layer: FoldedConv) -> torch.Tensor:
    """relu(conv2d(x)): oneDNN's conv with a fused ReLU post-op for float32 on the CPU (one pass over the
    output instead of two: the full-resolution layers are memory-bound), else conv2d + relu_."""
    if x.dtype == torch.float32 and x.device.type == "cpu" and not _NO_FUSED_RELU:
        try:
            return torch.ops.mkldnn._convolution_pointwise(x, layer.weight, layer.bias, list(layer.padding),
                                                           list(layer.stride), [1, 1], 1, "relu", [], "")
        except (AttributeError, RuntimeError):  # a torch without the op: the plain path from now on
            _NO_FUSED_RELU.append(True)
    return F.conv2d(x, layer.weight, layer.bias, layer.stride, layer.padding).relu_()


_NO_FUSED_RELU: list[bool] = []


def _run_folded(folded: list[FoldedConv], x: torch.Tensor) -> torch.Tensor:
    for layer in folded:
        x = _conv_relu(x, layer) if layer.relu else F.conv2d(x, layer.weight, layer.bias, layer.stride, layer.padding)
    return x
