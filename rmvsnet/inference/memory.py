"""Memory model of the engine: the peak bytes of a (tiled) sweep, the tile that fits a budget, and the
memory a device has.

Memory model (:func:`estimate_memory_bytes`): bytes = inputs (N·3·H·W) + features (N·C·h·w) + outputs
(depth, prob, index) + max(feature-tile working set, sweep-tile working set), the sweep's an explicit count
of the tensors alive at its peak times the element size, the feature stage's measured per input pixel,
both with a 10 % margin, plus the heap the allocator keeps (:class:`MemoryModel`). ``max_memory_gb``
picks the largest tile whose estimate fits (:func:`choose_tile`). ``benchmarks/scale.py`` validates the
model against the measured peak RSS (docs/RESULTS.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rmvsnet.errors import InputError
from rmvsnet.inference.native_step import NativeGRUStep
from rmvsnet.inference.tiles import DEFAULT_OVERLAP, round_up
from rmvsnet.models.cnn3d import SlidingWindowUNet3D
from rmvsnet.models.features import FEATURE_STRIDE

__all__ = ["MAX_FEATURE_TILE", "MEMORY_MODEL", "MemoryModel", "choose_tile", "device_memory_bytes",
           "estimate_memory_bytes", "estimate_model_memory_bytes", "memory_kw", "refinement_memory_bytes"]

#: Largest input tile of the feature stage (full-resolution pixels): exact at any size, and it keeps the
#: feature stage's working set (~54 floats per input pixel, measured) below the sweep's.
MAX_FEATURE_TILE = 2048
#: Receptive radius of the paper's feature net (input pixels), for the memory model; the inference
#: itself computes it from the layers (:func:`rmvsnet.inference.tiles.feature_receptive_field`).
FEATURE_RADIUS = 20


def device_memory_bytes(device: torch.device | str = "cpu") -> int | None:
    """Memory free for the engine on a device: CUDA's free device memory (``torch.cuda.mem_get_info``), or
    for the CPU ``MemAvailable`` of /proc/meminfo (Linux); None when unknown."""
    device = torch.device(device)
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free)
    if device.type != "cpu":
        return None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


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
    #: per input pixel of the authors' UNet feature net (full resolution, GroupNorm)
    feature_stage_unet: float = 200.0
    #: the authors' GroupNorm ConvGRU: temporaries per pixel in units of the first cell's width
    cell_maps_gn: float = 14.0
    #: per voxel of the 3D U-Net's padded volume beyond its copy of the cost (2·C) and its first level's
    #: convolution and normalisation outputs (3·base): the scores and the coarser levels
    volume_per_voxel_extra: float = 4.0
    #: the ZNCC sweep, per pixel of the working grid and plane of a chunk: a source's warp, mask and
    #: grid temporaries (11), the windowed means, products and variances (10), score sums (3)
    zncc_per_plane: float = 24.0
    #: the ZNCC sweep per input pixel and view: the weighted RGB copy (3) and the gray image (1)
    zncc_per_input: float = 4.0
    #: the refinement, per pixel of its depth grid (h·upsample × w·upsample): the maps of the problem
    #: (depth, interval, bounds, units, weights, ...) and of the iterations
    refine_per_grid_pixel: float = 40.0
    #: the refinement per photo-grid pixel: the reference (3) and shared maps, and per source its image
    #: (3), projection coefficients (3) and the float64 projections of the set-up (10)
    refine_per_photo_pixel: float = 8.0
    refine_per_photo_pixel_source: float = 16.0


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
    both: bool = False,
    subplane: int = 0,
) -> int:
    """Peak bytes of :func:`rmvsnet.inference.infer` beyond the interpreter, torch and the model themselves.

    Args:
        H, W: image size (full resolution). N: views. D: planes (streaming: memory does not grow with D;
            only the D homographies count). chunk: planes per streaming step (at most D count).
        tile, overlap: tile centre and overlap in full-resolution pixels (None = one tile).
        feature_tile: input tile side of the feature stage (None: the sweep crop's side, ``tile +
            2·overlap``, at most :data:`MAX_FEATURE_TILE`).
        channels: feature channels C.
        input_channels, hidden_channels: the ConvGRU regularizer's widths.
        element_size: bytes per element (4 for float32). include_inputs: count the (B=1) image tensor.
        native: the native backend's memory (:mod:`rmvsnet.inference.native_step`), else the torch backend's.
        both: the ``"both"`` sweep of a recurrent regularizer: the forward sweep's D scores per pixel of the
            crop are kept through the backward sweep (the one term that grows with D).
        subplane: K of the sub-plane depth: the winner ± K scores and the last K planes fed, per pixel.

    Returns:
        estimated peak bytes: inputs + features + outputs + max(margin · feature tile,
        allocator slack + margin · sweep crop) (:class:`MemoryModel`).

    Example:
        >>> small = estimate_memory_bytes(1200, 1600, 5, 256, tile=256)
        >>> small < estimate_memory_bytes(1200, 1600, 5, 256, tile=512) < estimate_memory_bytes(1200, 1600, 5, 256)
        True
    """
    mm = MEMORY_MODEL
    chunk = max(1, min(int(chunk), int(D)))  # a chunk beyond D sweeps D planes at once
    s = FEATURE_STRIDE
    h, w = H // s, W // s
    inputs = N * 3 * H * W * element_size if include_inputs else 0
    features = N * channels * h * w * element_size
    outputs = h * w * (2 * element_size + 8)  # depth, prob, index (int64)
    if tile is None:
        ch, cw = h, w
    else:
        t, o = round_up(tile, s) // s, round_up(overlap, s) // s
        ch, cw = min(h, t + 2 * o), min(w, t + 2 * o)
    ft = min(MAX_FEATURE_TILE, s * max(ch, cw)) if feature_tile is None else round_up(feature_tile, s)
    ft += 2 * round_up(FEATURE_RADIUS, s)
    feature_stage = min(ft, H) * min(ft, W) * (mm.feature_stage_native if native else mm.feature_stage) * element_size
    if native:
        step = NativeGRUStep.buffer_elements(input_channels, tuple(hidden_channels), chunk, ch, cw)
        per_pixel = chunk * channels + step / (ch * cw) + mm.fixed_per_pixel
    else:
        cost_stage = chunk * (3 * channels + mm.grid_per_plane)
        regularizer_stage = chunk * (2 * channels + input_channels) + mm.cell_maps * hidden_channels[0]
        per_pixel = max(cost_stage, regularizer_stage) + sum(hidden_channels) + mm.fixed_per_pixel
    if both:
        per_pixel += D  # the kept forward scores
    if subplane:
        per_pixel += 3 * subplane + 2  # the window, the last K planes fed, one plane of temporaries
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
    lo, hi = FEATURE_STRIDE, round_up(max(H, W), FEATURE_STRIDE)
    if estimate_memory_bytes(H, W, N, D, chunk, lo, overlap, **kw) > budget:
        raise InputError(f"{W}x{H} with N={N} does not fit in {max_memory_gb} GB even with the smallest tile: "
                         f"images and features alone need "
                         f"{estimate_memory_bytes(H, W, N, D, chunk, lo, 0, **kw) / 1e9:.2f} GB")
    while hi - lo > FEATURE_STRIDE:  # bisection on multiples of the stride; the estimate grows with the tile
        mid = round_up((lo + hi) // 2, FEATURE_STRIDE)
        if mid >= hi:
            break
        if estimate_memory_bytes(H, W, N, D, chunk, mid, overlap, **kw) <= budget:
            lo = mid
        else:
            hi = mid
    return lo


def memory_kw(model, element_size: int = 4, feature_tile: int | None = None, native: bool = False,
              direction: str = "forward", subplane: int = 0) -> dict:
    """The :func:`estimate_memory_bytes` widths of a sweepable model (features, GRU or per-plane 2D network),
    whether its ``direction`` keeps D scores per pixel (``"both"`` on a recurrent regularizer), and the
    sub-plane window K."""
    from torch import nn

    from rmvsnet.models.gru import GRURegularizer
    from rmvsnet.models.rmvsnet import is_recurrent

    reg = model.regularizer
    kw = dict(channels=model.feature_net.out_channels, element_size=element_size, feature_tile=feature_tile,
              native=native and isinstance(reg, GRURegularizer), both=direction == "both" and is_recurrent(model),
              subplane=subplane)
    if isinstance(reg, GRURegularizer):
        w = reg.conv_weights()
        kw.update(input_channels=w.reduce.weight.shape[0], hidden_channels=tuple(c.hidden_channels for c in w.cells))
    else:  # a stateless per-plane network: a convolution's input and output per plane, no state
        widths = [m.out_channels for m in reg.modules() if isinstance(m, nn.Conv2d)] or [1]
        kw.update(input_channels=2 * max(widths), hidden_channels=(0,))
    return kw


def estimate_model_memory_bytes(
    model, H: int, W: int, N: int, D: int, chunk: int = 4, tile: int | None = None,
    overlap: int = DEFAULT_OVERLAP, element_size: int = 4, native: bool = False, direction: str = "forward",
    subplane: int = 0,
) -> int:
    """Peak bytes of :func:`rmvsnet.inference.infer` of ``model`` (any model the engine runs), beyond the
    interpreter, torch and the model's parameters; the (B=1) inputs, N views of H×W, included.

    * a sweepable model (gru, spatial, wta): :func:`estimate_memory_bytes` with its widths (:func:`memory_kw`);
    * the authors' network (untiled; UNet features of one view at a time at full resolution, GroupNorm
      ConvGRU): the same count with its feature stage and cells;
    * a full-volume model (cnn3d, memory ∝ D): the features of all views at once, then the C·D·h·w volume,
      the 3D U-Net's padded copy and its first level (:class:`MemoryModel`);
    * the sliding-window U-Net (cnn3d-window, untiled, memory ∝ the window): one view's feature stage at a
      time, then its buffer of ``window + chunk`` cost planes, held twice while a chunk is appended, or once
      beside one window's U-Net (the cnn3d count on ``window`` planes) and the window's scores;
    * the ZNCC sweep: the images, their gray copies and, per plane of a chunk, the warps and window sums at
      its working scale.

    ``chunk`` counts at most D planes; ``direction`` ``"both"`` adds the kept scores of a recurrent
    regularizer (D per pixel of the swept crop); ``subplane`` K the sub-plane window (3K + 2 per pixel of a
    streaming sweep). The counts are conservative: ``tests/robustness/test_memory_model.py``
    checks each against the peak RSS measured at one size.

    Raises:
        InputError: for a model the memory model does not know.

    Example:
        >>> from rmvsnet.models import build_model
        >>> cnn3d = build_model("cnn3d")
        >>> big, small = (estimate_model_memory_bytes(cnn3d, 512, 640, 3, d) for d in (256, 64))
        >>> big > 3 * small
        True
        >>> gru = build_model("gru")
        >>> a, b = (estimate_model_memory_bytes(gru, 512, 640, 3, 64, chunk=c) for c in (4096, 64))
        >>> a == b
        True
    """
    from torch import nn

    from rmvsnet.inference.engine import sweepable
    from rmvsnet.models.authors import AuthorsRMVSNet
    from rmvsnet.models.zncc_sweep import ZNCCSweep

    mm = MEMORY_MODEL
    chunk = max(1, min(int(chunk), int(D)))
    es = element_size
    s = FEATURE_STRIDE
    h, w = H // s, W // s
    inputs = N * 3 * H * W * es
    reg = getattr(model, "regularizer", None)
    if isinstance(reg, SlidingWindowUNet3D):
        C = model.feature_net.out_channels
        features = N * C * h * w * es
        feature_stage = H * W * mm.feature_stage * es  # untiled: one view at a time, the whole image
        planes = min(D, reg.window + chunk) * C * h * w * es
        cost_stage = chunk * (3 * C + mm.grid_per_plane) * h * w * es
        scores = (reg.window + mm.fixed_per_pixel) * h * w * es
        sweep = planes + max(planes + cost_stage, _unet_bytes(reg, min(D, reg.window), h, w, C, es)) + scores
        return int(inputs + features + mm.allocator_slack_bytes + mm.margin * max(feature_stage, sweep))
    if sweepable(model):
        if not getattr(model, "tileable", True):
            tile = None
        kw = memory_kw(model, es, None, native, direction, subplane)
        return estimate_memory_bytes(H, W, N, D, chunk, tile, overlap, **kw)
    if isinstance(model, AuthorsRMVSNet):
        C = model.net.feature_net.out_channels
        hidden = tuple(c.hidden_channels for c in model.net.regularizer.cells)
        features = N * C * h * w * es
        feature_stage = H * W * mm.feature_stage_unet * es  # one view at a time, the whole image
        per_pixel = (chunk * (3 * C + mm.grid_per_plane) + mm.cell_maps_gn * hidden[0] + C + sum(hidden)
                     + mm.fixed_per_pixel)
        if direction == "both":
            per_pixel += D  # the kept forward scores
        if subplane:
            per_pixel += 3 * subplane + 2  # the window, the last K planes fed, one plane of temporaries
        sweep = h * w * per_pixel * es + D * 9 * 8
        return int(inputs + features + max(mm.margin * feature_stage, mm.allocator_slack_bytes + mm.margin * sweep))
    if isinstance(model, ZNCCSweep):
        hz, wz = round(H * model.scale), round(W * model.scale)
        gray = N * H * W * mm.zncc_per_input * es + N * hz * wz * es
        planes = hz * wz * (chunk * mm.zncc_per_plane + mm.fixed_per_pixel) * es
        return int(inputs + mm.allocator_slack_bytes + mm.margin * (gray + planes))
    if hasattr(model, "feature_net") and isinstance(reg, nn.Module):  # a full cost volume (cnn3d)
        C = model.feature_net.out_channels
        features = N * C * h * w * es
        feature_stage = N * H * W * mm.feature_stage * es  # all views in one batch
        volume = D * h * w * C * es
        unet = _unet_bytes(reg, D, h, w, C, es)
        return int(inputs + features + mm.allocator_slack_bytes + mm.margin * max(feature_stage, volume + unet))
    raise InputError(f"no memory model for {type(model).__name__}")


def _unet_bytes(reg, D: int, h: int, w: int, C: int, es: int) -> int:
    """The 3D U-Net's working set on a (C, D, h, w) volume beyond the volume itself (:class:`MemoryModel`)."""
    from torch import nn

    base = next((m.out_channels for m in reg.modules() if isinstance(m, nn.Conv3d)), 1)
    pad = lambda n: n + (-n) % 8  # noqa: E731 - the U-Net pads D, h and w to multiples of 8
    return pad(D) * pad(h) * pad(w) * (2 * C + 3 * base + MEMORY_MODEL.volume_per_voxel_extra) * es


def refinement_memory_bytes(H: int, W: int, N: int, upsample: int, photo_scale: float | None = 1.0,
                            element_size: int = 4) -> int:
    """Peak bytes of the variational refinement (:func:`rmvsnet.pipeline.refine.refine`) of one view of H×W
    with N − 1 sources: its depth grid is (H/4·upsample)×(W/4·upsample), its photo grid ``photo_scale``·H×W
    (never coarser than the depth grid); the images themselves are counted by the sweep's estimate.

    Example:
        >>> refinement_memory_bytes(512, 640, 3, 2) < refinement_memory_bytes(512, 640, 3, 8)
        True
    """
    mm = MEMORY_MODEL
    s = FEATURE_STRIDE
    grid = (H // s) * upsample * (W // s) * upsample
    photo = grid if photo_scale is None else max(grid, round(H * photo_scale) * round(W * photo_scale))
    S = max(1, N - 1)
    per = grid * mm.refine_per_grid_pixel + photo * (mm.refine_per_photo_pixel + S * mm.refine_per_photo_pixel_source)
    return int(mm.allocator_slack_bytes + mm.margin * per * element_size)
