"""The depth engine: the one streaming sweep loop, over tiles of the reference view, on a backend.

Every caller (``rmvsnet depth`` / ``reconstruct``, Lightning's ``predict_step`` and validation, the
benchmarks) runs :func:`infer`, so the figures that choose weights are measured on the code users run:

1. Features of every view once (:meth:`Backend.features`; tiled input crops with the feature net's
   receptive margin: exactly the untiled features).
2. Each reference tile (:mod:`rmvsnet.inference.tiles`) is swept over all D planes on its crop plus an
   ``overlap`` border; only the centre is kept. Each source contributes only the window of its features
   that the crop's plane-sweep projections can reach (:func:`~rmvsnet.inference.tiles.source_window`).
3. Per tile, :func:`sweep_features` feeds ``chunk`` planes at a time through the backend's cost and
   regularizer step into the streaming winner-take-all and online log-sum-exp
   (:class:`~rmvsnet.models.streaming.StreamingWinnerTakeAll`), so the winner's softmax probability is
   exact and memory does not grow with D; it also keeps the winner's ± K plane scores, whose softmax-weighted
   mean index places the depth between planes (``subplane``).

The backend (``torch``, the reference, or ``native``, the CPU speed path) is chosen in one place,
:func:`rmvsnet.inference.select.choose_backend`. Models that cannot stream (``cnn3d``, the ZNCC sweep) run
their own ``infer``; models whose ``tileable`` is False (whole-plane normalisations, the sliding-window
3D U-Net) run untiled on the torch backend. A regularizer may score planes later than it is fed them (the
sliding window's U-Net needs a window of planes first): the loop adds the scores of the planes each step
returns, and the rest after the last one (``finish``). :meth:`rmvsnet.models.RMVSNet.infer` stays the
plain, differentiable reference that the tests compare the engine with.

Convention: images (B, N, 3, H, W) in [0, 1], view 0 the reference, H and W multiples of 4; K (B, N, 3, 3)
at full resolution, E (B, N, 4, 4) world→camera, depths (B, D) ascending; ``tile`` and ``overlap`` in
full-resolution pixels (rounded up to multiples of the feature stride, 4). Outputs at 1/4 resolution.
The model must be in eval mode (BatchNorm with running statistics: training-mode statistics would differ
per tile) and on the images' device and dtype.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from rmvsnet.errors import InputError
from rmvsnet.geometry import intrinsics_crop, intrinsics_scale
from rmvsnet.inference.backends import Backend, CropViews, make_backend
from rmvsnet.inference.memory import MAX_FEATURE_TILE, choose_tile, memory_kw
from rmvsnet.inference.tiles import DEFAULT_OVERLAP, exact_overlap, round_up, source_window, tile_grid
from rmvsnet.models.features import FEATURE_STRIDE
from rmvsnet.models.rmvsnet import SWEEP_DIRECTIONS, check_mvs_inputs, is_recurrent, sweep_order
from rmvsnet.models.streaming import (
    DEFAULT_SUBPLANE,
    StreamingWinnerTakeAll,
    accumulate_both_directions,
    lagged_plane_scores,
)

__all__ = ["DEFAULT_DIRECTION", "EngineOptions", "crop_views", "infer", "sweepable", "sweep_features"]

#: the sweep ``rmvsnet depth`` runs: both directions of a recurrent regularizer, each plane scored by the mean
#: of its forward and backward scores. On the tuning scenes (seeds 40010-40014) it scored 0.00-0.05 more pixels
#: within 1 % of the range than the forward sweep alone, for twice the sweep's time (docs/RESULTS.md).
DEFAULT_DIRECTION = "both"


@dataclass
class EngineOptions:
    """How :func:`infer` sweeps.

    backend: ``"auto"`` (:func:`~rmvsnet.inference.select.choose_backend` decides: device, model, a
        measurement on this CPU), ``"torch"`` or ``"native"``.
    chunk: planes per streaming step. direction: ``"both"`` (default, :data:`DEFAULT_DIRECTION`: a recurrent
        regularizer is swept forward, keeping each plane's score (D·h·w floats per tile: memory grows with D),
        then backward, each plane scored by the mean of its two scores; one sweep for other regularizers),
        ``"forward"`` (d_min → d_max, memory independent of D) or ``"backward"``.
    tile: side of the kept tile centres, full-resolution pixels (None: from ``max_memory_gb`` if given,
        else one tile). overlap: border swept around each centre and discarded (None:
        :data:`~rmvsnet.inference.tiles.DEFAULT_OVERLAP`, or the exact receptive radius when smaller).
    max_memory_gb: memory budget that picks the tile (:func:`~rmvsnet.inference.memory.choose_tile`;
        ignored when ``tile`` is given).
    feature_tile: input tile side of the feature stage (None: the sweep crop's side, at most
        :data:`~rmvsnet.inference.memory.MAX_FEATURE_TILE`).
    max_planes: sweep only the first P planes of the sweep order (benchmarks: time per plane).
    compile_step: torch backend: compile the ConvGRU cells with ``torch.compile``.
    subplane: K: the depth is the softmax-weighted mean plane index over the winner ± K planes
        (:class:`~rmvsnet.models.streaming.StreamingWinnerTakeAll`, :func:`~rmvsnet.geometry.depth_at_index`;
        default :data:`~rmvsnet.models.streaming.DEFAULT_SUBPLANE`); 0: the winning plane's depth.
    """

    backend: str = "auto"
    chunk: int = 4
    direction: str = DEFAULT_DIRECTION
    tile: int | None = None
    overlap: int | None = None
    max_memory_gb: float | None = None
    feature_tile: int | None = None
    max_planes: int | None = None
    compile_step: bool = False
    subplane: int = DEFAULT_SUBPLANE


def sweepable(model: nn.Module) -> bool:
    """Whether the engine sweeps this model itself: a feature net and a streaming regularizer."""
    reg = getattr(model, "regularizer", None)
    return hasattr(model, "feature_net") and isinstance(reg, nn.Module) and bool(getattr(reg, "streaming", False))


def crop_views(feats: torch.Tensor | Sequence[torch.Tensor], K_feat: torch.Tensor, E: torch.Tensor,
               depths: torch.Tensor, crop: tuple[int, int, int, int] | None = None) -> CropViews:
    """The reference crop (y0, y1, x0, x1) of one sample's features (N, C, h, w) and each source's window
    (views, not copies), with cropped feature-resolution intrinsics K_feat (N, 3, 3); E (N, 4, 4).
    ``feats`` may also be N maps (C, h_v, w_v) of different sizes: each source's window lies in its own map."""
    N = len(feats)
    h, w = feats[0].shape[-2:]
    y0, y1, x0, x1 = (0, h, 0, w) if crop is None else crop
    sources, K_srcs = [], []
    for v in range(1, N):
        src_size = tuple(feats[v].shape[-2:])
        sy0, sy1, sx0, sx1 = source_window(K_feat[0], E[0], K_feat[v], E[v], depths, (y0, y1, x0, x1), src_size)
        sources.append(feats[v][:, sy0:sy1, sx0:sx1])
        K_srcs.append(intrinsics_crop(K_feat[v], sx0, sy0))
    return CropViews(feats[0][:, y0:y1, x0:x1], tuple(sources), intrinsics_crop(K_feat[0], x0, y0), E[0],
                     tuple(K_srcs), tuple(E[v] for v in range(1, N)))


