"""The engine's backends: how one crop's plane sweep computes its features, its variance cost for a chunk
of planes and the regularizer's step on that chunk. Two implement the same equations:

* :class:`TorchBackend`, the reference: any device and dtype, differentiable torch ops, built on Kornia: the
  crop's cameras are ``kornia.geometry.camera.PinholeCamera`` s, the plane homographies come from them and
  each source is warped with Kornia's ``remap`` (:func:`rmvsnet.geometry.remap_to_planes`: one call for all
  planes of a chunk, stacked along the height); the regularizer is the model's own ``step_chunk``. Its cost
  (:func:`torch_crop_cost`) accumulates the variance sums in place (tested against
  :func:`rmvsnet.models.cost.variance_cost`).
* :class:`NativeBackend`, the speed path on a CPU: the native kernels (:mod:`rmvsnet.inference.native_step`):
  warp, sampling and variance in one C pass over channels-last features, the ConvGRU's element-wise work
  fused around its convolutions; features channels-last with the BatchNorms folded in.

Which backend runs is decided in one place, :func:`rmvsnet.inference.select.choose_backend`.

Convention: a crop's tensors at feature resolution (:class:`CropViews`); scores (1, c, h, w) in sweep
order; the model in eval mode, no gradients for the native backend.
"""

from __future__ import annotations

import warnings
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from kornia.geometry.camera import PinholeCamera
from torch import nn

from rmvsnet.geometry import remap_to_planes, to_pinhole_camera
from rmvsnet.inference.features import tiled_features
from rmvsnet.inference.native_step import NativeGRUStep, channels_last_view, native_cost
from rmvsnet.inference.tiles import BEHIND_CAMERA_EPS
from rmvsnet.models.gru import GRURegularizer

__all__ = ["Backend", "CropSweep", "CropViews", "NativeBackend", "TorchBackend", "crop_cameras", "make_backend",
           "torch_crop_cost"]


@dataclass(frozen=True)
class CropViews:
    """One reference crop and the windows of the sources that its sweep can reach (feature resolution).

    ref: (C, h, w); sources: (C, hs_i, ws_i) each (views: any strides); K_ref, K_srcs: (3, 3) intrinsics of
    the crop / windows; E_ref, E_srcs: (4, 4) world→camera.
    """

    ref: torch.Tensor
    sources: tuple[torch.Tensor, ...]
    K_ref: torch.Tensor
    E_ref: torch.Tensor
    K_srcs: tuple[torch.Tensor, ...]
    E_srcs: tuple[torch.Tensor, ...]


class CropSweep(Protocol):
    """One crop's sweep on a backend: cost of a chunk of planes, then the regularizer's step on it (the
    state, when the regularizer has one, lives inside)."""

    def cost(self, depths: torch.Tensor) -> Any:
        """depths (c,) in sweep order → the cost in this backend's layout (only :meth:`step` reads it)."""

    def step(self, cost: Any) -> torch.Tensor:
        """The regularizer on the chunk, in sweep order → scores (1, k, h, w) of the next k planes not yet scored
        (k = c, or fewer for a regularizer that lags: :meth:`~rmvsnet.models.DepthRegularizer.finish`); the
        state advances."""

    def finish(self) -> torch.Tensor | None:
        """After the last chunk: the scores (1, r, h, w) of the planes the regularizer held back, or None."""


class Backend(Protocol):
    """What the engine's sweep loop needs from a backend."""

    name: str

    def features(self, model: nn.Module, images: torch.Tensor, feature_tile: int | None) -> torch.Tensor:
        """(B, N, 3, H, W) → (B, N, C, H/4, W/4) in the layout this backend's sweeps read."""

    def open(self, model: nn.Module, crop: CropViews, chunk: int) -> CropSweep:
        """A sweep of one crop, at most ``chunk`` planes per call."""


