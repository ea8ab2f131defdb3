"""Tiles of the reference view, the receptive fields that size their overlap, and the source windows a
tile's plane sweep can reach.

The reference view is cut into square tiles that are swept one after the other and stitched, so the
sweep's working set is proportional to one tile (:mod:`rmvsnet.inference.engine`).

Receptive field and overlap. Features do not limit tiling (they are computed exactly, in input tiles
with a margin of the feature net's receptive radius). The regularizer does: its score at plane j depends
on the cost within about ``r_step + j · r_rec`` (feature pixels), where ``r_step`` is the spatial radius
of one step through the layer stack (reduce conv, the cells, the score conv: 8 for the paper's 3×3
ConvGRU stack) and ``r_rec`` the radius the recurrent state adds per depth step (2 per 3×3 ConvGRU cell:
the gates' conv, then the candidate's conv of ``r ⊙ h``); the exact count
(:func:`regularizer_receptive_radius`) is ``2·D + 5`` for the winner over D ≥ 2 planes (517 feature px
= 2068 image px at D = 256): an overlap that large makes tiling exact (:func:`exact_overlap`, tested at
small sizes) but defeats it at scale. The influence of a distant cost decays quickly in practice, so the
default ``overlap`` (:data:`DEFAULT_OVERLAP`) is the measured distance beyond which results agree with the
untiled run to the stated tolerance (``benchmarks/scale.py --decay`` measures it; docs/RESULTS.md).

Convention: tiles and crops in feature pixels (1/4 resolution), end exclusive.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import nn

from rmvsnet.errors import InputError
from rmvsnet.geometry import plane_sweep_homographies
from rmvsnet.models.features import FEATURE_STRIDE
from rmvsnet.models.gru import GRURegularizer
from rmvsnet.models.regularizers import DepthRegularizer

__all__ = [
    "BEHIND_CAMERA_EPS",
    "DEFAULT_OVERLAP",
    "Tile",
    "exact_overlap",
    "feature_receptive_field",
    "regularizer_receptive_radius",
    "round_up",
    "source_window",
    "tile_grid",
]

#: Default overlap in full-resolution pixels (32 feature pixels): twice the overlap at which the ×4
#: stress test of ``benchmarks/scale.py --decay`` agrees with the untiled run.
DEFAULT_OVERLAP = 128
#: Homogeneous scale below which a plane point counts as behind the source camera (as in
#: :func:`rmvsnet.geometry.warp_to_planes`).
BEHIND_CAMERA_EPS = 1e-6


def round_up(x: int, m: int) -> int:
    """The smallest multiple of m that is >= x."""
    return -(-x // m) * m


def _conv_radius(conv: nn.Conv2d) -> int:
    k, d = conv.kernel_size[0], conv.dilation[0]
    return d * (k - 1) // 2


def feature_receptive_field(feature_net: nn.Module) -> tuple[int, int]:
    """Exact receptive radius (input pixels) and total stride of a feature net, from its conv layers.

    Output pixel ``i`` (centred on input pixel ``stride · i``) depends on input pixels within
    ``radius`` of it: ``radius = Σ_l r_l · Π_{m<l} s_m`` over the convolutions in order.

    Example:
        >>> from rmvsnet.models import FeatureNet
        >>> feature_receptive_field(FeatureNet())
        (20, 4)
    """
    radius, jump = 0, 1
    for m in feature_net.modules():
        if isinstance(m, nn.Conv2d):
            radius += _conv_radius(m) * jump
            jump *= m.stride[0]
    return radius, jump


def _gru_radius(reduce_r: int, cell_r: list[tuple[int, int]], score_r: int, num_depth: int, first: int) -> int:
    """Radius at which the scores of all planes depend on the cost of plane ``first``.

    ``a[l]`` is the radius at which cell l's state at the current step depends on that cost (None: not
    at all). A cell with gate radius g and candidate radius c maps ``x`` and a non-zero ``h`` at radius
    ``g + c`` (the candidate convolves ``σ(gates) ⊙ h``), but ``x`` only at ``max(g, c)`` while ``h ≡ 0``
    (step 0, where ``r ⊙ h`` and ``u ⊙ h`` vanish).
    """
    a: list[int | None] = [None] * len(cell_r)
    best = -1
    for t in range(first, num_depth):
        x: int | None = reduce_r if t == first else None
        for ell, (g, c) in enumerate(cell_r):
            via_x = None if x is None else x + (max(g, c) if t == 0 else g + c)
            via_h = None if a[ell] is None else a[ell] + g + c
            a[ell] = max((r for r in (via_x, via_h) if r is not None), default=None)
            x = a[ell]
        if x is not None:
            best = max(best, x + score_r)
    return best


def regularizer_receptive_radius(regularizer: DepthRegularizer, num_depth: int) -> int:
    """Exact spatial radius (feature pixels) of the costs that the winner over ``num_depth`` planes depends on.

    For the ConvGRU stack, a plane's cost enters through the reduce conv, climbs the cells and leaves
    through the score conv; the recurrent state carries it to later planes, each step widening it by a
    cell's ``2·r`` (``h' = u ⊙ h + (1 − u) ⊙ tanh(conv([x, σ(conv([x, h])) ⊙ h]))``: two convs deep in
    ``h``). At plane 0 the state is zero, so the first step widens by one conv only. With the paper's
    3×3 kernels this gives ``2·D + 5`` for D ≥ 2 (5 for D = 1). Planes after the second reach less far
    than the second (fewer recurrent steps), so only the first two are traced. Per-depth 2D
    regularizers span the sum of their conv radii, independent of D.

    Example:
        >>> [regularizer_receptive_radius(GRURegularizer(), d) for d in (1, 2, 3, 256)]
        [5, 9, 11, 517]
    """
    if num_depth < 1:
        raise InputError(f"num_depth must be at least 1, got {num_depth}")
    if isinstance(regularizer, GRURegularizer):
        w = regularizer.conv_weights()
        cells = [(c.gates.radius, c.candidate.radius) for c in w.cells]
        args = (w.reduce.radius, cells, w.score.radius, num_depth)
        return max(_gru_radius(*args, first) for first in range(min(2, num_depth)))
    if regularizer.recurrent or not regularizer.streaming or not regularizer.tileable:
        raise InputError(f"no receptive-field rule for {type(regularizer).__name__}")
    return sum(_conv_radius(m) for m in regularizer.modules() if isinstance(m, nn.Conv2d))


def exact_overlap(model: nn.Module, num_depth: int) -> int:
    """Overlap (full-resolution pixels, a multiple of 4) that makes tiled inference equal the untiled
    run to rounding: the regularizer's receptive radius over ``num_depth`` planes, times the stride.

    Example:
        >>> from rmvsnet.models import RMVSNet
        >>> exact_overlap(RMVSNet(), 2), exact_overlap(RMVSNet(), 256)
        (36, 2068)
    """
    return FEATURE_STRIDE * regularizer_receptive_radius(model.regularizer, num_depth)


@dataclass(frozen=True)
class Tile:
    """One tile on the feature grid: the kept centre ``[y0, y1) × [x0, x1)`` and the swept crop
    ``[cy0, cy1) × [cx0, cx1)`` (centre plus overlap, clipped to the grid), in feature pixels."""

    y0: int
    y1: int
    x0: int
    x1: int
    cy0: int
    cy1: int
    cx0: int
    cx1: int

    @property
    def crop(self) -> tuple[int, int, int, int]:
        """(cy0, cy1, cx0, cx1)."""
        return self.cy0, self.cy1, self.cx0, self.cx1

    @property
    def keep(self) -> tuple[slice, slice]:
        """The centre inside the crop."""
        return slice(self.y0 - self.cy0, self.y1 - self.cy0), slice(self.x0 - self.cx0, self.x1 - self.cx0)


def tile_grid(height: int, width: int, tile: int, overlap: int) -> Iterator[Tile]:
    """Tiles covering an ``height × width`` grid with centres of side ``tile`` and crops ``overlap`` wider.

    Example:
        >>> [(t.x0, t.x1, t.cx0, t.cx1) for t in tile_grid(4, 10, 4, 1)]
        [(0, 4, 0, 5), (4, 8, 3, 9), (8, 10, 7, 10)]
    """
    if tile < 1 or overlap < 0:
        raise InputError(f"tile must be >= 1 and overlap >= 0, got {tile} and {overlap}")
    for y0 in range(0, height, tile):
        y1 = min(y0 + tile, height)
        for x0 in range(0, width, tile):
            x1 = min(x0 + tile, width)
            yield Tile(y0, y1, x0, x1, max(0, y0 - overlap), min(height, y1 + overlap),
                       max(0, x0 - overlap), min(width, x1 + overlap))


def source_window(
    K_ref: torch.Tensor, E_ref: torch.Tensor, K_src: torch.Tensor, E_src: torch.Tensor, depths: torch.Tensor,
    crop: tuple[int, int, int, int], src_size: tuple[int, int],
) -> tuple[int, int, int, int]:
    """Window of a source feature map that a reference crop's plane-sweep samples can touch.

    For a homography whose homogeneous scale is positive on the crop, the image of the rectangle is the
    quadrilateral of its mapped corners, so the bounding box of the four corners over all planes bounds
    every sample.

    Args:
        K_ref, K_src: (3, 3) feature-resolution intrinsics (uncropped). E_ref, E_src: (4, 4) world→camera.
        depths: (D,) plane depths. crop: (y0, y1, x0, x1) reference feature pixels, end exclusive.
        src_size: (h, w) of the source feature map.

    Returns:
        (y0, y1, x0, x1), end exclusive, at least 2×2 (when the map is), containing every valid
        bilinear sample of every crop pixel on every plane; the whole map when some plane point of
        the crop lies behind the source camera (the projection is then unbounded).

    Example:
        >>> K = torch.tensor([[8.0, 0, 7.5], [0, 8.0, 7.5], [0, 0, 1]]); E = torch.eye(4)
        >>> source_window(K, E, K, E, torch.tensor([1.0, 2.0]), (2, 6, 3, 9), (16, 16))
        (2, 6, 3, 9)
    """
    hs, ws = src_size
    y0, y1, x0, x1 = crop
    corners = torch.tensor([[x0, y0, 1.0], [x1 - 1, y0, 1.0], [x0, y1 - 1, 1.0], [x1 - 1, y1 - 1, 1.0]],
                           dtype=K_ref.dtype, device=K_ref.device)
    H = plane_sweep_homographies(K_ref[None], E_ref[None], K_src[None], E_src[None], depths[None])[0]  # (D, 3, 3)
    q = torch.einsum("dij,kj->dki", H, corners)  # (D, 4, 3)
    if not bool((q[..., 2] > BEHIND_CAMERA_EPS).all()):
        return 0, hs, 0, ws
    uv = q[..., :2] / q[..., 2:]
    umin, vmin = uv.reshape(-1, 2).amin(0).tolist()
    umax, vmax = uv.reshape(-1, 2).amax(0).tolist()

    def clamp_range(lo: float, hi: float, n: int) -> tuple[int, int]:
        a = min(max(math.floor(lo), 0), n - 1)
        b = min(max(math.ceil(hi), 0), n - 1)
        if b - a < 1:  # keep two pixels (a 1-pixel map cannot be normalised for grid_sample)
            a, b = (a, a + 1) if a + 1 < n else (max(0, a - 1), a)
        return a, b + 1

    sy0, sy1 = clamp_range(vmin, vmax, hs)
    sx0, sx1 = clamp_range(umin, umax, ws)
    return sy0, sy1, sx0, sx1
