"""Custom data through COLMAP: sparse model → MVSNet scene, photos → scene (SfM), depth maps → COLMAP.

* :func:`colmap_to_scene` converts a registered, undistorted COLMAP model (binary or text) and its
  images into the plain scene layout (``images/``, ``cams/``, ``pair.txt``, plus ``views.json``).
* :func:`run_sfm` runs pycolmap's CPU pipeline (SIFT extraction, exhaustive matching, incremental
  mapping, undistortion to pinhole) on a folder of photos and converts the result.
* :func:`export_colmap_dense` writes rmvsnet depth maps as a COLMAP dense workspace, so that
  COLMAP's fusion and meshing can take over (``pycolmap.stereo_fusion`` runs on the CPU).
* :func:`read_colmap_array` / :func:`write_colmap_array`: COLMAP's ``.bin`` depth/normal map format.

Convention (pixel centres):
    COLMAP's sparse models put the centre of the top-left pixel at (0.5, 0.5); rmvsnet puts it at
    (0, 0) (:mod:`rmvsnet.geometry.cameras`). Importing therefore subtracts 0.5 from the principal
    point. COLMAP's *dense* code (patch match, ``fusion.cc``) instead back-projects depth-map pixel
    (row, col) through the model's K at integer (col, row), i.e. it reads K with centres at
    integers. :func:`export_colmap_dense` writes the cameras for those dense tools, so their K is
    rmvsnet's K at the depth maps' resolution, unshifted.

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

import contextlib
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from rmvsnet.data.io import (
    CamFile,
    atomic_path,
    read_cam,
    read_image,
    read_pfm,
    write_cam,
    write_image,
    write_pair,
    write_text,
)
from rmvsnet.data.scene import Scene
from rmvsnet.errors import InputError
from rmvsnet.geometry import intrinsics_scale, num_depth_from_resolution, select_source_views, view_selection_scores

__all__ = [
    "ConversionReport",
    "ConvertedView",
    "ExportReport",
    "SfmReport",
    "colmap_to_scene",
    "export_colmap_dense",
    "read_colmap_array",
    "read_model",
    "run_sfm",
    "write_colmap_array",
    "write_upright_photo",
]

logger = logging.getLogger(__name__)

DEPTH_PERCENTILES = (1.0, 99.0)  # of the sparse points' z per view (colmap2mvsnet, COLMAP)
DEPTH_MARGIN = 0.25  # fraction of the inverse-depth range added on each side
FAR_LIMIT = 2.0  # d_max is at most this times the far percentile
COLMAP_PIXEL_OFFSET = 0.5  # COLMAP sparse models: centre of the top-left pixel at (0.5, 0.5)
MIN_POINTS_PER_VIEW = 2  # fewer observed points give no depth range
IMAGE_FILE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
MODEL_FILES = ("cameras", "images", "points3D")
SCORE_CHUNK_ELEMENTS = 1 << 22  # bounds the (V, points, 3) temporaries of the view scores
TRACK_DEPTH_TOLERANCE = 0.01  # export: relative depth agreement for a depth sample to join a track
NORMAL_EDGE_RATIO = 3.0  # export normals: neighbouring depth steps this uneven mark an edge
SFM_MARKER = ".rmvsnet-sfm"  # marks a work folder that run_sfm may overwrite
EXIF_ORIENTATION = 0x0112  # EXIF tag: how to turn the stored pixels upright (1 = already upright)
NETWORK_OUTPUT_SCALE = 0.25  # the network's depth maps are at 1/4 of the image (rmvsnet.pipeline.depth)
NETWORK_MULTIPLE = 4  # images are cropped to a multiple of this before the network (Scene.load_view)


# ============================================================================ COLMAP array files


def write_colmap_array(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write a COLMAP dense array (``stereo/depth_maps/*.bin``, ``stereo/normal_maps/*.bin``).

    Layout (COLMAP ``mvs/mat.cc``): the text header ``W&H&C&``, then W·H·C float32 little-endian
    values, element (row, col, channel) at index ``channel·W·H + row·W + col`` (channel-major,
    then row-major).

    Args:
        array: (H, W) or (H, W, C) numbers; stored as float32.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "d.bin"
        >>> write_colmap_array(p, np.arange(6, dtype=np.float32).reshape(2, 3))
        >>> p.read_bytes()[:6], read_colmap_array(p).tolist()
        (b'3&2&1&', [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]])
    """
    a = np.asarray(array)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or 0 in a.shape:
        raise ValueError(f"COLMAP arrays are (H, W) or (H, W, C) and non-empty, got {np.shape(array)}")
    h, w, c = a.shape
    body = np.ascontiguousarray(np.transpose(a, (2, 0, 1)), dtype="<f4").tobytes()
    with atomic_path(path) as tmp:
        tmp.write_bytes(f"{w}&{h}&{c}&".encode() + body)


