"""Depth hypotheses for the plane sweep.

Convention: hypotheses are always returned in ascending depth (index 0 = ``d_min``,
index D−1 = ``d_max``), for both uniform and inverse-depth sampling. "Forward" order sweeps
index 0 → D−1 (near → far), "backward" order D−1 → 0.
"""

from __future__ import annotations

import torch
from kornia.geometry.camera import PinholeCamera

from rmvsnet.errors import InputError
from rmvsnet.geometry._checks import check_shape
from rmvsnet.geometry.cameras import backproject, take_cameras

__all__ = ["depth_at_index", "depth_hypotheses", "nearest_hypothesis_index", "num_depth_from_resolution"]


def _as_batch(x: torch.Tensor | float, ref: torch.Tensor | None = None) -> torch.Tensor:
    t = torch.as_tensor(x, dtype=torch.float64 if ref is None else ref.dtype)
    return t.reshape(-1)


def depth_hypotheses(
    depth_min: torch.Tensor | float,
    depth_max: torch.Tensor | float,
    num_depth: int,
    inverse: bool = True,
) -> torch.Tensor:
    """Depth planes between ``depth_min`` and ``depth_max``.

    Inverse sampling is uniform in 1/d (paper supplementary):
    ``d(i) = ((1/d_min − 1/d_max)·i/(D−1) + 1/d_max)⁻¹``, reordered ascending.

    Args:
        depth_min, depth_max: (B,) tensors or floats, ``0 < d_min < d_max``.
        num_depth: D ≥ 2.
        inverse: inverse-depth (default) or uniform sampling.

    Returns:
        (B, D) ascending depths, dtype of ``depth_min`` (float64 for Python floats).

    Example:
        >>> depth_hypotheses(1.0, 4.0, 4, inverse=False).tolist()
        [[1.0, 2.0, 3.0, 4.0]]
        >>> [round(d, 4) for d in depth_hypotheses(1.0, 4.0, 4).tolist()[0]]
        [1.0, 1.3333, 2.0, 4.0]
    """
    dmin = _as_batch(depth_min, depth_min if isinstance(depth_min, torch.Tensor) else None)
    dmax = _as_batch(depth_max, dmin).to(dmin)
    if num_depth < 2:
        raise InputError(f"number of depth planes must be at least 2, got {num_depth}")
    if not bool(torch.all((dmin > 0) & (dmax > dmin) & torch.isfinite(dmax))):
        raise InputError(
            f"depth range must satisfy 0 < d_min < d_max, got d_min={dmin.tolist()}, d_max={dmax.tolist()}"
        )
    s = torch.linspace(0, 1, num_depth, dtype=dmin.dtype, device=dmin.device)[None]  # (1, D)
    if inverse:
        inv = (1 / dmin[:, None] - 1 / dmax[:, None]) * (1 - s) + 1 / dmax[:, None]
        return 1 / inv
    return dmin[:, None] + (dmax - dmin)[:, None] * s


