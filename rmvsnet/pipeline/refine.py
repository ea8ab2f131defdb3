"""The variational depth refinement's optimiser (R-MVSNet §4.2): gradient descent on the energy of
:mod:`rmvsnet.geometry.refinement`, with the paper's step schedule, near the initial depth.

Convention:
    * **Variable.** The optimiser works on a dimensionless offset ``x`` from the initial map, in
      *inverse depth*: ``1/D = 1/D₀ + x·u(p)/D₀²`` where ``u(p) = min(ι(p), unit_pixels / r(p))`` is one
      unit in depth, ι the depth interval (one plane step of the sweep that produced D₀) and ``r`` the
      RMS over the sources that see p of ``|∂(source pixel)/∂D|`` on the photo grid. One unit of x moves
      the source projections by ``unit_pixels`` (or less where one whole interval moves them less); the
      step λ applies to x, so nothing depends on the units of depth. After every step x is clamped so
      the depth stays within ``±max_offset`` plane steps and at most ``max_depth_ratio·D₀`` of the map that
      stage started from (with ``coarse_iterations``, up to ``±2·max_offset`` of the input in all).
      With ``jump_planes``, x does not start at 0: first each pixel takes the best of a few whole-plane
      shifts of the map by its photo cost (a discrete search, energy only), then the descent goes on from there.
    * **Smoothness unit.** The smoothness is taken in units ``v = min(max(u(p), u(p')), u_ref)``, u_ref
      the ``smoothness_unit_quantile`` of u over the valid pixels: in units of x where units are small,
      in depth units (the paper's (D(p) − D(p'))²) above u_ref, so far, coarsely measured pixels lean on
      their neighbours. The step at each pixel is divided by the stiffness that adds, ``(v_p/u(p))²``
      with ``v_p = min(u(p), u_ref)`` (a Jacobi-style preconditioner); pairs whose initial depths differ
      by more than ``2·max_offset`` plane steps are left out (two clamped pixels can never meet).
    * **Resolutions.** The depth is refined on the grid ``(h·upsample, w·upsample)`` (the start upsampled as
      ``upsample_mode`` says: by default bilinearly over valid pixels, nearest at the input's depth jumps).
      The photo term is evaluated on its own grid,
      ``photo_scale`` × the image size (the images are resized to it, antialiased when shrinking, K follows with
      integer pixel centres), with the refined depth upsampled bilinearly to it; it is never coarser than the
      depth grid, and ``photo_scale = None`` uses the depth grid itself. With ``upsample > 1`` and
      ``coarse_iterations``, the first ``coarse_iterations`` of the ``iterations`` steps run on the input grid
      (fewer unknowns per photo pixel: a less noisy start; its photo grid ``coarse_photo_scale``, by default
      the same), then that result is upsampled and the other steps run on the finer grid, the clamp and the
      step schedule restarting there. By default both stages see the full-resolution photos.
    * **Intensities.** Images in [0, 1]; the photo term sees their grey mean (``photo_channels="grey"``) or
      all channels; the smoothness weights scale the grey reference by ``intensity_scale`` (8 with σ = 10:
      w = 1/e at ΔI ≈ 0.4 of the range).
    * The analytic gradient runs in float32 a band of ``band_rows`` rows at a time (every temporary
      stays small; no full-map allocation per term); ``gradient="autograd"`` takes the same step through
      the differentiable reference energy instead (``create_graph`` keeps the result differentiable
      end to end w.r.t. depth, images and cameras).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F

from rmvsnet.errors import InputError
from rmvsnet.geometry._checks import check_shape
from rmvsnet.geometry.cameras import intrinsics_scale
from rmvsnet.geometry.refinement import (
    _box_sum,
    photometric_energy,
    photometric_energy_and_gradient,
    project_depth,
    projection_coefficients,
    smoothness_energy,
    smoothness_energy_and_gradient,
    smoothness_weights,
    source_gradients,
)

__all__ = ["RefinementConfig", "RefinementInputs", "padded_sources", "refine", "refinement_energy"]

_QUANTILE_MAX = 1 << 24


@dataclass
class RefinementConfig:
    """Parameters of the refinement, with the paper's defaults where the paper gives them.

    Attributes:
        iterations: gradient-descent steps (paper: 20; 16 with the larger step below measured as accurate at
            4/5 of the cost, docs/RESULTS.md, issue #16).
        step: initial step λ(0) on the normalised offset x (paper: 10).
        decay: step decay, λ(t) = decay·λ(t−1) (paper: 0.9).
        max_offset: each stage's depth stays within ±max_offset plane steps of the map it started from.
        smoothness: λ_s, weight of the smoothness term (the paper gives the form, not the weight).
        sigma: σ of the smoothness weights (paper: 10), on the intensity scale below.
        intensity_scale: factor from [0, 1] images to the scale σ refers to (8: w = 1/e at ΔI ≈ 0.4 of
            the range, so only strong intensity edges cut the smoothness: weights that a surface's own
            texture cuts unevenly bias the smoothness on slanted surfaces; docs/RESULTS.md, issue #16).
        window: ZNCC box size of the photo cost (odd).
        upsample: integer factor applied to the input depth before refinement (paper: 2 on Tanks
            and Temples, 1 elsewhere).
        upsample_mode: "bilinear" (over valid pixels), "nearest", or "edge": bilinear, but nearest from the
            input pixels whose 3×3 neighbourhood spans more than ``edge_jump`` of their depth (depth edges,
            and the network's own speckle), so no pixel starts between the two sides of a jump (the default:
            docs/RESULTS.md, issue #16).
        edge_jump: the relative depth range of a 3×3 neighbourhood above which "edge" upsamples nearest.
        photo_scale: the photo term is evaluated at this fraction of the image resolution, or on the
            refinement grid where that is finer (None: always on the refinement grid). 1.0: the full-resolution
            photos at every step (the network's maps are at 1/4 resolution; 0.5, the previous default, was
            less accurate, docs/RESULTS.md, issue #16).
        unit_pixels: epipolar motion (px on the photo grid, RMS over the sources) of one unit of x.
        zncc_eps: variance regulariser of the ZNCC (small: a large one damps the correlation of ordinary
            low-contrast windows until the photo term hardly pulls; docs/RESULTS.md, issue #16). On the scale
            of the pooled variances: 5e-4 for one grey channel, about 3× that for three RGB channels.
        max_depth_ratio: the refined depth never exceeds this multiple of the initial one.
        min_window_fraction: a view counts at a pixel only where it sees at least this fraction of
            the ZNCC window's in-image pixels.
        smoothness_unit_quantile: u_ref (module Convention) is this quantile of the per-pixel units.
        band_rows: rows of the photo grid per band of the analytic gradient.
        image_gradient: the sources' ∂I/∂u, ∂I/∂v in the analytic gradient: "exact" (the derivative of
            the bilinear interpolation: the energy's own gradient) or "kornia" (bilinear samples of
            Kornia's central-difference image gradients, smooth in the sample position).
        best_views: at each pixel only this many sources, those of lowest photo cost, count (None: all).
        coarse_iterations: with upsample > 1, the first this many of the ``iterations`` steps run on the
            input grid, the rest on the upsampled grid from that result (0: all on the upsampled grid, the
            previous behaviour; the split was measured in docs/RESULTS.md, issue #16).
        smoothness_delta: None (the paper's quadratic smoothness) or δ of a Charbonnier smoothness in units
            of the smoothness unit (:func:`rmvsnet.geometry.refinement.smoothness_energy`): pairs more than
            δ apart pull with a bounded force (measured, not the default: docs/RESULTS.md, issue #16).
        coarse_photo_scale: with ``coarse_iterations``, the photo scale of the steps on the input grid (None:
            ``photo_scale``; measured, not the default: docs/RESULTS.md, issue #16).
        photo_channels: "grey" (the photo term on the mean of the channels: a third of the RGB term's work, as
            accurate with the smaller ``zncc_eps`` that one channel's smaller variances need) or "rgb" (the
            channels' statistics pooled).
        jump_planes: before the descent (in the first stage only), each pixel starts from the best of its start
            shifted by −jump_planes … jump_planes plane steps, ``jump_step`` apart, by the photo cost around it
            (0: from the start itself). 1 is the default: on the network's ¼-resolution maps it reaches pixels
            the descent leaves; on starts already within ½ plane it loses (docs/RESULTS.md, issue #16).
        jump_step: plane steps between the shifts tried.
        jump_window: the shifts' costs are summed over this box of the refinement grid before the choice.
        jump_margin: a shift is taken only where it lowers the pixel's photo cost by this fraction (0 measured best).
    """

    iterations: int = 16
    step: float = 12.0
    decay: float = 0.9
    max_offset: float = 2.0
    smoothness: float = 0.02
    sigma: float = 10.0
    intensity_scale: float = 8.0
    window: int = 5
    upsample: int = 1
    upsample_mode: str = "edge"
    photo_scale: float | None = 1.0
    unit_pixels: float = 0.25
    zncc_eps: float = 5e-4
    max_depth_ratio: float = 2.0
    min_window_fraction: float = 0.5
    smoothness_unit_quantile: float = 0.5
    band_rows: int = 32
    image_gradient: str = "exact"
    best_views: int | None = None
    coarse_iterations: int = 8
    smoothness_delta: float | None = None
    edge_jump: float = 0.05
    coarse_photo_scale: float | None = None
    photo_channels: str = "grey"
    jump_planes: float = 1.0
    jump_step: float = 1.0
    jump_window: int = 3
    jump_margin: float = 0.0

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise InputError(f"iterations must be >= 0, got {self.iterations}")
        if not (self.step >= 0 and self.decay > 0 and self.max_offset >= 0 and self.smoothness >= 0):
            raise InputError("step, max_offset and smoothness must be >= 0 and decay > 0")
        if self.unit_pixels <= 0 or self.zncc_eps <= 0 or self.max_depth_ratio <= 1:
            raise InputError("unit_pixels and zncc_eps must be > 0 and max_depth_ratio > 1")
        if not 0 <= self.smoothness_unit_quantile <= 1:
            raise InputError(f"smoothness_unit_quantile must be in [0, 1], got {self.smoothness_unit_quantile}")
        if not 0 <= self.min_window_fraction <= 1:
            raise InputError("min_window_fraction must be in [0, 1]")
        if self.sigma <= 0 or self.intensity_scale <= 0:
            raise InputError(f"sigma and intensity_scale must be > 0, got {self.sigma}, {self.intensity_scale}")
        if self.window < 1 or self.window % 2 == 0:
            raise InputError(f"window must be a positive odd size, got {self.window}")
        if int(self.upsample) != self.upsample or self.upsample < 1:
            raise InputError(f"upsample must be a positive integer, got {self.upsample}")
        if self.upsample_mode not in ("bilinear", "nearest", "edge"):
            raise InputError(f"upsample_mode must be 'bilinear', 'nearest' or 'edge', got {self.upsample_mode!r}")
        if self.photo_scale is not None and not self.photo_scale > 0:
            raise InputError(f"photo_scale must be > 0 or None, got {self.photo_scale}")
        if self.image_gradient not in ("exact", "kornia"):
            raise InputError(f"image_gradient must be 'exact' or 'kornia', got {self.image_gradient!r}")
        if self.best_views is not None and self.best_views < 1:
            raise InputError(f"best_views must be >= 1 or None, got {self.best_views}")
        if self.coarse_iterations < 0:
            raise InputError(f"coarse_iterations must be >= 0, got {self.coarse_iterations}")
        if self.coarse_photo_scale is not None and not self.coarse_photo_scale > 0:
            raise InputError(f"coarse_photo_scale must be > 0 or None, got {self.coarse_photo_scale}")
        if self.photo_channels not in ("rgb", "grey"):
            raise InputError(f"photo_channels must be 'rgb' or 'grey', got {self.photo_channels!r}")
        if self.band_rows < 1:
            raise InputError(f"band_rows must be >= 1, got {self.band_rows}")
        if not (self.jump_planes >= 0 and self.jump_step > 0 and 0 <= self.jump_margin < 1):
            raise InputError("jump_planes must be >= 0, jump_step > 0 and jump_margin in [0, 1)")
        if self.jump_window < 1 or self.jump_window % 2 == 0:
            raise InputError(f"jump_window must be a positive odd size, got {self.jump_window}")


@dataclass
class RefinementInputs:
    """What the refinement refines, and against what.

    Attributes:
        ref_image: (B, C, H, W) in [0, 1] at full resolution.
        src_images: (B, S, C, Hs, Ws) in [0, 1].
        K_ref: (B, 3, 3) for (H, W). E_ref: (B, 4, 4) world→camera.
        K_src: (B, S, 3, 3) for (Hs, Ws). E_src: (B, S, 4, 4).
        depth: (B, h, w) initial z-depths (e.g. winner-take-all at 1/4 resolution); 0 = none.
        interval: (B,), a float or (B, h, w): one depth-plane step at each pixel (for inverse-depth
            planes ``ι ≈ d²·(1/d_min − 1/d_max)/(D − 1)``); sets the units of the step and the clamp.
        valid: optional (B, h, w) bool; pixels outside it (and with depth 0) come back as 0.
        src_sizes: optional (B, S, 2) int (h_i, w_i): sources of different sizes, each zero-padded at the
            bottom and right to (Hs, Ws) (:func:`padded_sources`); K_src is each source's for its own size.
    """

    ref_image: torch.Tensor
    src_images: torch.Tensor
    K_ref: torch.Tensor
    E_ref: torch.Tensor
    K_src: torch.Tensor
    E_src: torch.Tensor
    depth: torch.Tensor
    interval: torch.Tensor | float
    valid: torch.Tensor | None = None
    src_sizes: torch.Tensor | None = None

    def check(self) -> None:
        check_shape(self.depth, ["B", "H", "W"], "depth")
        check_shape(self.ref_image, ["B", "C", "H", "W"], "ref_image")
        check_shape(self.src_images, ["B", "S", "C", "H", "W"], "src_images")
        check_shape(self.K_ref, ["B", 3, 3], "K_ref")
        check_shape(self.E_ref, ["B", 4, 4], "E_ref")
        check_shape(self.K_src, ["B", "S", 3, 3], "K_src")
        check_shape(self.E_src, ["B", "S", 4, 4], "E_src")
        B, S = self.src_images.shape[:2]
        if any(t.shape[0] != B for t in (self.ref_image, self.depth, self.K_ref, self.E_ref)):
            raise InputError("depth, ref_image, src_images, K_ref and E_ref must share the batch size B")
        if self.K_src.shape[:2] != (B, S) or self.E_src.shape[:2] != (B, S):
            raise InputError(f"K_src and E_src must be (B, S, ...) = ({B}, {S}, ...), got {tuple(self.K_src.shape)}")
        if self.src_images.shape[2] != self.ref_image.shape[1]:
            raise InputError("reference and source images must have the same number of channels")
        if S < 1:
            raise InputError("at least one source view is needed")
        if not torch.is_floating_point(self.depth):
            raise InputError("depth must be a floating-point tensor")
        if self.valid is not None and tuple(self.valid.shape) != tuple(self.depth.shape):
            raise InputError(f"valid must be (B, h, w) like depth {tuple(self.depth.shape)}, "
                             f"got {tuple(self.valid.shape)}")
        if self.src_sizes is not None:
            check_shape(self.src_sizes, [B, S, 2], "src_sizes")
            Hs, Ws = self.src_images.shape[-2:]
            if bool((self.src_sizes < 1).any() | (self.src_sizes[..., 0] > Hs).any()
                    | (self.src_sizes[..., 1] > Ws).any()):
                raise InputError(f"src_sizes must lie within src_images' {Hs}x{Ws}, got {self.src_sizes.tolist()}")


def _positive_map(value: torch.Tensor | float, depth: torch.Tensor, ok: torch.Tensor, name: str) -> torch.Tensor:
    """(B,), scalar or (B, H, W) → (B, H, W), checked positive where ``ok`` (1 elsewhere)."""
    B, H, W = depth.shape
    iv = torch.as_tensor(value, dtype=depth.dtype, device=depth.device)
    if iv.dim() <= 1:
        iv = iv.reshape(-1)
        if iv.numel() not in (1, B):
            raise InputError(f"{name} must be (B,) = ({B},) or (B, H, W), got {tuple(iv.shape)}")
        iv = iv.expand(B)[:, None, None].expand(B, H, W)
    elif iv.shape != (B, H, W):
        raise InputError(f"{name} must be (B,) or (B, H, W) = {(B, H, W)}, got {tuple(iv.shape)}")
    if not bool(torch.all((iv[ok] > 0) & torch.isfinite(iv[ok]))):
        raise InputError(f"{name} must be positive and finite wherever there is a depth")
    return torch.where(ok, iv, torch.ones_like(iv))


def _upsample_valid(x: torch.Tensor, ok: torch.Tensor, size: tuple[int, int], mode: str) -> torch.Tensor:
    """(B, h, w) values on valid pixels → (B, *size), bilinear over the valid pixels only (or nearest)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if mode == "nearest":
        return F.interpolate(x[:, None], size=size, mode="nearest")[:, 0]
    m = ok[:, None].to(x.dtype)
    num = F.interpolate((x * m.squeeze(1))[:, None], size=size, mode="bilinear", align_corners=False)
    den = F.interpolate(m, size=size, mode="bilinear", align_corners=False)
    return (num / den.clamp_min(1e-12))[:, 0]


def _depth_edges(depth: torch.Tensor, ok: torch.Tensor, jump: torch.Tensor) -> torch.Tensor:
    """(B, h, w) bool: valid pixels whose 3×3 neighbourhood of valid depths spans more than ``jump`` (B, h, w)."""
    xv = torch.where(ok, depth, torch.zeros_like(depth))[:, None]
    hi = F.max_pool2d(xv, 3, 1, 1)
    lo = -F.max_pool2d(torch.where(ok[:, None], -xv, torch.full_like(xv, -float("inf"))), 3, 1, 1)
    return ((hi - lo)[:, 0] > jump) & ok


def _upsample_edges(x: torch.Tensor, ok: torch.Tensor, size: tuple[int, int], edges: torch.Tensor) -> torch.Tensor:
    """(B, h, w) values → (B, *size): bilinear over valid pixels, nearest from the ``edges`` pixels (B, h, w)
    (:func:`_depth_edges`: no blend of the two sides of a depth edge)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    up = F.interpolate(edges[:, None].float(), size=size, mode="nearest")[:, 0] > 0.5
    near = F.interpolate(x[:, None], size=size, mode="nearest")[:, 0]
    return torch.where(up, near, _upsample_valid(x, ok, size, "bilinear"))


def _valid_up(ok: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    if tuple(ok.shape[-2:]) == tuple(size):
        return ok
    return F.interpolate(ok[:, None].float(), size=size, mode="nearest")[:, 0] > 0.5


def _resize_images(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(N, C, H, W) → (N, C, *size), bilinear with integer pixel centres, antialiased when shrinking."""
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    shrink = size[0] < images.shape[-2] or size[1] < images.shape[-1]
    return F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=shrink)


def padded_sources(views: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Source images (B, C, H_i, W_i) → (B, S, C, Hs, Ws) and, when their sizes differ, ``src_sizes``
    (B, S, 2): each zero-padded at the bottom and right to the largest (pixel coordinates unchanged).

    Example:
        >>> x, sizes = padded_sources([torch.ones(1, 3, 4, 6), torch.ones(1, 3, 6, 4)])
        >>> tuple(x.shape), sizes.tolist(), float(x[0, 1, 0, 0, 5])
        ((1, 2, 3, 6, 6), [[[4, 6], [6, 4]]], 0.0)
    """
    if len({tuple(v.shape) for v in views}) <= 1:
        return torch.stack(views, 1), None
    Hs, Ws = max(v.shape[-2] for v in views), max(v.shape[-1] for v in views)
    out = views[0].new_zeros(views[0].shape[0], len(views), views[0].shape[1], Hs, Ws)
    for j, v in enumerate(views):
        out[:, j, :, : v.shape[-2], : v.shape[-1]] = v
    sizes = torch.tensor([[v.shape[-2], v.shape[-1]] for v in views], dtype=torch.long, device=out.device)
    return out, sizes[None].expand(out.shape[0], -1, -1).contiguous()


def _unit_reference(unit: torch.Tensor, valid: torch.Tensor, quantile: float) -> torch.Tensor:
    """Per batch element, the ``quantile`` of ``unit`` over the valid pixels → (B, 1, 1) (1 where none)."""
    refs = []
    for u, ok in zip(unit, valid, strict=True):
        values = u[ok]
        if values.numel() > _QUANTILE_MAX:  # torch.quantile's input limit: an even subsample
            values = values[:: values.numel() // _QUANTILE_MAX + 1]
        refs.append(torch.quantile(values, quantile) if values.numel() else u.new_ones(()))
    return torch.stack(refs)[:, None, None]


@dataclass
class _Problem:
    """Everything fixed during the descent, on the two grids."""

    ok: torch.Tensor  # (B, Hr, Wr) refinement grid validity
    D0: torch.Tensor  # (B, Hr, Wr) initial depth (1 where not ok)
    rho0: torch.Tensor
    unit_rho: torch.Tensor
    step_rho: torch.Tensor  # one plane step, in inverse depth
    lo: torch.Tensor
    hi: torch.Tensor
    smooth_unit: torch.Tensor
    step_scale: torch.Tensor
    weights: tuple[torch.Tensor, torch.Tensor]
    ref: torch.Tensor  # (B, C, Hp, Wp) photo grid
    src: torch.Tensor  # (B, S, C, Hs', Ws')
    A: torch.Tensor  # (B, S, 3, Hp, Wp)
    b: torch.Tensor  # (B, S, 3)
    src_grads: torch.Tensor | None = None  # (B, S, C, 2, Hs', Ws') with image_gradient="kornia"
    src_sizes: torch.Tensor | None = None  # (B, S, 2) each source's own size within src (padded), if they differ


def _prepare(inputs: RefinementInputs, cfg: RefinementConfig, dtype: torch.dtype) -> _Problem:
    inputs.check()
    depth = inputs.depth
    ok = torch.isfinite(depth) & (depth > 0)
    if inputs.valid is not None:
        ok = ok & inputs.valid.bool()
    depth = torch.where(ok, depth, torch.zeros_like(depth)).to(dtype)
    iv = _positive_map(inputs.interval, depth, ok, "interval")
    B, h, w = depth.shape
    f = int(cfg.upsample)
    grid = (h * f, w * f)
    ok_r = _valid_up(ok, grid)
    if cfg.upsample_mode == "edge":
        edges = _depth_edges(depth, ok, cfg.edge_jump * depth)
        D0, iv = _upsample_edges(depth, ok, grid, edges), _upsample_edges(iv, ok, grid, edges)
    else:
        D0 = _upsample_valid(depth, ok, grid, cfg.upsample_mode)
        iv = _upsample_valid(iv, ok, grid, cfg.upsample_mode)
    D0 = torch.where(ok_r, D0, torch.ones_like(D0))
    iv = torch.where(ok_r, iv, torch.ones_like(iv))

    H, W = inputs.ref_image.shape[-2:]
    S, C, Hs, Ws = inputs.src_images.shape[1:]
    ps = cfg.photo_scale
    photo = grid if ps is None else (max(1, round(H * ps)), max(1, round(W * ps)))
    if photo[0] * photo[1] < grid[0] * grid[1]:  # never coarser than the refinement grid
        photo = grid
    grey = cfg.photo_channels == "grey"
    ref = _resize_images(inputs.ref_image.to(dtype), photo)
    if grey:
        ref = ref.mean(1, keepdim=True)
    Kr = intrinsics_scale(inputs.K_ref.double(), photo[1] / W, photo[0] / H)
    src_sizes = None
    if inputs.src_sizes is None:
        src_size = (max(1, round(Hs * photo[0] / H)), max(1, round(Ws * photo[1] / W)))
        src = _resize_images(inputs.src_images.to(dtype).reshape(B * S, C, Hs, Ws), src_size)
        src = src.reshape(B, S, C, *src_size)
        Ks = intrinsics_scale(inputs.K_src.double(), src_size[1] / Ws, src_size[0] / Hs)
    else:  # each source resized from its own size by the reference's photo-grid ratio, then padded again
        own = inputs.src_sizes.tolist()
        new = [[(max(1, round(h0 * photo[0] / H)), max(1, round(w0 * photo[1] / W))) for h0, w0 in row] for row in own]
        src_size = (max(n[0] for row in new for n in row), max(n[1] for row in new for n in row))
        src = inputs.src_images.new_zeros(B, S, C, *src_size, dtype=dtype)
        Ks = inputs.K_src.double().clone()
        for i in range(B):
            for j in range(S):
                (h0, w0), (h1, w1) = own[i][j], new[i][j]
                own_image = inputs.src_images[i, j, None, :, :h0, :w0].to(dtype)
                src[i, j, :, :h1, :w1] = _resize_images(own_image, (h1, w1))[0]
                Ks[i, j] = intrinsics_scale(Ks[i, j], w1 / w0, h1 / h0)
        src_sizes = torch.tensor(new, dtype=torch.long, device=src.device)
    if grey:
        src = src.mean(2, keepdim=True)
    A, b = projection_coefficients(Kr, inputs.E_ref.double(), Ks, inputs.E_src.double(), photo, dtype=dtype)

    # px of motion on the photo grid per unit depth, RMS over the sources that see the pixel
    with torch.no_grad():
        Dp = _upsample_valid(D0, ok_r, photo, "bilinear")
        u, v, _, du, dv = project_depth(Dp, A, b.to(dtype))
        if src_sizes is None:
            seen = (u >= 0) & (u <= src_size[1] - 1) & (v >= 0) & (v <= src_size[0] - 1)
        else:
            hs, ws = src_sizes[..., 0, None, None], src_sizes[..., 1, None, None]
            seen = (u >= 0) & (u <= ws - 1) & (v >= 0) & (v <= hs - 1)
        sq = torch.where(seen, du**2 + dv**2, torch.zeros_like(du)).sum(1) / seen.sum(1).clamp_min(1)
        rate = F.interpolate(sq.sqrt()[:, None], size=grid, mode="bilinear", align_corners=False,
                             antialias=photo[0] > grid[0])[:, 0].to(dtype)
    unit = cfg.unit_pixels / torch.maximum(rate, cfg.unit_pixels / iv)  # one unit of x, in depth at D0
    rho0, unit_rho, step_rho = 1 / D0, unit / D0**2, iv / D0**2
    lo = torch.maximum(rho0 - cfg.max_offset * step_rho, rho0 / cfg.max_depth_ratio)
    hi = rho0 + cfg.max_offset * step_rho
    lo, hi = (lo - rho0) / unit_rho, (hi - rho0) / unit_rho  # the clamp, in units of x
    smooth_unit = torch.minimum(unit, _unit_reference(unit, ok_r, cfg.smoothness_unit_quantile))
    step_scale = (smooth_unit / unit) ** 2
    ref_grid = _resize_images(inputs.ref_image.to(dtype), grid)
    weights = smoothness_weights(ref_grid, cfg.sigma, cfg.intensity_scale, ok_r,
                                 torch.where(ok_r, D0, torch.zeros_like(D0)), 2 * cfg.max_offset * iv)
    grads = source_gradients(src) if cfg.image_gradient == "kornia" else None
    return _Problem(ok_r, D0, rho0, unit_rho, step_rho, lo, hi, smooth_unit, step_scale, weights, ref, src,
                    A, b.to(dtype), grads, src_sizes)


def _photo_grad_banded(P: _Problem, Dp: torch.Tensor, okp: torch.Tensor, cfg: RefinementConfig,
                       per_pixel: bool = False, with_gradient: bool = True
                       ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """∂E_photo/∂D on the photo grid, ``band_rows`` rows at a time (each band with 2·r rows of context);
    with ``per_pixel``, also the photo energy of each pixel (both (B, Hp, Wp))."""
    Hp = Dp.shape[-2]
    ctx = 2 * (cfg.window // 2)
    grad = torch.empty_like(Dp)
    energy = torch.empty_like(Dp) if per_pixel else None
    for r0 in range(0, Hp, cfg.band_rows):
        r1 = min(Hp, r0 + cfg.band_rows)
        a0, a1 = max(0, r0 - ctx), min(Hp, r1 + ctx)
        e, g = photometric_energy_and_gradient(
            Dp[:, a0:a1], P.ref[..., a0:a1, :], P.src, P.A[..., a0:a1, :], P.b, okp[:, a0:a1], cfg.window,
            cfg.zncc_eps, cfg.min_window_fraction, rows=(r0 - a0, r1 - a0), edges=(a0 == 0, a1 == Hp),
            src_grads=P.src_grads, best=cfg.best_views, src_sizes=P.src_sizes, per_pixel=per_pixel,
            with_gradient=with_gradient)
        if with_gradient:
            grad[:, r0:r1] = g
        if per_pixel:
            energy[:, r0:r1] = e
    if per_pixel:  # each pixel's depth moves the costs of the windows that hold it
        energy = _box_sum(energy, cfg.window)
    return (grad, energy) if per_pixel else grad


def _jump_start(P: _Problem, cfg: RefinementConfig, photo: tuple[int, int], okp: torch.Tensor) -> torch.Tensor:
    """The start x (B, H, W) of a discrete search: at each pixel the best of the whole map shifted by
    k = −jump_planes … jump_planes plane steps, ``jump_step`` apart (in inverse depth, within the clamp), by the
    photo costs of the windows that hold the pixel, pooled onto the refinement grid (the adjoint of its
    upsampling) and summed over a ``jump_window`` box there; the energy only, no gradient."""
    per_plane = P.step_rho / P.unit_rho  # x of one plane step
    zero = torch.zeros((), dtype=P.D0.dtype, device=P.D0.device)
    best_e, best_x = None, torch.zeros_like(P.D0)
    n = int(round(cfg.jump_planes / cfg.jump_step))
    ks = [0.0] + [s * k * cfg.jump_step for k in range(1, n + 1) for s in (-1, 1)]
    for k in ks:
        xk = torch.minimum(torch.maximum(k * per_plane, P.lo), P.hi)
        D = torch.where(P.ok, 1 / (P.rho0 + xk * P.unit_rho), P.D0)
        if photo == tuple(P.ok.shape[-2:]):
            _, e = _photo_grad_banded(P, torch.where(P.ok, D, zero), P.ok, cfg, True, False)
        else:
            with torch.enable_grad():
                Dr = D.detach().requires_grad_(True)
                Dp = _upsample_valid(Dr, P.ok, photo, "bilinear")
                _, ep = _photo_grad_banded(P, torch.where(okp, Dp.detach(), zero), okp, cfg, True, False)
                (e,) = torch.autograd.grad(Dp, Dr, ep)
        if cfg.jump_window > 1:
            e = _box_sum(e, cfg.jump_window)
        if best_e is None:
            best_e = e * (1 - cfg.jump_margin)
            continue
        better = P.ok & (e < best_e)
        best_e, best_x = torch.where(better, e, best_e), torch.where(better, xk, best_x)
    return best_x


def refinement_energy(depth: torch.Tensor, P: _Problem, cfg: RefinementConfig) -> torch.Tensor:
    """The total energy (B,) of a depth map on the refinement grid (differentiable reference)."""
    photo = P.ref.shape[-2:]
    ok = P.ok
    Dp = _upsample_valid(depth, ok, photo, "bilinear")
    okp = _valid_up(ok, photo)
    e = photometric_energy(torch.where(okp, Dp, torch.zeros_like(Dp)), P.ref, P.src, P.A, P.b, okp, cfg.window,
                           cfg.zncc_eps, cfg.min_window_fraction, cfg.best_views, src_sizes=P.src_sizes)
    if cfg.smoothness > 0:
        e = e + cfg.smoothness * smoothness_energy(depth, P.weights, P.smooth_unit, delta=cfg.smoothness_delta)
    return e


def refine(
    inputs: RefinementInputs,
    config: RefinementConfig | None = None,
    gradient: str = "analytic",
    create_graph: bool = False,
) -> torch.Tensor:
    """Refine a depth map by gradient descent (paper §4.2; module Convention).

    Each step re-warps the sources through the current depth, takes ``∂E/∂x``, moves
    ``x ← x − λ(t)·s(p)·∂E/∂x`` (s the per-pixel preconditioner), clamps x and decays
    ``λ(t+1) = decay·λ(t)``.

    Args:
        inputs: :class:`RefinementInputs`.
        config: :class:`RefinementConfig` (paper defaults).
        gradient: "analytic" (float32, banded; the default) or "autograd" (the differentiable
            reference energy, in the inputs' dtype).
        create_graph: with "autograd", keep every step's graph so the result is differentiable
            w.r.t. the inputs; otherwise the result's gradient w.r.t. ``depth`` is the identity.

    Returns:
        (B, h·upsample, w·upsample) refined depths (0 where the input had none), in the depth's dtype.

    Example:
        >>> K = torch.tensor([[[16.0, 0, 7.5], [0, 16.0, 7.5], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> Es = E.clone(); Es[0, 0, 3] = -0.2  # source camera 0.2 to the right
        >>> img = torch.rand(1, 3, 16, 16)
        >>> inp = RefinementInputs(img, img[:, None], K, E, K[:, None], Es[:, None], torch.full((1, 4, 4), 2.0), 0.05)
        >>> out = refine(inp, RefinementConfig(upsample=2))
        >>> # each of the two stages at ×2 stays within ±max_offset = 2 plane steps of its own start, a step being
        >>> # the interval 0.05 in inverse depth at that start: 0.05 / 2² for the first, at most 0.05 · 0.525² for
        >>> # the second (its start is no nearer than 1 / (1/2 + 2 · 0.05 / 2²) = 1 / 0.525)
        >>> bound = 2 * 0.05 / 2.0**2 + 2 * 0.05 * 0.525**2
        >>> out.shape, bool(((1 / out - 1 / 2.0).abs() <= bound + 1e-5).all())  # 1e-5: float32 rounding
        (torch.Size([1, 8, 8]), True)
    """
    cfg = config or RefinementConfig()
    if gradient not in ("analytic", "autograd"):
        raise InputError(f"gradient must be 'analytic' or 'autograd', got {gradient!r}")
    if create_graph and gradient != "autograd":
        raise InputError("create_graph needs gradient='autograd'")
    if cfg.coarse_iterations and cfg.upsample > 1:  # the first steps on the input grid (module Convention)
        n = min(int(cfg.coarse_iterations), int(cfg.iterations))
        ps = cfg.photo_scale if cfg.coarse_photo_scale is None else cfg.coarse_photo_scale
        coarse = refine(inputs, replace(cfg, upsample=1, iterations=n, coarse_iterations=0, photo_scale=ps,
                                        coarse_photo_scale=None), gradient, create_graph)
        inputs = replace(inputs, depth=coarse)
        cfg = replace(cfg, iterations=int(cfg.iterations) - n, coarse_iterations=0, jump_planes=0)
    out_dtype = inputs.depth.dtype
    dtype = torch.float32 if gradient == "analytic" else out_dtype
    if create_graph:
        P = _prepare(inputs, cfg, dtype)
    else:
        with torch.no_grad():
            P = _prepare(inputs, cfg, dtype)
    photo = tuple(P.ref.shape[-2:])
    same_grid = photo == tuple(P.ok.shape[-2:])
    okp = _valid_up(P.ok, photo)
    lam = float(cfg.step)
    x = torch.zeros_like(P.D0)
    if cfg.jump_planes:  # a constant start (discrete), from the analytic energies in either mode
        with torch.no_grad():
            x = _jump_start(P, cfg, photo, okp)
    x.requires_grad_(create_graph)
    zero = torch.zeros((), dtype=dtype, device=x.device)
    with torch.enable_grad() if gradient == "autograd" else torch.no_grad():
        for _ in range(cfg.iterations):
            D = torch.where(P.ok, 1 / (P.rho0 + x * P.unit_rho), P.D0)
            if gradient == "autograd":
                if not create_graph:
                    x = x.detach().requires_grad_(True)
                    D = torch.where(P.ok, 1 / (P.rho0 + x * P.unit_rho), P.D0)
                e = refinement_energy(torch.where(P.ok, D, zero), P, cfg).sum()
                (gx,) = torch.autograd.grad(e, x, create_graph=create_graph)
            else:
                if same_grid:
                    gD = _photo_grad_banded(P, torch.where(P.ok, D, zero), P.ok, cfg)
                else:
                    with torch.enable_grad():  # the adjoint of the bilinear upsampling, by autograd
                        Dr = D.detach().requires_grad_(True)
                        Dp = _upsample_valid(Dr, P.ok, photo, "bilinear")
                        gp = _photo_grad_banded(P, torch.where(okp, Dp.detach(), zero), okp, cfg)
                        (gD,) = torch.autograd.grad(Dp, Dr, gp)
                if cfg.smoothness > 0:
                    gD = gD + cfg.smoothness * smoothness_energy_and_gradient(D, P.weights, P.smooth_unit,
                                                                                  delta=cfg.smoothness_delta)[1]
                gx = torch.where(P.ok, gD * (-(D**2) * P.unit_rho), zero)
            x = torch.minimum(torch.maximum(x - lam * P.step_scale * gx, P.lo), P.hi)
            lam *= cfg.decay
        refined = 1 / (P.rho0 + x * P.unit_rho)
    if not create_graph:
        refined = refined.detach()
    return torch.where(P.ok, refined, torch.zeros_like(refined)).to(out_dtype)
