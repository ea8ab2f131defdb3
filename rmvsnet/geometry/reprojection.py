"""Reprojection of depth maps between cameras, and the geometric consistency check used for
filtering (MVSNet criteria).

Convention: depth maps are (B, H, W) z-depths with 0 meaning "no depth"; pixel centres at integers;
world→camera extrinsics (see :mod:`rmvsnet.geometry.cameras`). Each camera argument is a Kornia
``PinholeCamera`` or the pair ``K`` (B, 3, 3), ``E`` (B, 4, 4).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.conversions import normalize_pixel_coordinates
from kornia.geometry.grid import create_meshgrid

from rmvsnet.geometry._checks import check_shape
from rmvsnet.geometry.cameras import backproject, project, take_cameras

__all__ = ["depth_to_points", "reproject_depth", "sample_map", "geometric_consistency"]


def _pixels(B: int, H: int, W: int, like: torch.Tensor) -> torch.Tensor:
    g = create_meshgrid(H, W, normalized_coordinates=False, device=like.device, dtype=like.dtype)
    return g.reshape(1, H * W, 2).expand(B, H * W, 2)


def depth_to_points(depth: torch.Tensor, *camera: PinholeCamera | torch.Tensor) -> torch.Tensor:
    """Back-project every pixel of a depth map to world coordinates.

    Args:
        depth: (B, H, W) z-depths. camera: a ``PinholeCamera`` or K (B, 3, 3), E (B, 4, 4) world→camera.

    Returns:
        (B, H, W, 3) world points (meaningless where depth is 0; mask with ``depth > 0``).

    Example:
        >>> K = torch.tensor([[[2.0, 0, 1], [0, 2.0, 1], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> depth_to_points(torch.full((1, 3, 3), 2.0), K, E)[0, 1, 2].tolist()
        [1.0, 0.0, 2.0]
    """
    check_shape(depth, ["B", "H", "W"], "depth")
    (cam,), _ = take_cameras(camera, 1)
    B, H, W = depth.shape
    pts = backproject(_pixels(B, H, W, depth), depth.reshape(B, H * W), cam)
    return pts.reshape(B, H, W, 3)


def reproject_depth(
    depth_ref: torch.Tensor, *cameras: PinholeCamera | torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each reference pixel's 3D point lands in the source camera.

    Args:
        depth_ref: (B, H, W). cameras: ``ref, src``, each a ``PinholeCamera`` or K (B, 3, 3), E (B, 4, 4).

    Returns:
        source pixel coordinates (B, H, W, 2) as (u, v) and source z-depths (B, H, W).

    Example:
        >>> K = torch.tensor([[[2.0, 0, 1], [0, 2.0, 1], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> uv, z = reproject_depth(torch.full((1, 3, 3), 2.0), K, E, K, E)
        >>> uv[0, 2, 1].tolist(), z[0, 2, 1].item()
        ([1.0, 2.0], 2.0)
    """
    (ref, src), _ = take_cameras(cameras, 2)
    B, H, W = depth_ref.shape
    pts = depth_to_points(depth_ref, ref).reshape(B, H * W, 3)
    uv, z = project(pts, src)
    return uv.reshape(B, H, W, 2), z.reshape(B, H, W)


def sample_map(values: torch.Tensor, coords: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """Sample (B, C, H, W) maps at pixel coordinates (B, h, w, 2) → (B, C, h, w) (zeros outside)."""
    check_shape(values, ["B", "C", "H", "W"], "values")
    H, W = values.shape[-2:]
    grid = normalize_pixel_coordinates(coords, H, W).to(values.dtype)
    return F.grid_sample(values, grid, mode=mode, padding_mode="zeros", align_corners=True)


def geometric_consistency(
    depth_ref: torch.Tensor,
    *args: PinholeCamera | torch.Tensor | float,
    reproj_px: float = 1.0,
    rel_depth: float = 0.01,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Forward-backward check of a reference depth map against one source depth map.

    Each reference pixel p with depth d is projected into the source view (q), the source depth
    there is sampled (bilinear), q is lifted with it and projected back into the reference (p′, d′).
    p is consistent when ``|p − p′| < reproj_px`` and ``|d′ − d| / d < rel_depth``.

    Args:
        depth_ref: (B, H, W), then ``ref_camera, depth_src, src_camera[, reproj_px[, rel_depth]]``: depth_src
            (B, Hs, Ws); each camera a ``PinholeCamera`` or K (B, 3, 3), E (B, 4, 4).

    Returns:
        mask (B, H, W) bool, reprojected depth d′ (B, H, W), pixel error (B, H, W) and relative
        depth error (B, H, W) (inf where undefined).

    Example:
        >>> K = torch.tensor([[[2.0, 0, 1], [0, 2.0, 1], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> d = torch.full((1, 3, 3), 2.0)
        >>> bool(geometric_consistency(d, K, E, d, K, E)[0].all())
        True
    """
    (ref,), rest = take_cameras(args, 1)
    if not rest:
        raise TypeError("geometric_consistency: expected depth_src after the reference camera")
    depth_src, rest = rest[0], rest[1:]
    (src,), rest = take_cameras(rest, 1)
    if len(rest) > 2:
        raise TypeError(f"geometric_consistency: {len(rest)} arguments after the cameras, expected ≤ 2")
    if len(rest) >= 1:
        reproj_px = float(rest[0])
    if len(rest) == 2:
        rel_depth = float(rest[1])
    check_shape(depth_ref, ["B", "H", "W"], "depth_ref")
    check_shape(depth_src, ["B", "H", "W"], "depth_src")
    B, H, W = depth_ref.shape
    Hs, Ws = depth_src.shape[-2:]
    uv, z = reproject_depth(depth_ref, ref, src)
    inside = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] <= Ws - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= Hs - 1)
    # Nearest sampling where any bilinear neighbour is empty would blend surfaces; use both.
    d_lin = sample_map(depth_src[:, None], uv)[:, 0]
    valid_src = sample_map((depth_src > 0)[:, None].to(depth_src.dtype), uv)[:, 0] > 0.999
    d_s = torch.where(valid_src, d_lin, torch.zeros_like(d_lin))
    pts = backproject(uv.reshape(B, H * W, 2), d_s.reshape(B, H * W), src)
    uv_back, z_back = project(pts, ref)
    uv_back, z_back = uv_back.reshape(B, H, W, 2), z_back.reshape(B, H, W)
    pix = _pixels(B, H, W, depth_ref).reshape(B, H, W, 2)
    err_px = (uv_back - pix).norm(dim=-1)
    err_rel = (z_back - depth_ref).abs() / depth_ref.clamp_min(1e-12)
    ok = inside & valid_src & (depth_ref > 0)
    inf = torch.full_like(err_px, float("inf"))
    err_px = torch.where(ok, err_px, inf)
    err_rel = torch.where(ok, err_rel, inf)
    mask = ok & (err_px < reproj_px) & (err_rel < rel_depth)
    return mask, torch.where(ok, z_back, torch.zeros_like(z_back)), err_px, err_rel
