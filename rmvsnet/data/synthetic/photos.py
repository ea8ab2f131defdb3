"""Photo-like texture images made by procedural synthesis (numpy only, fixed seeds).

They stand in for photographs: irregular structure at several scales (bricks, gravel, wood, bark,
foliage, text, fabric, ...), some with large flat areas (poster, clouds), some repetitive (tiles,
fabric). Each image depends only on its name, so scenes render identically whatever optional
packages are installed; nothing is downloaded.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["PHOTO_NAMES", "PHOTO_SIDE", "procedural_photo"]

# Sixteen names (the count the scene layouts draw from; do not change it without re-baselining scenes).
PHOTO_NAMES = (
    "bricks", "gravel", "wood", "marble", "text", "foliage", "tiles", "fabric",
    "rust", "camo", "coins", "mosaic", "bark", "carpet", "clouds", "poster",
)
PHOTO_SIDE = 512  # texels per side


class _Noise2D:
    """Value noise on a 2D lattice (bilinear-smoothstep), values in [0, 1]."""

    def __init__(self, rng: np.random.Generator, n: int = 256):
        self.n = n
        self.table = rng.random((n, n)).astype(np.float32)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
        fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        i0, j0 = x0.astype(np.int64) % self.n, y0.astype(np.int64) % self.n
        i1, j1 = (i0 + 1) % self.n, (j0 + 1) % self.n
        t = self.table
        a = t[j0, i0] * (1 - fx) + t[j0, i1] * fx
        b = t[j1, i0] * (1 - fx) + t[j1, i1] * fx
        return a * (1 - fy) + b * fy

    def fbm(self, x: np.ndarray, y: np.ndarray, octaves: int = 5, gain: float = 0.5) -> np.ndarray:
        total, amp, norm = np.zeros(x.shape, np.float32), 1.0, 0.0
        for o in range(octaves):
            f = 2.0**o
            total += amp * self(x * f + 31.7 * o, y * f + 17.3 * o)
            norm += amp
            amp *= gain
        return total / norm


def _voronoi(rng: np.random.Generator, x: np.ndarray, y: np.ndarray, cells: int):
    """Jittered-grid Voronoi over the unit square tiled by ``cells``²: (cell id, distance to the nearest
    seed, gap between the nearest and second-nearest distance), distances in cell units."""
    jit = rng.random((cells, cells, 2))
    gx, gy = x * cells, y * cells
    cx, cy = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
    best = np.full(x.shape, np.inf)
    second = np.full(x.shape, np.inf)
    ident = np.zeros(x.shape, np.int64)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            i, j = (cx + dx) % cells, (cy + dy) % cells
            px = cx + dx + jit[j, i, 0]
            py = cy + dy + jit[j, i, 1]
            d = np.hypot(gx - px, gy - py)
            closer = d < best
            second = np.where(closer, best, np.minimum(second, d))
            ident = np.where(closer, j * cells + i, ident)
            best = np.where(closer, d, best)
    return ident, best, second - best


def _palette(rng: np.random.Generator, k: int, lo: float = 0.1, hi: float = 0.9, sat: float = 0.7) -> np.ndarray:
    h = rng.random(k)
    s = rng.uniform(0.0, sat, k)
    v = rng.uniform(lo, hi, k)
    kk = (np.array([5.0, 3.0, 1.0])[None] + h[:, None] * 6) % 6
    return (v[:, None] - v[:, None] * s[:, None] * np.clip(np.minimum(kk, 4 - kk), 0, 1)).astype(np.float32)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0, 1)[..., None]
    return a * (1 - t) + b * t


def _make(name: str, n: int) -> np.ndarray:
    rng = np.random.default_rng(np.random.SeedSequence([20261217, PHOTO_NAMES.index(name)]))
    noise = _Noise2D(rng)
    y, x = np.mgrid[0:n, 0:n].astype(np.float64) / n  # (n, n) in [0, 1)
    pal = _palette(rng, 6)
    if name in ("bricks", "tiles"):
        rows = 14 if name == "bricks" else 10
        cols = 6 if name == "bricks" else 10
        r = np.floor(y * rows)
        xs = x * cols + (0.5 * (r % 2) if name == "bricks" else 0.0)
        c = np.floor(xs)
        fx, fy = xs - c, y * rows - r
        mortar = np.minimum(np.minimum(fx, 1 - fx) * (rows / cols), np.minimum(fy, 1 - fy)) < 0.07
        tile_id = (r.astype(np.int64) * 97 + c.astype(np.int64)) % 4096
        jitter = rng.random(4096).astype(np.float32)[tile_id]
        base = pal[(tile_id % 3)] if name == "tiles" else _mix(pal[0], pal[1], jitter)
        grain = noise.fbm(x * 40, y * 40, 4)
        img = base * (0.75 + 0.5 * grain[..., None]) * (0.85 + 0.3 * jitter[..., None])
        img = np.where(mortar[..., None], pal[2] * (0.7 + 0.4 * grain[..., None]), img)
    elif name in ("gravel", "mosaic", "coins"):
        cells = {"gravel": 24, "mosaic": 16, "coins": 9}[name]
        ident, d, gap = _voronoi(rng, x, y, cells)
        col = _palette(rng, cells * cells, 0.15, 0.95, 0.3 if name == "gravel" else 0.9)[ident]
        if name == "gravel":
            shade = np.clip(1.2 - 0.9 * d, 0.2, 1.2)[..., None]
            img = col * shade * (0.8 + 0.4 * noise.fbm(x * 60, y * 60, 3)[..., None])
            img = np.where((gap < 0.06)[..., None], 0.08, img)
        elif name == "mosaic":
            img = np.where((gap < 0.08)[..., None], np.array([0.85, 0.82, 0.75], np.float32), col)
        else:
            rad = rng.uniform(0.25, 0.45, cells * cells)[ident]
            inside = d < rad
            rim = np.abs(d - 0.85 * rad) < 0.04
            metal = _mix(pal[3], pal[4], noise.fbm(x * 30, y * 30, 4) + 0.3 * np.cos(12 * d))
            img = np.where(inside[..., None], metal, 0.06 + 0.05 * noise.fbm(x * 20, y * 20, 2)[..., None])
            img = np.where((inside & rim)[..., None], metal * 0.55, img)
    elif name in ("wood", "bark"):
        warp = noise.fbm(x * 3, y * 3, 4)
        if name == "wood":
            rr = np.hypot(x - 0.3, (y - 1.4) * 0.25) * 30 + 4 * warp
            t = 0.5 + 0.5 * np.sin(2 * np.pi * rr) ** 3
            img = _mix(np.array([0.35, 0.2, 0.1], np.float32), np.array([0.75, 0.55, 0.33], np.float32),
                       t * 0.7 + 0.3 * noise.fbm(x * 80, y * 3, 3))
        else:
            t = noise.fbm(x * 40 + 3 * warp, y * 4, 5)
            cracks = np.abs(np.sin(np.pi * (x * 18 + 2.5 * warp))) < 0.12
            img = _mix(np.array([0.18, 0.13, 0.09], np.float32), np.array([0.55, 0.47, 0.38], np.float32), t)
            img = np.where(cracks[..., None], img * 0.35, img)
    elif name == "marble":
        t = 0.5 + 0.5 * np.sin(10 * x + 6 * y + 9 * noise.fbm(x * 4, y * 4, 6))
        img = _mix(np.array([0.92, 0.9, 0.86], np.float32), pal[0] * 0.6, t**4)
    elif name == "text":
        img = np.full((n, n, 3), 0.9, np.float32) * (0.95 + 0.1 * noise.fbm(x * 8, y * 8, 3)[..., None])
        lines = 26
        ln = np.floor(y * lines)
        fy = y * lines - ln
        glyph_w = 1.0 / 60
        gx = np.floor(x / glyph_w)
        fx = x / glyph_w - gx
        gid = (ln.astype(np.int64) * 131 + gx.astype(np.int64)) % 8192
        code = rng.integers(0, 1 << 12, 8192)[gid]  # a 4x3 bitmap per glyph
        space = rng.random(8192)[gid] < 0.18
        bx = np.clip((fx * 3).astype(np.int64), 0, 2)
        by = np.clip(((fy - 0.2) / 0.6 * 4).astype(np.int64), 0, 3)
        bit = (code >> (by * 3 + bx)) & 1
        ink = (bit == 1) & (fy > 0.2) & (fy < 0.8) & (fx > 0.1) & (fx < 0.9) & ~space
        img = np.where(ink[..., None], np.array([0.08, 0.08, 0.12], np.float32), img)
    elif name == "foliage":
        img = np.broadcast_to(np.array([0.05, 0.12, 0.04], np.float32), (n, n, 3)).copy()
        leaves = 900
        cxs, cys = rng.random(leaves), rng.random(leaves)
        rs = rng.uniform(0.01, 0.04, leaves)
        angs = rng.uniform(0, np.pi, leaves)
        greens = _palette(rng, leaves, 0.2, 0.8, 0.2) * np.array([0.6, 1.0, 0.45], np.float32)
        for k in range(leaves):
            r = rs[k]
            x0, x1 = int(max(0, (cxs[k] - 2 * r) * n)), int(min(n, (cxs[k] + 2 * r) * n + 1))
            y0, y1 = int(max(0, (cys[k] - 2 * r) * n)), int(min(n, (cys[k] + 2 * r) * n + 1))
            if x1 <= x0 or y1 <= y0:
                continue
            dx, dy = x[y0:y1, x0:x1] - cxs[k], y[y0:y1, x0:x1] - cys[k]
            c, s = np.cos(angs[k]), np.sin(angs[k])
            u, v = (c * dx + s * dy) / (2 * r), (-s * dx + c * dy) / r
            inside = u * u + v * v < 1
            shade = (0.7 + 0.3 * u)[..., None]
            img[y0:y1, x0:x1] = np.where(inside[..., None], greens[k] * shade, img[y0:y1, x0:x1])
    elif name == "fabric":
        wv = 48
        a = 0.5 + 0.5 * np.sin(2 * np.pi * x * wv)
        b = 0.5 + 0.5 * np.sin(2 * np.pi * y * wv)
        over = (np.floor(x * wv) + np.floor(y * wv)) % 2 == 0
        t = np.where(over, a, b) * (0.8 + 0.4 * noise.fbm(x * 10, y * 10, 3))
        img = _mix(pal[0] * 0.5, pal[0], t)
    elif name == "rust":
        t = noise.fbm(x * 6, y * 6, 6)
        spots = noise.fbm(x * 25 + 5, y * 25, 4)
        img = _mix(np.array([0.45, 0.45, 0.48], np.float32), np.array([0.5, 0.22, 0.08], np.float32),
                   (t - 0.45) * 4)
        img = img * (0.7 + 0.6 * spots[..., None])
    elif name == "camo":
        t = noise.fbm(x * 5, y * 5, 5)
        level = np.digitize(t, [0.4, 0.5, 0.6])
        img = _palette(rng, 4, 0.15, 0.6, 0.5)[level]
    elif name == "carpet":
        t = noise.fbm(x * 150, y * 150, 2)
        img = _mix(pal[1] * 0.6, pal[1], t) * (0.85 + 0.3 * noise.fbm(x * 6, y * 6, 3)[..., None])
    elif name == "clouds":
        t = noise.fbm(x * 4, y * 4, 6)
        img = _mix(np.array([0.55, 0.6, 0.7], np.float32), np.array([0.75, 0.78, 0.82], np.float32), t)
    elif name == "poster":
        img = np.broadcast_to(pal[0], (n, n, 3)).copy()
        for k in range(40):
            x0, y0 = rng.random(2)
            w, h = rng.uniform(0.05, 0.4, 2)
            sel = (x >= x0) & (x < x0 + w) & (y >= y0) & (y < y0 + h)
            img[sel] = pal[k % 6] if k % 5 else 0.05
    else:  # pragma: no cover - PHOTO_NAMES is exhaustive
        raise ValueError(name)
    return np.ascontiguousarray(np.clip(img, 0, 1), dtype=np.float32)


@functools.cache
def procedural_photo(name: str, side: int = PHOTO_SIDE) -> np.ndarray:
    """The photo-like image ``name`` (:data:`PHOTO_NAMES`) as (side, side, 3) float32 in [0, 1].

    Example:
        >>> a = procedural_photo("gravel", 64)
        >>> a.shape, bool(np.array_equal(a, procedural_photo("gravel", 64)))
        ((64, 64, 3), True)
    """
    if name not in PHOTO_NAMES:
        raise ValueError(f"unknown photo-like texture {name!r}; expected one of {', '.join(PHOTO_NAMES)}")
    return _make(name, int(side))
