"""Variance cost of N ≥ 2 views on the reference camera's fronto-parallel planes.

The source feature maps are warped onto the planes ``z = d`` with the plane-induced homography through
Kornia's camera and warp (:func:`rmvsnet.geometry.remap_to_planes`, which the tests check against Kornia's
``warp_perspective`` and a float64 per-pixel projection); the reference features are used unwarped. The cost of a
channel is the variance over the N views, computed as the mean of squares minus the square of the
mean, accumulated view by view so only two running sums of the output size are held.

Convention: ``K_feat`` are the intrinsics at the feature resolution, i.e. ``intrinsics_scale(K, 1/4)``
of full-resolution intrinsics (integer pixel-centre rule); extrinsics are world→camera. Samples that
fall outside a source image or behind its camera contribute a zero feature (as in MVSNet).
"""

from __future__ import annotations

import torch

from rmvsnet.errors import InputError
from rmvsnet.geometry import remap_to_planes, to_pinhole_camera

__all__ = ["variance_cost"]


def variance_cost(features: torch.Tensor, K_feat: torch.Tensor, E: torch.Tensor, depths: torch.Tensor) -> torch.Tensor:
    """Variance cost of the views' features on a set of planes.

    Args:
        features: (B, N, C, h, w), view 0 the reference, N ≥ 2.
        K_feat: (B, N, 3, 3) intrinsics at the feature resolution.
        E: (B, N, 4, 4) world→camera extrinsics.
        depths: (B, d) plane depths (any order; the output follows it).

    Returns:
        (B, C, d, h, w) cost, differentiable w.r.t. the features.

    Example:
        >>> K = torch.tensor([[4.0, 0, 3.5], [0, 4.0, 3.5], [0, 0, 1]]).expand(1, 2, 3, 3)
        >>> E = torch.eye(4).expand(1, 2, 4, 4)
        >>> f = torch.rand(1, 1, 3, 8, 8).expand(1, 2, 3, 8, 8)  # two identical views
        >>> c = variance_cost(f, K, E, torch.tensor([[1.0, 2.0]]))
        >>> c.shape, bool(c.abs().max() < 1e-6)
        (torch.Size([1, 3, 2, 8, 8]), True)
    """
    if features.dim() != 5 or features.shape[1] < 2:
        raise InputError(f"features must have shape (B, N>=2, C, h, w), got {tuple(features.shape)}")
    B, N, C, h, w = features.shape
    if K_feat.shape != (B, N, 3, 3) or E.shape != (B, N, 4, 4):
        raise InputError(
            f"K and E must have shapes (B, N, 3, 3) and (B, N, 4, 4) with B={B}, N={N}; "
            f"got {tuple(K_feat.shape)} and {tuple(E.shape)}"
        )
    if depths.dim() != 2 or depths.shape[0] != B:
        raise InputError(f"depths must have shape (B={B}, d), got {tuple(depths.shape)}")
    ref = features[:, 0, :, None]  # (B, C, 1, h, w), the same on every plane
    total = ref.expand(B, C, depths.shape[1], h, w)
    total_sq = total * total
    ref_cam = to_pinhole_camera(K_feat[:, 0], E[:, 0], h, w)
    for v in range(1, N):
        src_cam = to_pinhole_camera(K_feat[:, v], E[:, v], h, w)
        warped, _ = remap_to_planes(features[:, v], ref_cam, src_cam, depths)
        total = total + warped
        total_sq = total_sq + warped * warped
    mean = total / N
    return total_sq / N - mean * mean
