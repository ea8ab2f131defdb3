"""Photometric measures: windowed zero-mean normalised cross-correlation and image gradients.

Convention: images are (B, C, H, W) floats; ZNCC pools the statistics over all channels and a
``window × window`` box (Kornia ``box_blur`` with zero padding, renormalised at the border).
"""

from __future__ import annotations

import torch
from kornia.filters import box_blur, spatial_gradient

from rmvsnet.geometry._checks import check_shape

__all__ = ["zncc", "image_gradients", "window_mean"]


def window_mean(x: torch.Tensor, window: int, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of ``x`` (B, C, H, W) over a ``window²`` box; with ``weight`` (B, 1, H, W) a weighted
    mean that ignores zero-weight pixels (and the image border)."""
    w = torch.ones_like(x[:, :1]) if weight is None else weight
    num = box_blur(x * w, (window, window), border_type="constant")
    den = box_blur(w, (window, window), border_type="constant")
    return num / den.clamp_min(1e-12)


def zncc(
    a: torch.Tensor, b: torch.Tensor, window: int = 7, mask: torch.Tensor | None = None, eps: float = 1e-6
) -> torch.Tensor:
    """Windowed ZNCC between two images, in [−1, 1].

    Args:
        a, b: (B, C, H, W) images. window: odd box size (7 in the paper's plane-sweep baseline).
        mask: optional (B, 1, H, W) weights (e.g. warp validity); masked pixels do not contribute.
        eps: regulariser of the variances (textureless windows tend to 0 correlation).

    Returns:
        (B, H, W) correlation.

    Example:
        >>> x = torch.rand(1, 1, 16, 16)
        >>> bool((zncc(x, 2 * x + 1)[0, 3:-3, 3:-3] > 0.999).all())
        True
    """
    check_shape(a, ["B", "C", "H", "W"], "a")
    check_shape(b, ["B", "C", "H", "W"], "b")
    ma, mb = window_mean(a, window, mask), window_mean(b, window, mask)
    cov = window_mean(a * b, window, mask) - ma * mb
    va = (window_mean(a * a, window, mask) - ma * ma).clamp_min(0)
    vb = (window_mean(b * b, window, mask) - mb * mb).clamp_min(0)
    num = cov.sum(1)
    den = torch.sqrt(va.sum(1) * vb.sum(1) + eps**2)
    return (num / den).clamp(-1, 1)


def image_gradients(image: torch.Tensor) -> torch.Tensor:
    """Sobel gradients (Kornia ``spatial_gradient``, normalised).

    Args:
        image: (B, C, H, W).

    Returns:
        (B, C, 2, H, W): d/dx then d/dy.

    Example:
        >>> x = torch.arange(5.0).repeat(5, 1)[None, None]  # ramp along x
        >>> g = image_gradients(x)
        >>> round(g[0, 0, 0, 2, 2].item(), 4), round(g[0, 0, 1, 2, 2].item(), 4)
        (1.0, 0.0)
    """
    check_shape(image, ["B", "C", "H", "W"], "image")
    return spatial_gradient(image, mode="sobel", order=1, normalized=True)