# ---------------------------------------------------------------------------------------------- torch backend
def crop_cameras(crop: CropViews) -> tuple[PinholeCamera, ...]:
    """Kornia ``PinholeCamera`` s of a crop: the reference first, then each source window (batch 1)."""
    cams = [to_pinhole_camera(crop.K_ref[None], crop.E_ref[None], *crop.ref.shape[-2:])]
    for src, K, E in zip(crop.sources, crop.K_srcs, crop.E_srcs, strict=True):
        cams.append(to_pinhole_camera(K[None], E[None], *src.shape[-2:]))
    return tuple(cams)


def torch_crop_cost(crop: CropViews, depths: torch.Tensor,
                    cameras: tuple[PinholeCamera, ...] | None = None) -> torch.Tensor:
    """Variance cost of one crop on ``c`` planes: depths (c,) → (1, C, c, h, w).

    Same arithmetic as :func:`rmvsnet.models.cost.variance_cost` (zero for samples outside a source or
    behind it; each source warped by :func:`rmvsnet.geometry.remap_to_planes` through the crop's Kornia
    cameras, ``cameras`` = :func:`crop_cameras` when given), with the sums accumulated in place.
    """
    ref = crop.ref
    C, h, w = ref.shape
    c = depths.shape[0]
    n = 1 + len(crop.sources)
    cams = crop_cameras(crop) if cameras is None else cameras
    # clone, not contiguous(): for c = 1 the expanded view is already contiguous, and contiguous() would
    # return the reference features themselves, which the in-place sums below would then overwrite
    total = ref[:, None].expand(C, c, h, w).clone(memory_format=torch.contiguous_format)  # (C, c, h, w)
    total_sq = (ref * ref)[:, None].expand(C, c, h, w).contiguous()
    for src, cam in zip(crop.sources, cams[1:], strict=True):
        warped, _ = remap_to_planes(src[None], cams[0], cam, depths[None], out_size=(h, w))
        warped = warped[0]  # (C, c, h, w)
        total.add_(warped)
        total_sq.addcmul_(warped, warped)
        del warped
    total.div_(n)
    total_sq.div_(n).addcmul_(total, total, value=-1.0)  # E[x²] − E[x]²
    return total_sq[None]


AdvanceFn = Callable[[torch.Tensor, list[torch.Tensor]], tuple[torch.Tensor, list[torch.Tensor]]]
_COMPILED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def compiled_advance(reg: GRURegularizer) -> AdvanceFn:
    """:meth:`GRURegularizer.advance` (the cells and the score conv of one plane) compiled with
    ``torch.compile`` (inductor): the cells' many small element-wise ops fused around the convolutions.
    Compiled once per regularizer; falls back to the eager step, with a warning, where compilation fails
    (e.g. no C++ compiler)."""
    fn = _COMPILED.get(reg)
    if fn is not None:
        return fn

    def flat(x: torch.Tensor, *state: torch.Tensor) -> tuple[torch.Tensor, ...]:
        score, new_state = reg.advance(x, list(state))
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
        return reg.advance(x, state)

    _COMPILED[reg] = step
    return step


class _TorchSweep:
    def __init__(self, regularizer: nn.Module, crop: CropViews, advance: AdvanceFn | None):
        self.reg, self.crop, self.advance = regularizer, crop, advance
        self.cameras = crop_cameras(crop)  # once per crop: the sweep's projections go through them
        self.state: Any = None
        self.started = False

    def cost(self, depths: torch.Tensor) -> torch.Tensor:
        return torch_crop_cost(self.crop, depths, self.cameras)

    def step(self, cost: torch.Tensor) -> torch.Tensor:
        if not self.started:
            self.state, self.started = self.reg.initial_state(cost[:, :, 0]), True
        if self.advance is None:
            scores, self.state = self.reg.step_chunk(cost, self.state)
            return scores
        x_all = self.reg.reduce_planes(cost)  # the compiled variant of GRURegularizer.step_chunk
        state = [s.contiguous(memory_format=torch.channels_last) for s in self.state]
        scores = []
        for j in range(x_all.shape[1]):
            score, state = self.advance(x_all[:, j], state)
            scores.append(score)
        self.state = state
        return torch.stack(scores, 1)

    def finish(self) -> torch.Tensor | None:
        return self.reg.finish(self.state) if self.started else None


