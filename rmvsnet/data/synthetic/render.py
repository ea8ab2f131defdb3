"""CPU rendering of synthetic scenes with Open3D's Embree raycaster: exact z-depth, view-consistent
Lambertian shading with cast shadows, supersampled colour, per-view photometric variation.

Convention: pixel centres at integer coordinates and z-depth (the project convention,
:mod:`rmvsnet.geometry.cameras`). Open3D's ``RaycastingScene.create_rays_pinhole`` puts pixel
``(u, v)``'s ray through ``(u + 0.5, v + 0.5)`` instead, so rays are built here from K and E by
:func:`pinhole_rays`; their camera-frame z component is 1, which makes ``t_hit`` the z-depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from rmvsnet.data.synthetic.scenes import SyntheticScene

__all__ = [
    "rowmul",
    "pinhole_rays",
    "RenderedView",
    "render_view",
    "render_rays",
    "shade_points",
    "apply_photometric",
    "PhotometricParams",
    "sample_photometric",
]

_SHADOW_EPS = 1e-4  # shadow-ray origin offset along the normal, in units of the scene extent


def rowmul(p: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``p @ A`` for (..., n) rows and a small (n, m) matrix (einsum: far faster than BLAS for tiny n)."""
    return np.einsum("...i,ij->...j", p, np.asarray(A, dtype=p.dtype))


def pinhole_rays(K: np.ndarray, E: np.ndarray, width: int, height: int, supersample: int = 1) -> np.ndarray:
    """Rays (H·s, W·s, 6) float32 ``[origin, direction]`` of a pinhole camera.

    Sub-pixel samples of pixel (u, v) sit at ``u + (i + 0.5)/s − 0.5``; with ``s = 1`` that is the
    pixel centre ``(u, v)`` itself. Directions are ``Rᵀ K⁻¹ (u, v, 1)``: their camera-frame z is 1,
    so a hit distance along them is the z-depth.

    Example:
        >>> K = np.array([[10.0, 0, 2], [0, 10, 1], [0, 0, 1]])
        >>> r = pinhole_rays(K, np.eye(4), 5, 3)
        >>> r.shape, r[1, 2].tolist()  # the principal point's ray is the optical axis
        ((3, 5, 6), [0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    """
    s = int(supersample)
    offs = (np.arange(s) + 0.5) / s - 0.5
    u = (np.arange(width)[:, None] + offs[None]).reshape(-1)
    v = (np.arange(height)[:, None] + offs[None]).reshape(-1)
    uu, vv = np.meshgrid(u, v)  # (H·s, W·s)
    pix = np.stack([uu, vv, np.ones_like(uu)], -1)
    R, t = E[:3, :3], E[:3, 3]
    d = rowmul(pix, np.linalg.inv(K).T @ R)  # row-vector form of Rᵀ K⁻¹ p
    c = -R.T @ t
    o = np.broadcast_to(c, d.shape)
    return np.concatenate([o, d], -1).astype(np.float32)


def _cast(rc: o3d.t.geometry.RaycastingScene, rays: np.ndarray) -> dict[str, np.ndarray]:
    out = rc.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays.reshape(-1, 6))))
    return {k: v.numpy() for k, v in out.items()}


def _surface_normals(scene: SyntheticScene, gid: np.ndarray, prim: np.ndarray, bary: np.ndarray,
                     flat: np.ndarray) -> np.ndarray:
    """Unit normals (N, 3): interpolated vertex normals on smooth objects, face normals elsewhere."""
    n = flat.astype(np.float64).copy()
    for k, obj in enumerate(scene.objects):
        if not obj.smooth:
            continue
        sel = gid == k
        if not sel.any():
            continue
        tri = obj.triangles[prim[sel]]
        b = bary[sel].astype(np.float64)
        vn = obj.vertex_normals
        n[sel] = (1 - b[:, :1] - b[:, 1:]) * vn[tri[:, 0]] + b[:, :1] * vn[tri[:, 1]] + b[:, 1:] * vn[tri[:, 2]]
    return n / np.linalg.norm(n, axis=1, keepdims=True).clip(1e-12)


