"""Point clouds on disk: binary PLY (rmvsnet.data.ply), written atomically; other formats read with Open3D.

Written files hold ``float x y z`` (float32), optional ``float nx ny nz`` and ``uchar red green
blue`` — the layout DTU / Tanks and Temples tools and MeshLab read.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from rmvsnet.data.ply import read_ply_file, write_ply_file
from rmvsnet.errors import InputError

__all__ = ["write_ply", "read_ply"]


def _as_numpy(x, name: str, dtype) -> np.ndarray:
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    return np.ascontiguousarray(a, dtype=dtype)


def _o3d():
    import open3d as o3d  # imported lazily: it is slow to import and not needed by most callers

    return o3d


def write_ply(path: str | os.PathLike, points, colors=None, normals=None) -> None:
    """Write a coloured point cloud as binary PLY, atomically (:func:`rmvsnet.data.ply.write_ply_file`).

    Args:
        path: output ``.ply`` path (folders are created).
        points: (N, 3) float array or tensor.
        colors: optional (N, 3) float in [0, 1] or uint8.
        normals: optional (N, 3) float.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "cloud.ply"
        >>> write_ply(p, np.eye(3), np.eye(3))
        >>> pts, cols = read_ply(p)
        >>> pts.tolist(), cols[0].tolist()
        ([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [1.0, 0.0, 0.0])
    """
    pts = _as_numpy(points, "points", np.float32)
    c = None
    if colors is not None:
        c = colors.detach().cpu().numpy() if isinstance(colors, torch.Tensor) else np.asarray(colors)
        if c.shape != pts.shape:
            raise ValueError(f"colors must have shape {pts.shape}, got {c.shape}")
        if c.dtype != np.uint8:
            c = (np.clip(c, 0, 1) * 255 + 0.5).astype(np.uint8)
    n = None
    if normals is not None:
        n = _as_numpy(normals, "normals", np.float32)
        if n.shape != pts.shape:
            raise ValueError(f"normals must have shape {pts.shape}, got {n.shape}")
    write_ply_file(path, pts, c, n)


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a point cloud: PLY with :func:`rmvsnet.data.ply.read_ply_file` (strict: a truncated or
    malformed file is an error, never made-up points), any other format Open3D reads by suffix.

    Returns:
        points (N, 3) float64 and colors (N, 3) float64 in [0, 1] (None when the file has none).

    Raises:
        InputError naming the file when it is missing, unreadable, malformed, holds no points or holds
        non-finite coordinates.
    """
    path = Path(path)
    if path.suffix.lower() == ".ply" or path.is_dir():
        return read_ply_file(path)
    what = "a point cloud (.ply)"
    if not path.exists():
        raise InputError(f"file not found; expected {what}", path)
    o3d = _o3d()
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(cloud.points, dtype=np.float64)
    if len(pts) == 0:
        raise InputError(f"no points (empty or unreadable file); expected {what}", path)
    if not np.isfinite(pts).all():
        bad = int((~np.isfinite(pts).all(axis=1)).sum())
        raise InputError(f"{bad} of {len(pts)} points have non-finite coordinates", path)
    colors = np.asarray(cloud.colors, dtype=np.float64) if cloud.has_colors() else None
    return pts, colors
