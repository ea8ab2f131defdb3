"""Direct (photometric) camera pose alignment: pose a photo against reference views with depth maps.

The pose of a target photo is found by minimising, over its 6 degrees of freedom, the difference between the
reference views' pixels and the target's pixels where those references' 3D points (from their depth maps)
project into it, with no feature match involved: Gauss-Newton / Levenberg-Marquardt on a coarse-to-fine
pyramid, with a Huber loss (iteratively reweighted) on *locally normalised* intensities (each pixel minus its
window's mean, over the window's standard deviation floored at :data:`NORM_FLOOR`), so the fit does not depend
on exposure and flat regions weigh little. A point that projects outside the target (or behind it) costs as
much as a residual at the Huber threshold's :data:`OUTSIDE_COST` multiple, so leaving the overlap does not pay.

Convention: world→camera extrinsics (4, 4), pinhole intrinsics with integer pixel centres at the given
resolution (the project's convention); the perturbation is applied on the left, ``E ← exp(ξ) E`` with
``ξ = (ω, v)``, ω an axis-angle rotation and v a translation in the target's camera frame.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, vector_to_skew_symmetric_matrix

from rmvsnet.geometry._checks import check_shape
from rmvsnet.geometry.cameras import intrinsics_scale
from rmvsnet.geometry.photometric import image_gradients, window_mean
from rmvsnet.geometry.reprojection import sample_map

__all__ = ["align_pose", "local_std", "normalise_locally"]

NORM_WINDOW = 5  # px, local normalisation box
NORM_FLOOR = 0.02  # grey levels in [0, 1]: windows flatter than this are damped, not amplified
HUBER = 0.5  # residual of normalised intensities where the loss turns linear
OUTSIDE_COST = 2.0  # a point outside the target costs as much as a residual of this many Huber thresholds


def local_std(image: torch.Tensor, window: int = NORM_WINDOW) -> torch.Tensor:
    """(B, 1, H, W) standard deviation of the grey of ``image`` (B, C, H, W) over each pixel's ``window²`` box."""
    check_shape(image, ["B", "C", "H", "W"], "image")
    g = image.mean(1, keepdim=True)
    m = window_mean(g, window)
    return (window_mean(g * g, window) - m * m).clamp_min(0).sqrt()


def normalise_locally(image: torch.Tensor, window: int = NORM_WINDOW, floor: float = NORM_FLOOR) -> torch.Tensor:
    """(B, 1, H, W) grey of ``image`` (B, C, H, W), each pixel minus its ``window²`` box mean, divided by the box's
    standard deviation (at least ``floor``).

    Example (gain and offset do not change it, the floor scaled with the gain):
        >>> x = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        >>> a, b = normalise_locally(x, floor=1e-3), normalise_locally(0.5 * x + 0.2, floor=0.5e-3)
        >>> bool(torch.allclose(a, b, atol=1e-9))
        True
    """
    check_shape(image, ["B", "C", "H", "W"], "image")
    g = image.mean(1, keepdim=True)
    m = window_mean(g, window)
    var = (window_mean(g * g, window) - m * m).clamp_min(0)
    return (g - m) / torch.sqrt(var + floor**2)