def read_colmap_array(path: str | os.PathLike) -> np.ndarray:
    """Read a COLMAP dense array (inverse of :func:`write_colmap_array`).

    Returns:
        (H, W) float32 for one channel, else (H, W, C).
    """
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError("file not found; expected a COLMAP depth/normal map (.bin)", path) from None
    except OSError as e:
        raise InputError(f"cannot read ({e.__class__.__name__}); expected a COLMAP .bin array", path) from None
    dims, pos = [], 0
    for _ in range(3):
        end = raw.find(b"&", pos, pos + 32)
        if end < 0:
            raise InputError("bad header; expected 'WIDTH&HEIGHT&CHANNELS&' followed by float32 data", path)
        try:
            dims.append(int(raw[pos:end].strip()))
        except ValueError:
            raise InputError(f"bad header value {raw[pos:end][:20]!r}; expected an integer", path) from None
        pos = end + 1
    w, h, c = dims
    if min(dims) <= 0:
        raise InputError(f"bad size {w}x{h}x{c}; expected positive width, height and channels", path)
    need = w * h * c * 4
    if len(raw) - pos != need:
        raise InputError(f"{len(raw) - pos} data bytes, expected {need} for {w}x{h}x{c} float32", path)
    a = np.frombuffer(raw, dtype="<f4", offset=pos).reshape(c, h, w).transpose(1, 2, 0).astype(np.float32)
    return a[..., 0].copy() if c == 1 else np.ascontiguousarray(a)


# ============================================================================ reading models


def _has_model(folder: Path) -> bool:
    return all((folder / f"{n}.bin").exists() or (folder / f"{n}.txt").exists() for n in MODEL_FILES)


def _find_model_dir(sparse_dir: Path) -> Path:
    """The folder holding the model files; descends into COLMAP's ``sparse/0`` when it is the only model."""
    if not sparse_dir.is_dir():
        raise InputError("COLMAP sparse folder not found; expected a folder with cameras, images and "
                         "points3D (.bin or .txt)", sparse_dir)
    if _has_model(sparse_dir):
        return sparse_dir
    subs = sorted(p for p in sparse_dir.iterdir() if p.is_dir() and _has_model(p))
    if len(subs) == 1:
        logger.info("using the COLMAP model in %s", subs[0])
        return subs[0]
    if len(subs) > 1:
        raise InputError(f"holds {len(subs)} COLMAP models ({', '.join(p.name for p in subs)}); pass one of "
                         "them (COLMAP's largest is usually 0)", sparse_dir)
    present = [n for n in MODEL_FILES if (sparse_dir / f"{n}.bin").exists() or (sparse_dir / f"{n}.txt").exists()]
    missing = [f"{n}.bin/.txt" for n in MODEL_FILES if n not in present]
    raise InputError(f"no COLMAP model here: missing {', '.join(missing)}", sparse_dir)


def read_model(sparse_dir: str | os.PathLike):
    """Read a COLMAP model (binary or text; ``sparse/`` with a single ``0/`` inside is accepted).

    Returns:
        (pycolmap.Reconstruction, the folder it was read from).
    """
    import pycolmap

    folder = _find_model_dir(Path(sparse_dir))
    rec = pycolmap.Reconstruction()
    try:
        rec.read(str(folder))
    except Exception as e:  # pycolmap raises ValueError/RuntimeError with COLMAP's check message
        raise InputError(f"unreadable COLMAP model ({str(e).strip()[:200]}); expected cameras, images and "
                         "points3D written by COLMAP", folder) from None
    return rec, folder


def _model_file(folder: Path, name: str) -> Path:
    b = folder / f"{name}.bin"
    return b if b.exists() else folder / f"{name}.txt"


def _pinhole_K(camera, cameras_file: Path, image_name: str) -> np.ndarray:
    """K (COLMAP pixel convention) of a pinhole camera; InputError for anything with distortion."""
    extra = np.asarray(camera.params)[list(camera.extra_params_idxs())]
    if not camera.is_perspective_pinhole() or np.any(extra != 0):
        detail = f" with distortion {camera.params_info} = {np.asarray(camera.params).tolist()}" if extra.size else ""
        raise InputError(
            f"camera {camera.camera_id} (image {image_name}) uses the {camera.model_name} model{detail}; rmvsnet "
            "needs undistorted pinhole images (PINHOLE / SIMPLE_PINHOLE): undistort first (`rmvsnet sfm` does it, "
            "or pycolmap.undistort_images / `colmap image_undistorter`) and convert the undistorted model",
            cameras_file)
    K = np.asarray(camera.calibration_matrix(), dtype=np.float64)
    # independent check that the model really projects like K (guards against exotic models)
    xs = np.array([[0.1, -0.2, 1.0], [-0.3, 0.25, 2.0], [0.0, 0.0, 1.0]])
    proj = np.asarray(camera.img_from_cam(xs, check_cheirality=False))
    if not np.allclose(proj, (xs @ K.T)[:, :2] / xs[:, 2:], atol=1e-6):
        raise InputError(f"camera {camera.camera_id} ({camera.model_name}) does not project like a pinhole; "
                         "undistort first", cameras_file)
    return K


