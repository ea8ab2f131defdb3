"""Variational depth-map refinement (R-MVSNet, Yao et al. 2019, §4.2) as a differentiable torch loop.

The paper refines the winner-take-all depth map D by gradient descent on

    E(D) = Σ_i Σ_p C(I_1(p), I_{i→1}(p))  +  λ_s Σ_p Σ_{p'∈N(p)} w(p, p') (D(p) − D(p'))²,

where ``I_{i→1}`` is source image i warped into the reference through the *current* depth map,
``C`` a ZNCC-based photo-consistency cost and ``w(p, p') = exp(−(I_1(p) − I_1(p'))² / σ)``. The
authors never released their implementation; this one follows the paper's formula and defaults
(step λ(0) = 10, λ(t) = 0.9·λ(t−1), 20 iterations, small range around the initial depth) and gets
its gradients from autograd through the differentiable warp (:func:`reproject_depth` +
:func:`sample_map`), never by hand.

Convention:
    * **Depth scale and normalisation.** The optimiser works on a dimensionless offset ``x`` from
      the initial map, in *inverse depth* (epipolar motion is nearly linear in 1/D, and for
      inverse-depth planes one plane step is the same everywhere): ``1/D = 1/D₀ + x·u(p)/D₀²``
      where ``u(p) = min(ι(p), unit_pixels / r(p))`` is one unit in depth, ι the depth interval
      (one plane step of the sweep that produced D₀) and ``r`` the RMS over the sources that see p
      of ``|∂(source pixel)/∂D|``. So one unit of x moves the source projections by
      ``unit_pixels`` (¼ px), or by less where one whole interval moves them less; the step λ
      applies to x. Nothing depends on the units of depth: scaling the scene (depths, camera
      translations, ι) by any factor leaves x, both energy terms and the result (scaled) unchanged,
      in millimetres (DTU) or metres alike, and the curvature of the photo term in x no longer
      depends on how many pixels one plane step happens to be (measured: a plain interval
      variable is stable at 0.2 px per interval and diverges to the clamp at 1 px per interval).
      After every step x is clamped so the depth stays within ``±max_offset`` plane steps
      (``1/D₀ ± max_offset·ι/D₀²``) and at most ``max_depth_ratio·D₀``.
    * **Photo term.** ``C_i(p) = m_i(p)·(1 − ZNCC_i(p))`` over a ``window × window`` box (ZNCC of
      :func:`rmvsnet.geometry.zncc`, RGB pooled, statistics restricted to pixels the source sees,
      ``zncc_eps`` damping low-contrast windows), where ``m_i`` masks pixels whose point falls out
      of source image i or behind its camera, whose window the source sees less than
      ``min_window_fraction`` of, or (when source depth maps are given) that lie more than
      ``occlusion_intervals`` plane steps behind the source's own surface. The paper's Σ_i is
      divided by the number of source views S, so the step means the same for any S.
    * **Smoothness.** ``λ_s Σ_p (1/|N|) Σ_{p'∈N(p)} w(p, p')·((D(p) − D(p'))/v)²`` with
      ``v = min(max(u(p), u(p')), u_ref)`` and ``u_ref`` the ``smoothness_unit_quantile`` (median) of
      u over the map's valid pixels. Where units are small (near, well-measured pixels) this is the
      term in units of x; above ``u_ref`` it is the paper's (D(p) − D(p'))² in depth units, scaled by
      the one global ``u_ref`` (so still scale-free). The step at each pixel is divided by the
      stiffness that adds, ``λ(t)·(v_p/u(p))²`` with ``v_p = min(u(p), u_ref)`` (a Jacobi-style
      preconditioner): every pixel's smoothness curvature stays at most ``4λ_s`` per unit² of its
      own step, so the default ``λ(0)·4λ_s = 0.8 < 2`` is stable, and a pixel whose one unit of x
      is k times ``u_ref`` in depth weighs its photo term k² less against its neighbours.
      Why: with a purely per-pixel unit (``smoothness_unit_quantile = 1``, the previous behaviour)
      every pixel trusts its photo term equally *per pixel of epipolar motion*, and the ZNCC's
      sub-pixel noise (~0.2 px at 128×96) becomes a depth error ∝ the interval. From a pure
      staircase on the walk scenes (far wall on the widest plane, 26× the near interval) that noise
      raised the depth MAE of the farthest 10 % of pixels by 32 % (4.70 → 6.19) and the whole map's
      by 5 %, while the error in plane steps fell everywhere; it also beat the accept-if-the-photo-
      cost-fell safeguard, since the photo cost there did fall (0.796 → 0.781, below its 0.794 at the
      GT). In depth units the far pixels lean on their neighbours, as in the paper's energy; the far
      decile then falls 4.70 → 4.55 and the map 15 %. Pairs whose
      initial depths differ by more than ``2·max_offset`` plane steps are left out: two clamped
      pixels can never meet, and the quadratic would only drag both sides of a depth edge to their
      clamp limits. ``w = exp(−ΔI²/σ)`` on the grey reference (mean of RGB) times
      ``intensity_scale`` = 64 with σ = 10: the edge threshold (w = 1/e) is ``ΔI = √σ/64 ≈ 0.05`` of
      the [0, 1] range (≈ 13 of 255 grey levels). Why this scale: the weights are meant to cut the
      smoothness at *depth* edges, which show as strong intensity edges, not at the neighbour-to-
      neighbour contrast of a surface's own texture. On the 8-bit scale (255, the previous default;
      1/e at ≈ 3 grey levels, below the texture's and even the sensor noise's neighbour contrast)
      most pairs on a textured surface had w ≈ 0, the smoothness hardly acted and a pure staircase
      kept its steps: its depth MAE fell 24 % on average over the test scenes (ring 0–2, walk 0–1 at
      128×96, 5 views, D = 16; walk 0 only 15 %). At 64 (and λ_s 0.04 → 0.02, since many more pairs
      now count) it falls 33 % (walk 0: 21 %; ring 5–6, walk 5–6: 34.5 %, none rising), the
      smooth-surface median error halves (≈ 0.11 → 0.06 plane steps on ring) and the WTA-like start
      improves from 42 % to 47 %. Neighbouring scales measured flat (45: 26 %, 80: 32 % at λ_s 0.03);
      on [0, 1] intensities (scale 1) ``exp(−ΔI²/10) ≥ 0.90`` for every pair, i.e. no edge awareness,
      and plain first-order smoothing flattens slanted textured surfaces into fronto-parallel terraces
      (measured worse). Tried without gain on the same scenes (photo-term changes): bicubic source
      sampling, Gaussian pre-smoothing of the images (σ 0.7–1.5 px), truncating each view's cost
      (0.3, 0.6), a semi-implicit (smoothness-Hessian-preconditioned) step: started from the GT, the
      photo term alone drifts to ~½ of the staircase error at 128×96, so it is the smoothness that
      has to remove the steps.
    * **Resolution.** Images come at full resolution (H, W) with intrinsics for that resolution; the
      depth map may be smaller (e.g. 1/4 from the network). Refinement runs at
      ``(h·upsample, w·upsample)``: the depth is upsampled (bilinear over valid pixels, validity by
      nearest), the images are resized to that size (bilinear, antialiased when shrinking) and every
      K is rescaled with :func:`rmvsnet.geometry.intrinsics_scale` (integer pixel centres).
    * Depth maps are (B, H, W) z-depths, 0 = no depth; such pixels stay exactly 0 and are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from rmvsnet.errors import InputError
from rmvsnet.geometry._checks import check_shape
from rmvsnet.geometry.cameras import intrinsics_scale
from rmvsnet.geometry.reprojection import reproject_depth, sample_map

__all__ = [
    "RefinementConfig",
    "photometric_cost",
    "photometric_energy",
    "smoothness_energy",
    "refinement_energy",
    "refine_depth",
]

# Projected points closer than this (relative to the reference depth) to a camera plane are "behind".
_MIN_DEPTH_FRACTION = 1e-3
_TINY = 1e-30
_QUANTILE_MAX = 1 << 24


@dataclass
class RefinementConfig:
    """Parameters of the refinement, with the paper's defaults where the paper gives them.

    Attributes:
        iterations: gradient-descent steps (paper: 20).
        step: initial step λ(0) on the normalised offset x (paper: 10; see the module Convention).
        decay: step decay, λ(t) = decay·λ(t−1) (paper: 0.9).
        max_offset: the depth stays within ±max_offset plane steps of the initial map (the paper
            refines "within a small range"; 2 covers a WTA label off by one plus its quantisation).
        smoothness: λ_s, weight of the smoothness term (the paper gives the form, not the weight);
            keep ``step·4·smoothness < 2`` for a stable first step.
        sigma: σ of the smoothness weights (paper: 10), on the intensity scale below.
        intensity_scale: factor from [0, 1] images to the scale σ refers to (64: the edge threshold
            w = 1/e at ΔI ≈ 0.05 of the range; see the module Convention, Smoothness).
        window: ZNCC box size of the photo cost (odd).
        neighbourhood: 4 or 8.
        upsample: integer factor applied to the input depth before refinement (paper: 2 on Tanks
            and Temples, 1 elsewhere).
        upsample_mode: "bilinear" (over valid pixels) or "nearest".
        occlusion_intervals: with source depth maps, a point more than this many plane steps
            behind the source's surface is occluded in that view (more than the ±max_offset range
            plus one WTA label, so a depth the clamp allows to be right is never masked out).
        unit_pixels: epipolar motion (px at the refinement resolution, RMS over the sources) of one
            unit of x where a plane step moves more than that. ¼ px is one plane step in the paper's
            setting (planes ~1 px apart at full resolution, depth maps at ¼ resolution), so
            λ(0) = 10 keeps the meaning it had there.
        zncc_eps: variance regulariser of the ZNCC; windows whose per-channel standard deviation is
            below about ``sqrt(zncc_eps/3)`` (≈ 0.1 here) count less, as their correlation is mostly noise.
        max_depth_ratio: the refined depth never exceeds this multiple of the initial one (near the
            far plane, −max_offset steps in inverse depth can reach infinity).
        min_window_fraction: a view counts at a pixel only where it sees at least this fraction of
            the ZNCC window (a correlation over a few pixels is noise with large gradients).
        smoothness_unit_quantile: u_ref, above which the smoothness is in depth units, is this
            quantile of the per-pixel units over the valid pixels (0.5: the median); 1 makes the
            smoothness per-pixel (in units of x) everywhere. See the module Convention.
    """

    iterations: int = 20
    step: float = 10.0
    decay: float = 0.9
    max_offset: float = 2.0
    smoothness: float = 0.02
    sigma: float = 10.0
    intensity_scale: float = 64.0
    window: int = 5
    neighbourhood: int = 4
    upsample: int = 1
    upsample_mode: str = "bilinear"
    occlusion_intervals: float = 3.0
    unit_pixels: float = 0.25
    zncc_eps: float = 3e-2
    max_depth_ratio: float = 2.0
    min_window_fraction: float = 0.5
    smoothness_unit_quantile: float = 0.5

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise InputError(f"iterations must be >= 0, got {self.iterations}")
        if not (self.step >= 0 and self.decay > 0 and self.max_offset >= 0 and self.smoothness >= 0):
            raise InputError("step, max_offset and smoothness must be >= 0 and decay > 0")
        if self.unit_pixels <= 0 or self.zncc_eps <= 0 or self.max_depth_ratio <= 1:
            raise InputError("unit_pixels and zncc_eps must be > 0 and max_depth_ratio > 1")
        if not 0 <= self.smoothness_unit_quantile <= 1:
            raise InputError(f"smoothness_unit_quantile must be in [0, 1], got {self.smoothness_unit_quantile}")
        if not 0 <= self.min_window_fraction <= 1 or self.occlusion_intervals < 0:
            raise InputError("min_window_fraction must be in [0, 1] and occlusion_intervals >= 0")
        if self.sigma <= 0 or self.intensity_scale <= 0:
            raise InputError(f"sigma and intensity_scale must be > 0, got {self.sigma}, {self.intensity_scale}")
        if self.window < 1 or self.window % 2 == 0:
            raise InputError(f"window must be a positive odd size, got {self.window}")
        if self.neighbourhood not in (4, 8):
            raise InputError(f"neighbourhood must be 4 or 8, got {self.neighbourhood}")
        if int(self.upsample) != self.upsample or self.upsample < 1:
            raise InputError(f"upsample must be a positive integer, got {self.upsample}")
        if self.upsample_mode not in ("bilinear", "nearest"):
            raise InputError(f"upsample_mode must be 'bilinear' or 'nearest', got {self.upsample_mode!r}")


def _check_views(
    depth: torch.Tensor,
    ref_image: torch.Tensor,
    src_images: torch.Tensor,
    K_ref: torch.Tensor,
    E_ref: torch.Tensor,
    K_src: torch.Tensor,
    E_src: torch.Tensor,
) -> None:
    check_shape(depth, ["B", "H", "W"], "depth")
    check_shape(ref_image, ["B", "C", "H", "W"], "ref_image")
    check_shape(src_images, ["B", "S", "C", "H", "W"], "src_images")
    check_shape(K_ref, ["B", 3, 3], "K_ref")
    check_shape(E_ref, ["B", 4, 4], "E_ref")
    check_shape(K_src, ["B", "S", 3, 3], "K_src")
    check_shape(E_src, ["B", "S", 4, 4], "E_src")
    B, S = src_images.shape[:2]
    if ref_image.shape[0] != B or depth.shape[0] != B or K_ref.shape[0] != B or E_ref.shape[0] != B:
        raise InputError("depth, ref_image, src_images, K_ref and E_ref must share the batch size B")
    if K_src.shape[:2] != (B, S) or E_src.shape[:2] != (B, S):
        raise InputError(f"K_src and E_src must be (B, S, ...) = ({B}, {S}, ...), got {tuple(K_src.shape)}")
    if src_images.shape[2] != ref_image.shape[1]:
        raise InputError("reference and source images must have the same number of channels")
    if S < 1:
        raise InputError("at least one source view is needed")


def _warp_sources(
    depth: torch.Tensor,
    valid: torch.Tensor,
    src_images: torch.Tensor,
    K_ref: torch.Tensor,
    E_ref: torch.Tensor,
    K_src: torch.Tensor,
    E_src: torch.Tensor,
    src_depths: torch.Tensor | None,
    occlusion_margin: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp every source into the reference through ``depth`` → (B, S, C, H, W) and mask (B, S, H, W)."""
    B, H, W = depth.shape
    S, C, Hs, Ws = src_images.shape[1:]
    d = depth[:, None].expand(B, S, H, W).reshape(B * S, H, W)
    uv, z, inside = _project_to_sources(d, K_ref, E_ref, K_src, E_src, (Hs, Ws))
    warped = sample_map(src_images.reshape(B * S, C, Hs, Ws), uv)  # (BS, C, H, W)
    with torch.no_grad():  # the mask is piecewise constant: no gradient through it
        mask = inside & valid[:, None].expand(B, S, H, W).reshape(B * S, H, W)
        if src_depths is not None:
            ds = src_depths.reshape(B * S, 1, Hs, Ws).to(depth.dtype)
            seen = sample_map(ds, uv, mode="nearest")[:, 0]
            # no source depth there = unknown, not occluded
            margin = occlusion_margin[:, None].expand(B, S, H, W).reshape(B * S, H, W)
            mask &= (seen <= 0) | (z <= seen + margin)
    warped = torch.where(mask[:, None], warped, torch.zeros_like(warped))  # masked samples may be garbage
    return warped.reshape(B, S, C, H, W), mask.reshape(B, S, H, W)


