"""Pinhole cameras as batches of tensors: intrinsics ``K`` (B, 3, 3) and world→camera extrinsics
``E`` (B, 4, 4).

Convention:
    * Extrinsics map world to camera: ``X_cam = R @ X_world + t`` with ``E = [[R, t], [0, 1]]``
      (the MVSNet ``cam.txt`` convention). The camera looks down its +z axis, x right, y down.
    * Depth is z-depth (the camera-frame z coordinate), never ray length.
    * Pixel centres are at integer coordinates (as in Kornia): pixel (0, 0) covers [-0.5, 0.5]².
      Resizing an image by factor ``s`` therefore maps ``u' = s·(u + 0.5) − 0.5``, so
      ``f' = s·f`` and ``c' = s·(c + 0.5) − 0.5``. Cropping at ``(x0, y0)`` maps ``c' = c − x0``.
    * A camera is either a :class:`kornia.geometry.camera.PinholeCamera` (intrinsics (B, 4, 4) with ``K`` in
      its top-left block, extrinsics (B, 4, 4) world→camera: Kornia's convention is the one above) or the
      pair of tensors ``K`` (B, 3, 3), ``E`` (B, 4, 4). Functions that take cameras accept either form per
      camera (:func:`take_cameras`); the plane sweep builds its homographies from the ``PinholeCamera``.
"""

from __future__ import annotations

import torch
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.conversions import convert_points_to_homogeneous
from kornia.geometry.linalg import transform_points

from rmvsnet.errors import InputError
from rmvsnet.geometry._checks import check_shape

__all__ = [
    "backproject",
    "camera_centers",
    "from_pinhole_camera",
    "intrinsics_crop",
    "intrinsics_scale",
    "project",
    "quarter_turn",
    "quarter_turns_to_match",
    "relative_pose",
    "similarity_from_points",
    "take_cameras",
    "to_pinhole_camera",
]