def sweep_features(
    model: nn.Module, feats: torch.Tensor | Sequence[torch.Tensor], K_feat: torch.Tensor, E: torch.Tensor,
    depths: torch.Tensor, backend: Backend, direction: str = "forward", chunk: int = 4,
    crop: tuple[int, int, int, int] | None = None, max_planes: int | None = None, subplane: int = 0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The sweep loop: one sample's crop over the planes, on precomputed features.

    Args:
        model: a :func:`sweepable` model. feats: (N, C, h, w) in the backend's layout (view 0 the reference),
            or N maps (C, h_v, w_v) of the views' own sizes.
        K_feat: (N, 3, 3) feature-resolution intrinsics. E: (N, 4, 4). depths: (D,) ascending.
        backend: :class:`~rmvsnet.inference.backends.TorchBackend` or ``NativeBackend``.
        direction, chunk: sweep order (:class:`EngineOptions`; a regularizer that does not recur is swept
            d_min → d_max) and planes per step. crop: (y0, y1, x0, x1) feature pixels (all).
        max_planes: stop after this many planes of the sweep order (``"both"``: the first P planes, swept both ways).
        subplane: K of the sub-plane depth (:class:`EngineOptions`; 0: the winning plane's depth).

    Returns:
        (best score, best index (long), log-sum-exp, depth), each (h_crop, w_crop); the depth as
        :meth:`~rmvsnet.models.streaming.StreamingWinnerTakeAll.depth` gives it.
    """
    if direction not in SWEEP_DIRECTIONS:
        raise InputError(f"direction must be one of {SWEEP_DIRECTIONS}, got {direction!r}")
    if chunk < 1:
        raise InputError(f"chunk must be at least 1, got {chunk}")
    both = direction == "both" and is_recurrent(model)
    order = sweep_order(depths.shape[0], direction, depths.device, is_recurrent(model))
    if max_planes is not None:
        order = order[:max_planes]
    views = crop_views(feats, K_feat, E, depths, crop)
    sweep = lambda o: _plane_scores(model, views, depths, backend, o, chunk)  # noqa: E731
    if subplane < 0:
        raise InputError(f"subplane must be >= 0, got {subplane}")
    acc = StreamingWinnerTakeAll(subplane)
    if both:  # the first P planes forward (their scores kept), then backward
        accumulate_both_directions(sweep, order.shape[0], acc, depths.device)
    else:
        for idx, scores in sweep(order):
            acc.update(scores, idx)
    best, index, lse = acc.result()
    return best[0], index[0], lse[0], acc.depth(depths[None])[0]


def _plane_scores(model: nn.Module, views: CropViews, depths: torch.Tensor, backend: Backend, order: torch.Tensor,
                  chunk: int):
    """One sweep over ``order``: yields (plane indices (k,), their scores (1, k, h, w)) chunk by chunk; a
    regularizer that lags (the sliding-window U-Net) scores the earliest k <= c planes not yet scored, and the
    rest after the last chunk (``finish``)."""
    sweep = backend.open(model, views, min(chunk, max(1, order.shape[0])))
    return lagged_plane_scores(order, chunk, lambda planes: sweep.step(sweep.cost(depths[planes])), sweep.finish)


def _check_view_list(model: nn.Module, views: list[torch.Tensor]) -> None:
    """N (B, 3, H_v, W_v) views of different sizes: one batch size, sizes multiples of the feature stride, and
    a model the engine sweeps (non-streaming models take one stacked tensor)."""
    if not sweepable(model):
        name = getattr(model, "regularizer_name", type(model).__name__)
        raise InputError(f"views of different sizes need a streaming regularizer (gru, spatial, wta), not {name}; "
                         "resize the images to one size")
    for v in views:
        if v.dim() != 4 or v.shape[1] != 3 or v.shape[0] != views[0].shape[0]:
            raise InputError(f"each view must be (B, 3, H, W) with one B, got {[tuple(x.shape) for x in views]}")
        if v.shape[-2] % FEATURE_STRIDE or v.shape[-1] % FEATURE_STRIDE:
            raise InputError(f"image height and width must be multiples of {FEATURE_STRIDE}, got "
                             f"{v.shape[-2]}x{v.shape[-1]}")


def infer(
    model: nn.Module, images: torch.Tensor | Sequence[torch.Tensor], K: torch.Tensor, E: torch.Tensor,
    depths: torch.Tensor, options: EngineOptions | None = None, *, timings: dict[str, float] | None = None, **overrides,
) -> dict[str, torch.Tensor]:
    """Winner-take-all depth and probability of each reference view, through the engine.

    Args:
        model: a model in eval mode: an :class:`~rmvsnet.models.RMVSNet` (streaming regularizers are swept
            here; ``cnn3d`` runs its own ``infer``), any model with ``feature_net`` and a streaming
            ``regularizer`` (``tileable`` False: untiled, torch backend), or one with an ``infer`` of
            RMVSNet's signature (the ZNCC sweep).
        images: (B, N, 3, H, W), or N tensors (B, 3, H_v, W_v) for views of different sizes (each view's
            features at its own size; each source sampled within its own image; outputs at the reference's
            size; streaming regularizers only). K: (B, N, 3, 3) full resolution, each view's for its size.
            E: (B, N, 4, 4). depths: (B, D) ascending.
        options: :class:`EngineOptions`; ``overrides`` replace its fields (``infer(..., tile=256)``).
        timings: if given, receives the process CPU seconds of the stages (``features_cpu_s``,
            ``sweep_cpu_s``), their wall seconds (``features_s``, ``sweep_s``), the tile (``tile_px``,
            0 = one tile), the number of tiles (``tiles``) and whether the native backend ran (``native``).

    Returns:
        dict with ``depth`` (B, h, w) (between planes: :class:`EngineOptions` ``subplane``), ``prob`` (B, h, w)
        the winner's probability and ``index`` (B, h, w) int64 the winner, h = H/4, w = W/4.

    Example:
        >>> from rmvsnet.models import RMVSNet
        >>> net = RMVSNet().double().eval()  # float64: an untrained net's near-uniform scores tie in float32
        >>> images = torch.rand(1, 2, 3, 32, 32, dtype=torch.float64)
        >>> K = torch.tensor([[32.0, 0, 15.5], [0, 32.0, 15.5], [0, 0, 1]]).double().expand(1, 2, 3, 3)
        >>> E = torch.eye(4).double().repeat(1, 2, 1, 1); E[0, 1, 0, 3] = 0.1
        >>> depths = torch.linspace(1, 2, 3).double()[None]
        >>> ref = net.infer(images, K, E, depths, direction="both", streaming=False)  # both full volumes
        >>> out = infer(net, images, K, E, depths, backend="torch", tile=16, overlap=exact_overlap(net, 3))
        >>> same = (out["index"] == ref["index"]).float().mean()
        >>> bool(same > 0.99), float((out["prob"] - ref["prob"]).abs().max()) < 1e-4
        (True, True)
    """
    from rmvsnet.inference.select import choose_backend

    opts = dataclasses.replace(options or EngineOptions(), **overrides)
    tiled = opts.tile is not None or opts.max_memory_gb is not None
    views = None  # per-view images when their sizes differ
    if not isinstance(images, torch.Tensor):
        views = list(images)
        if len({tuple(v.shape) for v in views}) <= 1:
            images, views = torch.stack(views, 1), None
        else:
            _check_view_list(model, views)
            images = views[0][:, None].expand(-1, len(views), -1, -1, -1)  # the reference's shape, for the checks
    if not sweepable(model):
        if tiled:
            name = getattr(model, "regularizer_name", type(model).__name__)
            raise InputError(f"tiled inference (--max-memory/--tile) needs a streaming regularizer "
                             f"(gru, spatial, wta), not {name}")
        if timings is not None:
            timings.update(native=0.0, tiles=1, tile_px=0)
        return model.infer(images, K, E, depths, direction=opts.direction, chunk=opts.chunk, subplane=opts.subplane)
    if model.training:
        raise InputError("call model.eval() before inference (BatchNorm statistics must not depend on the tile)")
    K, E, depths = check_mvs_inputs(images, K, E, depths)
    B, N, _, H, W = images.shape
    D = depths.shape[1]
    if H % FEATURE_STRIDE or W % FEATURE_STRIDE:
        raise InputError(f"image height and width must be multiples of {FEATURE_STRIDE}, got {H}x{W}")
    tileable = bool(getattr(model, "tileable", True))
    if tiled and not tileable:
        name = getattr(model, "regularizer_name", type(model).__name__)
        raise InputError(f"the {name} model cannot be tiled (--max-memory/--tile): its scores depend on whole planes")
    requested = "torch" if opts.compile_step and opts.backend == "auto" else opts.backend
    backend = make_backend(choose_backend(model, images.device, images.dtype, requested), opts.compile_step)
    native = backend.name == "native"
    h, w = H // FEATURE_STRIDE, W // FEATURE_STRIDE
    if tileable:
        overlap = min(DEFAULT_OVERLAP, exact_overlap(model, D)) if opts.overlap is None else opts.overlap
        if overlap < 0:
            raise InputError(f"overlap must be >= 0, got {overlap}")
        tile = opts.tile
        if tile is None and opts.max_memory_gb is not None:
            tile = choose_tile(H, W, N, D, opts.chunk, opts.max_memory_gb, overlap,
                               **memory_kw(model, images.element_size(), opts.feature_tile, native, opts.direction,
                                         opts.subplane))
        if tile is not None and tile < 1:
            raise InputError(f"tile must be >= 1, got {tile}")
        t = max(h, w) if tile is None else round_up(tile, FEATURE_STRIDE) // FEATURE_STRIDE
        o = round_up(overlap, FEATURE_STRIDE) // FEATURE_STRIDE
    else:
        tile, t, o = None, max(h, w), 0
    feature_tile = opts.feature_tile
    if feature_tile is None:
        feature_tile = min(MAX_FEATURE_TILE, FEATURE_STRIDE * min(max(h, w), t + 2 * o))
    K_feat = intrinsics_scale(K, 1.0 / FEATURE_STRIDE)
    clock = (time.perf_counter(), time.process_time())
    with torch.no_grad():
        if views is None:
            feats = backend.features(model, images, feature_tile)  # (B, N, C, h, w)
        else:  # each view at its own size: B lists of N maps (C, h_v, w_v)
            per_view = [backend.features(model, v[:, None], feature_tile)[:, 0] for v in views]
            feats = [[f[b] for f in per_view] for b in range(B)]
        after_features = (time.perf_counter(), time.process_time())
        num_tiles = 0
        depth = images.new_empty(B, h, w)
        prob = images.new_empty(B, h, w)
        index = torch.empty(B, h, w, dtype=torch.long, device=images.device)
        for b in range(B):
            for tl in tile_grid(h, w, t, o):
                best, idx, lse, dep = sweep_features(model, feats[b], K_feat[b], E[b], depths[b], backend,
                                                      opts.direction, opts.chunk, tl.crop, opts.max_planes,
                                                      opts.subplane)
                keep = tl.keep
                index[b, tl.y0 : tl.y1, tl.x0 : tl.x1] = idx[keep]
                prob[b, tl.y0 : tl.y1, tl.x0 : tl.x1] = torch.exp(best[keep] - lse[keep])
                depth[b, tl.y0 : tl.y1, tl.x0 : tl.x1] = dep[keep]
                del best, idx, lse, dep
                num_tiles += 1
    if timings is not None:
        end = (time.perf_counter(), time.process_time())
        timings.update(features_s=after_features[0] - clock[0], features_cpu_s=after_features[1] - clock[1],
                       sweep_s=end[0] - after_features[0], sweep_cpu_s=end[1] - after_features[1],
                       tile_px=0 if tile is None else FEATURE_STRIDE * t, tiles=num_tiles, native=float(native))
    return {"depth": depth, "prob": prob, "index": index}
