"""Tiled streaming inference: any image size in bounded memory.

R-MVSNet's streaming inference (:meth:`rmvsnet.models.RMVSNet.infer`) already keeps only O(h·w) maps
while it sweeps the depth planes, but its working set (cost chunk, warps, GRU temporaries) is still
proportional to the whole image. Here the reference view is cut into square tiles that are swept one
after the other and stitched, so the working set is proportional to one tile:

1. Features of every view are computed once, in tiles of the *input* image with a margin of the
   feature net's exact receptive radius (20 px for the paper's layers), so they are exactly the
   untiled features. Each image is standardised with the mean/std of the WHOLE image (the model
   standardises per image: a per-tile standardisation would change every feature).
2. Each reference tile is swept over all D planes on its crop of the reference features plus an
   ``overlap`` border; only the centre is kept. Each source contributes only the window of its
   features that the tile's plane-sweep projections can reach (the bounding box of the crop's four
   corners mapped by the homographies of all D planes, an exact bound: for a homography whose
   homogeneous scale is positive on the rectangle, the image of the rectangle is the quadrilateral of
   the mapped corners). The source windows are views, not copies.
3. Per tile the streaming winner-take-all and online log-sum-exp are exactly those of ``infer``.
   The sweep is reorganised for speed, same equations: each source is sampled once for all planes of
   a chunk (no per-plane copies), invalid samples are zeroed through the grid, the variance sums are
   accumulated in place (:func:`_tile_cost`, ~2× faster than :func:`rmvsnet.models.cost.variance_cost`),
   and the ConvGRU's reduce conv runs once per chunk with the cost's negation folded into its weights,
   in channels_last (:func:`gru_step_chunk`); ``compile_step`` compiles the cells with torch.compile.
   Where the native CPU kernels build (the default on a CPU), the sweep runs on them instead
   (:mod:`rmvsnet.pipeline.native_sweep`: the warp, sampling and variance in one C pass over
   channels-last features, the ConvGRU's element-wise work fused around its convolutions; ~2.8× faster),
   and the features are computed channels-last with the BatchNorms folded into the convolutions.

Receptive field and overlap. Features do not limit tiling (step 1 is exact). The regularizer does:
its score at plane j depends on the cost within about ``r_step + j · r_rec`` (feature pixels), where
``r_step`` is the spatial radius of one step through the layer stack (reduce conv, the cells, the score
conv: 8 for the paper's 3×3 ConvGRU stack) and ``r_rec`` the radius the recurrent state adds per depth
step (2 per 3×3 ConvGRU cell: the gates' conv, then the candidate's conv of ``r ⊙ h``); the exact count
(:func:`regularizer_receptive_radius`) is ``2·D + 5`` for the winner over D ≥ 2 planes (517 feature px
= 2068 image px at D = 256): an overlap that large makes tiling exact (:func:`exact_overlap`, tested at
small sizes) but defeats it at scale. The influence of a distant cost decays quickly in practice, so the default
``overlap`` (:data:`DEFAULT_OVERLAP`) is the measured distance beyond which results agree with the
untiled run to the stated tolerance (``benchmarks/scale.py --decay`` measures it): on a 640×512 ring
scene at D = 256 with PyTorch's random initialisation, tile centres are bitwise identical from 8
feature px of overlap on; with the regularizer's weights scaled ×4 (a much stronger recurrence, the
stress test) the influence of a cost falls ~5× per 4 px, and 16 feature px already give identical
argmax and |Δprob| < 1e-6. The default, 32 feature px = 128 image px, doubles that; check trained
weights with ``--decay --weights``.

Memory model (:func:`estimate_memory_bytes`): bytes = inputs (N·3·H·W) + features (N·C·h·w) + outputs
(depth, prob, index) + max(feature-tile working set, sweep-tile working set), the sweep's an explicit count
of the tensors alive at its peak times the element size, the feature stage's measured per input pixel,
both with a 10 % margin, plus the heap the allocator keeps (:class:`MemoryModel`). ``max_memory_gb``
picks the largest tile whose estimate fits. ``benchmarks/scale.py`` validates the model against the
measured peak RSS (within −5…+20 % at 1600×1200 and 6000×4000, tiled and untiled).

Convention: images (B, N, 3, H, W) in [0, 1], view 0 the reference, H and W multiples of 4; K (B, N, 3, 3)
at full resolution, E (B, N, 4, 4) world→camera, depths (B, D) ascending; ``tile`` and ``overlap`` in
full-resolution pixels (rounded up to multiples of the feature stride, 4). Outputs at 1/4 resolution,
as :meth:`RMVSNet.infer`. The model must be in eval mode (BatchNorm with running statistics: training-mode
statistics would differ per tile).
"""

from __future__ import annotations

