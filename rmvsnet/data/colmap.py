"""COLMAP files: sparse models (cameras, images, points3D as .bin or .txt) and dense arrays (.bin).

* :func:`read_model` reads a sparse model (pycolmap), :func:`pinhole_intrinsics` checks that a camera is
  an undistorted pinhole and returns its K.
* :func:`read_colmap_array` / :func:`write_colmap_array`: COLMAP's ``.bin`` depth/normal map format.

Scene conversion lives in :mod:`rmvsnet.data.colmap_import` (model → rmvsnet scene) and
:mod:`rmvsnet.data.colmap_export` (depth maps → COLMAP dense workspace); structure from motion in
:mod:`rmvsnet.pipeline.sfm`.

Convention (pixel centres):
    COLMAP's sparse models put the centre of the top-left pixel at (0.5, 0.5); rmvsnet puts it at
    (0, 0) (:mod:`rmvsnet.geometry.cameras`): ``COLMAP_PIXEL_OFFSET`` is subtracted from the principal
    point on import. COLMAP's *dense* code (patch match, ``fusion.cc``) instead back-projects depth-map
    pixel (row, col) through the model's K at integer (col, row), i.e. it reads K with centres at
    integers, so the dense export writes rmvsnet's K unshifted.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from rmvsnet.data.io import atomic_path
from rmvsnet.errors import InputError

__all__ = [
    "COLMAP_PIXEL_OFFSET",
    "MODEL_FILES",
    "model_file",
    "pinhole_intrinsics",
    "read_colmap_array",
    "read_model",
    "write_colmap_array",
]

logger = logging.getLogger(__name__)

COLMAP_PIXEL_OFFSET = 0.5  # COLMAP sparse models: centre of the top-left pixel at (0.5, 0.5)
MODEL_FILES = ("cameras", "images", "points3D")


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



# ============================================================================ sparse models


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


_BOM = b"\xef\xbb\xbf"


@contextlib.contextmanager
def _without_bom(folder: Path) -> Iterator[Path]:
    """``folder``, or a temporary copy of its files with the UTF-8 byte-order mark taken off the text files
    that start with one (Windows editors write it; COLMAP's text reader rejects the line it is on)."""
    texts = [p for p in folder.iterdir() if p.suffix.lower() == ".txt" and p.is_file()]

    def starts_with_bom(p: Path) -> bool:
        with open(p, "rb") as f:
            return f.read(len(_BOM)) == _BOM

    if not any(starts_with_bom(p) for p in texts):
        yield folder
        return
    with tempfile.TemporaryDirectory(prefix="rmvsnet-model-") as tmp:
        for p in folder.iterdir():
            if p.is_file():
                raw = p.read_bytes()
                (Path(tmp) / p.name).write_bytes(raw[len(_BOM):] if p in texts and raw.startswith(_BOM) else raw)
        yield Path(tmp)


def read_model(sparse_dir: str | os.PathLike):
    """Read a COLMAP model (binary or text; ``sparse/`` with a single ``0/`` inside is accepted).

    Returns:
        (pycolmap.Reconstruction, the folder it was read from).
    """
    import pycolmap

    folder = _find_model_dir(Path(sparse_dir))
    rec = pycolmap.Reconstruction()
    try:
        with _without_bom(folder) as readable:
            rec.read(str(readable))
    except Exception as e:  # pycolmap raises ValueError/RuntimeError with COLMAP's check message
        raise InputError(f"unreadable COLMAP model ({str(e).strip()[:200]}); expected cameras, images and "
                         "points3D written by COLMAP", folder) from None
    return rec, folder


def model_file(folder: Path, name: str) -> Path:
    b = folder / f"{name}.bin"
    return b if b.exists() else folder / f"{name}.txt"


def pinhole_intrinsics(camera, cameras_file: Path, image_name: str) -> np.ndarray:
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