# ============================================================================ conversion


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


def _list_images(images_dir: Path) -> list[str]:
    """Image files under ``images_dir`` (recursively) as COLMAP-style relative posix names."""
    out = []
    for p in images_dir.rglob("*"):
        rel = p.relative_to(images_dir)
        if p.is_file() and p.suffix.lower() in IMAGE_FILE_SUFFIXES and not any(s.startswith(".") for s in rel.parts):
            out.append(rel.as_posix())
    return sorted(out)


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
    cameras_file = _model_file(model_dir, "cameras")

    registered = {iid: rec.images[iid] for iid in rec.reg_image_ids()}
    if not registered:
        raise InputError("the model has no registered images", _model_file(model_dir, "images"))
    reg_names = {im.name for im in registered.values()}
    unregistered = [n for n in _list_images(images_dir) if n not in reg_names]

    # check every registered image before writing anything
    order = sorted(registered, key=lambda iid: (registered[iid].name, iid))
    Ks, Es, files = {}, {}, {}
    for iid in order:
        im = registered[iid]
        cam = rec.cameras[im.camera_id]
        K = _pinhole_K(cam, cameras_file, im.name).copy()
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
                         _model_file(model_dir, "points3D"))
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


# ============================================================================ structure from motion


@dataclass
class SfmReport:
    """What :func:`run_sfm` did: the model used, registration counts, timings, and the conversion."""

    work_dir: Path
    model_dir: Path
    num_images: int
    num_registered: int
    num_models: int
    reprojection_error: float
    seconds: dict[str, float]
    conversion: ConversionReport
    unregistered: list[str] = field(default_factory=list)

    def summary(self) -> str:
        t = ", ".join(f"{k} {v:.1f} s" for k, v in self.seconds.items())
        lines = [f"SfM registered {self.num_registered}/{self.num_images} images in {self.num_models} model(s) "
                 f"(mean reprojection error {self.reprojection_error:.3f} px; {t})"]
        if self.unregistered:
            lines.append(f"not registered (left out): {', '.join(self.unregistered[:10])}"
                         + (" ..." if len(self.unregistered) > 10 else ""))
        return "\n".join(lines + [self.conversion.summary()])


@contextlib.contextmanager
def _colmap_log(verbose: bool) -> Iterator[None]:
    """COLMAP logs through glog: keep it to errors unless ``verbose``."""
    import pycolmap

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = old if verbose else max(old, int(pycolmap.logging.Level.ERROR.value))
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def _exif_orientation(path: Path) -> int:
    """The photo's EXIF orientation tag (1, upright, when absent or unreadable)."""
    try:
        with Image.open(path) as im:
            return int(im.getexif().get(EXIF_ORIENTATION, 1))
    except Exception:  # PIL raises many types for broken files or EXIF blocks; COLMAP reports unreadable photos
        return 1


def write_upright_photo(src: str | os.PathLike, dst: str | os.PathLike, quality: int = 95) -> bool:
    """Write ``src`` to ``dst`` with its EXIF orientation applied to the pixels (atomically).

    Cameras often store pixels as the sensor read them and put the turn in the EXIF orientation tag;
    viewers apply it, COLMAP does not. A photo with a tag other than 1 is transposed
    (``PIL.ImageOps.exif_transpose``) and re-encoded in ``dst``'s format (JPEG at ``quality``); the
    tag is dropped. Any other photo is copied byte for byte.

    Returns:
        True when the pixels were turned.
    """
    from PIL import ImageOps

    src, dst = Path(src), Path(dst)
    if _exif_orientation(src) == 1:
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)
        return False
    try:
        with Image.open(src) as im:
            up = ImageOps.exif_transpose(im)
            up.load()
    except Exception as e:  # PIL raises many types for broken files
        raise InputError(f"unreadable photo ({e.__class__.__name__}); expected PNG/JPEG/TIFF/BMP", src) from None
    fmt = Image.registered_extensions().get(dst.suffix.lower(), "PNG")
    if fmt == "JPEG" and up.mode not in ("RGB", "L"):
        up = up.convert("RGB")
    up.info.pop("exif", None)
    with atomic_path(dst) as tmp:
        up.save(tmp, format=fmt, **({"quality": quality} if fmt == "JPEG" else {}))
    return True