import math
import time
import warnings
import weakref
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from rmvsnet.errors import InputError
from rmvsnet.geometry import homography_source_coords, intrinsics_crop, intrinsics_scale, plane_sweep_homographies
from rmvsnet.models.features import FEATURE_STRIDE, FeatureNet
from rmvsnet.models.gru import GRURegularizer
from rmvsnet.models.regularizers import DepthRegularizer
from rmvsnet.models.rmvsnet import DIRECTIONS, RMVSNet, check_mvs_inputs
from rmvsnet.models.streaming import StreamingWinnerTakeAll
from rmvsnet.pipeline.native_sweep import NativeGRUStep, channels_last_view, native_cost, native_usable

__all__ = [
    "DEFAULT_OVERLAP",
    "MAX_FEATURE_TILE",
    "MemoryModel",
    "Tile",
    "choose_tile",
    "compiled_cells_step",
    "gru_cells_step",
    "gru_step_chunk",
    "estimate_memory_bytes",
    "exact_overlap",
    "feature_receptive_field",
    "regularizer_receptive_radius",
    "source_window",
    "sweep_features",
    "tile_grid",
    "tiled_features",
    "tiled_infer",
]

#: Default overlap in full-resolution pixels (32 feature pixels): twice the overlap at which the ×4
#: stress test of ``benchmarks/scale.py --decay`` agrees with the untiled run (module docstring).
DEFAULT_OVERLAP = 128
#: Homogeneous scale below which a plane point counts as behind the source camera (as in
#: :func:`rmvsnet.geometry.warp_to_planes`).
BEHIND_CAMERA_EPS = 1e-6
#: Largest input tile of the feature stage (full-resolution pixels): exact at any size, and it keeps the
#: feature stage's working set (~54 floats per input pixel, measured) below the sweep's.
MAX_FEATURE_TILE = 2048
#: Receptive radius of the paper's feature net (input pixels), for the memory model; the inference
#: itself computes it from the layers (:func:`feature_receptive_field`).
FEATURE_RADIUS = 20


# ---------------------------------------------------------------------------------------------- receptive fields
def _conv_radius(conv: nn.Conv2d) -> int:
    k, d = conv.kernel_size[0], conv.dilation[0]
    return d * (k - 1) // 2