def _sample(image: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear samples (S, C, N) of ``image`` (C, H, W) at pixel coordinates ``uv`` (S, N, 2); zeros outside."""
    return sample_map(image[None].expand(uv.shape[0], *image.shape), uv[:, None])[:, :, 0]


def _update(E: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """exp(ξ) E for (S, 6) ξ = (ω, v) (rotation by axis-angle ω, then translation by v) and (S, 4, 4) E."""
    T = torch.eye(4, dtype=E.dtype).repeat(E.shape[0], 1, 1)
    T[:, :3, :3] = axis_angle_to_rotation_matrix(xi[:, :3])
    T[:, :3, 3] = xi[:, 3:]
    return T @ E


def _level(target: torch.Tensor, K: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The normalised target (1, h, w), its gradients (2, h, w) and intrinsics at ``scale`` of its size."""
    _, H, W = target.shape
    h, w = max(4, round(H * scale)), max(4, round(W * scale))
    img = F.interpolate(target[None], size=(h, w), mode="area") if (h, w) != (H, W) else target[None]
    n = normalise_locally(img)
    grad = image_gradients(n)[0, 0]  # (2, h, w): d/dx, d/dy (Sobel, normalised)
    return n[0], grad, intrinsics_scale(K, w / W, h / H)


def _evaluate(E: torch.Tensor, X: torch.Tensor, K: torch.Tensor, target: torch.Tensor, colours: torch.Tensor,
              outside: float):
    """The cost (S,) of poses ``E`` (S, 4, 4) for points ``X`` (N, 3) of reference values ``colours`` (N,) against the
    normalised ``target`` (1, h, w) with intrinsics ``K``; and the camera points (S, N, 3), their depths (clamped),
    pixels (S, N, 2), residuals (S, N) and the inside mask (S, N) the Gauss-Newton step needs."""
    h, w = target.shape[-2:]
    Xc = X @ E[:, :3, :3].transpose(1, 2) + E[:, None, :3, 3]  # (S, N, 3)
    z = Xc[..., 2]
    zs = z.clamp_min(1e-9)
    u = K[0, 0] * Xc[..., 0] / zs + K[0, 2]
    v = K[1, 1] * Xc[..., 1] / zs + K[1, 2]
    ok = (z > 1e-9) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    uv = torch.stack([u, v], -1)
    r = _sample(target, uv)[:, 0] - colours
    a = r.abs()
    rho = torch.where(a <= HUBER, 0.5 * r * r, HUBER * (a - 0.5 * HUBER))
    value = torch.where(ok, rho, torch.full_like(rho, outside)).mean(1)
    return value, Xc, zs, uv, r, ok


def align_pose(
    target: torch.Tensor,
    K: torch.Tensor,
    points: torch.Tensor,
    ref_images: list[torch.Tensor],
    ref_uv: list[torch.Tensor],
    ref_K: list[torch.Tensor],
    E_init: torch.Tensor,
    scales: tuple[float, ...] = (0.25, 0.5, 1.0),
    iterations: int = 12,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pose ``target`` from several starts against reference pixels with known 3D points (module docstring).

    Args:
        target: (C, H, W) the photo to pose, in [0, 1], pinhole (undistorted). K: (3, 3) its intrinsics.
        points: (N, 3) world points seen by the references, float64 or float32.
        ref_images: per reference r, (C, H_r, W_r) its photo at the resolution of ``ref_uv``.
        ref_uv: per reference r, (N_r, 2) the pixel of each of its points (``points`` holds the references'
            points one after another, N = Σ N_r). ref_K: per reference, (3, 3) its intrinsics (for the pyramid).
        E_init: (S, 4, 4) starting world→camera poses of the target.
        scales: pyramid levels, fractions of the given resolutions, coarse to fine.
        iterations: Gauss-Newton steps per level.

    Returns:
        (E (S, 4, 4) the aligned poses, cost (S,) mean Huber cost per point at the finest level (outside points
        included at :data:`OUTSIDE_COST`), inside (S,) fraction of the points in front of the target and inside
        it).
    """
    check_shape(target, ["C", "H", "W"], "target")
    check_shape(K, [3, 3], "K")
    check_shape(points, ["N", 3], "points")
    check_shape(E_init, ["S", 4, 4], "E_init")
    if sum(len(uv) for uv in ref_uv) != len(points):
        raise ValueError(f"points has {len(points)} rows but the references list {sum(len(uv) for uv in ref_uv)}")
    dt = torch.float64
    X = points.to(dt)
    E = E_init.to(dt).clone()
    S = E.shape[0]
    outside = HUBER * (OUTSIDE_COST * HUBER - 0.5 * HUBER)  # the Huber loss at OUTSIDE_COST thresholds
    cost = torch.zeros(S, dtype=dt)
    inside_frac = torch.zeros(S, dtype=dt)
    for scale in scales:
        n_t, g_t, Kl = _level(target.to(torch.float32), K.to(dt), scale)
        n_t, g_t, Kl = n_t.to(dt), g_t.to(dt), Kl.to(dt)
        colours = []
        for img, uv, Kr in zip(ref_images, ref_uv, ref_K, strict=True):
            n_r, _, Krl = _level(img.to(torch.float32), Kr.to(dt), scale)
            uv_l = (uv.to(dt) + 0.5) * torch.stack([Krl[0, 0] / Kr[0, 0], Krl[1, 1] / Kr[1, 1]]) - 0.5
            colours.append(_sample(n_r.to(dt), uv_l[None])[0, 0])
        c = torch.cat(colours)  # (N,)
        lam = torch.full((S,), 1e-3, dtype=dt)

        value, Xc, zs, uv, r, ok = _evaluate(E, X, Kl, n_t, c, outside)
        for _ in range(iterations):
            g = _sample(g_t, uv)  # (S, 2, N)
            fx, fy = Kl[0, 0], Kl[1, 1]
            x, y = Xc[..., 0], Xc[..., 1]
            du = torch.stack([fx / zs, torch.zeros_like(zs), -fx * x / zs**2], -1)  # (S, N, 3)
            dv = torch.stack([torch.zeros_like(zs), fy / zs, -fy * y / zs**2], -1)
            dI = g[:, 0, :, None] * du + g[:, 1, :, None] * dv  # (S, N, 3): d residual / d X_cam
            skew = vector_to_skew_symmetric_matrix(Xc.reshape(-1, 3)).view(S, -1, 3, 3)
            dX = torch.cat([-skew, torch.eye(3, dtype=dt).expand(S, X.shape[0], 3, 3)], -1)  # (S, N, 3, 6)
            J = (dI[..., None, :] @ dX)[..., 0, :]  # (S, N, 6)
            wgt = torch.where(r.abs() <= HUBER, torch.ones_like(r), HUBER / r.abs().clamp_min(1e-12)) * ok
            JtW = J.transpose(1, 2) * wgt[:, None]
            A = JtW @ J  # (S, 6, 6)
            b = -(JtW @ r[..., None])[..., 0]
            diag = torch.diagonal(A, dim1=1, dim2=2).clamp_min(1e-12)
            todo = torch.ones(S, dtype=torch.bool)
            for _try in range(4):  # Levenberg-Marquardt: each start steps at its first damping that lowers its cost
                step = torch.linalg.solve(A + lam[:, None, None] * torch.diag_embed(diag), b)
                E_new = _update(E, step)
                v_new, Xc_n, zs_n, uv_n, r_n, ok_n = _evaluate(E_new, X, Kl, n_t, c, outside)
                take = todo & (v_new < value)
                lam = torch.where(take, lam / 3, torch.where(todo, lam * 4, lam))
                E = torch.where(take[:, None, None], E_new, E)
                value = torch.where(take, v_new, value)
                Xc = torch.where(take[:, None, None], Xc_n, Xc)
                zs = torch.where(take[:, None], zs_n, zs)
                uv = torch.where(take[:, None, None], uv_n, uv)
                r = torch.where(take[:, None], r_n, r)
                ok = torch.where(take[:, None], ok_n, ok)
                todo &= ~take
                if not bool(todo.any()):
                    break
        cost, inside_frac = value, ok.to(dt).mean(1)
    return E.to(E_init.dtype), cost, inside_frac
