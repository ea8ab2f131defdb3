"""Plane-sweep homography warping of source features onto the reference camera's fronto-parallel planes
``z = d``, with Kornia's cameras and warps.

Convention: with world→camera extrinsics and ``[R | t] = E_src @ E_ref⁻¹`` (ref → src), the plane ``z = d``
of the reference camera induces ``H = K_src (R + t nᵀ / d) K_ref⁻¹``, ``n = (0, 0, 1)``, mapping reference
pixels to source pixels (pixel centres at integers). The third homogeneous coordinate of ``H p`` equals
``z_src / d``, so it is positive exactly when the 3D point lies in front of the source camera. A sample is
valid when that scale exceeds :data:`BEHIND_CAMERA_EPS` and its (u, v) lies in ``[0, W−1] × [0, H−1]`` of
the source; invalid samples are exactly 0 (as in MVSNet).

Cameras: each camera argument is a :class:`kornia.geometry.camera.PinholeCamera` or a pair ``K`` (B, 3, 3),
``E`` (B, 4, 4) (:func:`rmvsnet.geometry.cameras.take_cameras`); the homographies are built from the
``PinholeCamera`` (its ``camera_matrix``, ``intrinsics_inverse()`` and ``extrinsics``).

Two warps, both Kornia's, the same samples:

* :func:`warp_to_planes`, the reference: ``kornia.geometry.transform.warp_perspective(src, H⁻¹)`` on a
  (B·D) batch of the source (Kornia's matrix warp builds its own sampling grid from ``H``).
* :func:`remap_to_planes`, the plane sweep's path (the models' variance cost, hence training and the
  engine's torch backend): the source coordinates of every plane, stacked along the height, sampled with ONE
  ``kornia.geometry.transform.remap`` call per source (no per-plane copies of the source; invalid samples
  moved outside the map, where zero padding makes them exactly 0, so no C-channel mask product). Faster
  than the reference at the sweep's sizes (``benchmarks/warp.py``; figures in docs/RESULTS.md, Engine).
"""

from __future__ import annotations

import torch
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.grid import create_meshgrid
from kornia.geometry.transform import remap, warp_perspective

from rmvsnet.geometry._checks import check_shape
from rmvsnet.geometry.cameras import relative_pose, take_cameras

__all__ = [
    "BEHIND_CAMERA_EPS",
    "homography_source_coords",
    "plane_sweep_homographies",
    "plane_sweep_samples",
    "remap_to_planes",
    "warp_to_plane",
    "warp_to_planes",
]

#: Homogeneous scale ``z_src / d`` below which a plane point counts as behind the source camera.
BEHIND_CAMERA_EPS = 1e-6
#: Pixel coordinate given to invalid samples: all taps of a bilinear (or nearest) sample there are outside
#: the map, so zero padding makes the sample exactly 0.
OUTSIDE_PX = -2.0


def plane_sweep_homographies(*cameras_and_depths: PinholeCamera | torch.Tensor) -> torch.Tensor:
    """Homographies induced by the reference planes ``z = d`` (ref pixels → src pixels).

    Args:
        cameras_and_depths: ``ref, src, depths`` with ``ref``, ``src`` each a ``PinholeCamera`` or a pair
            ``K`` (B, 3, 3) (at the image's resolution), ``E`` (B, 4, 4) world→camera; ``depths`` (B, D) plane
            depths in the reference camera.

    Returns:
        (B, D, 3, 3) homographies.

    Example:
        >>> K = torch.eye(3)[None]; E = torch.eye(4)[None]
        >>> plane_sweep_homographies(K, E, K, E, torch.tensor([[1.0, 2.0]])).shape
        torch.Size([1, 2, 3, 3])
        >>> from rmvsnet.geometry import to_pinhole_camera
        >>> cam = to_pinhole_camera(K, E)
        >>> plane_sweep_homographies(cam, cam, torch.tensor([[1.0, 2.0]])).shape
        torch.Size([1, 2, 3, 3])
    """
    (ref, src), rest = take_cameras(cameras_and_depths, 2)
    if len(rest) != 1:
        raise TypeError(f"expected ref camera, src camera, depths; got {len(rest)} arguments after the cameras")
    (depths,) = rest
    check_shape(depths, [ref.batch_size, "D"], "depths")
    T = relative_pose(ref, src)  # (B, 4, 4)
    R, t = T[:, None, :3, :3], T[:, None, :3, 3:]  # (B, 1, 3, 3), (B, 1, 3, 1)
    n = torch.zeros(1, 1, 1, 3, dtype=depths.dtype, device=depths.device)
    n[..., 2] = 1.0
    plane = R + (t @ n) / depths[..., None, None]  # (B, D, 3, 3)
    K_ref_inv = ref.intrinsics_inverse()[:, None, :3, :3]
    return src.camera_matrix[:, None] @ plane @ K_ref_inv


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