def feature_receptive_field(feature_net: FeatureNet) -> tuple[int, int]:
    """Exact receptive radius (input pixels) and total stride of a feature net, from its conv layers.

    Output pixel ``i`` (centred on input pixel ``stride · i``) depends on input pixels within
    ``radius`` of it: ``radius = Σ_l r_l · Π_{m<l} s_m`` over the convolutions in order.

    Example:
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
        cells = [(_conv_radius(c.gates), _conv_radius(c.candidate)) for c in regularizer.cells]
        args = (_conv_radius(regularizer.reduce), cells, _conv_radius(regularizer.score), num_depth)
        return max(_gru_radius(*args, first) for first in range(min(2, num_depth)))
    if regularizer.recurrent or not regularizer.streaming:
        raise InputError(f"no receptive-field rule for {type(regularizer).__name__}")
    return sum(_conv_radius(m) for m in regularizer.modules() if isinstance(m, nn.Conv2d))


def _round_up(x: int, m: int) -> int:
    return -(-x // m) * m


def exact_overlap(model: RMVSNet, num_depth: int) -> int:
    """Overlap (full-resolution pixels, a multiple of 4) that makes tiled inference equal the untiled
    run to rounding: the regularizer's receptive radius over ``num_depth`` planes, times the stride.

    Example:
        >>> exact_overlap(RMVSNet(), 2), exact_overlap(RMVSNet(), 256)
        (36, 2068)
    """
    return FEATURE_STRIDE * regularizer_receptive_radius(model.regularizer, num_depth)


# ---------------------------------------------------------------------------------------------- tiles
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


# ---------------------------------------------------------------------------------------------- features
def tiled_features(
    model: RMVSNet, images: torch.Tensor, feature_tile: int | None = None, channels_last: bool = False
) -> torch.Tensor:
    """Features of every view, computed in input tiles, equal to ``model.features(images)`` (eval mode).

    Args:
        model: an :class:`RMVSNet` in eval mode.
        images: (B, N, 3, H, W), H and W multiples of 4.
        feature_tile: side of the input tiles (full-resolution pixels, rounded up to a multiple of 4;
            None = the whole image); each tile is extended by the feature net's receptive radius.
        channels_last: run the feature net in channels_last (2× faster on a CPU) and store the features
            channels-last (what the native sweep reads); the values are the same to rounding.

    Returns:
        (B, N, C, H/4, W/4), planar or (``channels_last``) with channels-last strides.

    Example:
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
    tile = max(H, W) if feature_tile is None else _round_up(max(1, feature_tile), stride)
    margin = _round_up(radius, stride)  # crops start on the stride grid so features align exactly
    h, w = H // stride, W // stride
    # planar storage for the torch sweep (grid_sample reads it faster), channels-last for the native one
    folded = _fold_batchnorm(fnet.layers) if channels_last else None
    if channels_last:
        out = images.new_empty(B, N, h, w, fnet.out_channels).permute(0, 1, 4, 2, 3)
    else:
        out = images.new_empty(B, N, fnet.out_channels, h, w)
    eps = 1e-5  # standardize_images' default
    for b in range(B):
        for v in range(N):
            img = images[b, v]
            if fnet.normalize_input:  # statistics of the whole image, as the untiled model uses
                var, mean = torch.var_mean(img, dim=(-3, -2, -1), correction=0, keepdim=True)
                inv_std = torch.rsqrt(var + eps)
            for t in tile_grid(h, w, tile // stride, margin // stride):
                crop = img[:, t.cy0 * stride : t.cy1 * stride, t.cx0 * stride : t.cx1 * stride]
                x = ((crop - mean) * inv_std if fnet.normalize_input else crop)[None]
                if channels_last:
                    x = x.contiguous(memory_format=torch.channels_last)
                    f = (fnet.layers(x) if folded is None else _run_folded(folded, x))[0]
                else:
                    f = fnet.layers(x)[0]  # (C, crop h, crop w)
                out[b, v, :, t.y0 : t.y1, t.x0 : t.x1] = f[:, t.y0 - t.cy0 : t.y1 - t.cy0, t.x0 - t.cx0 : t.x1 - t.cx0]
    return out


def _fold_batchnorm(layers: nn.Sequential) -> list[tuple[torch.Tensor, torch.Tensor | None, tuple, tuple, bool]] | None:
    """The feature net's layers (Conv+BN+ReLU blocks, plain convs) as (weight, bias, stride, padding, relu)
    with each eval-mode BatchNorm folded into its conv, weights channels-last: one oneDNN call per layer.
    None for layers of another kind (a custom feature net then runs as it is, on channels-last input)."""
    out = []
    for layer in layers:
        if isinstance(layer, nn.Conv2d):
            conv, bn, relu = layer, None, False
        elif (isinstance(layer, nn.Sequential) and len(layer) == 3 and isinstance(layer[0], nn.Conv2d)
              and isinstance(layer[1], nn.BatchNorm2d) and isinstance(layer[2], nn.ReLU)):
            conv, bn, relu = layer[0], layer[1], True
        else:
            return None
        weight = conv.weight.detach()
        bias = None if conv.bias is None else conv.bias.detach()
        if bn is not None:
            scale = bn.weight.detach() * torch.rsqrt(bn.running_var + bn.eps)
            weight = weight * scale[:, None, None, None]
            bias = bn.bias.detach() - bn.running_mean * scale + (0 if bias is None else bias * scale)
        out.append((weight.contiguous(memory_format=torch.channels_last), bias, conv.stride, conv.padding, relu))
    return out


def _conv_relu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride, padding) -> torch.Tensor:
    """relu(conv2d(x)): oneDNN's conv with a fused ReLU post-op for float32 on the CPU (one pass over the
    output instead of two: the full-resolution layers are memory-bound), else conv2d + relu_."""
    if x.dtype == torch.float32 and x.device.type == "cpu" and not _NO_FUSED_RELU:
        try:
            return torch.ops.mkldnn._convolution_pointwise(x, weight, bias, list(padding), list(stride), [1, 1], 1,
                                                           "relu", [], "")
        except (AttributeError, RuntimeError):  # a torch without the op: the plain path from now on
            _NO_FUSED_RELU.append(True)
    return F.conv2d(x, weight, bias, stride, padding).relu_()


_NO_FUSED_RELU: list[bool] = []


def _run_folded(folded: list, x: torch.Tensor) -> torch.Tensor:
    for weight, bias, stride, padding, relu in folded:
        x = _conv_relu(x, weight, bias, stride, padding) if relu else F.conv2d(x, weight, bias, stride, padding)
    return x


# ---------------------------------------------------------------------------------------------- source windows
def source_window(
    K_ref: torch.Tensor, E_ref: torch.Tensor, K_src: torch.Tensor, E_src: torch.Tensor, depths: torch.Tensor,
    crop: tuple[int, int, int, int], src_size: tuple[int, int],
) -> tuple[int, int, int, int]:
    """Window of a source feature map that a reference crop's plane-sweep samples can touch.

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


# ---------------------------------------------------------------------------------------------- sweep
#: Normalised grid coordinate of masked samples: all four bilinear taps fall outside the map.
OUTSIDE = -4.0


def _normalized_grid(coords: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel (u, v) → grid_sample's [-1, 1] with ``align_corners=True``."""
    scale = coords.new_tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)])
    return coords * scale - 1.0


