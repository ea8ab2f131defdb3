"""Structure from motion: a folder of photos → registered, undistorted COLMAP model → rmvsnet scene.

:func:`run_sfm` runs pycolmap's CPU pipeline (SIFT extraction, matching, incremental mapping,
undistortion to pinhole) and converts the result with :func:`rmvsnet.data.colmap_import.colmap_to_scene`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from rmvsnet.data.colmap_import import DEPTH_MARGIN, ConversionReport, colmap_to_scene
from rmvsnet.data.io import write_text
from rmvsnet.data.photos import IMAGE_FILE_SUFFIXES, exif_orientation, list_images, write_upright_photo
from rmvsnet.errors import InputError

__all__ = ["SfmReport", "run_sfm"]

logger = logging.getLogger(__name__)

SFM_MARKER = ".rmvsnet-sfm"  # marks a work folder that run_sfm may overwrite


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


def _upright_photos(images_dir: Path, names: list[str], staging: Path) -> Path:
    """The folder COLMAP should read: ``images_dir`` when every photo is stored upright, else
    ``staging`` holding all photos under the same names, the EXIF-rotated ones turned upright (the
    others hard-linked where the file system allows, else copied)."""
    tags = {n: exif_orientation(images_dir / n) for n in names}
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
    names = list_images(images_dir)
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
