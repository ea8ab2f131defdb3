"""Plane-sweep homography warping of source features onto the reference camera's
fronto-parallel planes ``z = d``.

Convention: with world→camera extrinsics and ``[R | t] = E_src @ E_ref⁻¹`` (ref → src), the plane
``z = d`` of the reference camera induces ``H = K_src (R + t nᵀ / d) K_ref⁻¹``, ``n = (0, 0, 1)``,
mapping reference pixels to source pixels (pixel centres at integers). The third homogeneous
coordinate of ``H p`` equals ``z_src / d``, so it is positive exactly when the 3D point lies in front
of the source camera.

Sampling: we compute the source coordinates of every reference pixel with the homography and
sample with ``grid_sample`` on a (B·D) batch (the same operation as Kornia's
``warp_perspective(src, H⁻¹)``, which it matches to float precision, see the tests), because that
also yields the validity mask and lets gradients flow to the depths.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import normalize_pixel_coordinates
from kornia.geometry.grid import create_meshgrid

from rmvsnet.geometry._checks import check_shape
from rmvsnet.geometry.cameras import relative_pose

__all__ = ["plane_sweep_homographies", "warp_to_plane", "warp_to_planes", "homography_source_coords"]


def plane_sweep_homographies(
    K_ref: torch.Tensor, E_ref: torch.Tensor, K_src: torch.Tensor, E_src: torch.Tensor, depths: torch.Tensor
) -> torch.Tensor:
    """Homographies induced by the reference planes ``z = d`` (ref pixels → src pixels).

    Args:
        K_ref, K_src: (B, 3, 3) intrinsics at the feature resolution.
        E_ref, E_src: (B, 4, 4) world→camera extrinsics.
        depths: (B, D) plane depths in the reference camera.

    Returns:
        (B, D, 3, 3) homographies.

    Example:
        >>> K = torch.eye(3)[None]; E = torch.eye(4)[None]
        >>> plane_sweep_homographies(K, E, K, E, torch.tensor([[1.0, 2.0]])).shape
        torch.Size([1, 2, 3, 3])
    """
    check_shape(K_ref, ["B", 3, 3], "K_ref")
    check_shape(K_src, ["B", 3, 3], "K_src")
    check_shape(depths, ["B", "D"], "depths")
    T = relative_pose(E_ref, E_src)  # (B, 4, 4)
    R, t = T[:, None, :3, :3], T[:, None, :3, 3:]  # (B, 1, 3, 3), (B, 1, 3, 1)
    n = torch.zeros(1, 1, 1, 3, dtype=depths.dtype, device=depths.device)
    n[..., 2] = 1.0
    plane = R + (t @ n) / depths[..., None, None]  # (B, D, 3, 3)
    return K_src[:, None] @ plane @ torch.linalg.inv(K_ref)[:, None]


def homography_source_coords(
    homographies: torch.Tensor, height: int, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Source pixel coordinates of every reference pixel under each homography.

    Args:
        homographies: (B, D, 3, 3) ref → src.
        height, width: reference image size.

    Returns:
        coords (B, D, H, W, 2) as (u, v) and w (B, D, H, W), the homogeneous scale (> 0 in front
        of the source camera).
    """
    check_shape(homographies, ["B", "D", 3, 3], "homographies")
    grid = create_meshgrid(height, width, normalized_coordinates=False, device=homographies.device,
                           dtype=homographies.dtype).reshape(-1, 2)  # (HW, 2)
    ones = torch.ones_like(grid[:, :1])
    p = torch.cat([grid, ones], dim=-1)  # (HW, 3)
    hp = torch.einsum("bdij,nj->bdni", homographies, p)  # (B, D, HW, 3)
    w = hp[..., 2]
    coords = hp[..., :2] / torch.where(w.abs() < 1e-12, torch.full_like(w, 1e-12), w)[..., None]
    B, D = homographies.shape[:2]
    return coords.reshape(B, D, height, width, 2), w.reshape(B, D, height, width)


def warp_to_planes(
    src: torch.Tensor,
    K_ref: torch.Tensor,
    E_ref: torch.Tensor,
    K_src: torch.Tensor,
    E_src: torch.Tensor,
    depths: torch.Tensor,
    out_size: tuple[int, int] | None = None,
    mode: str = "bilinear",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp a source feature map onto D fronto-parallel planes of the reference camera.

    Args:
        src: (B, C, Hs, Ws) source features (intrinsics ``K_src`` at this resolution).
        K_ref, K_src: (B, 3, 3). E_ref, E_src: (B, 4, 4) world→camera.
        depths: (B, D) plane depths. out_size: reference (H, W), default the source size.
        mode: ``grid_sample`` interpolation.

    Returns:
        warped (B, C, D, H, W), zero where the plane point falls outside the source image or
        behind the source camera, and mask (B, D, H, W) bool marking valid samples.
        Differentiable w.r.t. ``src``, ``depths`` and the cameras.

    Example:
        >>> K = torch.tensor([[[4.0, 0, 3.5], [0, 4.0, 3.5], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> x = torch.rand(1, 2, 8, 8)
        >>> w, m = warp_to_planes(x, K, E, K, E, torch.tensor([[1.0, 2.0]]))
        >>> w.shape, bool(m.all()), torch.allclose(w[:, :, 0], x, atol=1e-6)
        (torch.Size([1, 2, 2, 8, 8]), True, True)
    """
    check_shape(src, ["B", "C", "H", "W"], "src")
    B, C, Hs, Ws = src.shape
    H, W = (Hs, Ws) if out_size is None else out_size
    homs = plane_sweep_homographies(K_ref, E_ref, K_src, E_src, depths)
    D = homs.shape[1]
    coords, w = homography_source_coords(homs, H, W)  # (B, D, H, W, 2)
    u, v = coords[..., 0], coords[..., 1]
    mask = (w > 1e-6) & (u >= 0) & (u <= Ws - 1) & (v >= 0) & (v <= Hs - 1)
    grid = normalize_pixel_coordinates(coords, Hs, Ws).reshape(B * D, H, W, 2)
    src_rep = src[:, None].expand(B, D, C, Hs, Ws).reshape(B * D, C, Hs, Ws)
    out = F.grid_sample(src_rep, grid.to(src.dtype), mode=mode, padding_mode="zeros", align_corners=True)
    out = out.reshape(B, D, C, H, W) * mask[:, :, None].to(src.dtype)
    return out.transpose(1, 2), mask


def warp_to_plane(
    src: torch.Tensor,
    K_ref: torch.Tensor,
    E_ref: torch.Tensor,
    K_src: torch.Tensor,
    E_src: torch.Tensor,
    depth: torch.Tensor,
    out_size: tuple[int, int] | None = None,
    mode: str = "bilinear",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp onto one plane per batch item (the streaming path).

    Args:
        src: (B, C, Hs, Ws). depth: (B,) plane depth. Others as :func:`warp_to_planes`.

    Returns:
        warped (B, C, H, W) and mask (B, H, W).

    Example:
        >>> K = torch.tensor([[[4.0, 0, 3.5], [0, 4.0, 3.5], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> w, m = warp_to_plane(torch.rand(1, 3, 8, 8), K, E, K, E, torch.tensor([2.0]))
        >>> w.shape, m.shape
        (torch.Size([1, 3, 8, 8]), torch.Size([1, 8, 8]))
    """
    check_shape(depth, ["B"], "depth")
    out, mask = warp_to_planes(src, K_ref, E_ref, K_src, E_src, depth[:, None], out_size, mode)
    return out[:, :, 0], mask[:, 0]