def shade_points(scene: SyntheticScene, points: np.ndarray, normals: np.ndarray, gid: np.ndarray,
                 shadows: bool = True,
                 footprint: np.ndarray | None = None) -> np.ndarray:
    """Shaded colour (N, 3) float32 of surface points (N, 3) with unit normals (N, 3) on objects ``gid``.

    Depends on the surface point only (albedo, normal, light, shadows from
    :meth:`SyntheticScene.shadow_scene`), never on the viewer; ``footprint``
    (N,), the surface width a pixel covers in scene units, low-passes the texture as a pixel does
    (None: the unfiltered albedo).
    """
    albedo = np.zeros((points.shape[0], 3), dtype=np.float32)
    for k, obj in enumerate(scene.objects):
        sel = gid == k
        if not sel.any():
            continue
        q = rowmul(points[sel] - obj.t, obj.R / scene.unit_scale)  # local frame, canonical units
        nl = rowmul(normals[sel], obj.R)
        fp = None if footprint is None else footprint[sel] / scene.unit_scale
        albedo[sel] = obj.material.albedo(q, nl, scene.noise, fp)
    L = scene.light_dir
    ndl = np.clip(rowmul(normals, L[:, None])[:, 0], 0, None).astype(np.float32)
    if shadows and points.shape[0]:
        lo, hi = scene.bounds()
        eps = _SHADOW_EPS * float(np.linalg.norm(hi - lo))
        o = points + normals * eps
        rays = np.concatenate([o, np.broadcast_to(L, o.shape)], 1).astype(np.float32)
        lit = ~scene.shadow_scene().test_occlusions(o3d.core.Tensor(rays)).numpy()
        ndl = ndl * lit
    shade = scene.ambient + (1 - scene.ambient) * ndl
    return albedo * shade[:, None] * scene.light_color.astype(np.float32)