class TorchBackend:
    """The reference backend: torch ops on any device, Kornia's cameras and warp; the regularizer's own
    ``step_chunk``.

    Args:
        compile_step: run a ConvGRU's cells through ``torch.compile`` (:func:`compiled_advance`; a few seconds
            of compilation first; ``benchmarks/flops.py`` measures whether it pays).
    """

    name = "torch"

    def __init__(self, compile_step: bool = False):
        self.compile_step = compile_step

    def features(self, model: nn.Module, images: torch.Tensor, feature_tile: int | None) -> torch.Tensor:
        if getattr(model, "tileable", True):
            return tiled_features(model, images, feature_tile)
        # untileable feature nets see the whole image; one view at a time (eval mode: the same values)
        return torch.stack([model.feature_net(images[:, v]) for v in range(images.shape[1])], 1)

    def open(self, model: nn.Module, crop: CropViews, chunk: int) -> CropSweep:
        reg = model.regularizer
        compiled = self.compile_step and type(reg) is GRURegularizer
        return _TorchSweep(reg, crop, compiled_advance(reg) if compiled else None)


# ---------------------------------------------------------------------------------------------- native backend
class _NativeSweep:
    def __init__(self, regularizer: nn.Module, crop: CropViews, chunk: int):
        ref = channels_last_view(crop.ref)
        self.crop = CropViews(ref, tuple(channels_last_view(s) for s in crop.sources), crop.K_ref, crop.E_ref,
                              crop.K_srcs, crop.E_srcs)
        C, h, w = ref.shape
        self.buf = ref.new_empty(chunk, h, w, C)  # reused: a fresh buffer per chunk page-faults
        self.reg = regularizer
        self.gru = (NativeGRUStep(regularizer, h, w, ref.dtype, chunk)
                    if isinstance(regularizer, GRURegularizer) else None)
        self.state: Any = None

    def cost(self, depths: torch.Tensor) -> torch.Tensor:
        c = self.crop
        return native_cost(c.ref, list(c.sources), c.K_ref, c.E_ref, list(c.K_srcs), list(c.E_srcs), depths,
                           self.buf, BEHIND_CAMERA_EPS)  # (c, C, h, w) channels-last

    def step(self, cost: torch.Tensor) -> torch.Tensor:
        if self.gru is not None:
            return self.gru(cost)
        planes = cost.permute(1, 0, 2, 3)[None]  # (1, C, c, h, w) view
        if self.state is None:
            self.state = self.reg.initial_state(planes[:, :, 0])
        scores, self.state = self.reg.step_chunk(planes, self.state)
        return scores

    def finish(self) -> torch.Tensor | None:
        return None if self.gru is not None else self.reg.finish(self.state)


class NativeBackend:
    """The native CPU kernels (float32/float64, no gradients); for models whose ``native_ok`` is True."""

    name = "native"

    def features(self, model: nn.Module, images: torch.Tensor, feature_tile: int | None) -> torch.Tensor:
        return tiled_features(model, images, feature_tile, channels_last=True)

    def open(self, model: nn.Module, crop: CropViews, chunk: int) -> CropSweep:
        return _NativeSweep(model.regularizer, crop, chunk)


def make_backend(name: str, compile_step: bool = False) -> Backend:
    """The backend called ``name`` (``"torch"`` or ``"native"``)."""
    if name == "native":
        return NativeBackend()
    if name == "torch":
        return TorchBackend(compile_step)
    raise ValueError(f"unknown backend {name!r}")
