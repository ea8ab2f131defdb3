"""View-consistent surface appearance: solid textures evaluated at 3D surface points.

Every texture is a function of the surface point (in the object's own frame) and, for the
triplanar photo projection, of the surface normal — never of the viewing ray — so a point has
the same albedo in every view. Kinds:

* ``noise``: multi-octave value noise (fBm) between two colours, at a random base frequency;
* ``stripes``: sine stripes along a random direction, optionally warped by noise (repetitive);
* ``checker``: a 3D checkerboard (repetitive, strong corners);
* ``photo``: a photo-like image (bricks, gravel, wood, text, foliage, ...; :mod:`.photos`, made by
  procedural synthesis from fixed seeds, so identical whatever is installed) used as a texture map by
  triplanar projection (exact planar mapping on box faces);
* ``constant``: one colour (textureless);
* ``tiles``: square or running-bond tiles with grout lines, per-tile colour jitter (repetitive);
* ``grid``: thin lines of a regular grid on a flat or faintly noisy ground (repetitive, sparse);
* ``lowcontrast``: noise with two nearly equal colours (a few percent apart: weak texture).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from rmvsnet.data.synthetic.photos import PHOTO_NAMES, procedural_photo

__all__ = [
    "ValueNoise",
    "Material",
    "lod_fade",
    "photo_pyramid",
    "sample_mip",
    "random_material",
    "photo_texture",
    "PHOTO_NAMES",
    "MATERIAL_KINDS",
]

MATERIAL_KINDS = ("noise", "stripes", "checker", "photo", "constant", "tiles", "grid", "lowcontrast")
# Default sampling weights of the material kinds (photo and noise dominate, as real scenes are mostly textured);
# weights shorter than MATERIAL_KINDS leave the remaining kinds out.
MATERIAL_WEIGHTS = (0.3, 0.12, 0.1, 0.3, 0.18)
_HASH_BITS = 16
# Large odd constants for the lattice hash (any distinct odd 64-bit numbers work).
_HASH_MULT = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], dtype=np.uint64)
_MIX_MULT = np.uint64(0xFF51AFD7ED558CCD)


class ValueNoise:
    """Seeded 3D value noise: random values on the integer lattice, smoothstep-interpolated.

    Example:
        >>> n = ValueNoise(np.random.default_rng(0))
        >>> v = n(np.random.default_rng(1).normal(size=(1000, 3)) * 5)
        >>> bool((v >= 0).all() and (v <= 1).all()), v.shape
        (True, (1000,))
        >>> bool(np.allclose(n(np.zeros((1, 3))), n(np.zeros((1, 3)))))
        True
    """

    def __init__(self, rng: np.random.Generator):
        self.table = rng.random(1 << _HASH_BITS).astype(np.float32)

    def _lattice(self, ix: np.ndarray, iy: np.ndarray, iz: np.ndarray) -> np.ndarray:
        h = ix * _HASH_MULT[0] ^ iy * _HASH_MULT[1] ^ iz * _HASH_MULT[2]
        h ^= h >> np.uint64(29)
        h *= _MIX_MULT
        h ^= h >> np.uint64(32)
        return self.table[(h & np.uint64((1 << _HASH_BITS) - 1)).astype(np.intp)]

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """Noise at points ``p`` (N, 3) → (N,) in [0, 1]."""
        pf = np.floor(p)
        f = (p - pf).astype(np.float32)
        w = f * f * (3 - 2 * f)
        i = pf.astype(np.int64).view(np.uint64)
        one = np.uint64(1)
        x0, y0, z0 = i[:, 0], i[:, 1], i[:, 2]
        x1, y1, z1 = x0 + one, y0 + one, z0 + one
        wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
        c00 = self._lattice(x0, y0, z0) * (1 - wx) + self._lattice(x1, y0, z0) * wx
        c10 = self._lattice(x0, y1, z0) * (1 - wx) + self._lattice(x1, y1, z0) * wx
        c01 = self._lattice(x0, y0, z1) * (1 - wx) + self._lattice(x1, y0, z1) * wx
        c11 = self._lattice(x0, y1, z1) * (1 - wx) + self._lattice(x1, y1, z1) * wx
        c0 = c00 * (1 - wy) + c10 * wy
        c1 = c01 * (1 - wy) + c11 * wy
        return c0 * (1 - wz) + c1 * wz

    def fbm(self, p: np.ndarray, octaves: int = 4, footprint: np.ndarray | float | None = None,
            lacunarity: float = 2.0, gain: float = 0.5) -> np.ndarray:
        """Fractal sum of ``octaves`` noise layers, normalised to [0, 1] (N,).

        ``footprint`` (N,) or scalar, in the units of ``p``, is the width one pixel covers on the
        surface: octaves whose lattice cell is not larger than it are faded to their mean (0.5), the
        analytic low-pass a camera's pixel applies (no aliasing, and finer octaves are skipped).
        """
        total = np.zeros(p.shape[0], dtype=np.float32)
        amp, freq, norm = 1.0, 1.0, 0.0
        for o in range(octaves):
            fade = lod_fade(footprint, 1.0 / freq)
            if fade is not None:
                fade = np.broadcast_to(fade, total.shape)
            if fade is None:  # no filtering
                total += amp * self(p * freq + 17.0 * o)  # per-octave offset decorrelates the lattices
            elif (fade > 0).any():
                sel = fade > 0
                total += amp * 0.5
                total[sel] += amp * fade[sel] * (self(p[sel] * freq + 17.0 * o) - 0.5)
            else:
                total += amp * 0.5
            norm += amp
            amp *= gain
            freq *= lacunarity
        return total / norm


def lod_fade(footprint: np.ndarray | float | None, cell: float) -> np.ndarray | None:
    """Weight in [0, 1] of detail with lattice cell ``cell`` seen through a pixel of width ``footprint``:
    1 while the cell spans >= 2 pixels, 0 once it is no larger than one (smoothstep between)."""
    if footprint is None:
        return None
    r = np.clip(2.0 - 2.0 * np.atleast_1d(np.asarray(footprint, dtype=np.float32)) / cell, 0, 1)
    return (r * r * (3 - 2 * r)).astype(np.float32)


@functools.cache
def photo_texture(name: str) -> np.ndarray | None:
    """The photo-like image ``name`` (one of :data:`PHOTO_NAMES`) as (H, W, 3) float32 in [0, 1].

    Example:
        >>> t = photo_texture("bricks")
        >>> t.ndim, t.shape[2], float(t.min()) >= 0, float(t.max()) <= 1
        (3, 3, True, True)
    """
    if name not in PHOTO_NAMES:
        return None
    return procedural_photo(name)


@functools.cache
def photo_pyramid(name: str) -> tuple[np.ndarray, ...] | None:
    """Mip pyramid of :func:`photo_texture` (2× box downsampling down to ~8 texels)."""
    img = photo_texture(name)
    if img is None:
        return None
    levels = [img]
    while min(levels[-1].shape[:2]) >= 16:
        a = levels[-1]
        H, W = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
        levels.append(a[:H, :W].reshape(H // 2, 2, W // 2, 2, 3).mean(axis=(1, 3)))
    return tuple(levels)


def _sample_wrap(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup of (H, W, 3) at texel coordinates (u, v) with mirrored tiling (no seams)."""
    H, W = img.shape[:2]

    def mirror(x: np.ndarray, n: int) -> np.ndarray:
        x = np.mod(x, 2 * n - 2)
        return np.where(x > n - 1, 2 * n - 2 - x, x)

    u = mirror(u, W)
    v = mirror(v, H)
    x0 = np.clip(np.floor(u).astype(np.intp), 0, W - 2)
    y0 = np.clip(np.floor(v).astype(np.intp), 0, H - 2)
    fx = (u - x0)[:, None].astype(np.float32)
    fy = (v - y0)[:, None].astype(np.float32)
    top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    bot = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bot * fy