def depth_at_index(depths: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Depth at fractional plane indices, in the planes' own spacing.

    Between planes i and i + 1 the depth is interpolated linearly in 1/d when the planes are uniform in
    1/d (inverse sampling, to 1e-4 of a spacing), else linearly in d; integer indices give the planes exactly.

    Args:
        depths: (B, D) ascending planes, D ≥ 2. index: (B, h, w) float indices, clamped to [0, D − 1]
            (NaN stays NaN).

    Returns:
        (B, h, w) depths, differentiable in ``index``.

    Example:
        >>> planes = depth_hypotheses(1.0, 4.0, 4)  # 1, 4/3, 2, 4
        >>> at = depth_at_index(planes, torch.tensor([[[1.0, 1.5, 3.0]]], dtype=torch.float64))
        >>> [round(d, 4) for d in at.flatten().tolist()]  # 1.5: 1 / mean(3/4, 1/2)
        [1.3333, 1.6, 4.0]
    """
    check_shape(depths, ["B", "D"], "depths")
    B, D = depths.shape
    if D < 2:
        raise InputError(f"depth_at_index needs at least 2 planes, got {D}")
    inv = 1 / depths
    steps = inv[:, 1:] - inv[:, :-1]
    inverse = bool(((steps - steps.mean(1, keepdim=True)).abs() <= 1e-4 * steps.abs().mean(1, keepdim=True)).all())
    values = inv if inverse else depths
    f = index.to(depths.dtype).clamp(0, D - 1)
    lo = f.detach().nan_to_num(0.0).floor().long().clamp(0, D - 2)  # a NaN index gives a NaN depth
    t = f - lo
    flat = lo.reshape(B, -1)
    v0 = values.gather(1, flat).reshape(lo.shape)
    v1 = values.gather(1, flat + 1).reshape(lo.shape)
    v = v0 + t * (v1 - v0)
    return 1 / v if inverse else v


def nearest_hypothesis_index(
    depth: torch.Tensor,
    depth_min: torch.Tensor | float,
    depth_max: torch.Tensor | float,
    num_depth: int,
    inverse: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Index of the nearest hypothesis (in the sampling's own spacing) for each depth.

    Args:
        depth: (B, H, W) depths; 0 or non-finite = no ground truth.
        depth_min, depth_max: (B,) or floats. num_depth: D. inverse: sampling used.

    Returns:
        index (B, H, W) int64 in [0, D−1] and valid (B, H, W) bool: GT present and within
        half a plane spacing of the range.

    Example:
        >>> idx, ok = nearest_hypothesis_index(torch.tensor([[[1.1, 2.9, 9.0]]]), 1.0, 4.0, 4, inverse=False)
        >>> idx.tolist(), ok.tolist()
        ([[[0, 2, 3]]], [[[True, True, False]]])
    """
    check_shape(depth, ["B", "H", "W"], "depth")
    B = depth.shape[0]
    dmin = _as_batch(depth_min, depth).to(depth).expand(B)[:, None, None]
    dmax = _as_batch(depth_max, depth).to(depth).expand(B)[:, None, None]
    if inverse:
        pos = (1 / depth.clamp_min(1e-12) - 1 / dmin) / (1 / dmax - 1 / dmin) * (num_depth - 1)
    else:
        pos = (depth - dmin) / (dmax - dmin) * (num_depth - 1)
    valid = torch.isfinite(depth) & (depth > 0) & (pos > -0.5) & (pos < num_depth - 0.5)
    index = pos.nan_to_num(0.0).round().clamp(0, num_depth - 1).long()
    return index, valid


def num_depth_from_resolution(
    *camera_and_range: PinholeCamera | torch.Tensor,
) -> torch.Tensor:
    """Number of inverse-depth planes that matches the image resolution (paper supplementary).

    The image centre and its +1 px neighbour are back-projected at ``d_min``; ρ is their distance
    and ``D = (1/d_min − 1/d_max) / (1/d_min − 1/(d_min + ρ))``.

    Args:
        camera_and_range: ``camera, depth_min, depth_max``: the camera a ``PinholeCamera`` or K (B, 3, 3),
            E (B, 4, 4); depth_min, depth_max (B,).

    Returns:
        (B,) int64, at least 2.

    Example:
        >>> K = torch.tensor([[[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]]], dtype=torch.float64)
        >>> num_depth_from_resolution(K, torch.eye(4, dtype=torch.float64)[None],
        ...     torch.tensor([1.0], dtype=torch.float64), torch.tensor([3.0], dtype=torch.float64)).tolist()
        [67]
    """
    (camera,), rest = take_cameras(camera_and_range, 1)
    if len(rest) != 2:
        raise TypeError(f"num_depth_from_resolution: expected camera, depth_min, depth_max; got {len(rest)} "
                        "arguments after the camera")
    depth_min, depth_max = rest
    K = camera.camera_matrix
    B = K.shape[0]
    cx, cy = K[:, 0, 2], K[:, 1, 2]
    pix = torch.stack([torch.stack([cx, cy], -1), torch.stack([cx + 1, cy], -1)], 1)  # (B, 2, 2)
    dmin = torch.as_tensor(depth_min, dtype=K.dtype, device=K.device).reshape(-1).expand(B)
    dmax = torch.as_tensor(depth_max, dtype=K.dtype, device=K.device).reshape(-1).expand(B)
    pts = backproject(pix, dmin[:, None].expand(B, 2), camera)
    rho = (pts[:, 0] - pts[:, 1]).norm(dim=-1)
    d = (1 / dmin - 1 / dmax) / (1 / dmin - 1 / (dmin + rho))
    return d.round().long().clamp_min(2)