def _upright_photos(images_dir: Path, names: list[str], staging: Path) -> Path:
    """The folder COLMAP should read: ``images_dir`` when every photo is stored upright, else
    ``staging`` holding all photos under the same names, the EXIF-rotated ones turned upright (the
    others hard-linked where the file system allows, else copied)."""
    tags = {n: _exif_orientation(images_dir / n) for n in names}
    if all(t == 1 for t in tags.values()):
        return images_dir
    turned = []
    for n, t in tags.items():
        src, dst = images_dir / n, staging / n
        if t == 1:
            dst.parent.mkdir(parents=True, exist_ok=True)
            with contextlib.suppress(OSError):
                os.link(src, dst)
                continue
        if write_upright_photo(src, dst):
            turned.append(n)
    logger.info("applied the EXIF orientation of %d photo(s): %s", len(turned), ", ".join(turned[:10]))
    return staging


def run_sfm(
    images_dir: str | os.PathLike,
    work_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    camera_model: str = "SIMPLE_RADIAL",
    single_camera: bool = True,
    max_image_size: int = 3200,
    num_depth: int | None = None,
    num_sources: int = 10,
    depth_margin: float = DEPTH_MARGIN,
    verbose: bool = False,
    progress: Callable[[str], None] | None = None,
    seed: int = 0,
) -> SfmReport:
    """Photos → rmvsnet scene with pycolmap on the CPU.

    Stages: SIFT feature extraction, exhaustive matching, incremental mapping (the model with the
    most registered images is kept), undistortion to pinhole (``pycolmap.undistort_images``), then
    :func:`colmap_to_scene`. COLMAP's files stay in ``work_dir`` (``database.db``, ``sparse/``,
    ``undistorted/``; ``upright/``, photos turned by their EXIF orientation, which COLMAP ignores,
    when any has one) for users who continue in COLMAP; ``work_dir`` must be new, empty or one an
    earlier run wrote (its contents are replaced). Photos SfM cannot register are left out, listed
    in the report and logged as a warning.

    Args:
        images_dir: folder of photos (sub-folders allowed).
        work_dir: folder for COLMAP's files. out_dir: scene folder to write.
        camera_model: COLMAP model estimated during SfM (undistortion makes it pinhole afterwards).
        single_camera: all photos share one camera (one device, fixed zoom); else one per image.
        max_image_size: feature extraction downsizes larger images to this.
        num_depth, num_sources, depth_margin: passed to :func:`colmap_to_scene`.
        verbose: show COLMAP's own log. progress: called with one line per stage.
        seed: COLMAP's random seed (RANSAC), for repeatable runs.
    """
    import pycolmap

    images_dir, work_dir = Path(images_dir), Path(work_dir)
    say = progress or logger.info
    if not images_dir.is_dir():
        raise InputError("images folder not found; expected a folder of photos", images_dir)
    names = _list_images(images_dir)
    if len(names) < 2:
        raise InputError(f"found {len(names)} image(s); structure from motion needs at least 2 overlapping photos "
                         f"({'/'.join(IMAGE_FILE_SUFFIXES)})", images_dir)
    try:
        pycolmap.CameraModelId.__members__[camera_model]
    except KeyError:
        raise InputError(f"unknown COLMAP camera model {camera_model!r}; choose one of "
                         f"{', '.join(m for m in pycolmap.CameraModelId.__members__ if m != 'INVALID')}") from None
    marker = work_dir / SFM_MARKER
    if work_dir.is_dir() and any(work_dir.iterdir()) and not marker.exists():
        raise InputError("work folder exists and was not made by rmvsnet sfm; its database.db, sparse/ and "
                         "undistorted/ would be replaced: pass an empty or new folder", work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    write_text(marker, "folder written by rmvsnet sfm; re-runs replace its contents\n")
    db = work_dir / "database.db"
    if db.exists():  # a stale database would mix old features with new images
        db.unlink()
    sparse_root = work_dir / "sparse"
    undist = work_dir / "undistorted"
    upright = work_dir / "upright"
    for d in (sparse_root, undist, upright):
        if d.exists():
            shutil.rmtree(d)
    sparse_root.mkdir(parents=True)
    colmap_images = _upright_photos(images_dir, names, upright)  # COLMAP ignores EXIF orientation
    seconds: dict[str, float] = {}
    cpu = pycolmap.Device.cpu
    pycolmap.set_random_seed(seed)

    def stage(key: str, text: str, fn):
        say(f"{text} ...")
        t0 = time.perf_counter()
        out = fn()
        seconds[key] = time.perf_counter() - t0
        return out

    with _colmap_log(verbose):
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera_model
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.max_image_size = max_image_size
        extraction.use_gpu = False
        mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.PER_IMAGE
        stage("features", f"[1/5] extracting SIFT features from {len(names)} images",
              lambda: pycolmap.extract_features(db, colmap_images, image_names=names, camera_mode=mode,
                                                reader_options=reader, extraction_options=extraction, device=cpu))
        matching = pycolmap.FeatureMatchingOptions()
        matching.use_gpu = False
        stage("matching", f"[2/5] matching all {len(names) * (len(names) - 1) // 2} image pairs",
              lambda: pycolmap.match_exhaustive(db, matching_options=matching, device=cpu))
        mapping = pycolmap.IncrementalPipelineOptions()
        mapping.random_seed = seed
        models = stage("mapping", "[3/5] incremental mapping",
                       lambda: pycolmap.incremental_mapping(db, colmap_images, sparse_root, options=mapping))
        if not models:
            raise InputError("structure from motion registered no images: the photos may not overlap, may be "
                             "too few or too textureless (run with --verbose for COLMAP's log)", images_dir)
        best = max(models, key=lambda k: models[k].num_reg_images())
        rec = models[best]
        if len(models) > 1:
            logger.warning("SfM split the photos into %d models; keeping model %s with %d of %d images",
                           len(models), best, rec.num_reg_images(), len(names))
        model_dir = sparse_root / str(best)
        unregistered = sorted(set(names) - {im.name for im in rec.images.values() if im.has_pose})
        if unregistered:
            logger.warning("SfM could not register %d of %d photos; left out: %s", len(unregistered), len(names),
                           ", ".join(unregistered[:10]) + (" ..." if len(unregistered) > 10 else ""))
        stage("undistortion", "[4/5] undistorting to pinhole",
              lambda: pycolmap.undistort_images(undist, model_dir, colmap_images))
    conversion = stage("conversion", "[5/5] writing the scene",
                       lambda: colmap_to_scene(undist / "sparse", undist / "images", out_dir, num_depth=num_depth,
                                               num_sources=num_sources, depth_margin=depth_margin))
    return SfmReport(work_dir, model_dir, len(names), rec.num_reg_images(), len(models),
                     float(rec.compute_mean_reprojection_error()), seconds, conversion, unregistered)


# ============================================================================ export


@dataclass
class ExportReport:
    """What :func:`export_colmap_dense` wrote."""

    out_dir: Path
    names: list[str]
    depth_files: list[Path]
    size: dict[str, tuple[int, int]]
    num_points: int
    missing: list[int] = field(default_factory=list)

    def summary(self) -> str:
        s = (f"COLMAP dense workspace with {len(self.names)} depth maps in {self.out_dir} "
             f"({self.num_points} sparse points for view overlap)")
        if self.missing:
            s += f"\nno depth map for view(s) {self.missing[:20]}: left out"
        return s + (f"\nnext: `colmap stereo_fusion --workspace_path {self.out_dir} --output_path fused.ply` or, "
                    f"in Python, pycolmap.stereo_fusion('fused.ply', '{self.out_dir}', output_type='PLY')")


def _depth_grid(W: int, H: int, Wd: int, Hd: int) -> tuple[float, float]:
    """Scale factors from a (H, W) image to a (Hd, Wd) depth map computed from it.

    A map ``n`` times smaller (integer n) is taken as the network's output on the top-left crop to a
    multiple of 4 (Scene.load_view), i.e. exactly 1/n; any other size as a resize of the whole image.
    """
    n = round(W / Wd)
    if n >= 1 and 0 <= W - n * Wd < NETWORK_MULTIPLE * n and 0 <= H - n * Hd < NETWORK_MULTIPLE * n:
        return 1.0 / n, 1.0 / n
    return Wd / W, Hd / H


def _scaled_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    return intrinsics_scale(torch.from_numpy(np.asarray(K, dtype=np.float64)), sx, sy).numpy()


def _pfm_size(path: Path) -> tuple[int, int] | None:
    """(W, H) from a PFM header, None when unreadable."""
    try:
        with open(path, "rb") as f:
            f.readline()
            w, h = (int(x) for x in f.readline().split())
        return w, h
    except (OSError, ValueError):
        return None


def _normals_from_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame unit normals facing the camera; 0 where the depth is 0.

    Tangents are central differences where both neighbours are valid and neither step is more than
    ``NORMAL_EDGE_RATIO`` times the other in depth; otherwise the valid one-sided difference closer
    in depth (normals do not bridge depth edges). With no valid neighbour the normal faces the ray.
    """
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    P = rays * depth[..., None]
    valid = depth > 0

    def tangent(axis: int) -> tuple[np.ndarray, np.ndarray]:
        lo = (slice(None), slice(0, -1)) if axis == 1 else (slice(0, -1), slice(None))
        hi = (slice(None), slice(1, None)) if axis == 1 else (slice(1, None), slice(None))
        fwd, bwd = np.zeros_like(P), np.zeros_like(P)
        okf, okb = np.zeros_like(valid), np.zeros_like(valid)
        fwd[lo] = bwd[hi] = P[hi] - P[lo]
        okf[lo] = okb[hi] = valid[lo] & valid[hi]
        zf, zb = np.abs(fwd[..., 2]), np.abs(bwd[..., 2])
        smooth = okf & okb & (np.maximum(zf, zb) <= NORMAL_EDGE_RATIO * np.minimum(zf, zb) + 1e-12)
        use_f = okf & (~okb | (zf <= zb))
        t = np.where(use_f[..., None], fwd, bwd)
        return np.where(smooth[..., None], (fwd + bwd) / 2, t), okf | okb

    tx, okx = tangent(1)
    ty, oky = tangent(0)
    n = np.where((valid & okx & oky)[..., None], np.cross(tx, ty), -rays)
    n = np.where((n * rays).sum(-1, keepdims=True) > 0, -n, n)  # face the camera
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return np.where(valid[..., None], n, 0).astype(np.float32)


def _resize_nearest(a: np.ndarray, H: int, W: int) -> np.ndarray:
    ys = np.clip(((np.arange(H) + 0.5) * a.shape[0] / H).astype(int), 0, a.shape[0] - 1)
    xs = np.clip(((np.arange(W) + 0.5) * a.shape[1] / W).astype(int), 0, a.shape[1] - 1)
    return a[ys][:, xs]


def _image_on_grid(path: Path, K_img: np.ndarray, K_d: np.ndarray, Wd: int, Hd: int) -> np.ndarray:
    """The image resampled (area average) onto the depth map's pixel grid, from the two intrinsics."""
    img = Image.open(path).convert("RGB")
    ax, ay = K_img[0, 0] / K_d[0, 0], K_img[1, 1] / K_d[1, 1]  # image pixels per depth pixel
    # depth-pixel edges -0.5 and Wd - 0.5 in image coordinates (centres at integers), then PIL's edge coordinates
    x0, y0 = (-0.5 - K_d[0, 2]) * ax + K_img[0, 2] + 0.5, (-0.5 - K_d[1, 2]) * ay + K_img[1, 2] + 0.5
    box = (x0, y0, x0 + Wd * ax, y0 + Hd * ay)
    if np.allclose(box, (0, 0, *img.size), atol=1e-6) and img.size == (Wd, Hd):
        return np.asarray(img)
    W, H = img.size
    pad = max(0, math.ceil(max(-box[0], -box[1], box[2] - W, box[3] - H)))
    if pad:  # the grid reaches past the image border (rounding in a resize): repeat the edge pixels
        img = Image.fromarray(np.pad(np.asarray(img), ((pad, pad), (pad, pad), (0, 0)), mode="edge"))
        box = tuple(b + pad for b in box)
    return np.asarray(img.resize((Wd, Hd), Image.BOX, box=box))


def _find_depth(depths_dir: Path, v: int, kinds: Sequence[str]) -> Path | None:
    for k in kinds:
        p = depths_dir / f"{v:08d}_{k}.pfm"
        if p.exists():
            return p
    return None


@dataclass
class _ExportView:
    view: int
    name: str
    image_id: int
    depth: np.ndarray  # (Hd, Wd), 0 = none
    K: np.ndarray  # at the depth resolution, rmvsnet convention
    E: np.ndarray
    image: np.ndarray  # (Hd, Wd, 3) uint8


def _depth_intrinsics(scene: Scene, v: int, depth_path: Path, depth: np.ndarray, run_cams: Path | None):
    """K at the depth map's resolution: from the depth run's ``cams/`` (K at the ``_init`` resolution,
    exact also after ``--scale``) when present, else from the scene camera and the size ratio."""
    view = scene.views[v]
    Hd, Wd = depth.shape
    K_img = view.cam.intrinsic * np.array([[view.intrinsic_scale] * 3] * 2 + [[1, 1, 1]])
    cam_path = None if run_cams is None else run_cams / f"{v:08d}_cam.txt"
    if cam_path is not None and cam_path.exists():
        K = read_cam(cam_path).intrinsic
        init = _pfm_size(depth_path.with_name(f"{v:08d}_init.pfm")) or (Wd, Hd)
        K = _scaled_K(K, Wd / init[0], Hd / init[1])
    else:
        with Image.open(view.image_path) as pil:
            W, H = pil.size
        K = _scaled_K(K_img, *_depth_grid(W, H, Wd, Hd))
    if not (0 < K[0, 2] < Wd and 0 < K[1, 2] < Hd):
        raise InputError(f"depth map is {Wd}x{Hd}, but its camera's principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) "
                         "lies outside it; the depth maps do not belong to this scene", depth_path)
    return K, K_img


def _overlap_points(views: list[_ExportView], per_view: int, rng: np.random.Generator):
    """Depth samples with the views whose depth maps agree (COLMAP's fusion ranks views by shared points).

    Returns:
        world points (P, 3) and per view the observations [(xy (2,), point index)].
    """
    world, obs = [], [[] for _ in views]
    for k, a in enumerate(views):
        vv, uu = np.nonzero(a.depth > 0)
        if len(vv) == 0:
            continue
        pick = rng.choice(len(vv), size=min(per_view, len(vv)), replace=False)
        vv, uu = vv[pick], uu[pick]
        d = a.depth[vv, uu].astype(np.float64)
        cam = np.stack([(uu - a.K[0, 2]) / a.K[0, 0] * d, (vv - a.K[1, 2]) / a.K[1, 1] * d, d], -1)
        X = (cam - a.E[:3, 3]) @ a.E[:3, :3]  # Rᵀ (x − t)
        seen = np.full((len(X), len(views)), False)
        xy = np.zeros((len(X), len(views), 2))
        seen[:, k], xy[:, k] = True, np.stack([uu, vv], -1)
        for k2, b in enumerate(views):
            if k2 == k:
                continue
            c = X @ b.E[:3, :3].T + b.E[:3, 3]
            z = c[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = np.stack([b.K[0, 0] * c[:, 0] / z + b.K[0, 2], b.K[1, 1] * c[:, 1] / z + b.K[1, 2]], -1)
            iu, iv = np.round(uv[:, 0]), np.round(uv[:, 1])
            inside = (z > 0) & (iu >= 0) & (iv >= 0) & (iu < b.depth.shape[1]) & (iv < b.depth.shape[0])
            dz = np.zeros_like(z)
            dz[inside] = b.depth[iv[inside].astype(int), iu[inside].astype(int)]
            seen[:, k2] = inside & (dz > 0) & (np.abs(dz - z) < TRACK_DEPTH_TOLERANCE * dz)
            xy[:, k2] = uv
        for p in np.nonzero(seen.sum(1) >= 2)[0]:
            for j in np.nonzero(seen[p])[0]:
                obs[j].append((xy[p, j], len(world)))
            world.append(X[p])
    return np.asarray(world).reshape(-1, 3), obs


def export_colmap_dense(
    scene_dir: str | os.PathLike,
    depths_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    depth_kinds: Sequence[str] = ("refined", "init"),
    min_probability: float | None = None,
    input_types: Sequence[str] = ("geometric",),
    points_per_view: int = 2000,
) -> ExportReport:
    """Write rmvsnet depth maps as a COLMAP dense workspace.

    Layout written (``OUT`` = ``out_dir``)::

        OUT/images/{name}                              the image at the depth map's resolution
        OUT/sparse/{cameras,images,points3D,...}.bin   one PINHOLE camera per view, poses, points
        OUT/stereo/depth_maps/{name}.geometric.bin     depth (0 = none), COLMAP array format
        OUT/stereo/normal_maps/{name}.geometric.bin    camera-frame normals (from the depth map)
        OUT/stereo/patch-match.cfg, fusion.cfg         image names (sources from pair.txt)

    Images and cameras are brought to the depth maps' resolution (COLMAP's fusion rescales K
    without the half-pixel term, so equal sizes keep it exact); K is written in the convention of
    COLMAP's dense code (module docstring). K at the depth resolution comes from the depth run's
    ``cams/`` beside ``depths/`` when present (exact after ``rmvsnet depth --scale``), else from the
    scene camera: a map n times smaller is the network's output on the crop to a multiple of 4.
    The sparse points are depth samples (``points_per_view`` per view) with tracks of the views
    whose depth maps agree within 1 %: COLMAP's fusion picks the views to compare by shared sparse
    points. Names and COLMAP image ids come from ``views.json`` when the scene has one (a scene
    from :func:`colmap_to_scene`), else from the scene's image files.

    Args:
        scene_dir: the scene the depth maps were computed for.
        depths_dir: folder with ``{v:08d}_{kind}.pfm`` (or its parent, holding ``depths/``).
        depth_kinds: which depth map to take per view, first found wins.
        min_probability: when given, zero the pixels whose ``{v:08d}_prob.pfm`` is below it.
        input_types: COLMAP map types to write (``geometric`` and/or ``photometric``).
        points_per_view: depth samples per view for the sparse model.
    """
    import pycolmap

    scene_dir = Path(scene_dir)
    scene = Scene.from_folder(scene_dir)
    depths_dir, out_dir = Path(depths_dir), Path(out_dir)
    if not depths_dir.is_dir():
        raise InputError("depth folder not found; expected rmvsnet outputs {v:08d}_refined.pfm / _init.pfm",
                         depths_dir)
    if not any(depths_dir.glob("*.pfm")) and (depths_dir / "depths").is_dir():
        depths_dir = depths_dir / "depths"
    run_cams = depths_dir.parent / "cams"  # rmvsnet depth writes OUT/depths and OUT/cams (K at depth resolution)
    if not run_cams.is_dir() or run_cams.resolve() == (scene_dir / "cams").resolve():
        run_cams = None
    for t in input_types:
        if t not in ("geometric", "photometric"):
            raise InputError(f"unknown COLMAP input type {t!r}; expected geometric or photometric")
    names_json = scene_dir / "views.json"
    meta = {}
    if names_json.exists():
        try:
            meta = {int(k): v for k, v in json.loads(names_json.read_text()).items()}
        except (ValueError, AttributeError) as e:
            raise InputError(f"unreadable views.json ({e.__class__.__name__}); expected "
                             '{"0": {"name": ..., "colmap_image_id": ...}, ...}', names_json) from None

    views: list[_ExportView] = []
    missing = []
    for v in scene.ids:
        path = _find_depth(depths_dir, v, depth_kinds)
        if path is None:
            missing.append(v)
            continue
        depth = read_pfm(path)
        if depth.ndim != 2:
            raise InputError("depth map must be a 1-channel PFM (Pf)", path)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        if min_probability is not None:
            prob = read_pfm(depths_dir / f"{v:08d}_prob.pfm")
            if prob.shape != depth.shape:
                prob = _resize_nearest(prob, *depth.shape)
            depth = np.where(prob >= min_probability, depth, 0).astype(np.float32)
        K, K_img = _depth_intrinsics(scene, v, path, depth, run_cams)
        info = meta.get(v, {})
        views.append(_ExportView(v, info.get("name") or scene.views[v].image_path.name,
                                 int(info.get("colmap_image_id", v + 1)), depth, K, scene.views[v].cam.extrinsic,
                                 _image_on_grid(scene.views[v].image_path, K_img, K, depth.shape[1], depth.shape[0])))
    if not views:
        raise InputError(f"no depth maps {{v:08d}}_{{{'|'.join(depth_kinds)}}}.pfm for the scene's views",
                         depths_dir)
    if len({x.image_id for x in views}) != len(views):  # a hand-edited views.json: fresh ids
        for i, x in enumerate(views):
            x.image_id = i + 1

    for x in views:
        write_image(out_dir / "images" / x.name, x.image)
        normals = _normals_from_depth(x.depth, x.K)
        for t in input_types:
            write_colmap_array(out_dir / "stereo" / "depth_maps" / f"{x.name}.{t}.bin", x.depth)
            write_colmap_array(out_dir / "stereo" / "normal_maps" / f"{x.name}.{t}.bin", normals)

    world, obs = _overlap_points(views, points_per_view, np.random.default_rng(0))
    rec = pycolmap.Reconstruction()
    tracks: dict[int, list] = {}
    for k, x in enumerate(views):
        Hd, Wd = x.depth.shape
        rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=k + 1, model="PINHOLE", width=Wd, height=Hd,
                                                        params=[x.K[0, 0], x.K[1, 1], x.K[0, 2], x.K[1, 2]]))
        kp = np.array([o[0] for o in obs[k]], dtype=np.float64).reshape(-1, 2)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=x.name, keypoints=kp, camera_id=k + 1,
                                                        image_id=x.image_id),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(x.E[:3, :3]), x.E[:3, 3]))
        for i2d, (_, pidx) in enumerate(obs[k]):
            tracks.setdefault(pidx, []).append(pycolmap.TrackElement(x.image_id, i2d))
    for pidx, elements in tracks.items():
        rec.add_point3D(world[pidx], pycolmap.Track(elements))
    sparse = out_dir / "sparse"
    sparse.mkdir(parents=True, exist_ok=True)
    with _staging(sparse) as tmp:
        rec.write(str(tmp))

    by_view = {x.view: x.name for x in views}
    pm = []
    for x in views:
        srcs = [by_view[s] for s, _ in scene.views[x.view].sources if s in by_view]
        pm += [x.name, ", ".join(srcs) if srcs else "__auto__, 20"]
    write_text(out_dir / "stereo" / "patch-match.cfg", "\n".join(pm) + "\n")
    write_text(out_dir / "stereo" / "fusion.cfg", "\n".join(x.name for x in views) + "\n")
    return ExportReport(out_dir, [x.name for x in views],
                        [out_dir / "stereo" / "depth_maps" / f"{x.name}.{input_types[0]}.bin" for x in views],
                        {x.name: x.depth.shape[::-1] for x in views}, len(world), missing)


@contextlib.contextmanager
def _staging(folder: Path) -> Iterator[Path]:
    """A temporary sibling folder whose files are moved into ``folder`` on success (atomic per file)."""
    tmp = folder.parent / f".{folder.name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        for f in tmp.iterdir():
            os.replace(f, folder / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
