"""Depth-map filtering before fusion: photometric (probability) and geometric (multi-view
consistency) masks, MVSNet criteria.

Convention: depth maps are (V, H, W) z-depths with 0 meaning "no depth"; ``K`` (V, 3, 3) are the
intrinsics *at the depth maps' resolution* (depth maps from the network are at 1/4 of the image
size; scale K with :func:`rmvsnet.geometry.intrinsics_scale`); ``E`` (V, 4, 4) world→camera.
``sources[v]`` lists the source views of view ``v`` as indices into the V axis (not scene ids).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from rmvsnet.errors import InputError
from rmvsnet.geometry import geometric_consistency
from rmvsnet.geometry._checks import check_shape

__all__ = ["GeometricResult", "photometric_mask", "geometric_filter", "check_sources"]

#: R-MVSNet's probability threshold for its GRU regularizer (MVSNet's 3D CNN used 0.8).
PROB_THRESHOLD_GRU = 0.3
#: MVSNet's geometric criteria: reprojection error, relative depth difference, consistent views.
REPROJ_PX = 1.0
REL_DEPTH = 0.01
MIN_CONSISTENT = 3


class GeometricResult(NamedTuple):
    """Output of :func:`geometric_filter`, all (V, H, W).

    ``mask``: pixel consistent in at least ``min_consistent`` source views. ``count``: number of
    consistent source views (int64). ``mean_depth``: mean of the reference depth and the
    reprojected depths of the consistent sources (equals the depth where ``count`` is 0; 0 where
    there is no depth).
    """

    mask: torch.Tensor
    count: torch.Tensor
    mean_depth: torch.Tensor


def photometric_mask(prob: torch.Tensor, threshold: float = PROB_THRESHOLD_GRU) -> torch.Tensor:
    """Keep pixels whose winning-depth probability reaches ``threshold``.

    Args:
        prob: (V, H, W) probabilities in [0, 1] (any leading shape works).
        threshold: 0.3 for R-MVSNet's GRU model; MVSNet's 3D CNN used 0.8.

    Returns:
        bool mask of ``prob``'s shape; non-finite probabilities are dropped.

    Example:
        >>> photometric_mask(torch.tensor([[[0.1, 0.3, 0.9, float("nan")]]])).tolist()
        [[[False, True, True, False]]]
    """
    if not isinstance(prob, torch.Tensor):
        raise TypeError(f"prob: expected a torch.Tensor, got {type(prob).__name__}")
    return torch.isfinite(prob) & (prob >= threshold)


def check_sources(sources: list[list[int]] | None, num_views: int) -> list[list[int]]:
    """Validate per-view source lists (indices into the V axis); ``None`` means every other view.

    Example:
        >>> check_sources(None, 3)
        [[1, 2], [0, 2], [0, 1]]
    """
    if sources is None:
        return [[s for s in range(num_views) if s != v] for v in range(num_views)]
    if len(sources) != num_views:
        raise InputError(f"sources must hold one list per view ({num_views}), got {len(sources)}")
    out = []
    for v, srcs in enumerate(sources):
        srcs = [int(s) for s in srcs]
        for s in srcs:
            if not 0 <= s < num_views or s == v:
                raise InputError(f"view {v}: source index {s} must be another view's index in 0..{num_views - 1}")
        out.append(list(dict.fromkeys(srcs)))  # drop repeats, keep order
    return out


def geometric_filter(
    depths: torch.Tensor,
    K: torch.Tensor,
    E: torch.Tensor,
    sources: list[list[int]] | None,
    reproj_px: float = REPROJ_PX,
    rel_depth: float = REL_DEPTH,
    min_consistent: int = MIN_CONSISTENT,
    valid: torch.Tensor | None = None,
    max_pixels_per_chunk: int = 1 << 22,
) -> GeometricResult:
    """Multi-view geometric consistency filter (MVSNet): forward-backward check of every view
    against each of its source views with :func:`rmvsnet.geometry.geometric_consistency`.

    A pixel is consistent with a source view when projecting it there, lifting the source depth
    and projecting back lands within ``reproj_px`` pixels and ``rel_depth`` relative depth of the
    start; it is kept when consistent with at least ``min_consistent`` sources.

    Args:
        depths: (V, H, W) z-depths, 0 = none. K: (V, 3, 3) at the depth maps' resolution.
            E: (V, 4, 4) world→camera.
        sources: per view, source indices into the V axis (``None``: all other views).
        valid: optional (V, H, W) bool, e.g. :func:`photometric_mask`; invalid pixels count as
            "no depth" both as reference and as source.
        max_pixels_per_chunk: bound on pixels processed at once (memory), not a result parameter.

    Returns:
        :class:`GeometricResult` with mask, count and mean_depth, each (V, H, W) (computed in
        float32; mean_depth in the input's floating dtype).

    Example:
        >>> K = torch.tensor([[2.0, 0, 1], [0, 2.0, 1], [0, 0, 1]]).expand(2, 3, 3)
        >>> r = geometric_filter(torch.full((2, 3, 3), 2.0), K, torch.eye(4).expand(2, 4, 4), [[1], [0]],
        ...                      min_consistent=1)
        >>> bool(r.mask.all()), r.count.unique().tolist()
        (True, [1])
    """
    check_shape(depths, ["V", "H", "W"], "depths")
    V, H, W = depths.shape
    check_shape(K, [V, 3, 3], "K")
    check_shape(E, [V, 4, 4], "E")
    sources = check_sources(sources, V)
    out_dtype = depths.dtype if depths.is_floating_point() else torch.float32
    # float32 is ample for the 1 px / 1 % criteria and about twice as fast as float64
    d = torch.where(torch.isfinite(depths) & (depths > 0), depths, torch.zeros_like(depths)).float()
    if valid is not None:
        check_shape(valid, [V, H, W], "valid")
        d = torch.where(valid.bool(), d, torch.zeros_like(d))
    K = K.to(d.dtype)
    E = E.to(d.dtype)
    refs = torch.tensor([v for v, srcs in enumerate(sources) for _ in srcs], dtype=torch.long, device=d.device)
    srcs = torch.tensor([s for ss in sources for s in ss], dtype=torch.long, device=d.device)
    count = torch.zeros(V, H, W, dtype=torch.long, device=d.device)
    depth_sum = d.clone()
    step = max(1, max_pixels_per_chunk // (H * W))
    for i in range(0, len(refs), step):
        r, s = refs[i : i + step], srcs[i : i + step]
        ok, z_back, _, _ = geometric_consistency(d[r], K[r], E[r], d[s], K[s], E[s], reproj_px, rel_depth)
        count.index_add_(0, r, ok.long())
        depth_sum.index_add_(0, r, torch.where(ok, z_back, torch.zeros_like(z_back)))
    has = d > 0
    mask = has & (count >= min_consistent)
    mean_depth = torch.where(has, depth_sum / (1 + count).to(d.dtype), torch.zeros_like(d))
    return GeometricResult(mask, count, mean_depth.to(out_dtype))
