"""Pictures of results: colour-mapped depth and probability maps, and point clouds rendered by
projection with a z-buffer (no OpenGL). Needs neither matplotlib nor a display.

Convention: pixel centres at integers (a point lands on pixel ``round(u), round(v)``);
world→camera extrinsics, as everywhere in :mod:`rmvsnet.geometry`.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from rmvsnet.data.io import write_image

__all__ = ["VIRIDIS", "colormap", "colorize_depth", "colorize_probability", "render_point_cloud", "save_png"]

# Viridis (van der Walt & Smith, CC0) sampled at 33 evenly spaced points; interpolated linearly
# to a 256-entry table. Perceptually uniform with monotonically increasing lightness.
_VIRIDIS_ANCHORS = np.array(
    [[68, 1, 84], [71, 13, 96], [72, 24, 106], [72, 35, 116], [71, 45, 123], [69, 55, 129], [66, 64, 134],
     [62, 73, 137], [59, 82, 139], [55, 91, 141], [51, 99, 141], [47, 107, 142], [44, 114, 142], [41, 122, 142],
     [38, 130, 142], [35, 137, 142], [33, 145, 140], [31, 152, 139], [31, 160, 136], [34, 167, 133],
     [40, 174, 128], [50, 182, 122], [63, 188, 115], [78, 195, 107], [94, 201, 98], [112, 207, 87],
     [132, 212, 75], [152, 216, 62], [173, 220, 48], [194, 223, 35], [216, 226, 25], [236, 229, 27],
     [253, 231, 37]], dtype=np.float64)


def _lut(anchors: np.ndarray, size: int = 256) -> np.ndarray:
    x = np.linspace(0, 1, len(anchors))
    t = np.linspace(0, 1, size)
    return np.stack([np.interp(t, x, anchors[:, c]) for c in range(3)], -1).round().astype(np.uint8)


#: (256, 3) uint8 colour table, index 0 = low values (dark violet), 255 = high (yellow).
VIRIDIS = _lut(_VIRIDIS_ANCHORS)


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def colormap(t, valid=None) -> np.ndarray:
    """Map values in [0, 1] (clipped) to (…, 3) uint8 viridis colours; black where not ``valid``.

    Example:
        >>> colormap(np.array([0.0, 1.0])).tolist()
        [[68, 1, 84], [253, 231, 37]]
    """
    t = _np(t).astype(np.float64)
    ok = np.isfinite(t) if valid is None else (_np(valid).astype(bool) & np.isfinite(t))
    idx = np.clip(np.round(np.where(ok, t, 0) * 255), 0, 255).astype(np.int64)
    img = VIRIDIS[idx]
    img[~ok] = 0
    return img


def colorize_depth(depth, dmin: float | None = None, dmax: float | None = None) -> np.ndarray:
    """Colour-map a depth map: near (``dmin``) dark violet → far (``dmax``) yellow; no depth
    (0 or non-finite) black.

    Args:
        depth: (H, W) array or tensor. dmin, dmax: range mapped onto the colour table (default:
            min and max of the valid depths); values outside are clipped.

    Returns:
        (H, W, 3) uint8.

    Example:
        >>> colorize_depth(np.array([[0.0, 1.0, 3.0]])).tolist()
        [[[0, 0, 0], [68, 1, 84], [253, 231, 37]]]
    """
    d = _np(depth).astype(np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        return np.zeros((*d.shape, 3), np.uint8)
    lo = float(d[valid].min()) if dmin is None else float(dmin)
    hi = float(d[valid].max()) if dmax is None else float(dmax)
    t = (d - lo) / (hi - lo) if hi > lo else np.zeros_like(d)
    return colormap(t, valid)


def colorize_probability(prob) -> np.ndarray:
    """Colour-map probabilities in [0, 1] (0 dark violet → 1 yellow; non-finite black), (H, W, 3)
    uint8.

    Example:
        >>> colorize_probability(np.array([[0.0, 0.5, 1.0]]))[0, :, 1].tolist()
        [1, 145, 231]
    """
    p = _np(prob).astype(np.float64)
    if p.ndim != 2:
        raise ValueError(f"prob must have shape (H, W), got {p.shape}")
    return colormap(p)


def render_point_cloud(
    points,
    colors,
    K,
    E,
    width: int,
    height: int,
    point_size: int = 1,
    background: tuple[int, int, int] = (0, 0, 0),
) -> np.ndarray:
    """Render coloured points seen by a pinhole camera, nearest point per pixel (z-buffer).

    Args:
        points: (N, 3) world points. colors: (N, 3) float in [0, 1] or uint8.
        K: (3, 3) intrinsics at the output resolution. E: (4, 4) world→camera.
        width, height: output size. point_size: each point covers a ``point_size``² square.
        background: colour of pixels no point reaches.

    Returns:
        (height, width, 3) uint8.

    Example:
        >>> K = np.array([[2.0, 0, 1], [0, 2.0, 1], [0, 0, 1]])
        >>> pts = np.array([[0.0, 0, 2], [0, 0, 1]]); cols = np.array([[1.0, 0, 0], [0, 1.0, 0]])
        >>> render_point_cloud(pts, cols, K, np.eye(4), 3, 3)[1, 1].tolist()   # the nearer point wins
        [0, 255, 0]
    """
    pts = torch.as_tensor(_np(points), dtype=torch.float64).reshape(-1, 3)
    col = _np(colors)
    col = col if col.dtype == np.uint8 else (np.clip(col, 0, 1) * 255 + 0.5).astype(np.uint8)
    col = torch.as_tensor(col.reshape(-1, 3))
    if col.shape[0] != pts.shape[0]:
        raise ValueError(f"colors ({col.shape[0]}) and points ({pts.shape[0]}) differ in number")
    K = torch.as_tensor(_np(K), dtype=torch.float64)
    E = torch.as_tensor(_np(E), dtype=torch.float64)
    img = torch.tensor(background, dtype=torch.uint8).expand(height, width, 3).clone()
    if pts.shape[0] == 0:
        return img.numpy()
    cam = pts @ E[:3, :3].T + E[:3, 3]
    z = cam[:, 2]
    front = z > 0
    cam, z, col = cam[front], z[front], col[front]
    pix = cam @ K.T
    u0 = torch.round(pix[:, 0] / z).long()
    v0 = torch.round(pix[:, 1] / z).long()
    lo = -((point_size - 1) // 2)
    offsets = [(du, dv) for dv in range(lo, lo + point_size) for du in range(lo, lo + point_size)]

    def splat(du: int, dv: int) -> tuple[torch.Tensor, torch.Tensor]:
        u, v = u0 + du, v0 + dv
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        return inside.nonzero().squeeze(1), (v * width + u)[inside]

    zbuf = torch.full((height * width,), float("inf"), dtype=torch.float64)
    for du, dv in offsets:  # one offset at a time keeps memory O(N)
        i, key = splat(du, dv)
        zbuf.scatter_reduce_(0, key, z[i], reduce="amin")
    flat = img.view(-1, 3)
    for du, dv in offsets:
        i, key = splat(du, dv)
        win = z[i] == zbuf[key]  # ties: any of the nearest
        flat[key[win]] = col[i[win]]
    return img.numpy()


def save_png(path: str | os.PathLike, img) -> None:
    """Write an (H, W, 3) or (H, W) uint8 (or float in [0, 1]) picture as PNG, atomically."""
    a = _np(img)
    if a.ndim not in (2, 3):
        raise ValueError(f"picture must have shape (H, W) or (H, W, 3), got {a.shape}")
    write_image(path, a)