def _project_to_sources(
    d: torch.Tensor,
    K_ref: torch.Tensor,
    E_ref: torch.Tensor,
    K_src: torch.Tensor,
    E_src: torch.Tensor,
    src_hw: tuple[int, int],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reference depths (B·S, H, W) (row b·S + i for source i) → source pixels (B·S, H, W, 2), z-depths
    and in-view mask (B·S, H, W) (inside the image and in front of the camera).

    Points (nearly) on or behind a source's camera plane project to huge or non-finite pixels whose
    backward pass is 0/0; their depth is swapped for a constant before the differentiable projection,
    so they get no gradient at all (they are masked anyway).
    """
    B, S = K_src.shape[:2]
    Hs, Ws = src_hw
    cams = (
        K_ref[:, None].expand(B, S, 3, 3).reshape(B * S, 3, 3),
        E_ref[:, None].expand(B, S, 4, 4).reshape(B * S, 4, 4),
        K_src.reshape(B * S, 3, 3),
        E_src.reshape(B * S, 4, 4),
    )
    with torch.no_grad():
        _, z0 = reproject_depth(d.detach(), *cams)
        front = z0 > _MIN_DEPTH_FRACTION * d.detach()
    uv, z = reproject_depth(torch.where(front, d, torch.ones_like(d)), *cams)
    with torch.no_grad():
        u, v = uv[..., 0], uv[..., 1]
        inside = front & (z > _MIN_DEPTH_FRACTION * d) & (u >= 0) & (u <= Ws - 1) & (v >= 0) & (v <= Hs - 1)
    return uv, z, inside


def photometric_cost(
    depth: torch.Tensor,
    ref_image: torch.Tensor,
    src_images: torch.Tensor,
    K_ref: torch.Tensor,
    E_ref: torch.Tensor,
    K_src: torch.Tensor,
    E_src: torch.Tensor,
    valid: torch.Tensor | None = None,
    window: int = RefinementConfig.window,
    src_depths: torch.Tensor | None = None,
    occlusion_margin: torch.Tensor | float = 0.0,
    zncc_eps: float = RefinementConfig.zncc_eps,
    min_window_fraction: float = RefinementConfig.min_window_fraction,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-view, per-pixel photo cost ``1 − ZNCC`` of the sources warped through ``depth``.

    Args:
        depth: (B, H, W) reference z-depths at the resolution of ``ref_image`` (0 = none).
        ref_image: (B, C, H, W). src_images: (B, S, C, Hs, Ws).
        K_ref: (B, 3, 3) for (H, W). E_ref: (B, 4, 4) world→camera.
        K_src: (B, S, 3, 3) for (Hs, Ws). E_src: (B, S, 4, 4).
        valid: optional (B, H, W) bool; pixels outside it (and with depth 0) are ignored.
        window: odd ZNCC box size.
        src_depths: optional (B, S, Hs, Ws) source depth maps (0 = none) for occlusion masking.
        occlusion_margin: (B,), (B, H, W) or float depth: a point is occluded in source i when its
            source z-depth exceeds the source's depth there by more than this.

    Returns:
        cost (B, S, H, W) in [0, 2], exactly 0 where masked, and the mask (B, S, H, W) bool.

    Example:
        >>> K = torch.tensor([[[8.0, 0, 3.5], [0, 8.0, 3.5], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> img = torch.rand(1, 3, 8, 8)  # the same camera twice: perfect correlation
        >>> cost, mask = photometric_cost(torch.full((1, 8, 8), 2.0), img, img[:, None], K, E, K[:, None], E[:, None])
        >>> bool(mask.all()), float(cost.max()) < 0.05  # not exactly 0: zncc_eps damps the correlation
        (True, True)
    """
    _check_views(depth, ref_image, src_images, K_ref, E_ref, K_src, E_src)
    if ref_image.shape[-2:] != depth.shape[-2:]:
        raise InputError(f"depth {tuple(depth.shape)} and ref_image {tuple(ref_image.shape)} must have the same H, W")
    B, S = src_images.shape[:2]
    ok = torch.isfinite(depth) & (depth > 0)
    if valid is not None:
        check_shape(valid, ["B", "H", "W"], "valid")
        ok = ok & valid.bool()
    if src_depths is not None:
        check_shape(src_depths, ["B", "S", "H", "W"], "src_depths")
        if src_depths.shape[:2] != (B, S) or src_depths.shape[-2:] != src_images.shape[-2:]:
            raise InputError("src_depths must be (B, S, Hs, Ws) like src_images")
    d = torch.where(ok, depth, torch.ones_like(depth))  # keep masked pixels finite in the warp
    margin = _positive_map(occlusion_margin, d, "occlusion_margin", allow_zero=True)
    warped, mask = _warp_sources(d, ok, src_images, K_ref, E_ref, K_src, E_src, src_depths, margin)
    C, H, W = ref_image.shape[1:]
    ref = ref_image[:, None].expand(B, S, C, H, W).reshape(B * S, C, H, W).to(warped.dtype)
    m = mask.reshape(B * S, 1, H, W).to(warped.dtype)
    corr, seen_fraction = _masked_zncc(ref, warped.reshape(B * S, C, H, W), m, window, zncc_eps)
    corr, seen_fraction = corr.reshape(B, S, H, W), seen_fraction.reshape(B, S, H, W)
    # a correlation over a few seen pixels of the window is noise, with large gradients
    mask = mask & (seen_fraction >= min_window_fraction)
    cost = torch.where(mask, 1 - corr, torch.zeros_like(corr))
    return cost, mask


def _window_mean(x: torch.Tensor, window: int) -> torch.Tensor:
    """:func:`rmvsnet.geometry.window_mean` ``(x, window)`` (box mean over the in-image pixels) as two
    1-D depthwise convolutions: 2·window instead of window² multiply-adds per value (measured 3× faster
    than the 2-D box filter on CPU at 320×256, where the box filter was half of the refinement's time)."""
    r = window // 2
    C = x.shape[1] + 1
    col = torch.full((C, 1, window, 1), 1.0 / window, dtype=x.dtype, device=x.device)
    row = col.reshape(C, 1, 1, window)
    t = torch.cat([x, torch.ones_like(x[:, :1])], dim=1)  # the last channel counts in-image pixels
    t = F.conv2d(F.conv2d(t, col, padding=(r, 0), groups=C), row, padding=(0, r), groups=C)
    return t[:, :-1] / t[:, -1:]


def _masked_zncc(
    a: torch.Tensor, b: torch.Tensor, weight: torch.Tensor, window: int, eps: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`rmvsnet.geometry.zncc` ``(a, b, window, mask=weight, eps=eps)`` with all window sums in
    one box filter (the refinement evaluates it 20 times per view), plus the weighted fraction of
    each window's in-image pixels, i.e. ``window_mean(weight, window)``. Shapes: (N, C, H, W) images,
    (N, 1, H, W) weight → (N, H, W), (N, H, W)."""
    C = a.shape[1]
    aw, bw = a * weight, b * weight
    stats = _window_mean(torch.cat([aw, bw, aw * a, bw * b, aw * b, weight], dim=1), window)
    ma, mb, maa, mbb, mab, mw = stats.split([C, C, C, C, C, 1], dim=1)
    mw = mw.clamp_min(1e-12)  # window_mean's weighted mean is Σwx / Σw: divide the plain means by mean(w)
    ma, mb, maa, mbb, mab = ma / mw, mb / mw, maa / mw, mbb / mw, mab / mw
    cov = mab - ma * mb
    va = (maa - ma * ma).clamp_min(0)
    vb = (mbb - mb * mb).clamp_min(0)
    corr = cov.sum(1) / torch.sqrt(va.sum(1) * vb.sum(1) + eps**2)
    return corr.clamp(-1, 1), stats[:, -1]


def photometric_energy(
    depth: torch.Tensor,
    ref_image: torch.Tensor,
    src_images: torch.Tensor,
    K_ref: torch.Tensor,
    E_ref: torch.Tensor,
    K_src: torch.Tensor,
    E_src: torch.Tensor,
    valid: torch.Tensor | None = None,
    window: int = RefinementConfig.window,
    src_depths: torch.Tensor | None = None,
    occlusion_margin: torch.Tensor | float = 0.0,
    zncc_eps: float = RefinementConfig.zncc_eps,
    min_window_fraction: float = RefinementConfig.min_window_fraction,
) -> torch.Tensor:
    """The photo term ``(1/S) Σ_i Σ_p C_i(p)`` of the refinement energy, per batch element.

    Arguments as in :func:`photometric_cost`. Differentiable w.r.t. ``depth``, the images and the
    cameras (the masks are treated as constants).

    Returns:
        (B,) energies.

    Example:
        >>> K = torch.tensor([[[8.0, 0, 3.5], [0, 8.0, 3.5], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> img = torch.rand(1, 3, 8, 8); d = torch.full((1, 8, 8), 2.0, requires_grad=True)
        >>> e = photometric_energy(d, img, img[:, None], K, E, K[:, None], E[:, None])
        >>> e.shape, torch.autograd.grad(e.sum(), d)[0].shape
        (torch.Size([1]), torch.Size([1, 8, 8]))
    """
    cost, _ = photometric_cost(
        depth, ref_image, src_images, K_ref, E_ref, K_src, E_src, valid, window, src_depths, occlusion_margin, zncc_eps,
        min_window_fraction,
    )
    return cost.sum(dim=(2, 3)).mean(dim=1)


def _neighbour_offsets(neighbourhood: int) -> list[tuple[int, int]]:
    """Half of N(p) as (dy, dx); the other half is the same pairs seen from p'."""
    if neighbourhood == 4:
        return [(0, 1), (1, 0)]
    if neighbourhood == 8:
        return [(0, 1), (1, 0), (1, 1), (1, -1)]
    raise InputError(f"neighbourhood must be 4 or 8, got {neighbourhood}")


def _pair_views(x: torch.Tensor, dy: int, dx: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Views of (..., H, W) at p and at p + (dy, dx) over the pixels where both exist."""
    H, W = x.shape[-2:]
    y0, y1 = 0, H - dy
    x0, x1 = max(0, -dx), W - max(0, dx)
    return x[..., y0:y1, x0:x1], x[..., y0 + dy : y1 + dy, x0 + dx : x1 + dx]


def smoothness_energy(
    depth: torch.Tensor,
    ref_image: torch.Tensor,
    depth_unit: torch.Tensor | float,
    valid: torch.Tensor | None = None,
    sigma: float = RefinementConfig.sigma,
    intensity_scale: float = RefinementConfig.intensity_scale,
    neighbourhood: int = RefinementConfig.neighbourhood,
    initial_depth: torch.Tensor | None = None,
    max_jump: torch.Tensor | float | None = None,
) -> torch.Tensor:
    """Edge-aware smoothness ``Σ_p (1/|N|) Σ_{p'∈N(p)} w(p, p')·((D(p) − D(p'))/u(p))²`` per batch element.

    ``w = exp(−(I(p) − I(p'))²/σ)`` on the grey reference (mean over channels) times
    ``intensity_scale`` (see the module Convention). Pairs with an invalid or zero-depth pixel are
    left out, and so are pairs whose ``initial_depth`` differs by more than ``max_jump`` (at p):
    refine_depth passes the initial map and ``2·max_offset`` intervals, the largest gap two pixels
    clamped to ±max_offset can close, so the quadratic never drags a depth edge to its clamp limits.

    Args:
        depth: (B, H, W). ref_image: (B, C, H, W) in [0, 1].
        depth_unit: (B,) or (B, H, W) positive depth of one unit u of the normalised variable
            (refine_depth: ``min(u, u_ref)``, u the depth step that moves the source projections by
            ``unit_pixels``).
        valid: optional (B, H, W) bool. sigma, intensity_scale, neighbourhood: see :class:`RefinementConfig`.
        initial_depth: optional (B, H, W) depths that define the depth edges; max_jump: (B,),
            (B, H, W) or float, in depth units (both or neither).

    Returns:
        (B,) energies.

    Example:
        >>> img = torch.zeros(1, 3, 2, 2)  # flat image: w = 1
        >>> d = torch.tensor([[[1.0, 2.0], [1.0, 2.0]]])  # two horizontal pairs differ by 1 unit
        >>> smoothness_energy(d, img, torch.tensor([1.0])).tolist()  # 2 pairs × seen twice / |N| = 4
        [1.0]
        >>> smoothness_energy(d, img, 1.0, initial_depth=d, max_jump=0.5).tolist()  # both pairs are edges
        [0.0]
    """
    check_shape(depth, ["B", "H", "W"], "depth")
    check_shape(ref_image, ["B", "C", "H", "W"], "ref_image")
    if ref_image.shape[-2:] != depth.shape[-2:] or ref_image.shape[0] != depth.shape[0]:
        raise InputError(f"depth {tuple(depth.shape)} and ref_image {tuple(ref_image.shape)} must match in B, H, W")
    iv = _positive_map(depth_unit, depth, "depth_unit")
    ok = torch.isfinite(depth) & (depth > 0)
    if valid is not None:
        ok = ok & valid.bool()
    if (initial_depth is None) != (max_jump is None):
        raise InputError("initial_depth and max_jump go together")
    if initial_depth is not None:
        check_shape(initial_depth, ["B", "H", "W"], "initial_depth")
        jump = _positive_map(max_jump, depth, "max_jump", allow_zero=True)
    grey = ref_image.mean(dim=1) * intensity_scale  # (B, H, W)
    total = depth.new_zeros(depth.shape[0])
    for dy, dx in _neighbour_offsets(neighbourhood):
        d_a, d_b = _pair_views(depth, dy, dx)
        i_a, i_b = _pair_views(iv, dy, dx)
        g_a, g_b = _pair_views(grey, dy, dx)
        ok_a, ok_b = _pair_views(ok, dy, dx)
        w = torch.exp(-((g_a - g_b) ** 2) / sigma).to(depth.dtype)
        diff = d_a - d_b
        both = ok_a & ok_b
        if initial_depth is not None:
            r_a, r_b = _pair_views(initial_depth, dy, dx)
            j_a, _ = _pair_views(jump, dy, dx)
            both = both & ((r_a - r_b).abs() <= j_a)
        # the pair seen from p and from p', in the larger of the two units: a pixel whose unit is far
        # smaller than its neighbour's would otherwise feel a stiffness no fixed step survives
        term = 2 * w * diff**2 / torch.maximum(i_a, i_b) ** 2
        total = total + torch.where(both, term, torch.zeros_like(term)).sum(dim=(1, 2))
    return total / neighbourhood


def _positive_map(
    value: torch.Tensor | float, depth: torch.Tensor, name: str, allow_zero: bool = False
) -> torch.Tensor:
    """(B,), scalar or (B, H, W) → (B, H, W), checked positive (or ≥ 0) where there is depth (1 elsewhere)."""
    B, H, W = depth.shape
    iv = torch.as_tensor(value, dtype=depth.dtype, device=depth.device)
    if iv.dim() <= 1:
        iv = iv.reshape(-1)
        if iv.numel() not in (1, B):
            raise InputError(f"{name} must be (B,) = ({B},) or (B, H, W), got {tuple(iv.shape)}")
        iv = iv.expand(B)[:, None, None].expand(B, H, W)
    elif iv.shape != (B, H, W):
        raise InputError(f"{name} must be (B,) or (B, H, W) = {(B, H, W)}, got {tuple(iv.shape)}")
    ok = (depth > 0) & torch.isfinite(depth)
    pos = (iv >= 0) if allow_zero else (iv > 0)
    if not bool(torch.all(pos[ok] & torch.isfinite(iv)[ok])):
        raise InputError(f"{name} must be {'>= 0' if allow_zero else 'positive'} and finite wherever there is a depth")
    return torch.where(ok, iv, torch.ones_like(iv))


def refinement_energy(
    depth: torch.Tensor,
    ref_image: torch.Tensor,
    src_images: torch.Tensor,
    K_ref: torch.Tensor,
    E_ref: torch.Tensor,
    K_src: torch.Tensor,
    E_src: torch.Tensor,
    depth_unit: torch.Tensor | float,
    valid: torch.Tensor | None = None,
    config: RefinementConfig | None = None,
    src_depths: torch.Tensor | None = None,
    occlusion_margin: torch.Tensor | float = 0.0,
    initial_depth: torch.Tensor | None = None,
    max_jump: torch.Tensor | float | None = None,
) -> torch.Tensor:
    """Total energy ``photometric_energy + smoothness·smoothness_energy`` at one resolution.

    Args:
        depth: (B, H, W) at the resolution of ``ref_image`` (refine_depth handles resizing).
        Others as in :func:`photometric_cost` and :func:`smoothness_energy`; ``config`` gives
        window, σ, λ_s and neighbourhood. occlusion_margin: see :func:`photometric_cost`;
        initial_depth, max_jump: see :func:`smoothness_energy`.

    Returns:
        (B,) energies.

    Example:
        >>> K = torch.tensor([[[8.0, 0, 3.5], [0, 8.0, 3.5], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> img = torch.rand(1, 3, 8, 8); d = torch.full((1, 8, 8), 2.0)
        >>> cfg = RefinementConfig(smoothness=0.0)
        >>> e = refinement_energy(d, img, img[:, None], K, E, K[:, None], E[:, None], 0.1, config=cfg)
        >>> torch.allclose(e, photometric_energy(d, img, img[:, None], K, E, K[:, None], E[:, None]))
        True
    """
    cfg = config or RefinementConfig()
    photo = photometric_energy(
        depth, ref_image, src_images, K_ref, E_ref, K_src, E_src, valid, cfg.window, src_depths, occlusion_margin,
        cfg.zncc_eps, cfg.min_window_fraction,
    )
    if cfg.smoothness == 0:
        return photo
    smooth = smoothness_energy(
        depth, ref_image, depth_unit, valid, cfg.sigma, cfg.intensity_scale, cfg.neighbourhood, initial_depth, max_jump
    )
    return photo + cfg.smoothness * smooth


def _upsample_depth(
    depth: torch.Tensor, ok: torch.Tensor, factor: int, mode: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, h, w) depth and validity → (B, h·f, w·f); bilinear averages valid pixels only."""
    if factor == 1:
        return depth, ok
    size = (depth.shape[-2] * factor, depth.shape[-1] * factor)
    ok_up = F.interpolate(ok[:, None].to(depth.dtype), size=size, mode="nearest")[:, 0] > 0.5
    if mode == "nearest":
        d_up = F.interpolate(depth[:, None], size=size, mode="nearest")[:, 0]
    else:
        m = ok[:, None].to(depth.dtype)
        num = F.interpolate((depth * ok)[:, None], size=size, mode="bilinear", align_corners=False)
        den = F.interpolate(m, size=size, mode="bilinear", align_corners=False)
        d_up = (num / den.clamp_min(1e-12))[:, 0]
    return torch.where(ok_up, d_up, torch.zeros_like(d_up)), ok_up


def _resize_images(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(N, C, H, W) → (N, C, *size), bilinear with integer pixel centres, antialiased when shrinking."""
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    shrink = size[0] < images.shape[-2] or size[1] < images.shape[-1]
    return F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=shrink)


def refine_depth(
    depth: torch.Tensor,
    ref_image: torch.Tensor,
    src_images: torch.Tensor,
    K_ref: torch.Tensor,
    E_ref: torch.Tensor,
    K_src: torch.Tensor,
    E_src: torch.Tensor,
    depth_interval: torch.Tensor | float,
    valid: torch.Tensor | None = None,
    config: RefinementConfig | None = None,
    create_graph: bool = False,
    src_depths: torch.Tensor | None = None,
) -> torch.Tensor:
    """Refine a depth map by gradient descent on :func:`refinement_energy` (paper §4.2).

    Each step re-warps the sources through the current depth, takes ``∂E/∂x`` by autograd
    (``x`` = normalised offset in inverse depth, see the module Convention), moves
    ``x ← x − λ(t)·∂E/∂x``, clamps it so the depth stays within ±max_offset plane steps and decays
    ``λ(t+1) = decay·λ(t)``; the step is scaled per pixel where the smoothness is in depth units
    (see the module Convention, Smoothness).

    Args:
        depth: (B, h, w) initial z-depths (e.g. winner-take-all at 1/4 resolution); 0 = none.
        ref_image: (B, C, H, W) in [0, 1] at full resolution. src_images: (B, S, C, Hs, Ws) in [0, 1].
        K_ref: (B, 3, 3) for (H, W). E_ref: (B, 4, 4) world→camera.
        K_src: (B, S, 3, 3) for (Hs, Ws). E_src: (B, S, 4, 4).
        depth_interval: (B,) or (B, h, w) size of one depth-plane step at each pixel (for inverse-depth
            planes ``ι ≈ d²·(1/d_min − 1/d_max)/(D − 1)``); sets the units of the step and the clamp.
        valid: optional (B, h, w) bool; pixels outside it (and pixels with depth 0) come back as 0.
        config: :class:`RefinementConfig` (paper defaults).
        create_graph: keep the graph of every step so the result is differentiable end to end
            w.r.t. depth, images and cameras (for use inside training). Without it the steps are
            constants: the result's gradient w.r.t. ``depth`` is the identity and images get none.
        src_depths: optional (B, S, Hs', Ws') source depth maps for occlusion masking (any
            resolution; resized with nearest to the sources' refinement resolution).

    Returns:
        (B, h·upsample, w·upsample) refined depths (0 where the input had none).

    Example:
        >>> K = torch.tensor([[[16.0, 0, 7.5], [0, 16.0, 7.5], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> Es = E.clone(); Es[0, 0, 3] = -0.2  # source camera 0.2 to the right
        >>> img = torch.rand(1, 3, 16, 16)
        >>> out = refine_depth(torch.full((1, 4, 4), 2.0), img, img[:, None], K, E, K[:, None], Es[:, None],
        ...                    torch.tensor([0.05]), config=RefinementConfig(upsample=2))
        >>> inv_step = 0.05 / 2.0**2  # ±max_offset = 2 plane steps, in inverse depth
        >>> out.shape, bool(((1 / out - 1 / 2.0).abs() <= 2 * inv_step + 1e-6).all())
        (torch.Size([1, 8, 8]), True)
    """
    cfg = config or RefinementConfig()
    _check_views(depth, ref_image, src_images, K_ref, E_ref, K_src, E_src)
    B, h, w = depth.shape
    S = src_images.shape[1]
    if not torch.is_floating_point(depth):
        raise InputError("depth must be a floating-point tensor")
    ok = torch.isfinite(depth) & (depth > 0)
    if valid is not None:
        check_shape(valid, ["B", "H", "W"], "valid")
        if valid.shape != depth.shape:
            raise InputError(f"valid must be (B, h, w) like depth {tuple(depth.shape)}, got {tuple(valid.shape)}")
        ok = ok & valid.bool()
    depth0 = torch.where(ok, depth, torch.zeros_like(depth))
    iv = _positive_map(depth_interval, depth0, "depth_interval")
    dtype = depth.dtype

    # --- resolution: refine at (h, w)·upsample; images and K follow the depth
    f = int(cfg.upsample)
    D0, ok_up = _upsample_depth(depth0, ok, f, cfg.upsample_mode)
    if f > 1:
        iv, _ = _upsample_depth(iv, ok, f, cfg.upsample_mode)
        iv = torch.where(ok_up, iv, torch.ones_like(iv))
    Hr, Wr = D0.shape[-2:]
    H, W = ref_image.shape[-2:]
    Hs, Ws = src_images.shape[-2:]
    Hs_r, Ws_r = max(1, round(Hs * Hr / H)), max(1, round(Ws * Wr / W))
    ref = _resize_images(ref_image.to(dtype), (Hr, Wr))
    C = src_images.shape[2]
    src = _resize_images(src_images.to(dtype).reshape(B * S, C, Hs, Ws), (Hs_r, Ws_r)).reshape(B, S, C, Hs_r, Ws_r)
    Kr = intrinsics_scale(K_ref.to(dtype), Wr / W, Hr / H)
    Ks = intrinsics_scale(K_src.to(dtype), Ws_r / Ws, Hs_r / Hs)
    Er, Es = E_ref.to(dtype), E_src.to(dtype)
    sd = None
    if src_depths is not None:
        check_shape(src_depths, ["B", "S", "H", "W"], "src_depths")
        if src_depths.shape[:2] != (B, S):
            raise InputError(f"src_depths must be (B, S, H', W') = ({B}, {S}, ...), got {tuple(src_depths.shape)}")
        sd = F.interpolate(src_depths.to(dtype).reshape(B * S, 1, *src_depths.shape[-2:]), size=(Hs_r, Ws_r),
                           mode="nearest").reshape(B, S, Hs_r, Ws_r).detach()

    if not create_graph:  # the steps are constants: no graph into the inputs
        ref, src, Kr, Ks, Er, Es, D0_opt, iv_opt = (
            t.detach() for t in (ref, src, Kr, Ks, Er, Es, D0, iv)
        )
    else:
        D0_opt, iv_opt = D0, iv

    with torch.enable_grad():
        d0 = torch.where(ok_up, D0_opt, torch.ones_like(D0_opt))  # finite stand-in where there is no depth
        rate = _pixel_rate(d0, ok_up, Kr, Er, Ks, Es, (Hs_r, Ws_r), create_graph)  # px of motion per unit depth
        # one unit of x moves the projections by unit_pixels, but is never more than one depth interval
        unit = cfg.unit_pixels / torch.maximum(rate, cfg.unit_pixels / iv_opt)  # in depth, at D0
        # x lives in inverse depth (linear in the epipolar motion; exact for inverse-depth planes)
        rho0, unit_rho, step_rho = 1 / d0, unit / d0**2, iv_opt / d0**2
        lo = torch.maximum(rho0 - cfg.max_offset * step_rho, rho0 / cfg.max_depth_ratio)
        hi = rho0 + cfg.max_offset * step_rho
        lo, hi = (lo - rho0) / unit_rho, (hi - rho0) / unit_rho  # the clamp, in units of x
        margin = (cfg.occlusion_intervals * iv_opt).detach()
        edge_depth, max_jump = d0.detach(), (2 * cfg.max_offset * iv_opt).detach()
        # smoothness in depth units above the reference unit u_ref (the paper's (D(p) − D(p'))²), with
        # the step divided by the stiffness that adds, so every pixel stays stable
        smooth_unit = torch.minimum(unit, _unit_reference(unit, ok_up, cfg.smoothness_unit_quantile))
        step_scale = (smooth_unit / unit) ** 2
        lam = float(cfg.step)
        x = torch.zeros_like(d0, requires_grad=True)
        for _ in range(cfg.iterations):
            if not create_graph:
                x = x.detach().requires_grad_(True)
            D = torch.where(ok_up, 1 / (rho0 + x * unit_rho), torch.zeros_like(d0))
            energy = refinement_energy(
                D, ref, src, Kr, Er, Ks, Es, smooth_unit, ok_up, cfg, sd, margin, edge_depth, max_jump
            ).sum()
            (grad,) = torch.autograd.grad(energy, x, create_graph=create_graph)
            x = torch.minimum(torch.maximum(x - lam * step_scale * grad, lo), hi)
            lam *= cfg.decay
        refined = 1 / (rho0 + x * unit_rho)
    if not create_graph:  # the steps are constants; the gradient w.r.t. the input depth is the identity
        refined = D0 + (refined - D0).detach()
    return torch.where(ok_up, refined, torch.zeros_like(refined))


def _unit_reference(unit: torch.Tensor, valid: torch.Tensor, quantile: float) -> torch.Tensor:
    """Per batch element, the ``quantile`` of ``unit`` over the valid pixels → (B, 1, 1) (1 where none)."""
    refs = []
    for u, ok in zip(unit, valid, strict=True):
        values = u[ok]
        if values.numel() > _QUANTILE_MAX:  # torch.quantile's input limit: an even subsample
            values = values[:: values.numel() // _QUANTILE_MAX + 1]
        refs.append(torch.quantile(values, quantile) if values.numel() else u.new_ones(()))
    return torch.stack(refs)[:, None, None]


def _pixel_rate(
    depth: torch.Tensor,
    valid: torch.Tensor,
    K_ref: torch.Tensor,
    E_ref: torch.Tensor,
    K_src: torch.Tensor,
    E_src: torch.Tensor,
    src_hw: tuple[int, int],
    create_graph: bool,
) -> torch.Tensor:
    """RMS over the sources that see each pixel of ``|∂u_i/∂D|``: px of motion per unit depth (B, H, W).

    Each pixel's projection depends on its own depth only, so the gradient of the summed
    coordinates w.r.t. a zero probe added to the depth is the per-pixel derivative (autograd).
    """
    B, H, W = depth.shape
    S = K_src.shape[1]
    d = torch.where(valid, depth, torch.ones_like(depth))[:, None].expand(B, S, H, W).reshape(B * S, H, W)
    probe = torch.zeros_like(d, requires_grad=True)
    uv, _, seen = _project_to_sources(d + probe, K_ref, E_ref, K_src, E_src, src_hw)
    (du,) = torch.autograd.grad(uv[..., 0].sum(), probe, create_graph=create_graph, retain_graph=True)
    (dv,) = torch.autograd.grad(uv[..., 1].sum(), probe, create_graph=create_graph)
    sq = torch.where(seen, du**2 + dv**2, torch.zeros_like(du)).reshape(B, S, H, W)
    n = seen.reshape(B, S, H, W).sum(dim=1).clamp_min(1)
    # tiny floor keeps sqrt differentiable where no source sees the pixel (rate 0 there)
    return (sq.sum(dim=1) / n).clamp_min(_TINY).sqrt()