def intrinsics_scale(K: torch.Tensor, sx: float, sy: float | None = None) -> torch.Tensor:
    """Intrinsics of an image resized by ``(sx, sy)`` (new size = old size × s).

    Args:
        K: (*, 3, 3) intrinsics.
        sx, sy: scale factors along x and y (``sy`` defaults to ``sx``).

    Returns:
        (*, 3, 3) intrinsics under the integer pixel-centre convention (module docstring).

    Example:
        >>> K = torch.tensor([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
        >>> intrinsics_scale(K, 0.25)[:2].tolist()
        [[25.0, 0.0, 15.5], [0.0, 25.0, 11.5]]
    """
    check_shape(K, ["*", 3, 3], "K")
    sy = sx if sy is None else sy
    out = K.clone()
    out[..., 0, 0] = K[..., 0, 0] * sx
    out[..., 0, 1] = K[..., 0, 1] * sx
    out[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    out[..., 1, 1] = K[..., 1, 1] * sy
    out[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return out


def intrinsics_crop(K: torch.Tensor, x0: float, y0: float) -> torch.Tensor:
    """Intrinsics of the crop whose top-left pixel is ``(x0, y0)`` of the original image.

    Example:
        >>> K = torch.tensor([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
        >>> intrinsics_crop(K, 4, 8)[:2, 2].tolist()
        [60.0, 40.0]
    """
    check_shape(K, ["*", 3, 3], "K")
    out = K.clone()
    out[..., 0, 2] = K[..., 0, 2] - x0
    out[..., 1, 2] = K[..., 1, 2] - y0
    return out


def quarter_turn(K: torch.Tensor, E: torch.Tensor, height: int, width: int, turns: int = 1
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The camera of an (height, width) image turned 90° clockwise ``turns`` times (``torch.rot90(img,
    -turns, (-2, -1))``): the camera rolls about its optical axis, nothing else changes.

    One clockwise turn maps pixel (u, v) to (height − 1 − v, u) (pixel centres at integers) and camera
    coordinates (x, y, z) to (−y, x, z): ``K' = [[fy, s', H − 1 − cy], [0, fx, cx], [0, 0, 1]]`` (zero skew
    assumed) and ``E' = R_z E``.

    Args:
        K: (*, 3, 3) zero-skew intrinsics of the image. E: (*, 4, 4) world→camera. turns: any integer.

    Returns:
        (K', E') of the turned image (of size (width, height) for an odd number of turns).

    Example:
        >>> K = torch.tensor([[100.0, 0, 60], [0, 90.0, 40], [0, 0, 1]]); E = torch.eye(4)
        >>> K1, E1 = quarter_turn(K, E, 96, 128)
        >>> K1[:2].tolist(), E1[:2, :2].tolist()
        ([[90.0, 0.0, 55.0], [0.0, 100.0, 60.0]], [[0.0, -1.0], [1.0, 0.0]])
        >>> K4, E4 = quarter_turn(K, E, 96, 128, turns=4)
        >>> bool(torch.allclose(K4, K) and torch.allclose(E4, E))
        True
    """
    check_shape(K, ["*", 3, 3], "K")
    check_shape(E, ["*", 4, 4], "E")
    R = torch.zeros(4, 4, dtype=E.dtype, device=E.device)
    R[0, 1], R[1, 0], R[2, 2], R[3, 3] = -1, 1, 1, 1
    for _ in range(turns % 4):
        K2 = torch.zeros_like(K)
        K2[..., 0, 0], K2[..., 0, 2] = K[..., 1, 1], height - 1 - K[..., 1, 2]
        K2[..., 1, 1], K2[..., 1, 2] = K[..., 0, 0], K[..., 0, 2]
        K2[..., 2, 2] = 1
        K, E = K2, R @ E
        height, width = width, height
    return K, E


def quarter_turns_to_match(E_ref: torch.Tensor, E_src: torch.Tensor) -> torch.Tensor:
    """Clockwise quarter turns of the source image (:func:`quarter_turn`) that best align its roll with the
    reference camera's: learned features and ZNCC windows are not rotation invariant, so a portrait
    photo among landscape ones matches only once turned like them.

    The roll is the angle θ by which the reference's y axis (image down), seen in the source camera
    (``R_src R_refᵀ e_y``, its x and y), is turned from the source's own y axis; a turn adds 90°, so
    ``round(−θ / 90°) mod 4`` turns bring it nearest to 0. The y axis, not the x axis: cameras around an
    object differ by yaw about the vertical, which keeps the y axis (the x axis of a camera on the far
    side of a ring points the other way, which is not a roll).

    Args:
        E_ref, E_src: (*, 4, 4) world→camera.

    Returns:
        (*) int64 in 0..3.

    Example:
        >>> E = torch.eye(4); _, E1 = quarter_turn(torch.eye(3), E, 8, 8)   # the source turned once
        >>> int(quarter_turns_to_match(E, E)), int(quarter_turns_to_match(E, E1))
        (0, 3)
        >>> yaw = torch.eye(4); yaw[0, 0] = yaw[2, 2] = -1.0   # the camera on the far side of a ring: no turn
        >>> int(quarter_turns_to_match(E, yaw))
        0
    """
    check_shape(E_ref, ["*", 4, 4], "E_ref")
    check_shape(E_src, ["*", 4, 4], "E_src")
    y = (E_src[..., :3, :3] @ E_ref[..., :3, :3].transpose(-1, -2))[..., :, 1]  # ref's y axis, source frame
    theta = torch.atan2(-y[..., 0], y[..., 1])  # 0 for (0, 1, *), 90° for (-1, 0, *): one clockwise turn
    return torch.round(-theta / (torch.pi / 2)).long() % 4


def relative_pose(E_ref: torch.Tensor | PinholeCamera, E_src: torch.Tensor | PinholeCamera) -> torch.Tensor:
    """Pose that maps reference-camera coordinates to source-camera coordinates.

    Args:
        E_ref, E_src: (B, 4, 4) world→camera extrinsics, or the ``PinholeCamera`` s that hold them.

    Returns:
        (B, 4, 4) ``E_src @ E_ref⁻¹`` (ref camera → src camera).

    Example:
        >>> E = torch.eye(4)[None]
        >>> torch.allclose(relative_pose(E, E), E)
        True
    """
    E_ref = E_ref.extrinsics if isinstance(E_ref, PinholeCamera) else E_ref
    E_src = E_src.extrinsics if isinstance(E_src, PinholeCamera) else E_src
    check_shape(E_ref, ["B", 4, 4], "E_ref")
    check_shape(E_src, ["B", 4, 4], "E_src")
    # a general inverse, not Rᵀ: cam.txt rotations are rounded and not exactly orthonormal
    return E_src @ torch.linalg.inv(E_ref)


def camera_centers(E: torch.Tensor) -> torch.Tensor:
    """Camera centres in world coordinates, ``C = −Rᵀ t``.

    Args:
        E: (*, 4, 4) world→camera extrinsics.

    Returns:
        (*, 3) centres.

    Example:
        >>> E = torch.eye(4); E[2, 3] = 5.0
        >>> camera_centers(E).tolist()
        [-0.0, -0.0, -5.0]
    """
    check_shape(E, ["*", 4, 4], "E")
    R = E[..., :3, :3]
    t = E[..., :3, 3:]
    return -(R.transpose(-1, -2) @ t)[..., 0]


def similarity_from_points(src: torch.Tensor, dst: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Least-squares similarity ``dst ≈ s·R·src + t`` between corresponding points (Umeyama 1991), e.g.
    camera centres of a structure-from-motion model (arbitrary frame and scale) and of ground truth.

    Args:
        src, dst: (B, N, 3) corresponding points, N ≥ 3, not collinear.

    Returns:
        s (B,), R (B, 3, 3) a rotation (det +1, no reflection), t (B, 3).

    Example:
        >>> src = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]], dtype=torch.float64)
        >>> Rz = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
        >>> s, R, t = similarity_from_points(src, 2 * src @ Rz.T + torch.tensor([1.0, 2, 3], dtype=torch.float64))
        >>> round(float(s[0]), 6), bool(torch.allclose(R[0], Rz)), [round(v, 6) for v in t[0].tolist()]
        (2.0, True, [1.0, 2.0, 3.0])
    """
    check_shape(src, ["B", "N", 3], "src")
    check_shape(dst, list(src.shape), "dst")
    mu_s, mu_d = src.mean(1, keepdim=True), dst.mean(1, keepdim=True)
    a, b = src - mu_s, dst - mu_d
    cov = b.transpose(1, 2) @ a / src.shape[1]  # (B, 3, 3)
    U, S, Vh = torch.linalg.svd(cov)
    d = torch.ones_like(S)
    d[:, 2] = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vh))  # no reflection
    R = U @ torch.diag_embed(d) @ Vh
    scale = (S * d).sum(-1) / (a * a).sum(-1).mean(-1)
    t = mu_d[:, 0] - scale[:, None] * (R @ mu_s[:, 0, :, None])[..., 0]
    return scale, R, t


