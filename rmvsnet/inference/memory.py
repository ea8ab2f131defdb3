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
from rmvsnet.models.features import FEATURE_STRIDE

__all__ = ["MAX_FEATURE_TILE", "MEMORY_MODEL", "MemoryModel", "choose_tile", "device_memory_bytes",
           "estimate_memory_bytes"]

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
    """Peak bytes of :func:`rmvsnet.inference.infer` beyond the interpreter, torch and the model themselves.

    Args:
        H, W: image size (full resolution). N: views. D: planes (streaming: memory does not grow with D;
            only the D homographies count). chunk: planes per streaming step.
        tile, overlap: tile centre and overlap in full-resolution pixels (None = one tile).
        feature_tile: input tile side of the feature stage (None: the sweep crop's side, ``tile +
            2·overlap``, at most :data:`MAX_FEATURE_TILE`).
        channels: feature channels C.
        input_channels, hidden_channels: the ConvGRU regularizer's widths.
        element_size: bytes per element (4 for float32). include_inputs: count the (B=1) image tensor.
        native: the native backend's memory (:mod:`rmvsnet.inference.native_step`), else the torch backend's.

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
