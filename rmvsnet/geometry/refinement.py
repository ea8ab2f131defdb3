"""Energy terms of the variational depth refinement (R-MVSNet, Yao et al. 2019, §4.2), as pure functions.

The paper refines a depth map D by gradient descent on

    E(D) = Σ_i Σ_p C(I_1(p), I_{i→1}(p))  +  λ_s Σ_p Σ_{p'∈N(p)} w(p, p') (D(p) − D(p'))²,

``I_{i→1}`` source image i warped into the reference through D, ``C`` a ZNCC-based photo cost and
``w(p, p') = exp(−(I_1(p) − I_1(p'))² / σ)``. This module holds the two terms; the optimiser
(parameterisation, steps, resolutions) is :mod:`rmvsnet.pipeline.refine`.

Each term comes twice: a plain differentiable torch version (:func:`photometric_energy`,
:func:`smoothness_energy`; autograd through ``grid_sample``) that is the reference, and an analytic
``*_and_gradient`` version that the optimiser runs (no autograd graph, float32, a band of rows at a
time). Tests check one against the other and both against finite differences.

Convention:
    * Pixel centres at integer coordinates; world→camera extrinsics; (B, H, W) z-depths, 0 = none.
    * Projection: with ``A_i(p) = K_i R_i K_ref⁻¹ (u, v, 1)ᵀ`` and ``b_i = K_i t_i`` ([R_i | t_i] the
      reference→source motion), a reference pixel at depth d lands at the homogeneous source point
      ``h = d·A_i(p) + b_i``: source pixel ``(h_0/h_2, h_1/h_2)``, source z-depth ``h_2``
      (:func:`projection_coefficients`).
    * Photo term: ``C_i(p) = 1 − ZNCC_i(p)`` over a ``window × window`` box, RGB pooled (sums of the
      channels' covariances and variances), ``corr = cov / sqrt(var_ref·var_src + eps²)``. The window
      statistics are weighted by the mask ``m_i`` (the point lies in front of source i and inside its
      image, and the reference pixel is valid); a view counts at p where ``m_i(p)`` holds and it sees at
      least ``min_fraction`` of the window's in-image pixels. ``E_photo = Σ_p (1/S) Σ_i C_i(p)``
      (the paper's Σ_i divided by the number of sources S). Sources are sampled bilinearly; the
      analytic gradient uses the exact derivative of that interpolation. Masks are constants.
    * Smoothness: ``Σ_p (1/|N|) Σ_{p'∈N(p)} w(p, p')·((D(p) − D(p'))/max(u(p), u(p')))²`` with a
      per-pixel depth unit u and pair weights from :func:`smoothness_weights` (0 for pairs left out).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.filters import box_blur, spatial_gradient

from rmvsnet.errors import InputError
from rmvsnet.geometry._checks import check_shape

__all__ = [
    "projection_coefficients",
    "project_depth",
    "photometric_cost",
    "photometric_energy",
    "photometric_energy_and_gradient",
    "source_gradients",
    "view_weights",
    "smoothness_weights",
    "smoothness_energy",
    "smoothness_energy_and_gradient",
]

# Projected points closer than this (relative to the reference depth) to a camera plane are "behind".
_MIN_DEPTH_FRACTION = 1e-3


def projection_coefficients(
    K_ref: torch.Tensor, E_ref: torch.Tensor, K_src: torch.Tensor, E_src: torch.Tensor, size: tuple[int, int],
    dtype: torch.dtype | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel rays ``A`` (B, S, 3, H, W) and offsets ``b`` (B, S, 3): source point ``h = d·A + b``.

    Args:
        K_ref: (B, 3, 3) for the (H, W) grid ``size``. E_ref: (B, 4, 4) world→camera.
        K_src: (B, S, 3, 3). E_src: (B, S, 4, 4).
        dtype: of ``A`` (default: the cameras'); the 3×3 products and ``b`` stay in the cameras' precision.

    Example:
        >>> K = torch.tensor([[[2.0, 0, 1], [0, 2.0, 1], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> A, b = projection_coefficients(K, E, K[:, None], E[:, None], (3, 3))
        >>> (2.0 * A + b[..., None, None])[0, 0, :, 2, 1].tolist()  # the same camera: pixel (1, 2) at depth 2
        [2.0, 4.0, 2.0]
    """
    check_shape(K_ref, ["B", 3, 3], "K_ref")
    check_shape(E_ref, ["B", 4, 4], "E_ref")
    check_shape(K_src, ["B", "S", 3, 3], "K_src")
    check_shape(E_src, ["B", "S", 4, 4], "E_src")
    H, W = size
    rel = E_src @ torch.linalg.inv(E_ref)[:, None]  # (B, S, 4, 4) reference → source
    M = K_src @ rel[..., :3, :3] @ torch.linalg.inv(K_ref)[:, None]  # (B, S, 3, 3)
    b = (K_src @ rel[..., :3, 3:])[..., 0]  # (B, S, 3)
    M = M if dtype is None else M.to(dtype)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=M.dtype, device=M.device),
                            torch.arange(W, dtype=M.dtype, device=M.device), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)])  # (3, H, W)
    A = torch.einsum("bsij,jhw->bsihw", M, pix)
    return A.contiguous(), b