def _tile_cost(
    ref: torch.Tensor, sources: list[torch.Tensor], K_ref: torch.Tensor, E_ref: torch.Tensor,
    K_srcs: list[torch.Tensor], E_srcs: list[torch.Tensor], depths: torch.Tensor,
) -> torch.Tensor:
    """Variance cost of one crop on ``c`` planes: ref (C, h, w), sources (C, hs, ws) each (any strides),
    K (3, 3) of the crops/windows, E (4, 4), depths (c,) → (1, C, c, h, w).

    Same arithmetic as :func:`rmvsnet.models.cost.variance_cost` (zero for samples outside a source or
    behind it), but each source is sampled ONCE for all c planes (its planes stacked along the grid's
    height) instead of being replicated c times, invalid samples are zeroed through the grid (no
    C-channel mask product) and the sums are accumulated in place.
    """
    C, h, w = ref.shape
    c = depths.shape[0]
    n = 1 + len(sources)
    total = ref[:, None].expand(C, c, h, w).contiguous()  # (C, c, h, w)
    total_sq = (ref * ref)[:, None].expand(C, c, h, w).contiguous()
    for src, K_src, E_src in zip(sources, K_srcs, E_srcs, strict=True):
        hs, ws = src.shape[-2:]
        H = plane_sweep_homographies(K_ref[None], E_ref[None], K_src[None], E_src[None], depths[None])
        coords, z = homography_source_coords(H, h, w)  # (1, c, h, w, 2), (1, c, h, w)
        u, v = coords[..., 0], coords[..., 1]
        valid = (z > BEHIND_CAMERA_EPS) & (u >= 0) & (u <= ws - 1) & (v >= 0) & (v <= hs - 1)
        grid = _normalized_grid(coords, hs, ws)
        # invalid samples go far outside the map, where zero padding makes them exactly 0: the mask is
        # applied to the 2-channel grid instead of the C-channel warp
        grid = grid.masked_fill_(~valid[..., None], OUTSIDE).reshape(1, c * h, w, 2).to(src.dtype)
        warped = F.grid_sample(src[None], grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        warped = warped.view(C, c, h, w)
        total.add_(warped)
        total_sq.addcmul_(warped, warped)
        del warped, grid, coords, z, valid
    total.div_(n)
    total_sq.div_(n).addcmul_(total, total, value=-1.0)  # E[x²] − E[x]²
    return total_sq[None]


CellsStep = Callable[[torch.Tensor, list[torch.Tensor]], tuple[torch.Tensor, list[torch.Tensor]]]
_COMPILED_CELLS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def gru_cells_step(reg: GRURegularizer, x: torch.Tensor, state: list[torch.Tensor]):
    """The recurrent part of one ConvGRU plane: the reduced cost ``x`` (B, C_in, h, w) through the cells
    (the model's own modules) and the score conv → score (B, h, w) and the new state."""
    new_state = []
    for cell, hidden in zip(reg.cells, state, strict=True):
        x = cell(x, hidden)
        new_state.append(x)
    return reg.score(x)[:, 0], new_state


def compiled_cells_step(reg: GRURegularizer) -> CellsStep:
    """:func:`gru_cells_step` compiled with ``torch.compile`` (inductor): the cells' many small element-wise
    ops (concatenations, gates, products) fused around the oneDNN convolutions. Compiled once per
    regularizer; shapes become dynamic after the first tile of another size. Falls back to the eager
    step, with a warning, where compilation fails (e.g. no C++ compiler).
    """
    fn = _COMPILED_CELLS.get(reg)
    if fn is not None:
        return fn

    def flat(x: torch.Tensor, *state: torch.Tensor) -> tuple[torch.Tensor, ...]:
        score, new_state = gru_cells_step(reg, x, list(state))
        return (score, *new_state)

    compiled = torch.compile(flat)
    broken: list[Exception] = []

    def step(x: torch.Tensor, state: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        if not broken:
            try:
                out = compiled(x, *state)
                return out[0], list(out[1:])
            except Exception as e:  # noqa: BLE001 - any backend failure: run eagerly instead
                warnings.warn(f"torch.compile of the GRU step failed ({e.__class__.__name__}); running eagerly",
                              stacklevel=2)
                broken.append(e)
        return gru_cells_step(reg, x, state)

    _COMPILED_CELLS[reg] = step
    return step


def gru_step_chunk(
    reg: GRURegularizer, cost: torch.Tensor, state: list[torch.Tensor], cells_step: CellsStep | None = None
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """``reg.step_chunk`` reorganised for speed, same equations: cost (B, C, c, h, w) → scores (B, c, h, w).

    The reduce conv does not depend on the state, so it runs once on all c planes, with the cost's
    negation folded into its weights (``conv(−x, W) + b = conv(x, −W) + b``: no negated copy); all
    convolutions run in channels_last, oneDNN's native layout (no reorders around each call). Measured
    in ``benchmarks/flops.py``; checked against ``reg.step_chunk`` in the tests.
    """
    B, C, c, h, w = cost.shape
    planes = cost.transpose(1, 2).reshape(B * c, C, h, w).contiguous(memory_format=torch.channels_last)
    red = reg.reduce
    x_all = F.conv2d(planes, -red.weight, red.bias, red.stride, red.padding, red.dilation, red.groups)
    x_all = x_all.reshape(B, c, *x_all.shape[1:])  # (B, c, C_in, h, w), a view
    del planes
    state = [s.contiguous(memory_format=torch.channels_last) for s in state]
    step = cells_step or (lambda x, st: gru_cells_step(reg, x, st))
    scores = []
    for j in range(c):
        score, state = step(x_all[:, j], state)
        scores.append(score)
    return torch.stack(scores, 1), state


def sweep_features(
    model: RMVSNet,
    feats: torch.Tensor,
    K_feat: torch.Tensor,
    E: torch.Tensor,
    depths: torch.Tensor,
    direction: str = "forward",
    chunk: int = 4,
    crop: tuple[int, int, int, int] | None = None,
    max_planes: int | None = None,
    compile_step: bool = False,
    native: bool | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Streaming sweep of one sample on precomputed features (an ``infer`` on features).

    Args:
        model: :class:`RMVSNet` with a streaming regularizer.
        feats: (N, C, h, w) features of the whole views (view 0 the reference).
        K_feat: (N, 3, 3) feature-resolution intrinsics. E: (N, 4, 4). depths: (D,) ascending.
        direction: ``"forward"`` (d_min → d_max) or ``"backward"``.
        chunk: planes warped per step (the regularizer still runs plane by plane).
        crop: (y0, y1, x0, x1) reference feature pixels to sweep (default all); each source
            contributes only its :func:`source_window`.
        max_planes: stop after this many planes (benchmarks: time per plane); default all D.
        compile_step: run the ConvGRU cells through :func:`compiled_cells_step` (GRU only, torch path).
        native: use the native CPU kernels (:mod:`rmvsnet.pipeline.native_sweep`: fused cost, and for the
            GRU the fused cell steps); None = wherever they can run (CPU, float32/64, kernels built).
            Features in channels-last storage (``tiled_features(channels_last=True)``) avoid a copy.

    Returns:
        (best score, best index (long), log-sum-exp), each (h_crop, w_crop).
    """
    if direction not in DIRECTIONS:
        raise InputError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    if chunk < 1:
        raise InputError(f"chunk must be at least 1, got {chunk}")
    N, _, h, w = feats.shape
    D = depths.shape[0]
    y0, y1, x0, x1 = (0, h, 0, w) if crop is None else crop
    ref = feats[0, :, y0:y1, x0:x1]
    K_ref = intrinsics_crop(K_feat[0], x0, y0)
    sources, K_srcs = [], []
    for v in range(1, N):
        sy0, sy1, sx0, sx1 = source_window(K_feat[0], E[0], K_feat[v], E[v], depths, (y0, y1, x0, x1), (h, w))
        sources.append(feats[v, :, sy0:sy1, sx0:sx1])
        K_srcs.append(intrinsics_crop(K_feat[v], sx0, sy0))
    E_srcs = [E[v] for v in range(1, N)]
    order = torch.arange(D, device=feats.device)
    if direction == "backward":
        order = order.flip(0)
    if max_planes is not None:
        order = order[:max_planes]
    reg = model.regularizer
    gru = isinstance(reg, GRURegularizer)
    if native is None:
        native = native_usable(feats) and not compile_step
    if native:
        return _sweep_native(reg, ref, sources, K_ref, E[0], K_srcs, E_srcs, depths, order, chunk)
    cells_step = compiled_cells_step(reg) if compile_step and gru else None
    acc = StreamingWinnerTakeAll()
    state = None
    for s in range(0, order.shape[0], chunk):
        idx = order[s : s + chunk]
        cost = _tile_cost(ref, sources, K_ref, E[0], K_srcs, E_srcs, depths[idx])  # (1, C, c, h, w)
        if state is None:
            state = reg.initial_state(cost[:, :, 0])
        if gru:
            scores, state = gru_step_chunk(reg, cost, state, cells_step)
        else:
            scores, state = reg.step_chunk(cost, state)
        del cost
        acc.update(scores, idx)
    best, index, lse = acc.result()
    return best[0], index[0], lse[0]


def _sweep_native(
    reg: DepthRegularizer, ref: torch.Tensor, sources: list[torch.Tensor], K_ref: torch.Tensor, E_ref: torch.Tensor,
    K_srcs: list[torch.Tensor], E_srcs: list[torch.Tensor], depths: torch.Tensor, order: torch.Tensor, chunk: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`sweep_features`' loop on the native kernels (same outputs as the torch loop, to rounding)."""
    ref = channels_last_view(ref)
    sources = [channels_last_view(s) for s in sources]
    C, h, w = ref.shape
    buf = ref.new_empty(min(chunk, order.shape[0]), h, w, C)  # reused: a fresh buffer per chunk page-faults
    gru = NativeGRUStep(reg, h, w, ref.dtype, buf.shape[0]) if isinstance(reg, GRURegularizer) else None
    acc = StreamingWinnerTakeAll()
    state = None
    for s in range(0, order.shape[0], chunk):
        idx = order[s : s + chunk]
        cost = native_cost(ref, sources, K_ref, E_ref, K_srcs, E_srcs, depths[idx], buf, BEHIND_CAMERA_EPS)
        if gru is not None:  # cost (c, C, h, w) channels-last
            scores = gru(cost)
        else:
            planes = cost.permute(1, 0, 2, 3)[None]  # (1, C, c, h, w) view
            if state is None:
                state = reg.initial_state(planes[:, :, 0])
            scores, state = reg.step_chunk(planes, state)
        acc.update(scores, idx)
    best, index, lse = acc.result()
    return best[0], index[0], lse[0]


# ---------------------------------------------------------------------------------------------- memory model
@dataclass(frozen=True)
class MemoryModel:
    """What is alive at the peaks, per pixel, in elements (see :func:`estimate_memory_bytes`).

    feature_stage: per input pixel of a feature tile, measured (peak RSS of the feature stage alone at
    1600×1200): 54; the count of the standardised crop (3 + 3), a conv output and its BatchNorm output
    at full resolution (8 + 8) and oneDNN's blocked copies of input and output (16 + 8) gives 46.
    The sweep, per pixel of the swept crop, is the larger of two stages plus what lives throughout:
    the cost stage, per plane of a chunk: the cost sum, its sum of squares and one source's warp (3 C)
    and that source's grid temporaries (``grid_per_plane``: homogeneous points 3, pixel coordinates 2,
    normalised grid 2, masks 1, clamped scale 1, padding 2); the regularizer stage: the cost and its
    channels-last copy per plane (2 C), the reduced planes (C_in per plane) and the first cell's
    temporaries (``cell_maps`` maps of its hidden width: concatenations, gates, gated state,
    candidate, blend); throughout: the GRU states (Σ hidden) and ``fixed_per_pixel`` (the pixel grid 5,
    the winner-take-all's best, index, max and sum 5). ``margin`` covers what the count misses (the
    6000×4000 sweep measured 6 % above it); ``allocator_slack_bytes`` the heap the allocator keeps
    after the feature stage, under the sweep (32–130 MiB measured). Validated against the peak RSS in
    ``benchmarks/scale.py``.

    The native path (``native=True``) holds less: its feature stage (channels-last, BatchNorm folded, ReLU
    in place) ``feature_stage_native`` per input pixel (23 measured, 1 view at 1600×1200); its sweep the
    reused cost buffer (chunk · C) and the GRU step's maps (:meth:`NativeGRUStep.buffer_elements`: the
    reduced costs, per channels-last cell its state, [x, h] buffer or r ⊙ h map and conv outputs, the
    planar cells' padded maps, a chunk's scores), plus ``fixed_per_pixel``.
    """

    feature_stage: float = 54.0
    feature_stage_native: float = 26.0
    grid_per_plane: float = 11.0
    cell_maps: float = 11.0
    fixed_per_pixel: float = 10.0
    margin: float = 1.1
    allocator_slack_bytes: int = 128 * 2**20


MEMORY_MODEL = MemoryModel()


def estimate_memory_bytes(
    H: int,
    W: int,
    N: int,
    D: int,
    chunk: int = 4,
    tile: int | None = None,
    overlap: int = DEFAULT_OVERLAP,
    feature_tile: int | None = None,
    channels: int = 32,
    input_channels: int = 16,
    hidden_channels: tuple[int, ...] = (16, 4, 1),
    element_size: int = 4,
    include_inputs: bool = True,
    native: bool = False,
) -> int:
    """Peak bytes of :func:`tiled_infer` beyond the interpreter, torch and the model themselves.

    Args:
        H, W: image size (full resolution). N: views. D: planes (streaming: memory does not grow with D;
            only the D homographies count). chunk: planes per streaming step.
        tile, overlap: tile centre and overlap in full-resolution pixels (None = one tile).
        feature_tile: input tile side of the feature stage (None: the sweep crop's side, ``tile +
            2·overlap``, at most :data:`MAX_FEATURE_TILE`).
        channels: feature channels C.
        input_channels, hidden_channels: the ConvGRU regularizer's widths.
        element_size: bytes per element (4 for float32). include_inputs: count the (B=1) image tensor.
        native: the native CPU kernels' path (:mod:`rmvsnet.pipeline.native_sweep`), else the torch path.

    Returns:
        estimated peak bytes: inputs + features + outputs + max(margin · feature tile,
        allocator slack + margin · sweep crop) (:class:`MemoryModel`).

    Example:
        >>> small = estimate_memory_bytes(1200, 1600, 5, 256, tile=256)
        >>> small < estimate_memory_bytes(1200, 1600, 5, 256, tile=512) < estimate_memory_bytes(1200, 1600, 5, 256)
        True
    """
    mm = MEMORY_MODEL
    s = FEATURE_STRIDE
    h, w = H // s, W // s
    inputs = N * 3 * H * W * element_size if include_inputs else 0
    features = N * channels * h * w * element_size
    outputs = h * w * (2 * element_size + 8)  # depth, prob, index (int64)
    if tile is None:
        ch, cw = h, w
    else:
        t, o = _round_up(tile, s) // s, _round_up(overlap, s) // s
        ch, cw = min(h, t + 2 * o), min(w, t + 2 * o)
    ft = min(MAX_FEATURE_TILE, s * max(ch, cw)) if feature_tile is None else _round_up(feature_tile, s)
    ft += 2 * _round_up(FEATURE_RADIUS, s)
    feature_stage = min(ft, H) * min(ft, W) * (mm.feature_stage_native if native else mm.feature_stage) * element_size
    if native:
        step = NativeGRUStep.buffer_elements(input_channels, tuple(hidden_channels), chunk, ch, cw)
        per_pixel = chunk * channels + step / (ch * cw) + mm.fixed_per_pixel
    else:
        cost_stage = chunk * (3 * channels + mm.grid_per_plane)
        regularizer_stage = chunk * (2 * channels + input_channels) + mm.cell_maps * hidden_channels[0]
        per_pixel = max(cost_stage, regularizer_stage) + sum(hidden_channels) + mm.fixed_per_pixel
    sweep = ch * cw * per_pixel * element_size + D * 9 * 8
    working = max(mm.margin * feature_stage, mm.allocator_slack_bytes + mm.margin * sweep)
    return int(inputs + features + outputs + working)


def choose_tile(
    H: int, W: int, N: int, D: int, chunk: int, max_memory_gb: float, overlap: int = DEFAULT_OVERLAP, **kw
) -> int | None:
    """Largest tile (full-resolution pixels, multiple of 4) whose :func:`estimate_memory_bytes` fits the budget.

    Returns:
        None when the whole image fits as one tile.

    Raises:
        InputError: when even the smallest tile (4 px) does not fit.

    Example:
        >>> t = choose_tile(4000, 6000, 5, 256, 4, max_memory_gb=4.0)
        >>> estimate_memory_bytes(4000, 6000, 5, 256, 4, t) <= 4e9 < estimate_memory_bytes(4000, 6000, 5, 256, 4, t + 4)
        True
    """
    budget = max_memory_gb * 1e9
    if estimate_memory_bytes(H, W, N, D, chunk, None, overlap, **kw) <= budget:
        return None
    lo, hi = FEATURE_STRIDE, _round_up(max(H, W), FEATURE_STRIDE)
    if estimate_memory_bytes(H, W, N, D, chunk, lo, overlap, **kw) > budget:
        raise InputError(f"{W}x{H} with N={N} does not fit in {max_memory_gb} GB even with the smallest tile: "
                         f"images and features alone need "
                         f"{estimate_memory_bytes(H, W, N, D, chunk, lo, 0, **kw) / 1e9:.2f} GB")
    while hi - lo > FEATURE_STRIDE:  # bisection on multiples of the stride; the estimate grows with the tile
        mid = _round_up((lo + hi) // 2, FEATURE_STRIDE)
        if mid >= hi:
            break
        if estimate_memory_bytes(H, W, N, D, chunk, mid, overlap, **kw) <= budget:
            lo = mid
        else:
            hi = mid
    return lo


# ---------------------------------------------------------------------------------------------- entry point
def tiled_infer(
    model: RMVSNet,
    images: torch.Tensor,
    K: torch.Tensor,
    E: torch.Tensor,
    depths: torch.Tensor,
    tile: int | None = None,
    overlap: int | None = None,
    max_memory_gb: float | None = None,
    chunk: int = 4,
    direction: str = "forward",
    feature_tile: int | None = None,
    max_planes: int | None = None,
    compile_step: bool = False,
    timings: dict[str, float] | None = None,
    native: bool | None = None,
) -> dict[str, torch.Tensor]:
    """Winner-take-all depth and probability, computed tile by tile (same outputs as :meth:`RMVSNet.infer`).

    Args:
        model: :class:`RMVSNet` with a streaming regularizer (gru, spatial, wta), in eval mode.
        images: (B, N, 3, H, W). K: (B, N, 3, 3) full resolution. E: (B, N, 4, 4). depths: (B, D) ascending.
        tile: side of the kept tile centres, full-resolution pixels (multiple of 4 after rounding up).
            None: from ``max_memory_gb`` if given, else one tile (the whole image).
        overlap: border swept around each centre and discarded (full-resolution pixels). None:
            :data:`DEFAULT_OVERLAP`, or the exact receptive radius when that is smaller (D small, or a
            non-recurrent regularizer).
        max_memory_gb: memory budget for :func:`choose_tile` (ignored when ``tile`` is given).
        chunk: planes warped per streaming step. direction: sweep direction.
        feature_tile: input tile side of the feature stage (None: the sweep crop's side, at most
            :data:`MAX_FEATURE_TILE`, so the feature stage needs no more memory than the sweep).
        max_planes: sweep only the first P planes of the sweep order (benchmarking; the outputs then
            cover those planes only).
        compile_step: compile the ConvGRU cells with ``torch.compile`` (:func:`compiled_cells_step`;
            a few seconds of compilation first; see ``benchmarks/flops.py`` for whether it pays).
        timings: if given, receives the process CPU seconds of the stages (``features_cpu_s``,
            ``sweep_cpu_s``), their wall seconds (``features_s``, ``sweep_s``), the tile (``tile_px``,
            0 = one tile), the number of tiles (``tiles``) and whether the native kernels ran (``native``).
        native: run the sweep on the native CPU kernels (features then in channels_last); None = where
            they can run (:func:`rmvsnet.pipeline.native_sweep.native_usable`) unless ``compile_step``.

    Returns:
        dict with ``depth`` (B, h, w), ``prob`` (B, h, w) and ``index`` (B, h, w) int64, h = H/4, w = W/4.

    Example:
        >>> net = RMVSNet().eval()
        >>> images = torch.rand(1, 2, 3, 32, 32)
        >>> K = torch.tensor([[32.0, 0, 15.5], [0, 32.0, 15.5], [0, 0, 1]]).expand(1, 2, 3, 3)
        >>> E = torch.eye(4).repeat(1, 2, 1, 1); E[0, 1, 0, 3] = 0.1
        >>> depths = torch.linspace(1, 2, 3)[None]
        >>> ref = net.infer(images, K, E, depths)
        >>> out = tiled_infer(net, images, K, E, depths, tile=16, overlap=exact_overlap(net, 3))
        >>> bool((out["index"] == ref["index"]).all()), bool(torch.allclose(out["prob"], ref["prob"], atol=1e-5))
        (True, True)
    """
    if not isinstance(model, RMVSNet) or not model.regularizer.streaming:
        raise InputError("tiled inference needs an RMVSNet with a streaming regularizer (gru, spatial, wta)")
    if model.training:
        raise InputError("call model.eval() before tiled inference (BatchNorm statistics must not depend on the tile)")
    K, E, depths = check_mvs_inputs(images, K, E, depths)
    B, N, _, H, W = images.shape
    D = depths.shape[1]
    if H % FEATURE_STRIDE or W % FEATURE_STRIDE:
        raise InputError(f"image height and width must be multiples of {FEATURE_STRIDE}, got {H}x{W}")
    if overlap is None:
        overlap = min(DEFAULT_OVERLAP, exact_overlap(model, D))
    if overlap < 0:
        raise InputError(f"overlap must be >= 0, got {overlap}")
    if native is None:
        native = native_usable(images) and not compile_step
    if tile is None and max_memory_gb is not None:
        fnet = model.feature_net
        gru = isinstance(model.regularizer, GRURegularizer)
        kw = dict(channels=fnet.out_channels, element_size=images.element_size(), feature_tile=feature_tile,
                  native=native and gru)
        if gru:
            kw.update(input_channels=model.regularizer.reduce.out_channels,
                      hidden_channels=tuple(c.hidden_channels for c in model.regularizer.cells))
        tile = choose_tile(H, W, N, D, chunk, max_memory_gb, overlap, **kw)
    if tile is not None and tile < 1:
        raise InputError(f"tile must be >= 1, got {tile}")
    h, w = H // FEATURE_STRIDE, W // FEATURE_STRIDE
    t = max(h, w) if tile is None else _round_up(tile, FEATURE_STRIDE) // FEATURE_STRIDE
    o = _round_up(overlap, FEATURE_STRIDE) // FEATURE_STRIDE
    K_feat = intrinsics_scale(K, 1.0 / FEATURE_STRIDE)
    if feature_tile is None:
        feature_tile = min(MAX_FEATURE_TILE, FEATURE_STRIDE * min(max(h, w), t + 2 * o))
    clock = (time.perf_counter(), time.process_time())
    with torch.no_grad():
        feats = tiled_features(model, images, feature_tile, channels_last=native)  # (B, N, C, h, w)
        after_features = (time.perf_counter(), time.process_time())
        num_tiles = 0
        depth = images.new_empty(B, h, w)
        prob = images.new_empty(B, h, w)
        index = torch.empty(B, h, w, dtype=torch.long, device=images.device)
        for b in range(B):
            for tl in tile_grid(h, w, t, o):
                best, idx, lse = sweep_features(model, feats[b], K_feat[b], E[b], depths[b], direction, chunk,
                                                (tl.cy0, tl.cy1, tl.cx0, tl.cx1), max_planes, compile_step, native)
                keep = (slice(tl.y0 - tl.cy0, tl.y1 - tl.cy0), slice(tl.x0 - tl.cx0, tl.x1 - tl.cx0))
                index[b, tl.y0 : tl.y1, tl.x0 : tl.x1] = idx[keep]
                prob[b, tl.y0 : tl.y1, tl.x0 : tl.x1] = torch.exp(best[keep] - lse[keep])
                depth[b, tl.y0 : tl.y1, tl.x0 : tl.x1] = depths[b][idx[keep]]
                del best, idx, lse
                num_tiles += 1
    if timings is not None:
        end = (time.perf_counter(), time.process_time())
        timings.update(features_s=after_features[0] - clock[0], features_cpu_s=after_features[1] - clock[1],
                       sweep_s=end[0] - after_features[0], sweep_cpu_s=end[1] - after_features[1],
                       tile_px=0 if tile is None else FEATURE_STRIDE * t, tiles=num_tiles, native=float(native))
    return {"depth": depth, "prob": prob, "index": index}
