"""A registered, undistorted COLMAP model and its images → a plain rmvsnet scene.

:func:`colmap_to_scene` writes ``images/``, ``cams/``, ``pair.txt`` and ``views.json`` (pixel
convention: :mod:`rmvsnet.data.colmap`).

Convention (view order):
    Images are matched by COLMAP image id and name, never by folder order. Output view ``v`` is the
    v-th registered image in sorted order of its COLMAP *name*; ``views.json`` records
    ``{v: {"name", "colmap_image_id", "camera_id"}}``.

Depth range per view: the camera-space z of the sparse points the image observes, sorted;
``d_lo = z[⌊0.01·n⌋]``, ``d_hi = z[⌊0.99·n⌋]`` (as COLMAP's own ``ComputeDepthRanges``), then widened
in inverse depth, where the planes are spaced, by ``depth_margin`` times the inverse range on each
side: with ``s = 1/d_lo − 1/d_hi``, ``d_min = 1 / (1/d_lo + m·s)`` and
``d_max = 1 / max(1/d_hi − m·s, 1/(2·d_hi))`` (at most twice the far percentile). The inverse range,
and so D, grows by ``1 + 2m`` (unless the far limit applies). Sparse points under-sample far, grazing
surfaces. Measured on a rendered 8-view ring (640×480, `rmvsnet sfm`): m = 0.25 kept ≥ 99.2 % of every
view's ground-truth depths with D ≈ 390–440; the same margin taken in depth (0.25 of d_hi − d_lo)
kept only 98.2 % with the same D; COLMAP's and colmap2mvsnet's stretch (×0.75, ×1.25 in depth) kept
100 % but needed D ≈ 490–520.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from rmvsnet.data.colmap import COLMAP_PIXEL_OFFSET, model_file, pinhole_intrinsics, read_model
from rmvsnet.data.io import CamFile, atomic_path, read_image, write_cam, write_image, write_pair, write_text
from rmvsnet.data.photos import list_images
from rmvsnet.errors import InputError
from rmvsnet.geometry import intrinsics_scale, num_depth_from_resolution, select_source_views, view_selection_scores

__all__ = ["DEPTH_MARGIN", "ConversionReport", "ConvertedView", "colmap_to_scene"]

logger = logging.getLogger(__name__)

DEPTH_PERCENTILES = (1.0, 99.0)  # of the sparse points' z per view (colmap2mvsnet, COLMAP)
DEPTH_MARGIN = 0.25  # fraction of the inverse-depth range added on each side
FAR_LIMIT = 2.0  # d_max is at most this times the far percentile
MIN_POINTS_PER_VIEW = 2  # fewer observed points give no depth range
SCORE_CHUNK_ELEMENTS = 1 << 22  # bounds the (V, points, 3) temporaries of the view scores
NETWORK_OUTPUT_SCALE = 0.25  # the network's depth maps are at 1/4 of the image (rmvsnet.pipeline.depth)


@dataclass
class ConvertedView:
    """One converted view: its scene index, COLMAP identity, depth range and source count."""

    view: int
    name: str
    colmap_image_id: int
    camera_id: int
    num_points: int
    depth_min: float
    depth_max: float
    num_depth: int
    num_sources: int


@dataclass
class ConversionReport:
    """What :func:`colmap_to_scene` did. ``unregistered``: image files not registered in the model
    (skipped); ``skipped``: registered images that could not be used, with the reason."""

    out_dir: Path
    model_dir: Path
    views: list[ConvertedView]
    unregistered: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    depth_margin: float = DEPTH_MARGIN

    def summary(self) -> str:
        lines = [f"{len(self.views)} views written to {self.out_dir} (model {self.model_dir})"]
        if self.views:
            d = [v.num_depth for v in self.views]
            lines.append(f"depth planes per view: {min(d)}..{max(d)}; depth range "
                         f"{min(v.depth_min for v in self.views):.4g}..{max(v.depth_max for v in self.views):.4g} "
                         f"(1-99 % of the sparse points' z, widened by {self.depth_margin:g} of the inverse range)")
        if self.unregistered:
            lines.append(f"skipped {len(self.unregistered)} image(s) not registered in the model: "
                         + ", ".join(self.unregistered[:10]) + (" ..." if len(self.unregistered) > 10 else ""))
        for name, why in self.skipped.items():
            lines.append(f"skipped {name}: {why}")
        lonely = [v.name for v in self.views if v.num_sources == 0]
        if lonely:
            lines.append(f"{len(lonely)} view(s) share no points with any other view: {', '.join(lonely[:10])}")
        return "\n".join(lines)


def _depth_range(z: np.ndarray, margin: float, percentiles: tuple[float, float]) -> tuple[float, float]:
    z = np.sort(z)
    n = len(z)
    lo = z[min(n - 1, int(math.floor(n * percentiles[0] / 100)))]
    hi = z[min(n - 1, int(math.floor(n * percentiles[1] / 100)))]
    span = 1 / lo - 1 / hi
    if span <= 0:  # all points at one depth: still give the sweep some room
        span = 1 / hi
    return float(1 / (1 / lo + margin * span)), float(1 / max(1 / hi - margin * span, 1 / (FAR_LIMIT * hi)))


def _pair_scores(points: np.ndarray, centers: np.ndarray, visible: np.ndarray, theta0: float, sigma1: float,
                 sigma2: float) -> torch.Tensor:
    """:func:`view_selection_scores` summed over chunks of points (the score is a sum over points)."""
    V = centers.shape[0]
    scores = torch.zeros(V, V, dtype=torch.float64)
    c = torch.from_numpy(centers).double()
    step = max(1, SCORE_CHUNK_ELEMENTS // max(1, 3 * V))
    for s in range(0, points.shape[0], step):
        scores += view_selection_scores(torch.from_numpy(points[s : s + step]).double(), c,
                                        torch.from_numpy(visible[:, s : s + step]), theta0, sigma1, sigma2)
    return scores


def _copy_image(src: Path, dst_stem: Path) -> Path:
    """Copy a PNG/JPEG as is (``.jpeg`` becomes ``.jpg``); convert anything else to PNG."""
    suf = src.suffix.lower()
    if suf in (".png", ".jpg", ".jpeg"):
        dst = dst_stem.with_suffix(".png" if suf == ".png" else ".jpg")
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)
    else:
        dst = dst_stem.with_suffix(".png")
        write_image(dst, read_image(src))
    return dst


def colmap_to_scene(
    sparse_dir: str | os.PathLike,
    images_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    num_depth: int | None = None,
    num_sources: int = 10,
    depth_margin: float = DEPTH_MARGIN,
    theta0: float = 5.0,
    sigma1: float = 1.0,
    sigma2: float = 10.0,
    depth_percentiles: tuple[float, float] = DEPTH_PERCENTILES,
    resolution_scale: float = NETWORK_OUTPUT_SCALE,
) -> ConversionReport:
    """Convert an undistorted COLMAP model and its images into a plain rmvsnet scene.

    Writes ``out_dir/images/{v:08d}.png|jpg`` (PNG/JPEG copied as is), ``cams/{v:08d}_cam.txt``
    (world→camera extrinsic from ``cam_from_world``, K at the image's resolution in rmvsnet's pixel
    convention, ``DEPTH_MIN DEPTH_INTERVAL DEPTH_NUM DEPTH_MAX``), ``pair.txt`` and ``views.json``.
    See the module docstring for the view order, pixel convention and depth range.

    Args:
        sparse_dir: COLMAP model folder (``cameras``, ``images``, ``points3D`` as .bin or .txt; a
            folder with a single model ``0/`` inside also works).
        images_dir: the images the model was built from (``image.name`` is relative to it).
        out_dir: scene folder to write.
        num_depth: depth planes D for every view; default: from each view's resolution
            (:func:`rmvsnet.geometry.num_depth_from_resolution`) at ``resolution_scale`` times the
            image size, by default the network's output (1/4), as ``rmvsnet depth --auto-depth``.
        num_sources: source views kept per view in ``pair.txt``.
        depth_margin: widening of each view's depth range, as a fraction of its inverse-depth range
            per side (D grows by ``1 + 2·depth_margin``).
        theta0, sigma1, sigma2: view-selection score parameters (degrees; MVSNet's 5, 1, 10).
        depth_percentiles: percentiles of the sparse points' z giving the range before the margin.

    Returns:
        A :class:`ConversionReport`. Images present in ``images_dir`` but not registered are
        skipped, listed in the report and logged as a warning.
    """
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    if num_depth is not None and num_depth < 2:
        raise InputError(f"--num-depth must be at least 2, got {num_depth}")
    if num_sources < 1:
        raise InputError(f"--num-sources must be at least 1, got {num_sources}")
    if depth_margin < 0:
        raise InputError(f"depth margin must be >= 0, got {depth_margin}")
    rec, model_dir = read_model(sparse_dir)
    if not images_dir.is_dir():
        raise InputError("images folder not found; expected the folder the COLMAP model's image names refer to",
                         images_dir)
    cameras_file = model_file(model_dir, "cameras")

    registered = {iid: rec.images[iid] for iid in rec.reg_image_ids()}
    if not registered:
        raise InputError("the model has no registered images", model_file(model_dir, "images"))
    reg_names = {im.name for im in registered.values()}
    unregistered = [n for n in list_images(images_dir) if n not in reg_names]

    # check every registered image before writing anything
    order = sorted(registered, key=lambda iid: (registered[iid].name, iid))
    Ks, Es, files = {}, {}, {}
    for iid in order:
        im = registered[iid]
        cam = rec.cameras[im.camera_id]
        K = pinhole_intrinsics(cam, cameras_file, im.name).copy()
        K[0, 2] -= COLMAP_PIXEL_OFFSET
        K[1, 2] -= COLMAP_PIXEL_OFFSET
        path = images_dir / im.name
        if not path.is_file():
            raise InputError(f"image {im.name!r} (COLMAP image id {iid}) is registered in the model but missing on "
                             f"disk; pass the images folder the model was built from", path)
        try:
            with Image.open(path) as pil:
                size = pil.size
        except Exception as e:  # PIL raises many types for broken files
            raise InputError(f"unreadable image ({e.__class__.__name__})", path) from None
        if size != (cam.width, cam.height):
            raise InputError(f"image is {size[0]}x{size[1]} but its COLMAP camera {cam.camera_id} is "
                             f"{cam.width}x{cam.height}; pass the images the model was built from (the "
                             "undistorted ones for an undistorted model)", path)
        E = np.eye(4)
        E[:3] = np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
        Ks[iid], Es[iid], files[iid] = K, E, path

    # sparse points and their tracks (observations by registered images)
    col = {iid: i for i, iid in enumerate(order)}
    xyz, tracks = [], []
    for p in rec.points3D.values():
        ids = {col[e.image_id] for e in p.track.elements if e.image_id in col}
        if ids:
            xyz.append(p.xyz)
            tracks.append(ids)
    points = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    visible = np.zeros((len(order), len(points)), dtype=bool)
    for j, ids in enumerate(tracks):
        visible[list(ids), j] = True

    skipped: dict[str, str] = {}
    ranges: dict[int, tuple[float, float, int]] = {}
    for iid in order:
        i = col[iid]
        E = Es[iid]
        z = points[visible[i]] @ E[2, :3] + E[2, 3]
        z = z[z > 0]
        if len(z) < MIN_POINTS_PER_VIEW:
            skipped[registered[iid].name] = (f"observes {len(z)} triangulated point(s) in front of the camera; "
                                             "cannot derive a depth range")
            continue
        ranges[iid] = (*_depth_range(z, depth_margin, depth_percentiles), len(z))
    kept = [iid for iid in order if iid in ranges]
    for name, why in skipped.items():
        logger.warning("skipping %s: %s", name, why)
    if not kept:
        raise InputError("no registered image observes enough triangulated points for a depth range",
                         model_file(model_dir, "points3D"))
    if unregistered:
        logger.warning("skipping %d image(s) in %s that the COLMAP model does not register: %s", len(unregistered),
                       images_dir, ", ".join(unregistered[:10]) + (" ..." if len(unregistered) > 10 else ""))

    rows = [col[iid] for iid in kept]
    vis = visible[rows]
    shared = vis.sum(0) >= 2
    K_t = torch.from_numpy(np.stack([Ks[iid] for iid in kept]))
    E_t = torch.from_numpy(np.stack([Es[iid] for iid in kept]))
    dmin = torch.tensor([ranges[iid][0] for iid in kept], dtype=torch.float64)
    dmax = torch.tensor([ranges[iid][1] for iid in kept], dtype=torch.float64)
    if num_depth is None:
        D = num_depth_from_resolution(intrinsics_scale(K_t, resolution_scale), E_t, dmin, dmax).tolist()
    else:
        D = [int(num_depth)] * len(kept)
    centers = np.stack([-Es[iid][:3, :3].T @ Es[iid][:3, 3] for iid in kept])
    scores = _pair_scores(points[shared], centers, vis[:, shared], theta0, sigma1, sigma2)
    sources = select_source_views(scores, num_sources)

    views, meta = [], {}
    for v, iid in enumerate(kept):
        im = registered[iid]
        _copy_image(files[iid], out_dir / "images" / f"{v:08d}")
        lo, hi, n = ranges[iid]
        write_cam(out_dir / "cams" / f"{v:08d}_cam.txt",
                  CamFile(Es[iid], Ks[iid], lo, (hi - lo) / (D[v] - 1), D[v], hi))
        meta[str(v)] = {"name": im.name, "colmap_image_id": int(iid), "camera_id": int(im.camera_id)}
        views.append(ConvertedView(v, im.name, int(iid), int(im.camera_id), n, lo, hi, D[v], len(sources[v])))
    write_pair(out_dir / "pair.txt", dict(enumerate(sources)))
    write_text(out_dir / "views.json", json.dumps(meta, indent=2) + "\n")
    return ConversionReport(out_dir, model_dir, views, unregistered, skipped, depth_margin)