def project_depth(
    depth: torch.Tensor, A: torch.Tensor, b: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Source pixels of reference depths and their derivatives w.r.t. the depth.

    Args:
        depth: (B, H, W). A: (B, S, 3, H, W). b: (B, S, 3) (:func:`projection_coefficients`).

    Returns:
        u, v, z (source z-depth), du/dd, dv/dd, each (B, S, H, W). Points behind the source
        (``z ≤ 1e-3·d``) get u = v = −1e6 (outside every image) and zero derivatives.
    """
    h = depth[:, None, None] * A + b[..., None, None]  # (B, S, 3, H, W)
    z = h[:, :, 2]
    front = z > _MIN_DEPTH_FRACTION * depth[:, None]
    zs = torch.where(front, z, torch.ones_like(z))
    u, v = h[:, :, 0] / zs, h[:, :, 1] / zs
    du = (A[:, :, 0] - u * A[:, :, 2]) / zs
    dv = (A[:, :, 1] - v * A[:, :, 2]) / zs
    far = torch.full_like(u, -1e6)
    zero = torch.zeros_like(u)
    return (torch.where(front, u, far), torch.where(front, v, far), z, torch.where(front, du, zero),
            torch.where(front, dv, zero))


def _check_photo(depth, ref, src, A, b) -> None:
    check_shape(depth, ["B", "H", "W"], "depth")
    check_shape(ref, ["B", "C", "H", "W"], "ref_image")
    check_shape(src, ["B", "S", "C", "Hs", "Ws"], "src_images")
    check_shape(A, ["B", "S", 3, "H", "W"], "A")
    check_shape(b, ["B", "S", 3], "b")
    B, S, C = src.shape[:3]
    if ref.shape[0] != B or depth.shape[0] != B or tuple(ref.shape[-2:]) != tuple(depth.shape[-2:]):
        raise InputError(f"depth {tuple(depth.shape)} and ref_image {tuple(ref.shape)} must match src_images' "
                         f"batch and each other's H, W")
    if ref.shape[1] != C or A.shape[:2] != (B, S) or tuple(A.shape[-2:]) != tuple(depth.shape[-2:]):
        raise InputError("ref_image and src_images must share C; A must be (B, S, 3, H, W) like depth")


def _window_sum(x: torch.Tensor, window: int) -> torch.Tensor:
    """Sums over a ``window²`` box, zero outside the image (Kornia's separable box filter)."""
    return box_blur(x, window, border_type="constant", separable=True) * float(window * window)


def _in_image_count(H: int, W: int, window: int, like: torch.Tensor) -> torch.Tensor:
    return _window_sum(torch.ones(1, 1, H, W, dtype=like.dtype, device=like.device), window)[0, 0]


def _channel_dot(x: torch.Tensor, y: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Σ_c x_c·y_c over dim 2 of (B, S, C, H, W) (broadcasting), kept as (B, S, 1, H, W); one pass for C = 1."""
    if x.shape[2] == 1 and y.shape[2] == 1:
        return torch.mul(x, y) if out is None else torch.mul(x, y, out=out)
    return torch.sum(x * y, 2, keepdim=True) if out is None else torch.sum(x * y, 2, keepdim=True, out=out)


def _band_in_image_count(H: int, W: int, window: int, edges: tuple[bool, bool], like: torch.Tensor) -> torch.Tensor:
    """(H, W) in-image pixels of each pixel's window in a band of H rows whose top / bottom is the map's edge
    where ``edges`` says so (elsewhere the map goes on): the product of the row and column counts."""
    r = window // 2
    ys = torch.arange(H, dtype=like.dtype, device=like.device)
    xs = torch.arange(W, dtype=like.dtype, device=like.device)
    up = ys.clamp(max=r) if edges[0] else torch.full_like(ys, r)  # rows of the window above, in the map
    down = (H - 1 - ys).clamp(max=r) if edges[1] else torch.full_like(ys, r)
    ny = 1 + up + down
    nx = (xs + r).clamp(max=W - 1) - (xs - r).clamp(min=0) + 1
    return ny[:, None] * nx[None, :]


def _inside(u: torch.Tensor, v: torch.Tensor, Hs: int, Ws: int, src_sizes: torch.Tensor | None = None) -> torch.Tensor:
    """(B, S, H, W) samples within each source: the (Hs, Ws) map, or its top-left (h_i, w_i) of ``src_sizes``
    (B, S, 2) when the sources are of different sizes, padded to one."""
    if src_sizes is None:
        return (u >= 0) & (u <= Ws - 1) & (v >= 0) & (v <= Hs - 1)
    check_shape(src_sizes, [u.shape[0], u.shape[1], 2], "src_sizes")
    hs = src_sizes[..., 0, None, None].to(u.dtype)
    ws = src_sizes[..., 1, None, None].to(u.dtype)
    return (u >= 0) & (u <= ws - 1) & (v >= 0) & (v <= hs - 1)


def photometric_cost(
    depth: torch.Tensor,
    ref_image: torch.Tensor,
    src_images: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    valid: torch.Tensor | None = None,
    window: int = 5,
    eps: float = 3e-3,
    min_fraction: float = 0.5,
    src_sizes: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-view, per-pixel photo cost ``1 − ZNCC`` of the sources warped through ``depth`` (differentiable).

    Args:
        depth: (B, H, W) reference z-depths (0 = none). ref_image: (B, C, H, W). src_images: (B, S, C, Hs, Ws).
        A, b: :func:`projection_coefficients` for the (H, W) grid. valid: optional (B, H, W) bool.
        window: odd box size. eps: variance regulariser. min_fraction: see the module Convention.
        src_sizes: optional (B, S, 2) (h, w) of each source within ``src_images`` when sources of different
            sizes are zero-padded (bottom, right) to one (Hs, Ws): samples beyond a source's own size
            count as outside it.

    Returns:
        cost (B, S, H, W) in [0, 2], exactly 0 where a view does not count, and that mask (B, S, H, W).

    Example:
        >>> K = torch.tensor([[[8.0, 0, 3.5], [0, 8.0, 3.5], [0, 0, 1]]]); E = torch.eye(4)[None]
        >>> A, b = projection_coefficients(K, E, K[:, None], E[:, None], (8, 8))
        >>> img = torch.rand(1, 3, 8, 8)  # the same camera twice: (almost) perfect correlation
        >>> cost, mask = photometric_cost(torch.full((1, 8, 8), 2.0), img, img[:, None], A, b)
        >>> bool(mask.all()), float(cost.max()) < 0.05
        (True, True)
    """
    _check_photo(depth, ref_image, src_images, A, b)
    B, S, C, Hs, Ws = src_images.shape
    H, W = depth.shape[-2:]
    ok = torch.isfinite(depth) & (depth > 0)
    if valid is not None:
        ok = ok & valid.bool()
    d = torch.where(ok, depth, torch.ones_like(depth))
    u, v, _, _, _ = project_depth(d, A.to(d.dtype), b.to(d.dtype))
    with torch.no_grad():
        m = (_inside(u, v, Hs, Ws, src_sizes) & ok[:, None]).to(depth.dtype)  # (B, S, H, W)
    grid = torch.stack([2 * u / max(Ws - 1, 1) - 1, 2 * v / max(Hs - 1, 1) - 1], -1).reshape(B * S, H, W, 2)
    warped = F.grid_sample(src_images.reshape(B * S, C, Hs, Ws).to(depth.dtype), grid, mode="bilinear",
                           padding_mode="zeros", align_corners=True).reshape(B, S, C, H, W)
    a = ref_image.to(depth.dtype)[:, None].expand(B, S, C, H, W)
    mm = m[:, :, None]
    stats = _window_sum(torch.cat([mm * a, mm * warped, mm * a * a, mm * warped * warped, mm * a * warped, mm],
                                  dim=2).reshape(B * S, 5 * C + 1, H, W), window).reshape(B, S, 5 * C + 1, H, W)
    sa, sb, saa, sbb, sab, n = stats.split([C, C, C, C, C, 1], dim=2)
    n = n.clamp_min(1e-12)
    ma, mb = sa / n, sb / n
    cov = (sab / n - ma * mb).sum(2)
    va = (saa / n - ma * ma).sum(2)
    vb = (sbb / n - mb * mb).sum(2)
    corr = cov / torch.sqrt(va * vb + eps**2)
    with torch.no_grad():
        counts = m.bool() & (n[:, :, 0] >= min_fraction * _in_image_count(H, W, window, depth) - 1e-6)
    return torch.where(counts, 1 - corr, torch.zeros_like(corr)), counts


def view_weights(cost: torch.Tensor, counts: torch.Tensor, best: int | None = None) -> torch.Tensor:
    """Per-pixel weights of the views in the photo energy (B, S, H, W): ``1/S`` where a view counts, or,
    with ``best = k < S``, ``1/k`` for the k counting views of lowest cost at that pixel and 0 for the rest
    (an occluded source costs more than those that see the point; selection is a constant of each step).

    Args:
        cost: (B, S, H, W) from :func:`photometric_cost`. counts: its (B, S, H, W) mask. best: k or None.

    Example:
        >>> cost = torch.tensor([0.1, 0.9, 0.2]).reshape(1, 3, 1, 1); counts = torch.ones_like(cost, dtype=torch.bool)
        >>> view_weights(cost, counts, 2).flatten().tolist()  # the two best views, each 1/2
        [0.5, 0.0, 0.5]
    """
    S = cost.shape[1]
    if best is None or best >= S:
        return counts.to(cost.dtype) / S
    c = torch.where(counts, cost.detach(), torch.full_like(cost, float("inf")))
    idx = c.topk(best, dim=1, largest=False).indices
    sel = torch.zeros_like(counts).scatter_(1, idx, True) & counts
    return sel.to(cost.dtype) / best


def photometric_energy(
    depth: torch.Tensor,
    ref_image: torch.Tensor,
    src_images: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    valid: torch.Tensor | None = None,
    window: int = 5,
    eps: float = 3e-3,
    min_fraction: float = 0.5,
    best: int | None = None,
    src_sizes: torch.Tensor | None = None,
) -> torch.Tensor:
    """The photo term ``Σ_p Σ_i w_i(p) C_i(p)`` per batch element (B,), differentiable (autograd reference);
    ``w`` from :func:`view_weights` (``1/S``: the paper's Σ_i over the S sources, divided by S).

    Arguments as in :func:`photometric_cost`; ``best`` as in :func:`view_weights`.
    """
    cost, counts = photometric_cost(depth, ref_image, src_images, A, b, valid, window, eps, min_fraction,
                                   src_sizes)
    return (view_weights(cost, counts, best) * cost).sum(dim=(1, 2, 3))


def source_gradients(src_images: torch.Tensor) -> torch.Tensor:
    """Image gradients of the sources for the photo term's analytic gradient: (B, S, C, 2, Hs, Ws), x then y.

    Kornia's central differences (``spatial_gradient(mode="diff")``, normalised: a ramp of slope s gives s;
    borders replicated), so ``∂I/∂u`` at a sub-pixel point is the bilinear sample of a smooth gradient
    image instead of the piecewise-constant derivative of the bilinear interpolation itself.

    Example:
        >>> ramp = torch.arange(5.0).repeat(4, 1)[None, None, None]  # I = x: ∂I/∂x = 1, ∂I/∂y = 0
        >>> g = source_gradients(ramp)
        >>> g.shape, g[0, 0, 0, 0, 1:-1, 1:-1].unique().tolist(), float(g[0, 0, 0, 1].abs().max())
        (torch.Size([1, 1, 1, 2, 4, 5]), [1.0], 0.0)
    """
    check_shape(src_images, ["B", "S", "C", "Hs", "Ws"], "src_images")
    B, S, C, Hs, Ws = src_images.shape
    g = spatial_gradient(src_images.reshape(B * S, C, Hs, Ws), mode="diff", order=1, normalized=True)
    return g.reshape(B, S, C, 2, Hs, Ws)


def _bilinear_with_gradient(
    src: torch.Tensor, u: torch.Tensor, v: torch.Tensor, inside: torch.Tensor, grads: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Bilinear samples of ``src`` (N, C, Hs, Ws) at (u, v) (N, H, W) and their derivatives along u and v,
    each (N, C, H, W), 0 where not ``inside``: the interpolation's own (exact, piecewise linear) or, given
    ``grads`` (N, C, 2, Hs, Ws) from :func:`source_gradients`, the bilinear samples of those."""
    N, C, Hs, Ws = src.shape
    H, W = u.shape[-2:]
    uc = torch.where(inside, u, torch.zeros_like(u))
    vc = torch.where(inside, v, torch.zeros_like(v))
    x0 = uc.floor().clamp_(0, max(Ws - 2, 0))
    y0 = vc.floor().clamp_(0, max(Hs - 2, 0))
    fx, fy = (uc - x0)[:, None], (vc - y0)[:, None]  # (N, 1, H, W)
    x1 = 1 if Ws > 1 else 0
    y1 = Ws if Hs > 1 else 0
    Ct = C if grads is None else 3 * C
    idx = (y0 * Ws + x0).long().reshape(N, 1, H * W).expand(N, Ct, H * W)
    flat = src.reshape(N, C, Hs * Ws)
    if grads is not None:
        flat = torch.cat([flat, grads.transpose(1, 2).reshape(N, 2 * C, Hs * Ws)], dim=1)  # x then y
    g = lambda k: flat.gather(2, idx + k).reshape(N, Ct, H, W)  # noqa: E731
    i00, i01, i10, i11 = g(0), g(x1), g(y1), g(y1 + x1)
    top = i00 + fx * (i01 - i00)
    bot = i10 + fx * (i11 - i10)
    m = inside[:, None]
    zero = torch.zeros((), dtype=src.dtype, device=src.device)
    if grads is not None:
        val, gu, gv = (top + fy * (bot - top)).split([C, C, C], dim=1)
        return torch.where(m, val, zero), torch.where(m, gu, zero), torch.where(m, gv, zero)
    val = top + fy * (bot - top)
    gu = (i01 - i00) + fy * ((i11 - i10) - (i01 - i00))
    gv = bot - top
    return torch.where(m, val, zero), torch.where(m, gu, zero), torch.where(m, gv, zero)


def _box_sum(x: torch.Tensor, window: int, rows: tuple[int, int] | None = None) -> torch.Tensor:
    """Sums over a ``window²`` box of (..., H, W), zero outside the map, at the output rows ``rows`` = (q0, q1)
    (all without): separable shifted adds in place (the same sums as :func:`_window_sum`, in another order;
    on a CPU faster than Kornia's filter or a grouped convolution for the photo term's small windows and,
    in place, without the page faults of new temporaries, docs/RESULTS.md)."""
    r = window // 2
    H = x.shape[-2]
    q0, q1 = (0, H) if rows is None else rows
    y = x.clone()
    for k in range(1, min(r, x.shape[-1] - 1) + 1):
        y[..., k:] += x[..., :-k]
        y[..., :-k] += x[..., k:]
    z = y[..., q0:q1, :].clone()
    for k in range(1, r + 1):
        lo, hi = max(q0, k), q1  # output rows with a row k above them in the map
        if hi > lo:
            z[..., lo - q0:hi - q0, :] += y[..., lo - k:hi - k, :]
        lo, hi = q0, min(q1, H - k)  # ... and with one k below
        if hi > lo:
            z[..., lo - q0:hi - q0, :] += y[..., lo + k:hi + k, :]
    return z


def photometric_energy_and_gradient(
    depth: torch.Tensor,
    ref_image: torch.Tensor,
    src_images: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    valid: torch.Tensor | None = None,
    window: int = 5,
    eps: float = 3e-3,
    min_fraction: float = 0.5,
    rows: tuple[int, int] | None = None,
    edges: tuple[bool, bool] = (True, True),
    src_grads: torch.Tensor | None = None,
    best: int | None = None,
    src_sizes: torch.Tensor | None = None,
    per_pixel: bool = False,
    with_gradient: bool = True,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """:func:`photometric_energy` and its gradient w.r.t. ``depth``, analytically (no autograd graph).

    For one view, with window sums Σ over the box around p, ``n = Σ m``, means ``ma = Σ m a / n`` etc.,
    ``s = sqrt(va·vb + eps²)``, ``corr = cov / s``, and ``γ(p) = −w(p) / n(p)`` (w from :func:`view_weights`):

        ∂E/∂b_c(q) = m(q)·[a_c(q)·Σ(γ/s) − Σ(γ·ma_c/s) − b_c(q)·Σ(γβ) + Σ(γβ·mb_c)],  β = cov·va/s³,

    (b the warped source, a the reference; the Σ are box sums around q, the adjoint of the forward
    box), then ``∂E/∂d(q) = Σ_i Σ_c ∂E/∂b_c(q)·(∂I_c/∂u·∂u/∂d + ∂I_c/∂v·∂v/∂d)``. The channel sums of the
    second moments are taken before the box (``Σ_c`` commutes with it), and the last product is the adjoint
    of the bilinear sampling w.r.t. the sample position (ATen's ``grid_sampler_2d_backward``: the exact
    derivative of the interpolation), on the wanted rows only.

    Args:
        As in :func:`photometric_cost`, for a band of rows of a larger map when ``rows`` is given:
        rows = (r0, r1), the rows of the band (0-based, in the band) whose energy and gradient are
        wanted; the band must hold ``2·(window // 2)`` rows of context on each side of them, except
        where ``edges`` says that side is the map's own edge (top, bottom).
        src_grads: optional (B, S, C, 2, Hs, Ws) from :func:`source_gradients`: ``∂I/∂u, ∂I/∂v`` are then
            bilinear samples of these image gradients (smooth in u, v) instead of the exact derivative of
            the bilinear interpolation (piecewise constant, the gradient of this energy to rounding). The
            two agree to second order in the image's smoothness; docs/RESULTS.md (issue #16) says which
            the refinement uses and why.
        per_pixel: return the energy per pixel, ``Σ_i w_i(p) C_i(p)`` (B, r1 − r0, W), instead of its sum.
        with_gradient: False: the energy only (about half the work), and None for the gradient.

    Returns:
        energy (B,) over the wanted rows (or per pixel, above), gradient (B, r1 − r0, W) (the whole map without
        ``rows``).
    """
    _check_photo(depth, ref_image, src_images, A, b)
    B, S, C, Hs, Ws = src_images.shape
    H, W = depth.shape[-2:]
    r0, r1 = (0, H) if rows is None else rows
    rad = window // 2
    q0, q1 = max(0, r0 - rad), min(H, r1 + rad)  # rows whose cost reaches the wanted rows' gradient
    Q, R, N = q1 - q0, r1 - r0, B * S
    dt = depth.dtype
    ok = torch.isfinite(depth) & (depth > 0)
    if valid is not None:
        ok = ok & valid.bool()
    d = torch.where(ok, depth, torch.ones_like(depth))[:, None]  # (B, 1, H, W)
    A = A.to(dt)
    bb = b.to(dt)[..., None, None]  # (B, S, 3, 1, 1)
    # the projection (project_depth's, in fewer passes): h = d·A + b, (u, v) = (h_0, h_1)/h_2 in front
    hz = torch.addcmul(bb[:, :, 2], d, A[:, :, 2])  # (B, S, H, W)
    front = hz > _MIN_DEPTH_FRACTION * d
    iz = torch.where(front, hz, torch.ones_like(hz)).reciprocal_()
    u = torch.addcmul(bb[:, :, 0], d, A[:, :, 0]).mul_(iz)
    v = torch.addcmul(bb[:, :, 1], d, A[:, :, 1]).mul_(iz)
    inside = _inside(u, v, Hs, Ws, src_sizes) & front & ok[:, None]  # (B, S, H, W)
    src = src_images.reshape(N, C, Hs, Ws).to(dt)
    if src_grads is None:
        grid = torch.stack([u * (2 / max(Ws - 1, 1)) - 1, v * (2 / max(Hs - 1, 1)) - 1], -1).reshape(N, H, W, 2)
        bw = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    else:
        grads = src_grads.reshape(N, C, 2, Hs, Ws).to(dt)
        bw, gu, gv = _bilinear_with_gradient(src, u.reshape(N, H, W), v.reshape(N, H, W), inside.reshape(N, H, W),
                                             grads)
    m = inside.to(dt)[:, :, None]  # (B, S, 1, H, W)
    bw = bw.reshape(B, S, C, H, W).mul_(m)
    a = ref_image.to(dt)[:, None]  # (B, 1, C, H, W)
    # window statistics: Σ m·a_c, Σ b_c, Σ m·|a|², Σ |b|², Σ a·b, Σ m (b is 0 where m is)
    X = torch.empty(B, S, 2 * C + 4, H, W, dtype=dt, device=depth.device)
    torch.mul(a, m, out=X[:, :, :C])
    X[:, :, C:2 * C] = bw
    torch.mul(_channel_dot(a, a), m, out=X[:, :, 2 * C:2 * C + 1])
    _channel_dot(bw, bw, out=X[:, :, 2 * C + 1:2 * C + 2])
    _channel_dot(a, bw, out=X[:, :, 2 * C + 2:2 * C + 3])
    X[:, :, 2 * C + 3:] = m
    stats = _box_sum(X, window, (q0, q1))
    del X
    sa, sb, saa, sbb, sab, n = stats.split([C, C, 1, 1, 1, 1], dim=2)
    inv_n = n.clamp_min(1e-12).reciprocal()
    ma, mb = sa * inv_n, sb * inv_n  # (B, S, C, Q, W)
    cov = (sab * inv_n).sub_(_channel_dot(ma, mb))  # (B, S, 1, Q, W)
    va = (saa * inv_n).sub_(_channel_dot(ma, ma))
    vb = (sbb * inv_n).sub_(_channel_dot(mb, mb))
    inv_s = torch.addcmul(torch.full_like(va, eps**2), va, vb).rsqrt_()
    # in-image counts of a band: the band's cut sides are not the map's edges
    count = _band_in_image_count(H, W, window, edges, depth)[q0:q1]
    counts = (m[..., q0:q1, :] > 0) & (n >= min_fraction * count - 1e-6)  # (B, S, 1, Q, W)
    cost = torch.where(counts, 1 - cov * inv_s, torch.zeros_like(cov))
    wv = view_weights(cost[:, :, 0], counts[:, :, 0], best)[:, :, None]  # (B, S, 1, Q, W)
    energy = (wv * cost)[..., r0 - q0:r1 - q0, :]
    energy = energy.sum(dim=(1, 2)) if per_pixel else energy.reshape(B, -1).sum(1)
    if not with_gradient:
        return energy, None
    gamma = -wv * inv_n  # ∂E/∂corr / n
    ga = gamma * inv_s
    gb = gamma * cov * va * inv_s**3
    Y = torch.empty(B, S, 2 * C + 2, Q, W, dtype=dt, device=depth.device)
    Y[:, :, :1] = ga
    torch.mul(ga, ma, out=Y[:, :, 1:C + 1])
    Y[:, :, C + 1:C + 2] = gb
    torch.mul(gb, mb, out=Y[:, :, C + 2:])
    back = _box_sum(Y, window, (r0 - q0, r1 - q0))
    Sa, Sma, Sb, Smb = back.split([1, C, 1, C], dim=2)
    w0 = slice(r0, r1)
    dE_db = (a[..., w0, :] * Sa).sub_(Sma).sub_(bw[..., w0, :] * Sb).add_(Smb).mul_(m[..., w0, :])  # (B, S, C, R, W)
    izw, uw, vw = iz[..., w0, :], u[..., w0, :], v[..., w0, :]
    du = (A[:, :, 0, w0] - uw * A[:, :, 2, w0]).mul_(izw)  # (B, S, R, W)
    dv = (A[:, :, 1, w0] - vw * A[:, :, 2, w0]).mul_(izw)
    if src_grads is None:  # Σ_c ∂E/∂b_c·∂I_c/∂(u, v): the adjoint of the sampling w.r.t. the grid
        _, gg = torch.ops.aten.grid_sampler_2d_backward(dE_db.reshape(N, C, R, W), src, grid[:, w0].contiguous(),
                                                         0, 0, True, [False, True])
        gg = gg.reshape(B, S, R, W, 2)
        grad = (gg[..., 0] * du).mul_(2 / max(Ws - 1, 1)).add_((gg[..., 1] * dv).mul_(2 / max(Hs - 1, 1))).sum(1)
    else:
        ge = lambda g: (dE_db * g.reshape(B, S, C, H, W)[..., w0, :]).sum(2)  # noqa: E731
        grad = (ge(gu) * du + ge(gv) * dv).sum(1)
    grad = torch.where(ok[:, w0], grad, torch.zeros_like(grad))
    return energy, grad


def smoothness_weights(
    ref_image: torch.Tensor,
    sigma: float = 10.0,
    intensity_scale: float = 8.0,
    valid: torch.Tensor | None = None,
    initial_depth: torch.Tensor | None = None,
    max_jump: torch.Tensor | float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights ``w = exp(−ΔI²/σ)`` of the horizontal (B, H, W−1) and vertical (B, H−1, W) neighbour pairs.

    ``I`` is the grey reference (mean of the channels) times ``intensity_scale``; pairs with an invalid
    pixel, and pairs whose ``initial_depth`` differs by more than ``max_jump`` (a depth edge, at the
    first pixel of the pair; (B,), (B, H, W) or float), get weight 0.

    Example:
        >>> w_x, w_y = smoothness_weights(torch.zeros(1, 3, 2, 3))  # a flat image: every pair weighs 1
        >>> w_x.shape, w_y.shape, float(w_x.min())
        (torch.Size([1, 2, 2]), torch.Size([1, 1, 3]), 1.0)
    """
    check_shape(ref_image, ["B", "C", "H", "W"], "ref_image")
    grey = ref_image.mean(dim=1) * intensity_scale
    w_x = torch.exp(-((grey[:, :, 1:] - grey[:, :, :-1]) ** 2) / sigma)
    w_y = torch.exp(-((grey[:, 1:] - grey[:, :-1]) ** 2) / sigma)
    keep = torch.ones_like(grey, dtype=torch.bool) if valid is None else valid.bool()
    if initial_depth is not None:
        keep = keep & (initial_depth > 0)
    kx, ky = keep[:, :, 1:] & keep[:, :, :-1], keep[:, 1:] & keep[:, :-1]
    if initial_depth is not None and max_jump is not None:
        jump = torch.as_tensor(max_jump, dtype=initial_depth.dtype, device=initial_depth.device)
        jump = jump.reshape(-1, 1, 1) if jump.dim() <= 1 else jump
        jump = jump.expand_as(initial_depth)
        kx = kx & ((initial_depth[:, :, 1:] - initial_depth[:, :, :-1]).abs() <= jump[:, :, :-1])
        ky = ky & ((initial_depth[:, 1:] - initial_depth[:, :-1]).abs() <= jump[:, :-1])
    return torch.where(kx, w_x, torch.zeros_like(w_x)), torch.where(ky, w_y, torch.zeros_like(w_y))


def _robust(t2: torch.Tensor, delta: float | None) -> torch.Tensor:
    """ρ(t) of squared differences ``t2``: t² (quadratic) or ``2δ²(sqrt(1 + t²/δ²) − 1)`` (Charbonnier: t² for
    |t| ≪ δ, a pull bounded by 2δ beyond)."""
    return t2 if delta is None else 2 * delta**2 * (torch.sqrt(1 + t2 / delta**2) - 1)


def smoothness_energy(
    depth: torch.Tensor, weights: tuple[torch.Tensor, torch.Tensor], unit: torch.Tensor | float, neighbours: int = 4,
    delta: float | None = None,
) -> torch.Tensor:
    """``Σ_p (1/|N|) Σ_{p'∈N(p)} w·ρ((D(p) − D(p'))/max(u(p), u(p')))`` over the 4-neighbourhood (B,).

    Each pair is seen from both of its pixels (hence 2·w per pair). ``weights`` from
    :func:`smoothness_weights`; ``unit`` (B, H, W), (B,) or a float, positive. ``ρ(t) = t²`` (the paper's),
    or with ``delta`` the Charbonnier ``2δ²(sqrt(1 + t²/δ²) − 1)``: t² for |t| ≪ δ, a pull that stays below
    2δ per pair beyond (an edge-preserving, TV-like penalty for large differences).

    Example:
        >>> d = torch.tensor([[[1.0, 2.0], [1.0, 2.0]]])  # two horizontal pairs 1 unit apart
        >>> smoothness_energy(d, smoothness_weights(torch.zeros(1, 3, 2, 2)), 1.0).tolist()  # 2·2/4
        [1.0]
    """
    check_shape(depth, ["B", "H", "W"], "depth")
    w_x, w_y = weights
    u = torch.as_tensor(unit, dtype=depth.dtype, device=depth.device)
    u = (u.reshape(-1, 1, 1) if u.dim() <= 1 else u).expand_as(depth)
    ux = torch.maximum(u[:, :, 1:], u[:, :, :-1])
    uy = torch.maximum(u[:, 1:], u[:, :-1])
    ex = (w_x * _robust(((depth[:, :, 1:] - depth[:, :, :-1]) / ux) ** 2, delta)).sum(dim=(1, 2))
    ey = (w_y * _robust(((depth[:, 1:] - depth[:, :-1]) / uy) ** 2, delta)).sum(dim=(1, 2))
    return 2 * (ex + ey) / neighbours


def smoothness_energy_and_gradient(
    depth: torch.Tensor, weights: tuple[torch.Tensor, torch.Tensor], unit: torch.Tensor | float, neighbours: int = 4,
    delta: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`smoothness_energy` (B,) and its gradient w.r.t. ``depth`` (B, H, W), analytically."""
    check_shape(depth, ["B", "H", "W"], "depth")
    w_x, w_y = weights
    u = torch.as_tensor(unit, dtype=depth.dtype, device=depth.device)
    u = (u.reshape(-1, 1, 1) if u.dim() <= 1 else u).expand_as(depth)
    ux2 = torch.maximum(u[:, :, 1:], u[:, :, :-1]) ** 2
    uy2 = torch.maximum(u[:, 1:], u[:, :-1]) ** 2
    dx = depth[:, :, 1:] - depth[:, :, :-1]
    dy = depth[:, 1:] - depth[:, :-1]
    tx2, ty2 = dx**2 / ux2, dy**2 / uy2
    ex, ey = (w_x * _robust(tx2, delta)).sum(dim=(1, 2)), (w_y * _robust(ty2, delta)).sum(dim=(1, 2))
    energy = 2 * (ex + ey) / neighbours
    cx, cy = w_x / ux2, w_y / uy2
    if delta is not None:  # dρ/d(t²) = 1/sqrt(1 + t²/δ²)
        cx = cx / torch.sqrt(1 + tx2 / delta**2)
        cy = cy / torch.sqrt(1 + ty2 / delta**2)
    gx, gy = (4.0 / neighbours) * cx * dx, (4.0 / neighbours) * cy * dy
    grad = torch.zeros_like(depth)
    grad[:, :, 1:] += gx
    grad[:, :, :-1] -= gx
    grad[:, 1:] += gy
    grad[:, :-1] -= gy
    return energy, grad