def sample_mip(levels: tuple[np.ndarray, ...], u: np.ndarray, v: np.ndarray,
               footprint: np.ndarray | None) -> np.ndarray:
    """Trilinear (mip-mapped) lookup at level-0 texel coordinates; ``footprint`` (N,) in level-0 texels."""
    if footprint is None:
        return _sample_wrap(levels[0], u, v)
    lod = np.clip(np.log2(np.maximum(footprint, 1e-6)), 0, len(levels) - 1)
    l0 = np.floor(lod).astype(np.intp)
    fr = (lod - l0).astype(np.float32)[:, None]
    out = np.zeros((u.shape[0], 3), dtype=np.float32)
    for level in np.unique(l0):
        sel = l0 == level
        a = _sample_wrap(levels[level], (u[sel] + 0.5) / 2.0**level - 0.5, (v[sel] + 0.5) / 2.0**level - 0.5)
        nxt = min(level + 1, len(levels) - 1)
        b = _sample_wrap(levels[nxt], (u[sel] + 0.5) / 2.0**nxt - 0.5, (v[sel] + 0.5) / 2.0**nxt - 0.5)
        out[sel] = a * (1 - fr[sel]) + b * fr[sel]
    return out


def _filtered_square(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Box-filtered (width ``w``) square wave that is +1 on even and −1 on odd unit cells."""
    def tri(t):  # integral of the square wave, a triangle wave
        return np.abs(np.mod(t / 2.0, 1.0) - 0.5)

    return 2.0 * (tri(x - 0.5 * w) - tri(x + 0.5 * w)) / w


@dataclass
class Material:
    """A surface's albedo as a function of the local surface point and normal.

    ``period`` is the texture's base wavelength in scene units (noise cell, stripe period,
    checker cell, or the width one photograph covers).
    """

    kind: str
    colors: np.ndarray  # (2, 3) the two colours a scalar texture blends between
    period: float = 0.2
    octaves: int = 4
    direction: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    warp: float = 0.0
    sharpness: float = 1.0
    photo: str | None = None
    tint: np.ndarray = field(default_factory=lambda: np.ones(3))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    detail: float = 0.0  # amplitude of fine noise multiplied onto photo textures

    def albedo(
        self, q: np.ndarray, n: np.ndarray, noise: ValueNoise, footprint: np.ndarray | None = None
    ) -> np.ndarray:
        """Albedo (N, 3) float32 at local points ``q`` (N, 3) with local unit normals ``n`` (N, 3).

        ``footprint`` (N,), in the units of ``q``, is the surface width one pixel covers: detail
        finer than it is filtered out (analytically for noise, stripes and checker, by mip-mapping
        for photos). None evaluates the unfiltered texture.
        """
        c0, c1 = self.colors[0].astype(np.float32), self.colors[1].astype(np.float32)
        p = q / self.period + self.offset
        w = None if footprint is None else np.maximum(footprint / self.period, 1e-6).astype(np.float32)
        if self.kind == "constant":
            return np.broadcast_to(c0, (q.shape[0], 3)).copy()
        if self.kind == "noise":
            t = noise.fbm(p, self.octaves, w)
            t = np.clip(0.5 + (t - 0.5) * self.sharpness, 0, 1)
        elif self.kind == "stripes":
            phase = 2 * np.pi * np.einsum("ij,j->i", p, self.direction)
            if self.warp > 0:
                phase = phase + self.warp * 2 * np.pi * noise.fbm(p * 0.5, 3, None if w is None else w * 0.5)
            sharp = self.sharpness if w is None else np.maximum(0.3, self.sharpness * np.clip(0.25 / w, 0, 1))
            t = np.tanh(sharp * np.sin(phase)) / np.tanh(sharp)
            if w is not None:  # a pixel-wide box attenuates the stripe wave about like this Gaussian
                t = t * np.exp(-(np.pi**2) * w**2 / 2)
            t = 0.5 + 0.5 * t
        elif self.kind == "checker":
            if w is None:
                t = (np.floor(p).astype(np.int64).sum(axis=1) % 2).astype(np.float32)
            else:
                sq = _filtered_square(p, w[:, None])
                t = 0.5 - 0.5 * sq[:, 0] * sq[:, 1] * sq[:, 2]
            t = 0.15 + 0.7 * t + 0.15 * noise.fbm(p * 4.0, 1, None if w is None else w * 4.0)
        elif self.kind == "photo":
            return self._photo(q, n, noise, footprint)
        elif self.kind == "lowcontrast":
            t = noise.fbm(p, self.octaves, w)
        elif self.kind in ("tiles", "grid"):
            t = self._tiles(p, n, noise, w)
        else:
            raise ValueError(f"unknown material kind {self.kind!r}")
        t = np.asarray(t, dtype=np.float32)[:, None]
        return c0 * (1 - t) + c1 * t

    def _tiles(self, p: np.ndarray, n: np.ndarray, noise: ValueNoise, w: np.ndarray | None) -> np.ndarray:
        """Blend weight (N,) of ``tiles`` (per-tile jitter, grout of width ``warp`` cells; ``sharpness``
        > 0 staggers alternate rows by half a tile, a running bond) or ``grid`` (lines of width ``warp``).

        The tiling plane is the one across the normal's dominant axis (exact on box faces). Lines and
        tile jitter finer than the pixel footprint ``w`` fade to their area mean, like the checker.
        """
        ax = np.argmax(np.abs(n), axis=1)
        x = np.where(ax == 0, p[:, 1], p[:, 0])
        y = np.where(ax == 2, p[:, 1], p[:, 2])
        row = np.floor(y)
        if self.sharpness > 0:
            x = x + 0.5 * (row.astype(np.int64) % 2)
        col = np.floor(x)
        fx, fy = x - col, y - row
        g = float(self.warp)
        dist = np.minimum(np.minimum(fx, 1 - fx), np.minimum(fy, 1 - fy))  # to the nearest cell edge
        line = (dist < g / 2).astype(np.float32)
        if w is not None:  # lines thinner than a pixel blend to their area fraction
            fade = lod_fade(w, g)
            line = fade * line + (1 - fade) * (1 - (1 - g) ** 2)
        if self.kind == "grid":
            faint = noise.fbm(p * 0.5, 2, None if w is None else w * 0.5)
            return (line + (1 - line) * 0.12 * faint).astype(np.float32)
        lattice = np.stack([col, row, ax.astype(np.float64) * 7.0], 1)
        jitter = noise(lattice)  # at lattice points the noise is the lattice value: one value per tile
        if w is not None:
            fade = lod_fade(w, 1.0)
            jitter = 0.5 + fade * (jitter - 0.5)
        fine = noise.fbm(p * 5.0, 2, None if w is None else w * 5.0)
        return ((1 - line) * (0.25 + 0.75 * (0.7 * jitter + 0.3 * fine))).astype(np.float32)

    def _photo(self, q: np.ndarray, n: np.ndarray, noise: ValueNoise, footprint: np.ndarray | None) -> np.ndarray:
        levels = photo_pyramid(self.photo) if self.photo else None
        if levels is None:
            return Material("noise", self.colors, self.period, self.octaves).albedo(q, n, noise, footprint)
        texels = max(levels[0].shape[:2]) / self.period  # texels per scene unit
        fp = None if footprint is None else footprint * texels
        w = np.abs(n) ** 4  # triplanar blend weights; one-hot on axis-aligned (box) faces
        w = (w / w.sum(axis=1, keepdims=True).clip(1e-12)).astype(np.float32)
        out = np.zeros((q.shape[0], 3), dtype=np.float32)
        o = self.offset * max(levels[0].shape[:2])
        for axis, (a, b) in enumerate(((1, 2), (0, 2), (0, 1))):
            sel = w[:, axis] > 1e-3
            if not sel.any():
                continue
            # image rows run down: v grows against the second planar axis
            col = sample_mip(levels, q[sel, a] * texels + o[a], -q[sel, b] * texels + o[b],
                             None if fp is None else fp[sel])
            out[sel] += w[sel, axis : axis + 1] * col
        out *= self.tint.astype(np.float32)
        if self.detail > 0:
            cell = self.period * 0.05
            d = noise.fbm(q / cell, 1, None if footprint is None else footprint / cell)
            out *= (1 - self.detail) + 2 * self.detail * d[:, None]
        return out


def _random_color(rng: np.random.Generator, lo: float = 0.08, hi: float = 0.95) -> np.ndarray:
    # random hue, varied saturation and value, so materials range from grey to vivid
    h = rng.random()
    s = rng.uniform(0.0, 0.8)
    v = rng.uniform(lo, hi)
    k = (np.array([5.0, 3.0, 1.0]) + h * 6) % 6
    return v - v * s * np.clip(np.minimum(k, 4 - k), 0, 1)


def random_material(
    rng: np.random.Generator,
    feature_scale: float = 1.0,
    weights: tuple[float, ...] = MATERIAL_WEIGHTS,
    kind: str | None = None,
) -> Material:
    """Draw a material; ``feature_scale`` (scene units) sets the typical texture wavelength.

    Example:
        >>> m = random_material(np.random.default_rng(3), kind="stripes")
        >>> m.kind, m.colors.shape
        ('stripes', (2, 3))
    """
    if kind is None:
        wts = np.zeros(len(MATERIAL_KINDS))
        wts[: len(weights)] = weights  # trailing zero weights leave the draw of shorter weight tuples unchanged
        kind = MATERIAL_KINDS[rng.choice(len(MATERIAL_KINDS), p=wts / wts.sum())]
    c0 = _random_color(rng)
    c1 = _random_color(rng)
    if np.abs(c0 - c1).sum() < 0.4:  # keep scalar textures visible
        c1 = np.clip(1.0 - c0 + rng.uniform(-0.1, 0.1, 3), 0.05, 0.95)
    d = rng.normal(size=3)
    m = Material(kind=kind, colors=np.stack([c0, c1]), offset=rng.uniform(0, 100, 3), direction=d / np.linalg.norm(d))
    if kind == "noise":
        m.period = feature_scale * rng.uniform(0.03, 0.3)
        m.octaves = int(rng.integers(3, 6))
        m.sharpness = rng.uniform(1.0, 3.0)
    elif kind == "stripes":
        m.period = feature_scale * rng.uniform(0.03, 0.15)
        m.warp = rng.choice([0.0, rng.uniform(0.2, 1.5)])
        m.sharpness = rng.uniform(0.5, 6.0)
    elif kind == "checker":
        m.period = feature_scale * rng.uniform(0.03, 0.15)
    elif kind == "photo":
        m.photo = PHOTO_NAMES[rng.integers(len(PHOTO_NAMES))]
        m.period = feature_scale * rng.uniform(0.4, 2.0)
        m.tint = rng.uniform(0.75, 1.1, 3)
        m.offset = rng.uniform(0, 1, 3)
        m.detail = rng.choice([0.0, rng.uniform(0.05, 0.2)])
        m.octaves = 4
    elif kind in ("tiles", "grid"):
        m.period = feature_scale * rng.uniform(0.04, 0.25)
        m.warp = rng.uniform(0.04, 0.12) if kind == "tiles" else rng.uniform(0.03, 0.1)
        m.sharpness = float(rng.random() < 0.5)  # running bond or aligned rows
    elif kind == "lowcontrast":
        m.period = feature_scale * rng.uniform(0.1, 0.6)
        m.octaves = int(rng.integers(2, 4))
        m.colors = np.stack([c0, np.clip(c0 * rng.uniform(1.02, 1.06), 0, 1)])  # a few percent apart
    return m