def render_rays(scene: SyntheticScene, rc: o3d.t.geometry.RaycastingScene, rays: np.ndarray,
                pixel_angle: float | None = None, shadows: bool = True,
                background: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Colour of arbitrary rays (N, 6).

    Args:
        pixel_angle: angle (radians) one pixel subtends, for the texture low-pass (the footprint on a
            surface is ``distance · pixel_angle / sqrt(|cos incidence|)``); None: unfiltered textures.
        background: colour the misses with the scene's background (else they are NaN).

    Returns:
        colour (N, 3) float32, hit distance (N,) in units of each ray's direction (inf = miss) and
        geometry id (N,) int64 (−1 = miss).
    """
    hit = _cast(rc, rays)
    th = hit["t_hit"]
    ok = np.isfinite(th)
    color = np.empty((rays.shape[0], 3), dtype=np.float32)
    d = rays[:, 3:].astype(np.float64)
    dlen = np.linalg.norm(d, axis=1)
    gid_all = np.where(ok, hit["geometry_ids"].astype(np.int64), -1)
    if ok.any():
        gid = gid_all[ok]
        X = rays[ok, :3].astype(np.float64) + th[ok, None].astype(np.float64) * d[ok]
        n = _surface_normals(scene, gid, hit["primitive_ids"][ok].astype(np.int64), hit["primitive_uvs"][ok],
                             hit["primitive_normals"][ok])
        cos = (n * d[ok]).sum(1) / dlen[ok]
        # closed meshes seen from outside: this only orients open faces, never flips an outward normal
        n = np.where((cos > 0)[:, None], -n, n)
        fp = None
        if pixel_angle is not None:
            # geometric mean of the stretched and unstretched pixel axes at oblique incidence
            fp = th[ok] * dlen[ok] * pixel_angle / np.sqrt(np.clip(np.abs(cos), 0.05, 1))
        color[ok] = shade_points(scene, X, n, gid, shadows, fp)
    if (~ok).any():
        color[~ok] = scene.background.color(d[~ok] / dlen[~ok, None], scene.noise, pixel_angle) if background \
            else np.nan
    return color, th, gid_all


@dataclass
class RenderedView:
    """One rendered view: ``image`` (H, W, 3) float32 before photometric variation, ``depth`` (H, W)
    float32 z-depth (0 = background), ``mask`` (H, W) bool, ``geometry_ids`` (H, W) int64 (−1 = none)."""

    image: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    geometry_ids: np.ndarray


def render_view(scene: SyntheticScene, rc: o3d.t.geometry.RaycastingScene, K: np.ndarray, E: np.ndarray,
                size: tuple[int, int], supersample: int = 2, shadows: bool = True,
                filter_textures: bool = True) -> RenderedView:
    """Render colour (box-filtered over ``supersample²`` sub-pixel rays) and exact GT depth at pixel centres.

    With ``filter_textures`` texture detail finer than a pixel is removed analytically (what a
    pixel's area integral does), so textures do not alias differently in different views.

    Example:
        >>> from rmvsnet.data.synthetic.scenes import build_scene, make_cameras
        >>> s = build_scene(0, "ring"); K, E = make_cameras(s, 2, (40, 32))
        >>> r = render_view(s, s.raycasting_scene(), K, E[0], (40, 32))
        >>> r.image.shape, r.depth.shape, bool(r.mask.any())
        ((32, 40, 3), (32, 40), True)
    """
    W, H = size
    s = int(supersample)
    pixel_angle = 1.0 / float(np.sqrt(K[0, 0] * K[1, 1])) if filter_textures else None
    # exact depth at the pixel centres (t_hit along rays with camera-frame z = 1 is the z-depth)
    centre_rays = pinhole_rays(K, E, W, H, 1).reshape(-1, 6)
    if s == 1:
        color, t, gid = render_rays(scene, rc, centre_rays, pixel_angle, shadows)
    else:
        hit = _cast(rc, centre_rays)
        t = hit["t_hit"]
        gid = np.where(np.isfinite(t), hit["geometry_ids"].astype(np.int64), -1)
        color, _, _ = render_rays(scene, rc, pinhole_rays(K, E, W, H, s).reshape(-1, 6), pixel_angle, shadows,
                                  background=False)
        # the background is smooth at pixel scale: one evaluation per pixel serves all its sub-samples
        color = color.reshape(H, s, W, s, 3)
        miss = np.isnan(color[..., 0])  # (H, s, W, s)
        px = miss.any(axis=(1, 3))  # (H, W)
        if px.any():
            d = centre_rays.reshape(H, W, 6)[px, 3:].astype(np.float64)
            bg = scene.background.color(d / np.linalg.norm(d, axis=1, keepdims=True), scene.noise, pixel_angle)
            full = np.zeros((H, W, 3), dtype=np.float32)
            full[px] = bg
            color = np.where(miss[..., None], full[:, None, :, None, :], color)
    t = t.reshape(H, W)
    mask = np.isfinite(t)
    depth = np.where(mask, t, 0).astype(np.float32)
    img = color.reshape(H, s, W, s, 3).mean(axis=(1, 3)) if s > 1 else color.reshape(H, W, 3)
    return RenderedView(img.astype(np.float32), depth, mask, gid.reshape(H, W))


# ----------------------------------------------------------------------------- photometric variation


@dataclass
class PhotometricParams:
    """Per-view camera response: ``out = blur(clip(gain·wb·img)^gamma) + noise``."""

    gain: float = 1.0
    gamma: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    noise_sigma: float = 0.0
    blur_sigma: float = 0.0


def sample_photometric(rng: np.random.Generator, strength: float = 1.0) -> PhotometricParams:
    """Draw a view's photometric parameters; ``strength`` 0 gives the identity, 1 modest variation.

    Example:
        >>> sample_photometric(np.random.default_rng(0), 0.0)
        PhotometricParams(gain=1.0, gamma=1.0, white_balance=(1.0, 1.0, 1.0), noise_sigma=0.0, blur_sigma=0.0)
    """
    s = float(strength)
    if s <= 0:
        return PhotometricParams()
    gain = float(np.exp(np.clip(rng.normal(0, 0.15), -0.35, 0.35) * s))
    gamma = float(np.exp(rng.uniform(-0.12, 0.12) * s))
    wb = tuple(float(x) for x in np.exp(rng.uniform(-0.06, 0.06, 3) * s))
    noise = float(rng.uniform(0.002, 0.012) * s)
    blur = float(rng.choice([0.0, rng.uniform(0.3, 0.8)]) * s)
    return PhotometricParams(gain, gamma, wb, noise, blur)


def _gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    r = max(1, int(np.ceil(3 * sigma)))
    x = np.arange(-r, r + 1)
    k = np.exp(-(x**2) / (2 * sigma**2))
    k /= k.sum()
    pad = np.pad(img, ((r, r), (r, r), (0, 0)), mode="edge")
    H, W = img.shape[:2]
    tmp = sum(k[i] * pad[:, i : i + W] for i in range(2 * r + 1))
    return sum(k[i] * tmp[i : i + H] for i in range(2 * r + 1)).astype(np.float32)


def apply_photometric(img: np.ndarray, p: PhotometricParams, rng: np.random.Generator) -> np.ndarray:
    """Apply :class:`PhotometricParams` to an (H, W, 3) image in [0, 1]; returns float32 in [0, 1]."""
    out = np.clip(img * p.gain * np.asarray(p.white_balance, dtype=np.float32), 0, 1) ** p.gamma
    if p.blur_sigma > 0.05:
        out = _gaussian_blur(out, p.blur_sigma)
    if p.noise_sigma > 0:
        out = out + rng.normal(0, p.noise_sigma, out.shape).astype(np.float32)
    return np.clip(out, 0, 1).astype(np.float32)