def project(
    points: torch.Tensor, K: torch.Tensor | PinholeCamera, E: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points into a camera.

    Args:
        points: (B, N, 3) world points.
        K: (B, 3, 3) intrinsics and E: (B, 4, 4) world→camera extrinsics, or K a ``PinholeCamera`` (E None).

    Returns:
        pixels (B, N, 2) as (u, v) and z-depths (B, N). Points behind the camera get their
        (meaningless) projection; callers mask with ``depth > 0``.

    Example:
        >>> K = torch.tensor([[[10.0, 0, 5], [0, 10, 5], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> uv, z = project(torch.tensor([[[1.0, 0.0, 2.0]]]), K, E)
        >>> uv.tolist(), z.tolist()
        ([[[10.0, 5.0]]], [[2.0]])
    """
    check_shape(points, ["B", "N", 3], "points")
    (camera,), _ = take_cameras((K,) if E is None else (K, E), 1)
    K, E = camera.camera_matrix, camera.extrinsics
    cam = transform_points(E, points)  # (B, N, 3)
    z = cam[..., 2]
    pix = cam @ K.transpose(-1, -2)  # K acts on rays; dividing by z gives pixels
    return pix[..., :2] / pix[..., 2:3], z


def backproject(
    pixels: torch.Tensor, depth: torch.Tensor, K: torch.Tensor | PinholeCamera, E: torch.Tensor | None = None
) -> torch.Tensor:
    """Lift pixels with z-depths to world points (inverse of :func:`project`).

    Args:
        pixels: (B, N, 2) (u, v). depth: (B, N) z-depths.
        K: (B, 3, 3) and E: (B, 4, 4) world→camera, or K a ``PinholeCamera`` (E None).

    Returns:
        (B, N, 3) world points.

    Example:
        >>> K = torch.tensor([[[10.0, 0, 5], [0, 10, 5], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> backproject(torch.tensor([[[10.0, 5.0]]]), torch.tensor([[2.0]]), K, E).tolist()
        [[[1.0, 0.0, 2.0]]]
    """
    check_shape(pixels, ["B", "N", 2], "pixels")
    check_shape(depth, ["B", "N"], "depth")
    (camera,), _ = take_cameras((K,) if E is None else (K, E), 1)
    E = camera.extrinsics
    rays = convert_points_to_homogeneous(pixels) @ camera.intrinsics_inverse()[:, :3, :3].transpose(-1, -2)
    rays = rays / rays[..., 2:3]  # unit z
    cam = rays * depth[..., None]
    return transform_points(torch.linalg.inv(E), cam)


def to_pinhole_camera(K: torch.Tensor, E: torch.Tensor, height: int = 0, width: int = 0) -> PinholeCamera:
    """Wrap (K, E) in a :class:`kornia.geometry.camera.PinholeCamera` (same conventions).

    Args:
        K: (B, 3, 3) intrinsics. E: (B, 4, 4) world→camera extrinsics.
        height, width: image size in pixels (0: not known; nothing here reads it).

    Example:
        >>> cam = to_pinhole_camera(torch.eye(3)[None], torch.eye(4)[None], 4, 6)
        >>> cam.batch_size, int(cam.width[0])
        (1, 6)
    """
    check_shape(K, ["B", 3, 3], "K")
    check_shape(E, ["B", 4, 4], "E")
    B = max(K.shape[0], E.shape[0])
    if K.shape[0] != E.shape[0] and 1 not in (K.shape[0], E.shape[0]):
        raise InputError(f"K and E must have the same batch size (or one of 1), got {tuple(K.shape)} and "
                         f"{tuple(E.shape)}")
    K, E = K.expand(B, 3, 3), E.expand(B, 4, 4)
    K4 = torch.eye(4, dtype=K.dtype, device=K.device).repeat(B, 1, 1)
    K4[:, :3, :3] = K
    h = torch.full((B,), float(height), dtype=K.dtype, device=K.device)
    w = torch.full((B,), float(width), dtype=K.dtype, device=K.device)
    return PinholeCamera(K4, E, h, w)


def from_pinhole_camera(camera: PinholeCamera) -> tuple[torch.Tensor, torch.Tensor]:
    """(K (B, 3, 3), E (B, 4, 4)) from a Kornia ``PinholeCamera``.

    Example:
        >>> K, E = from_pinhole_camera(to_pinhole_camera(torch.eye(3)[None], torch.eye(4)[None], 4, 6))
        >>> K.shape, E.shape
        (torch.Size([1, 3, 3]), torch.Size([1, 4, 4]))
    """
    return camera.camera_matrix, camera.extrinsics


def take_cameras(args: tuple, count: int) -> tuple[list[PinholeCamera], tuple]:
    """Read ``count`` cameras from the front of ``args``, each a ``PinholeCamera`` or a pair ``K`` (B, 3, 3),
    ``E`` (B, 4, 4) (wrapped with :func:`to_pinhole_camera`); returns the cameras and the remaining args.

    Example:
        >>> cam = to_pinhole_camera(torch.eye(3)[None], torch.eye(4)[None])
        >>> cams, rest = take_cameras((cam, torch.eye(3)[None], torch.eye(4)[None], "depths"), 2)
        >>> [type(c).__name__ for c in cams], rest
        (['PinholeCamera', 'PinholeCamera'], ('depths',))
    """
    cams: list[PinholeCamera] = []
    i = 0
    for k in range(count):
        if i < len(args) and isinstance(args[i], PinholeCamera):
            cams.append(args[i])
            i += 1
        elif i + 1 < len(args) and isinstance(args[i], torch.Tensor) and isinstance(args[i + 1], torch.Tensor):
            cams.append(to_pinhole_camera(args[i], args[i + 1]))
            i += 2
        else:
            raise TypeError(f"camera {k + 1} of {count}: expected a kornia PinholeCamera or tensors K (B, 3, 3), "
                            f"E (B, 4, 4), got {[type(a).__name__ for a in args[i : i + 2]]}")
    return cams, tuple(args[i:])