def plane_sweep_samples(
    *cameras_and_depths: PinholeCamera | torch.Tensor,
    out_size: tuple[int, int],
    src_size: tuple[int, int],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where every reference pixel of every plane samples the source, and whether that sample is valid.

    Args:
        cameras_and_depths: ``ref, src, depths`` as :func:`plane_sweep_homographies`.
        out_size: reference (H, W). src_size: source (Hs, Ws).

    Returns:
        homographies (B, D, 3, 3), coords (B, D, H, W, 2) source pixels (u, v), valid (B, D, H, W) bool.
    """
    homs = plane_sweep_homographies(*cameras_and_depths)
    H, W = out_size
    Hs, Ws = src_size
    coords, w = homography_source_coords(homs, H, W)
    u, v = coords[..., 0], coords[..., 1]
    valid = (w > BEHIND_CAMERA_EPS) & (u >= 0) & (u <= Ws - 1) & (v >= 0) & (v <= Hs - 1)
    return homs, coords, valid


def _split(args: tuple) -> tuple[torch.Tensor, tuple]:
    if not args or not isinstance(args[0], torch.Tensor):
        raise TypeError("the first argument must be the source features (B, C, H, W)")
    check_shape(args[0], ["B", "C", "H", "W"], "src")
    return args[0], args[1:]


def warp_to_planes(
    *src_cameras_depths: PinholeCamera | torch.Tensor,
    out_size: tuple[int, int] | None = None,
    mode: str = "bilinear",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp a source feature map onto D fronto-parallel planes of the reference camera: the reference warp,
    Kornia's ``warp_perspective`` with ``H⁻¹`` on a (B·D) batch.

    Args:
        src_cameras_depths: ``src, ref, src_camera, depths``: ``src`` (B, C, Hs, Ws) source features;
            ``ref`` and ``src_camera`` each a ``PinholeCamera`` or ``K`` (B, 3, 3), ``E`` (B, 4, 4)
            world→camera, intrinsics at the feature resolution; ``depths`` (B, D) plane depths.
        out_size: reference (H, W), default the source size. mode: ``'bilinear'`` or ``'nearest'``.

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
    src, rest = _split(src_cameras_depths)
    B, C, Hs, Ws = src.shape
    H, W = (Hs, Ws) if out_size is None else out_size
    homs, _, mask = plane_sweep_samples(*rest, out_size=(H, W), src_size=(Hs, Ws))
    D = homs.shape[1]
    src_rep = src[:, None].expand(B, D, C, Hs, Ws).reshape(B * D, C, Hs, Ws)
    # warp_perspective takes the src → dst map and samples src at M⁻¹ p, so M = H⁻¹
    M = torch.linalg.inv(homs).reshape(B * D, 3, 3).to(src.dtype)
    out = warp_perspective(src_rep, M, (H, W), mode=mode, padding_mode="zeros", align_corners=True)
    out = out.reshape(B, D, C, H, W) * mask[:, :, None].to(src.dtype)
    return out.transpose(1, 2), mask


def remap_to_planes(
    *src_cameras_depths: PinholeCamera | torch.Tensor,
    out_size: tuple[int, int] | None = None,
    mode: str = "bilinear",
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`warp_to_planes` (same arguments, same values) by one Kornia ``remap`` of each source over the
    planes stacked along the height: the plane sweep's warp.

    Returns:
        warped (B, C, D, H, W) (zero where invalid) and mask (B, D, H, W). Differentiable w.r.t. ``src``,
        ``depths`` and the cameras.

    Example:
        >>> K = torch.tensor([[[4.0, 0, 3.5], [0, 4.0, 3.5], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> x = torch.rand(1, 2, 8, 8); d = torch.tensor([[1.0, 2.0]])
        >>> a, ma = remap_to_planes(x, K, E, K, E, d); b, mb = warp_to_planes(x, K, E, K, E, d)
        >>> a.shape, bool((ma == mb).all()), torch.allclose(a, b, atol=1e-6)
        (torch.Size([1, 2, 2, 8, 8]), True, True)
    """
    src, rest = _split(src_cameras_depths)
    B, C, Hs, Ws = src.shape
    H, W = (Hs, Ws) if out_size is None else out_size
    homs, coords, mask = plane_sweep_samples(*rest, out_size=(H, W), src_size=(Hs, Ws))
    D = homs.shape[1]
    maps = coords.masked_fill(~mask[..., None], OUTSIDE_PX).reshape(B, D * H, W, 2).to(src.dtype)
    out = remap(src, maps[..., 0], maps[..., 1], mode=mode, padding_mode="zeros", align_corners=True)
    return out.view(B, C, D, H, W), mask


def warp_to_plane(
    *src_cameras_depth: PinholeCamera | torch.Tensor,
    out_size: tuple[int, int] | None = None,
    mode: str = "bilinear",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp onto one plane per batch item.

    Args:
        src_cameras_depth: as :func:`warp_to_planes`, with ``depth`` (B,) one plane depth per item.

    Returns:
        warped (B, C, H, W) and mask (B, H, W).

    Example:
        >>> K = torch.tensor([[[4.0, 0, 3.5], [0, 4.0, 3.5], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> w, m = warp_to_plane(torch.rand(1, 3, 8, 8), K, E, K, E, torch.tensor([2.0]))
        >>> w.shape, m.shape
        (torch.Size([1, 3, 8, 8]), torch.Size([1, 8, 8]))
    """
    *args, depth = src_cameras_depth
    check_shape(depth, ["B"], "depth")
    out, mask = warp_to_planes(*args, depth[:, None], out_size=out_size, mode=mode)
    return out[:, :, 0], mask[:, 0]
