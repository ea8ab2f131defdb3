"""Structure from motion: a folder of photos → registered, undistorted COLMAP model → rmvsnet scene.

:func:`run_sfm` runs pycolmap's CPU pipeline (SIFT extraction, matching, global mapping with COLMAP's
GLOMAP, incremental mapping where that leaves photos out, a choice between the candidate models by the
verified matches they explain (:func:`score_model`), and where candidates disagree grossly by a dense
photo-consistency check (:mod:`rmvsnet.pipeline.sfm_photo`, :func:`_choose_photo`), a polish of the kept model
(every verified match triangulated from its poses, a robust bundle adjustment, the principal point freed
through wide lenses and, through narrow ones, estimated with a prior at the image centre: :func:`_polish`),
undistortion to pinhole) and converts the result with
:func:`rmvsnet.data.colmap_import.colmap_to_scene`.

Why global mapping first: on walk-throughs (a camera moving forward along a street, focal length
unknown) COLMAP's incremental mapper settles in wrong models from its initial pair: 8/8 views
registered but 11–16° and 30–90 % of the camera spread off, even with the true intrinsics held fixed
and only correct matches kept, and with a mean reprojection error about 3× that of the right model.
Rotation averaging and global positioning use every pair at once and do not depend on one pair; on the
same scenes they land within 0.3° and 0.7 % (docs/RESULTS.md, "SfM cameras per scene kind"). Known
limits there: a principal point off the image centre, which COLMAP keeps at the centre, leaves up to about its
offset over the focal length in rotation error (hence the polish's principal point); repeated texture can lead
every global model astray (a tuning scene of objects). Runs repeat exactly by default (``repeatable``: the photos
enter the database in name order, and only the feature extraction uses several threads).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from rmvsnet.data.colmap_import import DEPTH_MARGIN, ConversionReport, colmap_to_scene
from rmvsnet.data.io import write_text
from rmvsnet.data.photos import (
    IMAGE_FILE_SUFFIXES,
    TRANSPOSING_ORIENTATIONS,
    exif_orientation,
    list_images,
    write_upright_photo,
)
from rmvsnet.errors import InputError

__all__ = ["SfmReport", "run_sfm"]

logger = logging.getLogger(__name__)

SFM_MARKER = ".rmvsnet-sfm"  # marks a work folder that run_sfm may overwrite
EXHAUSTIVE_MAX_VIEWS = 30  # matcher "auto": all pairs up to this many photos, else sequential
SEQUENTIAL_OVERLAP = 10  # sequential matching: each photo with the next this many
MIN_FEATURES = 50  # fewer SIFT features: a photo is reported as textureless
#: Fewer SIFT features in the median photo: extract again with the lower peak threshold (COLMAP's: 0.02 / 3).
#: On tuning scenes with 300–900 features per photo it took the centre error from 1.4–7.5 % of the camera
#: spread to 0.4–1.2 %; on a walk with 1300 it made it worse (0.7 % to 2.4 %; docs/RESULTS.md). With the polish,
#: 0.001 rather than 0.002 took the seven such tuning scenes from 0.58 % mean / 1.35 % worst to 0.52 % / 0.85 %.
LOW_TEXTURE_FEATURES = 1000
LOW_TEXTURE_PEAK_THRESHOLD = 0.001
#: Second mapping attempt (COLMAP's defaults in brackets): registration with fewer matches and inliers.
RELAXED = {"min_num_matches": 8,  # [15] verified matches for a pair to count
           "init_min_num_inliers": 50,  # [100] inliers of the initial pair
           "abs_pose_min_num_inliers": 15,  # [30] 2D-3D inliers to register a photo
           "abs_pose_min_inlier_ratio": 0.15,  # [0.25]
           "max_reg_trials": 6,  # [3] registration attempts per photo
           "init_min_tri_angle": 8.0}  # [16] degrees, initial pair
MAPPERS = ("auto", "global", "incremental")
SCRATCH = ("sparse_global", "sparse_global_guess", "sparse_incremental", "sparse_retry")  # attempts' folders
MIN_PP_FOV = 50.0  # degrees, horizontal: narrower lenses get the principal point with a prior (PP_PRIOR)
MAX_PP_OFFSET = 0.1  # principal point refinement: furthest from the image centre, as a fraction of the size
#: Through lenses narrower than ``MIN_PP_FOV`` the principal point is not freed outright: the freed estimate is
#: pulled toward the image centre by a Gaussian prior of this standard deviation (a fraction of the image size
#: along each axis; real and generated cameras are within 1-2 %), weighed against its covariance from the bundle
#: adjustment at ``PP_NOISE_PX`` of reprojection noise (:func:`_principal_point_with_prior`), then held there.
#: Around a ring the vertical coordinate is hardly determined (σ 10-19 px at 1 px against 1-3 px for the
#: horizontal one on the tuning rings and objects) and freed it went 28 px wrong on one; with the prior the eight
#: 8-view tuning rings and objects went from 0.16-0.53° / 0.20-1.28 % (held) to 0.11-0.46° / 0.15-0.77 %
#: (docs/RESULTS.md).
PP_PRIOR = 0.01
PP_NOISE_PX = 1.0
PRINCIPAL_POINT_MODES = ("held", "free", "prior")
PP_STAGE = {"held": "", "free": " with the principal point", "prior": " with the principal point (prior at the centre)"}
GUIDED_MATCHING = True  # after verification, match again along the pair's epipolar geometry
SCORE_THRESHOLD_PX = 2.0  # model choice: a verified match is explained within this Sampson distance
#: Model choice: a model listed earlier (calibrated global, global from the guess, incremental) is passed over
#: when the best-scoring model explains this fraction more of one photo's verified matches than of the others'
#: (the median photo's), or of all matches.
MAX_PHOTO_DROP = 0.25
#: The two global models disagree when a camera centre differs by more than this fraction of the camera
#: spread after aligning them; the incremental model then votes, agreeing with one within ``AGREE``.
DISAGREE = 0.1
AGREE = 0.05
#: Dense photo-consistency check between the candidate models (:mod:`rmvsnet.pipeline.sfm_photo`): ``off``;
#: ``report`` (each candidate's score in the report, the choice unchanged); ``choose`` (:func:`_choose_photo`).
PHOTO_CHECKS = ("off", "report", "choose")
#: ``choose``: a candidate whose cameras are more than ``DISAGREE`` of the spread from the current choice's is kept
#: instead only when it densely matches this fraction more of the pixels (``PhotoScore.matched_all``). On the
#: tuning scenes a mirrored model and one 13 % off scored 7-8 points below the right one; between models that agree
#: within 10 % the score differed by up to 7 points (objects 40002: for the model closer to the truth as made, but
#: the polish then left it 0.80 % off against the other's 0.70 %), hence the gate (docs/RESULTS.md).
PHOTO_MARGIN = 0.04
#: Final polish of the kept model: every verified match triangulated from its poses, tracks seen in two photos
#: included (the mappers keep tracks of three or more: 98 points on a low-texture scene of objects), then a
#: bundle adjustment with a Cauchy loss of this scale in pixels, so the wrong matches a repeated or weak texture
#: lets through weigh little. Chosen on the tuning scenes (0.25 / 0.5 / 1 / 2 px; docs/RESULTS.md).
POLISH_LOSS_SCALE_PX = 0.25
POLISH_MAX_ERROR_PX = 4.0  # after the polish, points reprojecting further than this in a photo are dropped
#: Camera positions: the standard deviation of each camera centre from the covariance of a bundle adjustment of the
#: kept model at this reprojection noise (pixels), as a fraction of the camera spread, relative to the two
#: best-connected cameras, which are held (so it grows along a chain of photos); above ``MAX_POSITION_SIGMA`` for a
#: photo, the report warns that the positions are poorly determined (docs/RESULTS.md: the tuning rows and scenes).
POSITION_NOISE_PX = 1.0
MAX_POSITION_SIGMA = 0.03
#: With dense registration, when at most this fraction of the cameras is above ``MAX_POSITION_SIGMA``, they are taken
#: out of the model and posed again densely against the rest (more: the report warns only).
MAX_WEAK_FRACTION = 1 / 3
#: When every camera taken out is posed again and the model then is within this of the model before the take-out
#: (:func:`_disagreement`, of the camera spread), the take-out confirmed SfM's poses and the model before it is kept:
#: adjusted again without them, the principal point and focal length follow the shorter chain (tuning walk 40000,
#: 8 views: f 3.7 % long and 1.34 % of the spread off, against 0.64 % before the take-out). The wrongly posed blocks
#: of the tuning rows were posed again tens of % of the spread away.
CONFIRM_APART = MAX_POSITION_SIGMA
#: Cameras whose position σ is above this (and not above ``MAX_POSITION_SIGMA``) are posed again from the rest, the
#: ``PROBE_MAX`` least determined of them, one at a time (:func:`_leave_one_out`).
PROBE_SIGMA = 0.01
PROBE_MAX = 2
EXIF_IFD, EXIF_MAKE, EXIF_MODEL, EXIF_FOCAL_LENGTH = 0x8769, 0x010F, 0x0110, 0x920A  # EXIF tags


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
    reasons: dict[str, str] = field(default_factory=dict)  # why each unregistered photo was left out
    attempts: int = 1  # mapping runs (global, incremental, relaxed incremental)
    mapper: str = "global"  # which mapper made the kept model ("incremental + relaxed": the retry added photos)
    scores: dict[str, float] = field(default_factory=dict)  # per candidate model: ModelScore.consistent
    candidates: dict[str, Path] = field(default_factory=dict)  # with keep_candidates: each candidate's folder
    consensus: str = ""  # when the global models disagreed: what the incremental model's vote decided
    photo_scores: dict[str, float] = field(default_factory=dict)  # photo_check: per candidate, PhotoScore.matched_all
    photo_consistent: dict[str, float] = field(default_factory=dict)  # the same, PhotoScore.consistent_all
    densely_registered: list[str] = field(default_factory=list)  # photos posed again after SfM (sfm_dense)
    position_sigma: dict[str, float] = field(default_factory=dict)  # per photo, position_uncertainty (of the spread)
    reposed_how: dict[str, str] = field(default_factory=dict)  # each of them: "SIFT" (relative pose) or "dense"
    #: photos quarter-turned to the majority orientation without an EXIF tag (the way they were turned is unknown)
    #: and then turned 180° because the model fitted them better so (:func:`_choose_half_turns`)
    turned_half: list[str] = field(default_factory=list)
    #: photos taken out as poorly determined and posed again close to where SfM had them (:data:`CONFIRM_APART`):
    #: the model keeps SfM's poses for them
    confirmed: list[str] = field(default_factory=list)
    #: cameras posed again from the rest alone (:func:`_leave_one_out`) and moved: how far the models were apart
    moved: dict[str, float] = field(default_factory=dict)

    def summary(self) -> str:
        t = ", ".join(f"{k} {v:.1f} s" for k, v in self.seconds.items())
        lines = [f"SfM registered {self.num_registered}/{self.num_images} images in {self.num_models} model(s) "
                 f"({self.mapper} mapping; mean reprojection error {self.reprojection_error:.3f} px; {t})"]
        if len(self.scores) > 1:
            lines.append("candidate models, verified matches explained: "
                         + ", ".join(f"{k} {100 * v:.1f} %" for k, v in self.scores.items()))
        if self.photo_scores:
            lines.append("candidate models, pixels densely matched (photo-consistency): "
                         + ", ".join(f"{k} {100 * v:.1f} %" for k, v in self.photo_scores.items()))
        if self.consensus:
            lines.append(self.consensus)
        if self.densely_registered:
            lines.append("posed again after SfM (from SIFT matches with the model, or by dense photometric "
                         "alignment): " + ", ".join(f"{n} ({self.reposed_how.get(n, 'dense')})"
                                                   for n in self.densely_registered))
        if self.position_sigma:
            worst = max(self.position_sigma, key=self.position_sigma.get)
            values = sorted(self.position_sigma.values())
            loose = sum(v > MAX_POSITION_SIGMA for v in values)
            pct = lambda v: "not determined" if math.isinf(v) else f"{100 * v:.1f} %"  # noqa: E731
            lines.append(f"camera position uncertainty at {POSITION_NOISE_PX:g} px, of the camera spread: median "
                         f"{pct(values[len(values) // 2])}, largest {pct(self.position_sigma[worst])} ({worst})"
                         + (f"; {loose} camera(s) above {100 * MAX_POSITION_SIGMA:.0f} %: poorly determined" if loose
                            else ""))
        if self.confirmed:
            lines.append("poorly determined, taken out and posed again from the rest where SfM had them (its poses "
                         "kept): " + ", ".join(self.confirmed))
        if self.moved:
            lines.append("posed again from the other photos alone, and moved (the models apart, of the camera spread): "
                         + ", ".join(f"{n} ({100 * v:.1f} %)" for n, v in self.moved.items()))
        if self.turned_half:
            lines.append("turned 180° after the mapping (quarter-turned photos with no EXIF tag, the other way round "
                         "fits the shared camera better): " + ", ".join(self.turned_half))
        lines += [f"not registered: {n} ({self.reasons.get(n, 'no pose found')})" for n in self.unregistered]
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


def _upright_photos(images_dir: Path, names: list[str], staging: Path) -> tuple[Path, list[str]]:
    """The folder COLMAP should read: ``images_dir`` when every photo is stored upright and all share
    one orientation, else ``staging`` holding all photos under the same names, the EXIF-rotated ones
    turned upright, and those in the minority orientation (portrait among landscape, or the reverse)
    turned a quarter so that photos from one camera keep one size and share its intrinsics: back to the
    stored pixels when an EXIF tag turned them, else anticlockwise (the others hard-linked where the file
    system allows, else copied). Also the names of the photos turned without a tag: which way their pixels
    had been turned is unknown, so they may be upside down against the sensor (:func:`_choose_half_turns`)."""
    from PIL import Image

    tags = {n: exif_orientation(images_dir / n) for n in names}
    wide = {}
    for n in names:
        try:
            with Image.open(images_dir / n) as im:
                w, h = im.size
        except Exception:  # PIL raises many types for broken files; COLMAP reports unreadable photos
            continue
        if tags[n] in TRANSPOSING_ORIENTATIONS:
            w, h = h, w
        if w != h:
            wide[n] = w > h
    landscape = 2 * sum(wide.values()) >= len(wide)
    sideways = {n for n, v in wide.items() if v != landscape}
    if all(t == 1 for t in tags.values()) and not sideways:
        return images_dir, []
    turned = []
    for n, t in tags.items():
        src, dst = images_dir / n, staging / n
        if t == 1 and n not in sideways:
            dst.parent.mkdir(parents=True, exist_ok=True)
            with contextlib.suppress(OSError):
                os.link(src, dst)
                continue
        if write_upright_photo(src, dst, quarter_turn=n in sideways):
            turned.append(n)
    logger.info("turned %d photo(s) upright (EXIF orientation) or to the majority orientation: %s", len(turned),
                ", ".join(turned[:10]))
    return staging, sorted(n for n in sideways if tags[n] not in TRANSPOSING_ORIENTATIONS)


def _turned_half(rec, name: str):
    """A copy of ``rec`` with photo ``name`` turned 180° in its image plane: its keypoints (x, y) → (W − x, H − y)
    and its camera turned half a turn about its optical axis (cam_from_world premultiplied by diag(−1, −1, 1)).
    With the principal point at the image centre the two models are the same; off it, only one fits."""
    import numpy as np
    import pycolmap

    out = pycolmap.Reconstruction(rec)
    im = next(i for i in out.images.values() if i.name == name)
    camera = out.cameras[im.camera_id]
    size = np.array([camera.width, camera.height], np.float64)
    for point in im.points2D:
        point.xy = size - np.asarray(point.xy)
    E = im.cam_from_world().matrix()
    Q = np.diag([-1.0, -1.0, 1.0])
    out.frame(im.frame_id).set_cam_from_world(im.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(Q @ E[:, :3]),
                                                                             Q @ E[:, 3]))
    return out


def _match_cost(rec, scale: float = POLISH_LOSS_SCALE_PX) -> float:
    """The Cauchy cost of the model's observations: the sum of log(1 + (r / scale)²) over every point's track, r its
    reprojection error in pixels (inf behind a camera), as the polish's adjustment weighs them."""
    import numpy as np

    errors = []
    for point in rec.points3D.values():
        for el in point.track.elements:
            im = rec.images[el.image_id]
            uv = im.project_point(point.xyz)
            errors.append(math.inf if uv is None else float(np.linalg.norm(uv - im.points2D[el.point2D_idx].xy)))
    e = np.asarray(errors, np.float64)
    return float(np.log1p((e / scale) ** 2).sum())


def _choose_half_turns(rec, names: list[str], num_threads: int = -1) -> list[str]:
    """Of ``names`` (registered photos quarter-turned without an EXIF tag), those to turn 180°: one at a time in
    name order, a photo is turned when a robust adjustment with the principal point free fits the model's
    observations better with it turned (:func:`_turned_half`, :func:`_match_cost`). A file's pixels may have been
    turned either way: the other way round it reaches SfM upside down against the sensor, its principal point
    mirrored through the centre, and one shared camera cannot hold both (on a held-out scene of objects: 0.98 % of
    the camera spread, against 0.12 % turned the right way). Where the principal point is at the centre the two
    fit alike and either is right."""
    current = rec
    cost = _match_cost(_robust_adjustment(current, num_threads, True))
    turned = []
    for name in names:
        candidate = _turned_half(current, name)
        c = _match_cost(_robust_adjustment(candidate, num_threads, True))
        if c < cost:
            current, cost = candidate, c
            turned.append(name)
    return turned


def _apply_half_turns(rec, names: list[str], db_path: Path, image_dir: Path):
    """``rec`` with photos ``names`` turned 180° (:func:`_turned_half`), and the same turn applied to their files in
    ``image_dir`` (the staging folder's own copies) and to their keypoints in the database (positions and affine
    shapes), so that later triangulations, undistortion and the depth maps see them so."""
    import numpy as np
    import pycolmap
    from PIL import Image

    from rmvsnet.data.io import atomic_path

    db = pycolmap.Database.open(str(db_path))
    try:
        for name in names:
            rec = _turned_half(rec, name)
            im = next(i for i in rec.images.values() if i.name == name)
            camera = rec.cameras[im.camera_id]
            kp = np.array(db.read_keypoints(im.image_id), np.float32)
            kp[:, 0], kp[:, 1] = camera.width - kp[:, 0], camera.height - kp[:, 1]
            if kp.shape[1] == 6:  # COLMAP's affine shape (a11, a12, a21, a22) turns with the image
                kp[:, 2:] *= -1
            elif kp.shape[1] == 4:  # (scale, orientation)
                kp[:, 3] = np.mod(kp[:, 3] + 2 * np.pi, 2 * np.pi) - np.pi
            db.update_keypoints(im.image_id, kp)
            path = image_dir / name
            with Image.open(path) as photo:
                fmt = photo.format or "PNG"
                turned = photo.transpose(Image.Transpose.ROTATE_180)
                turned.load()
            with atomic_path(path) as tmp:
                turned.save(tmp, format=fmt, **({"quality": 95} if fmt == "JPEG" else {}))
    finally:
        db.close()
    return rec


def _same_camera(images_dir: Path, names: list[str]) -> bool:
    """Whether the photos look like one camera: one image size and one EXIF make, model and focal length."""
    from PIL import Image

    keys = set()
    for n in names:
        try:
            with Image.open(images_dir / n) as im:
                exif = im.getexif()
                sub = exif.get_ifd(EXIF_IFD)
                keys.add((im.size, exif.get(EXIF_MAKE), exif.get(EXIF_MODEL), sub.get(EXIF_FOCAL_LENGTH)))
        except Exception:  # PIL raises many types for broken files; COLMAP reports unreadable photos
            return False
        if len(keys) > 1:
            return False
    return True


def _global_options(seed: int, num_threads: int = -1):
    """GLOMAP's options on the CPU with ``seed`` and ``num_threads`` (-1: all cores)."""
    import pycolmap

    opts = pycolmap.GlobalPipelineOptions()
    opts.num_threads = num_threads
    opts.mapper.num_threads = num_threads
    opts.mapper.bundle_adjustment.ceres.solver_options.num_threads = num_threads
    opts.random_seed = seed
    opts.mapper.random_seed = seed
    opts.mapper.global_positioning.use_gpu = False
    opts.mapper.global_positioning.random_seed = seed
    opts.mapper.rotation_averaging.random_seed = seed
    opts.mapper.bundle_adjustment.ceres.use_gpu = False
    return opts


def _min_fov_deg(rec) -> float:
    """The narrowest horizontal field of view among the model's cameras, in degrees."""
    return min(math.degrees(2 * math.atan(c.width / (2 * c.focal_length_x))) for c in rec.cameras.values())


def _adjustment(rec, num_threads: int, refine_principal_point: bool):
    """COLMAP's bundle adjustment options and configuration for every registered photo of ``rec``: poses, points,
    focal length and distortion (and the principal point with ``refine_principal_point``) free, squared loss, the
    gauge held by COLMAP's two-camera frame. Returns (options, config)."""
    import pycolmap

    ba = pycolmap.BundleAdjustmentOptions()
    ba.print_summary = False
    ba.refine_principal_point = refine_principal_point
    ba.ceres.solver_options.num_threads = num_threads
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    return ba, config


def _refine_principal_point(rec, model_dir: Path, num_threads: int = -1):
    """A final bundle adjustment of ``rec`` (saved in ``model_dir``) that also frees the principal point
    (COLMAP keeps it at the image centre); kept, and written to ``model_dir``, when every principal point
    stays within :data:`MAX_PP_OFFSET` of the image size from the centre, else the saved model is
    returned. Only for one camera shared by many photos, which pins it down, with a field of view of
    at least :data:`MIN_PP_FOV` (a principal point shift of δ px turns the view by about δ/f radians, so
    through a narrow lens it trades against the rotations). On generated scenes with the principal point
    up to 2 % off centre it cut the centre error of walk-throughs (60–75° lenses) from 1.4–2.6 % of the
    spread to 0.2–0.6 %, and of a wide-baseline row from 2.1 % to 1.1 %; on objects seen through 38–50°
    lenses it cost up to 1.8° of rotation (docs/RESULTS.md)."""
    import pycolmap

    opts, config = _adjustment(rec, num_threads, True)
    # the adjuster, not pycolmap.bundle_adjustment, which turns COLMAP's log on
    pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()
    rec.update_point_3d_errors()
    off = _principal_point_offset(rec)
    if off <= MAX_PP_OFFSET:
        rec.write(str(model_dir))
        return rec
    logger.info("principal point refinement rejected: %.1f %% of the image size off centre", 100 * off)
    return pycolmap.Reconstruction(str(model_dir))


def _principal_point_offset(rec) -> float:
    """How far the model's principal points are from the image centres: the largest offset along either axis,
    as a fraction of the image's size along it."""
    return max(max(abs(c.principal_point_x - c.width / 2) / c.width, abs(c.principal_point_y - c.height / 2) / c.height)
               for c in rec.cameras.values())


def _polish(rec, db_path: Path, image_dir: Path, num_threads: int = -1, principal_point: str = "held",
            max_pp_offset: float = MAX_PP_OFFSET):
    """``rec`` with its points triangulated again from every verified match in the database at ``db_path``
    (poses held; two-view tracks kept, at COLMAP's triangulation thresholds), then a bundle adjustment of poses,
    points, focal length and distortion with a Cauchy loss of :data:`POLISH_LOSS_SCALE_PX`, and the points then
    further than :data:`POLISH_MAX_ERROR_PX` from one of their observations dropped. ``rec`` itself is not
    changed; it is returned as it is when the polish loses a photo or finds no point.

    ``principal_point``: ``held`` where ``rec`` has it; ``free``: adjusted too, kept only while every principal
    point stays within ``max_pp_offset`` of the image size from the centre (else the adjustment is run again with
    it held); ``prior``: as ``free``, then moved to :func:`_principal_point_with_prior` of that estimate and the
    polish run again from the freed poses with it held there (one camera only; else as ``held``).

    Why: GLOMAP's model keeps only tracks of three or more photos that pass its own filters, and its bundle
    adjustment uses a Huber loss of 1 px; on low-texture scenes that leaves few points per photo (98 in all on
    one scene of objects) and the poses follow a handful of wrong matches. On the tuning scenes the polish took the
    mean centre error from 0.76 % to 0.58 % of the camera spread (13 of 15 within 1 deg / 1 %, was 11), and on
    DTU photos every candidate model (0.44-2.96 deg, 0.67-10.98 %) to 0.39-0.40 deg / 0.64-0.67 %
    (docs/RESULTS.md)."""
    import pycolmap

    if principal_point not in PRINCIPAL_POINT_MODES:
        raise ValueError(f"principal_point must be one of {PRINCIPAL_POINT_MODES}, got {principal_point!r}")
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = num_threads
    opts.extract_colors = False
    opts.triangulation.ignore_two_view_tracks = False
    with tempfile.TemporaryDirectory() as tmp:
        out = pycolmap.triangulate_points(pycolmap.Reconstruction(rec), str(db_path), str(image_dir), tmp,
                                          clear_points=True, options=opts)
    if out.num_reg_images() < rec.num_reg_images() or out.num_points3D() == 0:
        return rec
    if principal_point == "prior" and out.num_cameras() != 1:
        principal_point = "held"
    triangulated = out
    out = _robust_adjustment(triangulated, num_threads, principal_point != "held")
    if principal_point != "held" and (off := _principal_point_offset(out)) > max_pp_offset:
        logger.info("principal point refinement rejected: %.1f %% of the image size off centre", 100 * off)
        out = _robust_adjustment(triangulated, num_threads, False)
    elif principal_point == "prior":
        pp = _principal_point_with_prior(out, num_threads)
        start = pycolmap.Reconstruction(out)
        camera = next(iter(start.cameras.values()))
        if pp is None:  # no covariance: the centre, as COLMAP holds it
            pp = (camera.width / 2, camera.height / 2)
        params = camera.params.copy()
        params[list(camera.principal_point_idxs())] = pp
        camera.params = params
        return _polish(start, db_path, image_dir, num_threads, "held")
    for point_id in list(out.point3D_ids()):
        if _max_reprojection_px(out, point_id) > POLISH_MAX_ERROR_PX:
            out.delete_point3D(point_id)
    if out.num_points3D() == 0:
        return rec
    return out


def _principal_point_with_prior(rec, num_threads: int = -1, prior: float = PP_PRIOR,
                                noise_px: float = PP_NOISE_PX) -> tuple[float, float] | None:
    """The principal point of ``rec``'s one camera (a free adjustment's) moved toward the image centre by
    :func:`principal_point_map` with its covariance from :func:`principal_point_covariance` at ``noise_px``;
    ``None`` when the covariance cannot be estimated."""
    camera = next(iter(rec.cameras.values()))
    cov = principal_point_covariance(rec, noise_px, num_threads)
    if cov is None:
        return None
    x = principal_point_map((camera.principal_point_x, camera.principal_point_y), cov,
                            (camera.width, camera.height), prior)
    return float(x[0]), float(x[1])


def principal_point_map(estimate, cov, size, prior: float = PP_PRIOR):
    """The most probable principal point given an estimate ``m`` (2,) px with covariance ``Σ`` (2, 2) px² and a
    Gaussian prior at the image centre ``c`` (``size`` = (width, height) over 2) whose standard deviations are
    ``prior`` times the width and the height (diagonal ``P``): ``c + P (P + Σ)⁻¹ (m − c)``, the maximum of the
    product of the two Gaussians. A coordinate the estimate pins down (small variance) keeps it; one it hardly
    determines stays near the centre. Returns (2,) float64 numpy."""
    import numpy as np

    m = np.asarray(estimate, np.float64)
    c = np.asarray(size, np.float64) / 2
    P = np.diag((prior * np.asarray(size, np.float64)) ** 2)
    return c + P @ np.linalg.solve(P + np.asarray(cov, np.float64), m - c)


def principal_point_covariance(rec, noise_px: float = PP_NOISE_PX, num_threads: int = -1):
    """The (2, 2) covariance (px²) of the principal point of ``rec``'s one camera, from a squared-loss bundle
    adjustment of a copy (poses, points, focal length, distortion and principal point; the gauge held by COLMAP's
    two-camera frame, so that moving every camera alike stays free) at ``noise_px`` of reprojection noise per
    coordinate; ``None`` when COLMAP cannot estimate it (rank deficient). Holding two whole poses instead, as
    :func:`position_uncertainty` does, would hide the trade between the principal point and a common turn of
    every camera (on a tuning ring σ 1.3 px for the vertical coordinate rather than 13.9 px)."""
    import numpy as np
    import pycolmap

    out = pycolmap.Reconstruction(rec)
    if out.num_cameras() != 1 or out.num_reg_images() < 3:
        return None
    ba, config = _adjustment(out, num_threads, True)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(ba, config, out)
    adjuster.solve()
    options = pycolmap.BACovarianceOptions()
    options.params = pycolmap.BACovarianceOptionsParams.ALL
    cov = pycolmap.estimate_ba_covariance(options, out, adjuster)
    if cov is None:
        return None
    camera = next(iter(out.cameras.values()))
    C = cov.get_other_params_cov(camera.params)
    if C is None or np.asarray(C).shape != (len(camera.params),) * 2:
        return None
    idx = list(camera.principal_point_idxs())
    C = np.asarray(C)[np.ix_(idx, idx)] * noise_px ** 2
    return C if np.isfinite(C).all() else None


def _robust_adjustment(rec, num_threads: int, refine_principal_point: bool):
    """A copy of ``rec`` after a bundle adjustment of poses, points, focal length, distortion (and the principal
    point with ``refine_principal_point``) with a Cauchy loss of :data:`POLISH_LOSS_SCALE_PX`."""
    import pycolmap

    out = pycolmap.Reconstruction(rec)
    ba, config = _adjustment(out, num_threads, refine_principal_point)
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    ba.ceres.loss_function_scale = POLISH_LOSS_SCALE_PX
    pycolmap.create_default_bundle_adjuster(ba, config, out).solve()  # not pycolmap.bundle_adjustment: its log
    out.update_point_3d_errors()
    return out


def _core_pair(rec) -> list[int]:
    """Image ids of the registered photo that sees the most 3D points and of the photo sharing the most with it."""
    seen: dict[int, set[int]] = {i: set() for i in rec.reg_image_ids()}
    for pid, p in rec.points3D.items():
        for el in p.track.elements:
            if el.image_id in seen:
                seen[el.image_id].add(pid)
    first = max(seen, key=lambda i: (len(seen[i]), -i))
    second = max((i for i in seen if i != first), key=lambda i: (len(seen[i] & seen[first]), -i))
    return [first, second]


def position_uncertainty(rec, noise_px: float = POSITION_NOISE_PX, num_threads: int = -1) -> dict[str, float]:
    """Per registered photo name: the standard deviation of its camera centre (the root of the trace of its 3×3
    covariance) over the camera spread (mean distance of the centres to their centroid), from the covariance of a
    bundle adjustment of a copy of ``rec`` (poses and points, the intrinsics held, squared loss) with ``noise_px``
    of reprojection noise per coordinate, relative to the frame of two photos held fixed (:func:`_core_pair`: the
    photo seeing the most points and its best partner; they are not listed). Large values say the photos do not
    pin the positions down (e.g. a row of cameras seeing mostly distant scenery, where moving a camera along the
    row hardly moves any projection, or a part of the model joined to the rest by few points); ``inf`` for every
    photo when COLMAP finds the problem rank deficient (some positions not determined at all); ``{}`` for fewer
    than three photos."""
    import numpy as np
    import pycolmap

    out = pycolmap.Reconstruction(rec)
    registered = set(out.reg_frame_ids())
    for im in out.images.values():  # COLMAP's covariance reads every frame's pose: placeholders, not registered
        if im.frame_id not in registered:
            out.frame(im.frame_id).set_cam_from_world(im.camera_id, pycolmap.Rigid3d())
    ba = pycolmap.BundleAdjustmentOptions()
    ba.print_summary = False
    ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
    ba.ceres.solver_options.num_threads = num_threads
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in out.reg_image_ids():
        config.add_image(image_id)
    if out.num_reg_images() < 3:
        return {}
    held = _core_pair(out)
    for image_id in held:  # the frame: the best-connected photo and its best partner, held
        config.set_constant_rig_from_world_pose(out.images[image_id].frame_id)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(ba, config, out)
    adjuster.solve()
    options = pycolmap.BACovarianceOptions()
    options.params = pycolmap.BACovarianceOptionsParams.POSES
    cov = pycolmap.estimate_ba_covariance(options, out, adjuster)
    ims = [out.images[i] for i in out.reg_image_ids()]
    if cov is None:  # COLMAP found the problem rank deficient: some positions are not determined at all
        return {im.name: math.inf for im in ims if im.image_id not in held}
    C = np.stack([im.projection_center() for im in ims])
    spread = float(np.linalg.norm(C - C.mean(0), axis=1).mean())
    sigma = {}
    for im in ims:
        P = cov.get_cam_cov_from_world(im.image_id)  # tangent space [rotation, translation]
        if P is None or np.asarray(P).shape != (6, 6):  # a gauge camera: (partly) held
            continue
        world_from_cam = pycolmap.get_covariance_for_inverse(im.cam_from_world(), np.asarray(P))
        sigma[im.name] = float(noise_px * np.sqrt(np.trace(world_from_cam[3:, 3:])) / max(spread, 1e-12))
    return sigma


def _max_reprojection_px(rec, point_id: int) -> float:
    """The largest reprojection error (pixels) of point ``point_id`` over the photos that observe it."""
    import numpy as np

    point = rec.points3D[point_id]
    worst = 0.0
    for el in point.track.elements:
        im = rec.images[el.image_id]
        uv = im.project_point(point.xyz)
        if uv is None:
            return math.inf
        worst = max(worst, float(np.linalg.norm(uv - im.points2D[el.point2D_idx].xy)))
    return worst


@dataclass
class ModelScore:
    """How well a model's cameras explain the verified matches (no ground truth): ``consistent`` is the
    fraction of all geometrically verified inlier matches in the database whose Sampson distance under the
    model's relative pose and intrinsics is within ``threshold_px`` (a match in a pair with an unregistered
    photo counts as unexplained); ``per_image`` the same per photo name, over the pairs it is in (photos
    without a verified match are not listed)."""

    consistent: float
    per_image: dict[str, float]
    threshold_px: float

    @property
    def worst(self) -> tuple[str, float]:
        """The photo whose matches the model explains least, and that fraction."""
        name = min(self.per_image, key=self.per_image.get)
        return name, self.per_image[name]


def _sampson_px(E, x1, x2, f: float):
    """Sampson distances (pixels) of normalized correspondences ``x1``, ``x2`` (M, 2) under the essential
    matrix ``E`` (3, 3; x2ᵀ E x1 = 0), scaled by the focal length ``f``."""
    import numpy as np

    h1 = np.c_[x1, np.ones(len(x1))]  # (M, 3)
    h2 = np.c_[x2, np.ones(len(x2))]
    Ex1 = h1 @ E.T  # (M, 3): epipolar lines in image 2
    Etx2 = h2 @ E  # (M, 3): epipolar lines in image 1
    num = np.einsum("ij,ij->i", h2, Ex1)
    den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    return f * np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


def score_model(rec, db_path: str | os.PathLike, threshold_px: float = 2.0) -> ModelScore:
    """Score the model ``rec`` by the verified two-view matches of the database at ``db_path`` it explains
    (:class:`ModelScore`). Unlike the mean reprojection error, which only sees the observations the mapper
    kept (a camera placed wrong keeps few, and low-error, ones), this checks every verified match, so one
    camera far from where its matches put it, or two consistent-looking but different models, are told apart.
    Keypoints are unprojected through each photo's camera (distortion included); the distance is Sampson's
    first-order epipolar distance, in pixels at the mean focal length of the pair."""
    import numpy as np
    import pycolmap

    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    db = pycolmap.Database.open(str(db_path))
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        keypoints: dict[int, np.ndarray] = {}

        def normalized(image_id: int, model_image) -> np.ndarray:
            if image_id not in keypoints:
                xy = db.read_keypoints(image_id)[:, :2].astype(np.float64)
                keypoints[image_id] = model_image.camera.cam_from_img(xy)
            return keypoints[image_id]

        total = {n: 0 for n in names.values()}
        good = {n: 0 for n in names.values()}
        for pair_id, tvg in zip(*db.read_two_view_geometries(), strict=False):
            m = np.asarray(tvg.inlier_matches)
            if len(m) == 0:
                continue
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            na, nb = names.get(a), names.get(b)
            if na is None or nb is None:
                continue
            total[na] += len(m)
            total[nb] += len(m)
            ia, ib = by_name.get(na), by_name.get(nb)
            if ia is None or ib is None:
                continue
            b_from_a = ib.cam_from_world() * ia.cam_from_world().inverse()
            E = pycolmap.essential_matrix_from_pose(b_from_a)
            f = math.sqrt(ia.camera.mean_focal_length() * ib.camera.mean_focal_length())
            d = _sampson_px(E, normalized(a, ia)[m[:, 0]], normalized(b, ib)[m[:, 1]], f)
            k = int((d <= threshold_px).sum())
            good[na] += k
            good[nb] += k
    finally:
        db.close()
    all_matches = sum(total.values())
    per_image = {n: good[n] / total[n] for n in total if total[n]}  # photos with no verified match: nothing to explain
    return ModelScore(sum(good.values()) / all_matches if all_matches else 0.0, per_image, threshold_px)


def _disagreement(a, b) -> float:
    """How far two models' cameras are apart: the largest distance between the centres of the photos both
    registered, after the similarity that maps ``a``'s centres onto ``b``'s, over ``b``'s spread (mean
    distance to the centroid); infinite with fewer than 3 photos in common."""
    import numpy as np
    import torch

    from rmvsnet.geometry import similarity_from_points

    ca = {im.name: im.projection_center() for im in a.images.values() if im.has_pose}
    cb = {im.name: im.projection_center() for im in b.images.values() if im.has_pose}
    common = sorted(set(ca) & set(cb))
    if len(common) < 3:
        return math.inf
    A = torch.from_numpy(np.stack([ca[n] for n in common])).double()  # (N, 3)
    B = torch.from_numpy(np.stack([cb[n] for n in common])).double()
    sc, R, t = similarity_from_points(A[None], B[None])
    spread = float((B - B.mean(0)).norm(dim=-1).mean())
    return float((sc[0] * A @ R[0].T + t[0] - B).norm(dim=-1).max()) / max(spread, 1e-12)


def _take_out_confirmed(after, before, dropped: set[str], posed: set[str], apart: float = CONFIRM_APART) -> bool:
    """Whether taking the cameras ``dropped`` out of the model ``before`` and posing them again from the rest
    (``posed``: the photos posed again; ``after``: the model then) confirmed SfM's poses: every one of them posed again,
    no other photo, and ``after`` within ``apart`` of ``before`` (:func:`_disagreement`, of the camera spread). Then
    ``before`` stands: adjusted with every camera (the principal point and focal length free through wide lenses), it
    is better determined than the rest adjusted without them (tuning walk 40000, 8 views: 0.64 % of the spread, against
    0.98-1.34 % posed again; docs/RESULTS.md)."""
    return bool(dropped) and posed == dropped and _disagreement(after, before) <= apart


def _leave_one_out(rec, sigma: dict[str, float], db_path: Path, image_dir: Path, num_threads: int, pp_mode: str,
                   seed: int = 0, say=None) -> tuple[object, dict[str, float]]:
    """Each of the (at most :data:`PROBE_MAX`) least determined cameras of ``rec`` whose position σ (``sigma``, of
    the spread) is above :data:`PROBE_SIGMA` and not above :data:`MAX_POSITION_SIGMA`, one at a time: taken out,
    the rest polished (:func:`_polish`), posed again from the rest alone
    (:func:`rmvsnet.pipeline.sfm_dense.register_densely`: its SIFT matches with the model, else densely, with its
    checks) and polished with it. The new model is kept when it is more than :data:`CONFIRM_APART` from the model
    before (:func:`_disagreement`): SfM's own pose rested on points triangulated with the camera itself, the new
    one on points that do not depend on it. Else, or when the photo is refused, the model stays as it was, and so
    does the database (the pose's guided matches are not kept). Returns the model and, per camera moved, how far
    the models were apart. On a generated 30-view row of wide baselines (seed 50001) the last camera, σ 2.3 %,
    was 4.3 % of the spread off, a second minimum of the bundle adjustment; posed again from the rest, the row is
    0.52 % off (docs/RESULTS.md)."""
    from rmvsnet.pipeline.sfm_dense import register_densely

    moved: dict[str, float] = {}
    probes = sorted((n for n, v in sigma.items() if PROBE_SIGMA < v <= MAX_POSITION_SIGMA), key=lambda n: -sigma[n])
    for name in probes[:PROBE_MAX]:
        backup = db_path.with_name(db_path.name + ".probe")
        shutil.copyfile(db_path, backup)
        keep = False
        try:
            rest = _polish(_without(rec, {name}), db_path, image_dir, num_threads, principal_point=pp_mode)
            found = register_densely(rest, db_path, image_dir, [name], progress=say, seed=seed).get(name)
            if found is not None and found.accepted:
                after = _polish(rest, db_path, image_dir, num_threads, principal_point=pp_mode)
                apart = _disagreement(after, rec)
                keep = apart > CONFIRM_APART and after.num_reg_images() == rec.num_reg_images()
                if keep:
                    rec, moved[name] = after, apart
        finally:  # the probe's guided matches stay in the database only when its pose is kept
            if keep:
                backup.unlink()
            else:
                os.replace(backup, db_path)
    return rec, moved


def _without(rec, names: set[str]):
    """A copy of the pycolmap model ``rec`` with the photos ``names`` deregistered."""
    import pycolmap

    out = pycolmap.Reconstruction(rec)
    for im in list(out.images.values()):
        if im.name in names:
            out.deregister_frame(im.frame_id)
    return out


def _choose(scores: list[ModelScore], max_drop: float = MAX_PHOTO_DROP) -> int:
    """Index of the model to keep, candidates listed in order of preference: the first one that the
    best-scoring model does not beat by more than ``max_drop`` on all verified matches, nor on one photo's
    matches beyond what it gains on the median photo. It is a guard against gross failures only: a camera
    placed far off loses most of its own matches (a ring whose calibrated model had two cameras 5–7 %
    explained against 59–76 %), but between two sound-looking models the one explaining more matches is
    often the worse one (tuning walk 40000: 96.5 % explained, 13 % of the camera spread off, against 94.8 %
    and 0.7 %): the principal point is held at the image centre, and poses that absorb its offset fit the
    photos better (docs/RESULTS.md). A photo a model leaves out counts as explained by 0 %, so a model with
    fewer photos is passed over for one that places them."""
    top = scores[max(range(len(scores)), key=lambda i: scores[i].consistent)]

    def keeps(s: ModelScore) -> bool:
        drops = sorted(v - s.per_image[n] for n, v in top.per_image.items())
        typical = max(drops[len(drops) // 2], 0.0)
        return top.consistent - s.consistent <= max_drop and drops[-1] - typical <= max_drop

    return next(i for i, s in enumerate(scores) if keeps(s))


def _choose_photo(photo: list, chosen: int, apart: list[float], margin: float = PHOTO_MARGIN,
                  gate: float = DISAGREE) -> int:
    """Index of the model to keep given each candidate's dense photo-consistency
    (:class:`rmvsnet.pipeline.sfm_photo.PhotoScore`, photos a model leaves out counted as unmatched), the
    choice ``chosen`` made from the verified matches (:func:`_choose`, the vote) and how far each candidate's
    cameras are from the chosen one's (``apart``, :func:`_disagreement`): among the candidates more than ``gate``
    apart, the one matching the most pixels when it matches more than ``margin`` more than ``chosen`` does, else
    ``chosen``. It settles gross disagreements only (a mirrored model, cameras a tenth of the spread off): between
    models that agree the score's differences are not the models' errors."""
    rivals = [i for i in range(len(photo)) if i != chosen and apart[i] > gate]
    if not rivals:
        return chosen
    top = max(rivals, key=lambda i: photo[i].matched_all)
    return top if photo[top].matched_all - photo[chosen].matched_all > margin else chosen


def _relaxed(mapping):
    """A copy of the mapper options with lower registration thresholds (second attempt)."""
    import copy

    m = copy.deepcopy(mapping)
    m.min_num_matches = RELAXED["min_num_matches"]
    m.mapper.init_min_num_inliers = RELAXED["init_min_num_inliers"]
    m.mapper.abs_pose_min_num_inliers = RELAXED["abs_pose_min_num_inliers"]
    m.mapper.abs_pose_min_inlier_ratio = RELAXED["abs_pose_min_inlier_ratio"]
    m.mapper.max_reg_trials = RELAXED["max_reg_trials"]
    m.mapper.init_min_tri_angle = RELAXED["init_min_tri_angle"]
    return m


def _match_stats(db_path: Path) -> tuple[dict[str, int], dict[str, tuple[int, str]]]:
    """Per photo name: its SIFT keypoint count, and its best verified pair (inlier matches, other photo)."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        images = {im.image_id: im.name for im in db.read_all_images()}
        best: dict[str, tuple[int, str]] = {}
        for pair_id, tvg in zip(*db.read_two_view_geometries(), strict=False):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            n = int(len(tvg.inlier_matches))
            for x, y in ((a, b), (b, a)):
                if images.get(x) and n > best.get(images[x], (0, ""))[0]:
                    best[images[x]] = (n, images.get(y, "?"))
        keypoints = {name: int(db.num_keypoints_for_image(iid)) for iid, name in images.items()}
    finally:
        db.close()
    return keypoints, best


def _match_partners(db_path: Path) -> dict[str, set[str]]:
    """Per photo name: the photos it has at least one geometrically verified match with."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        images = {im.image_id: im.name for im in db.read_all_images()}
        partners: dict[str, set[str]] = {}
        for pair_id, tvg in zip(*db.read_two_view_geometries(), strict=False):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            if len(tvg.inlier_matches) and a in images and b in images:
                partners.setdefault(images[a], set()).add(images[b])
                partners.setdefault(images[b], set()).add(images[a])
    finally:
        db.close()
    return partners


def _median_keypoints(db_path: Path) -> int:
    """The median photo's SIFT keypoint count in the database."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        counts = sorted(int(db.num_keypoints_for_image(im.image_id)) for im in db.read_all_images())
    finally:
        db.close()
    return counts[len(counts) // 2] if counts else 0


def _registrable(stats: tuple[dict[str, int], dict[str, tuple[int, str]]], names: list[str]) -> int:
    """How many photos a mapper could register: enough features and at least one verified match."""
    keypoints, best = stats
    return sum(keypoints.get(n, 0) >= MIN_FEATURES and best.get(n, (0, ""))[0] > 0 for n in names)


def _why_unregistered(stats: tuple[dict[str, int], dict[str, tuple[int, str]]], names: list[str],
                      registered: set[str], partners: dict[str, set[str]] | None = None) -> dict[str, str]:
    """One line per photo SfM left out: no features, no verified match, verified matches only with photos
    that are left out too (with ``partners``, from :func:`_match_partners`), or matched but not posed."""
    keypoints, best = stats
    out = {}
    for n in names:
        if n in registered:
            continue
        k = keypoints.get(n, 0)
        m, other = best.get(n, (0, ""))
        if k < MIN_FEATURES:
            out[n] = f"only {k} SIFT features (textureless, blurred or too small)"
        elif m == 0:
            out[n] = f"{k} features, but no geometrically verified match with any other photo (no overlap?)"
        elif partners is not None and not partners.get(n, set()) & registered:
            group = sorted(partners.get(n, set()))
            listed = ", ".join(group[:5]) + (", ..." if len(group) > 5 else "")
            out[n] = (f"{k} features, verified matches only with photos that are not registered either "
                      f"({listed}; best {m}): no overlap with the model")
        else:
            out[n] = (f"{k} features, best {m} verified matches (with {other}), but no pose could be estimated "
                      "against the model (too little overlap with the registered photos, or a wide baseline)")
    return out


def run_sfm(
    images_dir: str | os.PathLike,
    work_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    camera_model: str = "SIMPLE_RADIAL",
    shared_intrinsics: str = "auto",
    max_image_size: int = 3200,
    num_depth: int | None = None,
    num_sources: int = 10,
    depth_margin: float = DEPTH_MARGIN,
    verbose: bool = False,
    progress: Callable[[str], None] | None = None,
    seed: int = 0,
    matcher: str = "auto",
    retry: bool = True,
    mapper: str = "auto",
    refine_principal_point: bool = True,
    num_threads: int = -1,
    repeatable: bool = True,
    keep_candidates: bool = False,
    polish: bool = True,
    photo_check: str = "choose",
    dense_registration: bool = True,
) -> SfmReport:
    """Photos → rmvsnet scene with pycolmap on the CPU.

    Stages: SIFT feature extraction (the EXIF focal length, when a photo has one, is COLMAP's prior;
    again with a lower peak threshold when the median photo has fewer than ``LOW_TEXTURE_FEATURES``),
    matching with guided matching (exhaustive up to ``EXHAUSTIVE_MAX_VIEWS`` photos, else sequential
    in name order), mapping: with ``mapper="auto"`` focal lengths from the pairs' fundamental matrices
    (``calibrate_view_graph``), global mapping (GLOMAP: rotation averaging, global positioning, bundle
    adjustment), global mapping from COLMAP's focal guess, then, only when both leave photos out or
    fail, incremental mapping; the candidates are scored by the verified matches they explain
    (:func:`score_model`) and the first one not far worse for any photo is kept (:func:`_choose`); where a
    candidate's cameras are more than ``DISAGREE`` of the spread from the kept one's, a dense photo-consistency
    check can keep it instead (``photo_check``, :func:`_choose_photo`); when
    photos are still left out, a relaxed incremental attempt (:data:`RELAXED`) that
    continues from the kept model (registering into it; its poses are refined, not replaced); with one
    shared camera the principal point is estimated in the polish (freed through lenses of at least
    ``MIN_PP_FOV``, pulled toward the image centre by a prior through narrower ones: :data:`PP_PRIOR`)
    (:func:`_polish`: every verified match triangulated from the kept poses, a bundle adjustment with a
    Cauchy loss); cameras whose position is poorly determined (:func:`position_uncertainty`) are taken out when
    they are a minority; photos still left out, and those, are posed again from their SIFT matches with the model
    or by dense photometric alignment and join the model only when the checks pass (``dense_registration``,
    :mod:`rmvsnet.pipeline.sfm_dense`), the model then polished again; undistortion
    to pinhole (``pycolmap.undistort_images``), then :func:`colmap_to_scene`. COLMAP's files stay in
    ``work_dir`` (``database.db``, ``sparse/``, ``undistorted/``; ``upright/``, photos turned by their
    EXIF orientation, which COLMAP ignores, when any has one) for users who continue in COLMAP;
    ``work_dir`` must be new, empty or one an earlier run wrote (its contents are replaced). Photos SfM
    cannot register are left out, each named with the reason in the report and a warning.

    Args:
        images_dir: folder of photos (sub-folders allowed).
        work_dir: folder for COLMAP's files. out_dir: scene folder to write.
        camera_model: COLMAP model estimated during SfM (undistortion makes it pinhole afterwards).
        shared_intrinsics: ``yes``: all photos share one camera (one device, fixed zoom); ``no``: one
            camera per photo; ``auto``: shared when all photos have one size and the same EXIF make,
            model and focal length.
        max_image_size: feature extraction downsizes larger images to this.
        num_depth, num_sources, depth_margin: passed to :func:`colmap_to_scene`.
        verbose: show COLMAP's own log. progress: called with one line per stage.
        seed: COLMAP's random seed (RANSAC), for repeatable runs.
        matcher: ``exhaustive``, ``sequential`` (photos in name order, e.g. a video or a walk) or ``auto``.
        retry: run the relaxed incremental attempt when photos are left out.
        mapper: ``auto`` (global, then incremental if photos are left out), ``global`` or ``incremental``
            (COLMAP's incremental mapper alone, the earlier default).
        refine_principal_point: with one shared camera, the principal point is estimated too: through a lens of
            at least ``MIN_PP_FOV`` freed, in the polish (:func:`_polish`) or without it in a final bundle
            adjustment (:func:`_refine_principal_point`); through a narrower lens, in the polish only, with a
            prior at the image centre (:func:`_principal_point_with_prior`).
        num_threads: COLMAP's threads (-1: all cores): for the feature extraction, and with ``repeatable=False``
            for every stage.
        repeatable: the same photos give the same cameras: the photos are entered into the database in name
            order before the feature extraction (its threads would number them in the order they finish), and
            matching, mapping and the adjustments run on one thread (with several, RANSAC's random draws and the
            adjustments' sums depend on the threads' timing; on one 8-view row 14 runs on all cores
            ended 0.60-1.47 % of the camera spread off, docs/RESULTS.md). The extraction gives the same features
            on any number of threads. ``False``: every stage on ``num_threads`` (faster on many cores).
        keep_candidates: keep every candidate model's folder in ``work_dir`` (the kept one is moved to
            ``sparse/0``), listed in the report's ``candidates``.
        polish: the kept model's points triangulated again from every verified match and a robust bundle
            adjustment (:func:`_polish`).
        photo_check: ``report``: each candidate model's dense photo-consistency
            (:func:`rmvsnet.pipeline.sfm_photo.model_photo_score`) in the report; ``choose``: where a candidate's
            cameras are more than ``DISAGREE`` of the spread from the chosen model's, the check runs and can keep
            it instead (:func:`_choose_photo`); ``off``: neither.
        dense_registration: with one shared camera, photos still left out after the retry, and the cameras taken
            out for their position uncertainty, are posed again from their SIFT matches with the model or by direct
            photometric alignment against the registered photos' depth maps, checked, and matched along that
            pose (:func:`rmvsnet.pipeline.sfm_dense.register_densely`), after the polish; those that pass join
            the model, which is polished again. When every camera taken out comes back within
            :data:`CONFIRM_APART` of where SfM had it, SfM's model is kept (:func:`_take_out_confirmed`). When none
            is taken out, the least determined cameras are posed again from the rest, and moved when the models
            then disagree (:func:`_leave_one_out`).

    The report also holds each camera's position uncertainty (:func:`position_uncertainty`) and warns when one is
    above :data:`MAX_POSITION_SIGMA` of the camera spread.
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
    if shared_intrinsics not in ("auto", "yes", "no"):
        raise InputError(f"shared intrinsics must be auto, yes or no, got {shared_intrinsics!r}")
    if mapper not in MAPPERS:
        raise InputError(f"mapper must be {', '.join(MAPPERS)}, got {mapper!r}")
    if photo_check not in PHOTO_CHECKS:
        raise InputError(f"photo check must be {', '.join(PHOTO_CHECKS)}, got {photo_check!r}")
    if matcher not in ("auto", "exhaustive", "sequential"):
        raise InputError(f"matcher must be auto, exhaustive or sequential, got {matcher!r}")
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
    for d in (sparse_root, undist, upright, *(work_dir / k for k in SCRATCH)):
        if d.exists():
            shutil.rmtree(d)
    sparse_root.mkdir(parents=True)
    colmap_images, unknown_turns = _upright_photos(images_dir, names, upright)  # COLMAP ignores EXIF orientation
    seconds: dict[str, float] = {}
    quiet = int(pycolmap.logging.Level.ERROR.value)
    cpu = pycolmap.Device.cpu
    pycolmap.set_random_seed(seed)

    def stage(key: str, text: str, fn):
        say(f"{text} ...")
        t0 = time.perf_counter()
        out = fn()
        seconds[key] = seconds.get(key, 0.0) + time.perf_counter() - t0
        if not verbose:  # GLOMAP's calls turn COLMAP's log back on
            pycolmap.logging.minloglevel = max(quiet, int(pycolmap.logging.minloglevel))
        return out

    with _colmap_log(verbose):
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera_model
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.max_image_size = max_image_size
        extraction.use_gpu = False
        extraction.num_threads = num_threads
        shared = shared_intrinsics == "yes" or (shared_intrinsics == "auto" and _same_camera(colmap_images, names))
        mode = pycolmap.CameraMode.SINGLE if shared else pycolmap.CameraMode.PER_IMAGE

        def extract() -> None:
            if repeatable:  # image ids in name order, whatever order the extraction threads finish in
                pycolmap.Database.open(str(db)).close()
                pycolmap.import_images(db, colmap_images, mode, names, reader)
            pycolmap.extract_features(db, colmap_images, image_names=names, camera_mode=mode, reader_options=reader,
                                      extraction_options=extraction, device=cpu)

        stage("features", f"[1/5] extracting SIFT features from {len(names)} images "
              f"({'one shared camera' if shared else 'one camera per photo'})", extract)
        typical = _median_keypoints(db)
        if typical < LOW_TEXTURE_FEATURES:  # a low-texture scene: more, weaker features place the cameras better
            db.unlink()
            extraction.sift.peak_threshold = LOW_TEXTURE_PEAK_THRESHOLD
            stage("features", f"[1/5] {typical} SIFT features in the median photo: extracting again with peak "
                  f"threshold {LOW_TEXTURE_PEAK_THRESHOLD}", extract)
        if repeatable:  # from here on one thread: see ``repeatable``
            num_threads = 1
        matching = pycolmap.FeatureMatchingOptions()
        matching.use_gpu = False
        matching.num_threads = num_threads
        matching.guided_matching = GUIDED_MATCHING
        exhaustive = matcher == "exhaustive" or (matcher == "auto" and len(names) <= EXHAUSTIVE_MAX_VIEWS)
        if exhaustive:
            stage("matching", f"[2/5] matching all {len(names) * (len(names) - 1) // 2} image pairs",
                  lambda: pycolmap.match_exhaustive(db, matching_options=matching, device=cpu))
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = SEQUENTIAL_OVERLAP
            pairing.loop_detection = False  # needs a vocabulary tree file
            stage("matching", f"[2/5] matching each photo with the next {SEQUENTIAL_OVERLAP} (name order)",
                  lambda: pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing,
                                                    device=cpu))
        mapping = pycolmap.IncrementalPipelineOptions()
        mapping.random_seed = seed
        mapping.num_threads = num_threads
        tried: list[tuple[str, pycolmap.Reconstruction, Path, int]] = []  # (mapper, model, folder, models made)
        runs = []

        def attempt(name: str, fn, root: Path) -> None:
            root.mkdir(parents=True, exist_ok=True)
            runs.append(name)
            models = fn(root)
            if models:
                k = max(models, key=lambda k: models[k].num_reg_images())
                tried.append((name, models[k], root / str(k), len(models)))

        stats = _match_stats(db)
        reachable = _registrable(stats, names)  # photos without features or matches cannot be registered

        def short() -> bool:  # no model yet, or the best one leaves out photos a mapper could register
            return not tried or max(t[1].num_reg_images() for t in tried) < reachable

        if mapper in ("auto", "global"):
            # GLOMAP needs focal lengths near the truth: estimate them from the pairs' fundamental matrices
            # (EXIF priors are cross-checked; COLMAP's default guess, 1.2 x the longer side, is a 45 degree
            # lens, and on walk 50002 the global mapper failed from it). The calibration also marks pairs
            # whose calibrated pose fails its checks as degenerate, which can cut photos off (objects
            # 50001, 50002): it runs on a copy of the database.
            calibrated = work_dir / "sparse_global" / "database.db"
            calibrated.parent.mkdir(parents=True)
            shutil.copyfile(db, calibrated)
            calibration = pycolmap.ViewGraphCalibrationOptions()
            glomap = _global_options(seed, num_threads)
            calibration.random_seed = seed
            if stage("calibration", "[3/5] calibrating focal lengths from the image pairs",
                     lambda: pycolmap.calibrate_view_graph(calibrated, calibration)):
                stage("mapping", "[3/5] global mapping (rotation averaging, global positioning)",
                      lambda: attempt("global", lambda root: pycolmap.global_mapping(
                          calibrated, colmap_images, root, options=glomap), calibrated.parent))
            # the calibration can also mislead the global mapper (ring 50002: one camera 76 % of the spread
            # off, rotations 0.6 deg): the model from COLMAP's guess is always made, and the two are scored
            stage("mapping", "[3/5] global mapping from the default focal length guess",
                  lambda: attempt("global (uncalibrated)", lambda root: pycolmap.global_mapping(
                      db, colmap_images, root, options=glomap), work_dir / "sparse_global_guess"))
        if mapper == "incremental" or (mapper == "auto" and short()):
            stage("mapping_incremental", "[3/5] incremental mapping"
                  + (" (the global models left photos out)" if mapper == "auto" else ""),
                  lambda: attempt("incremental", lambda root: pycolmap.incremental_mapping(
                      db, colmap_images, root, options=mapping), work_dir / "sparse_incremental"))
        consensus = ""
        unsettled = False
        glob = [t for t in tried if t[0].startswith("global")]
        if mapper == "auto" and len(glob) == 2 and (gap := _disagreement(glob[0][1], glob[1][1])) > DISAGREE:
            # the two global models disagree: one of them is wrong (ring 50002: one camera 91 % of the spread
            # off in the calibrated model), and their scores do not say which; the incremental model votes
            if not any(t[0] == "incremental" for t in tried):
                stage("mapping_incremental", f"[3/5] the global models disagree ({100 * gap:.0f} % of the camera "
                      "spread): incremental mapping to decide",
                      lambda: attempt("incremental", lambda root: pycolmap.incremental_mapping(
                          db, colmap_images, root, options=mapping), work_dir / "sparse_incremental"))
            inc = [t for t in tried if t[0] == "incremental"]
            agree = [g for g in glob if inc and _disagreement(g[1], inc[0][1]) <= AGREE]
            if len(agree) == 1:
                tried.remove(agree[0])
                tried.insert(0, agree[0])
                consensus = (f"the global models disagree by {100 * gap:.0f} % of the camera spread; kept the one the "
                             "incremental model agrees with")
            else:
                consensus = (f"the global models disagree by {100 * gap:.0f} % of the camera spread and the "
                             "incremental model agrees with neither")
                unsettled = True  # warned below unless the photo-consistency check settles it
        if not tried:
            raise InputError("structure from motion registered no images: the photos may not overlap, may be "
                             "too few or too textureless (run with --verbose for COLMAP's log)", images_dir)
        attempts = len(runs)
        scores = stage("scoring", "[3/5] scoring the candidate models against the verified matches",
                       lambda: [score_model(t[1], db, SCORE_THRESHOLD_PX) for t in tried])
        chosen = _choose(scores)
        photo: list = []
        apart = [0.0 if i == chosen else _disagreement(t[1], tried[chosen][1]) for i, t in enumerate(tried)]
        if photo_check == "report" or (photo_check == "choose" and max(apart) > DISAGREE):
            # only where a candidate's cameras are far from the chosen one's does the check decide anything
            from rmvsnet.pipeline.sfm_photo import model_photo_score

            photo = stage("photo_check", "[3/5] dense photo-consistency of the candidate models",
                          lambda: [model_photo_score(t[1], colmap_images, names) for t in tried])
            if photo_check == "choose":
                by_photo = _choose_photo(photo, chosen, apart)
                if by_photo != chosen:
                    consensus = (f"{consensus}; " if consensus else "") + (
                        f"kept {tried[by_photo][0]} over {tried[chosen][0]}: dense photo-consistency "
                        f"{100 * photo[by_photo].matched_all:.1f} % against {100 * photo[chosen].matched_all:.1f} %")
                    chosen = by_photo
                    unsettled = False
        if unsettled:
            consensus += ": the cameras may be unreliable"
            logger.warning("SfM: %s", consensus)
        used, rec, kept, num_models = tried[chosen]
        candidates = {t[0]: sparse_root / "0" if i == chosen else t[2] for i, t in enumerate(tried)}
        if retry and rec.num_reg_images() < reachable:
            # continue from the kept model with lower thresholds: the left-out photos (and those of the
            # smaller models) are registered into it, a merge that keeps one frame
            retry_root = work_dir / "sparse_retry"
            retry_root.mkdir()
            more = stage("mapping_retry", f"[3/5] {len(names) - rec.num_reg_images()} photo(s) left out: "
                         "incremental mapping again with relaxed thresholds",
                         lambda: pycolmap.incremental_mapping(db, colmap_images, retry_root, options=_relaxed(mapping),
                                                              input_path=kept))
            attempts += 1
            if more:
                k = max(more, key=lambda k: more[k].num_reg_images())
                if more[k].num_reg_images() > rec.num_reg_images():
                    rec, kept, used = more[k], retry_root / str(k), f"{used} + relaxed incremental"
                    kept.mkdir(exist_ok=True)  # continuing from a model, COLMAP does not always write it
                    rec.write(str(kept))
        best = "0"
        shutil.move(kept, sparse_root / best)
        wide = _min_fov_deg(rec) >= MIN_PP_FOV
        turned_half: list[str] = []
        pp_mode = "held" if not (shared and refine_principal_point) else "free" if wide else "prior"
        if pp_mode == "free" and not polish:
            rec = stage("refinement", "[3/5] bundle adjustment with the principal point",
                        lambda: _refine_principal_point(rec, sparse_root / best, num_threads))
        # through wide lenses the polish frees the principal point itself: on the tuning walks and rows that took the
        # worst centre error from 1.56 % (a squared-loss adjustment with it, then the polish holding it) to 0.89 %
        if polish:
            rec = stage("polish", "[3/5] triangulating every verified match from the kept poses, robust bundle "
                        f"adjustment{PP_STAGE[pp_mode]}",
                        lambda: _polish(rec, db, colmap_images, num_threads, principal_point=pp_mode))
            todo = [n for n in unknown_turns if n in {im.name for im in rec.images.values() if im.has_pose}]
            if todo and pp_mode != "held":
                turned_half = stage("turns", f"[3/5] {len(todo)} photo(s) turned a quarter with no EXIF tag: which way "
                                    "round fits the shared camera", lambda: _choose_half_turns(rec, todo, num_threads))
                if turned_half:
                    rec = _apply_half_turns(rec, turned_half, db, colmap_images)
                    rec = stage("polish", f"[3/5] {len(turned_half)} photo(s) turned 180°: triangulating and "
                                "adjusting again", lambda: _polish(rec, db, colmap_images, num_threads,
                                                                  principal_point=pp_mode))
            rec.write(str(sparse_root / best))
        dense: dict = {}
        dropped: dict[str, float] = {}
        confirmed: list[str] = []
        left = [n for n in names if stats[0].get(n, 0) >= MIN_FEATURES
                and n not in {im.name for im in rec.images.values() if im.has_pose}]
        sigma = stage("uncertainty", "[3/5] camera position uncertainty (bundle adjustment covariance)",
                      lambda: position_uncertainty(rec, num_threads=num_threads))
        weak = sorted(n for n, v in sigma.items() if v > MAX_POSITION_SIGMA)
        before, before_sigma = rec, sigma  # the model as SfM and the polish left it
        if dense_registration and shared and weak and len(weak) <= MAX_WEAK_FRACTION * rec.num_reg_images():
            # a minority of cameras hangs on the rest by little (tuning rows: a block posed 68 deg wrong, a bent or
            # folded end): they are taken out and posed again densely against the well-determined rest
            rec = _without(rec, set(weak))
            dropped = {n: sigma[n] for n in weak}
            left += weak
            if polish:  # the rest adjusted again without them
                rec = stage("polish", f"[3/5] {len(weak)} camera(s) poorly determined, taken out: triangulating and "
                            "adjusting the rest again", lambda: _polish(rec, db, colmap_images, num_threads,
                                                                        principal_point=pp_mode))
        moved: dict[str, float] = {}
        if dense_registration and shared and polish and not dropped:
            rec, moved = stage("probe", "[3/5] the least determined cameras posed again from the rest",
                               lambda: _leave_one_out(rec, sigma, db, colmap_images, num_threads, pp_mode, seed, say))
            if moved:
                used = f"{used} + cameras posed again from the rest"
                rec.write(str(sparse_root / best))
                sigma = stage("uncertainty", "[3/5] camera position uncertainty (bundle adjustment covariance)",
                              lambda: position_uncertainty(rec, num_threads=num_threads))
        if dense_registration and shared and left:
            # after the polish: its poses lend the depth maps; a photo posed in one round is triangulated (polished
            # with the rest) before it lends its own depths to the next; each round tries the photos most like the
            # registered ones first
            from rmvsnet.pipeline.sfm_dense import MAX_TRIES, register_densely

            refused: set[str] = set()  # tried since the model last changed, and refused
            for _round in range(2 * len(left)):
                todo = [n for n in left if not (n in dense and dense[n].accepted) and n not in refused]
                if not todo:
                    break
                rec = pycolmap.Reconstruction(rec)
                found = stage("dense", f"[3/5] {len(todo)} photo(s) left out: posing them from their SIFT matches "
                              "with the model or by dense photometric alignment",
                              lambda rec=rec, todo=todo: register_densely(rec, db, colmap_images, todo, progress=say,
                                                                          seed=seed, max_tries=MAX_TRIES))
                dense.update(found)
                if not any(d.accepted for d in found.values()):
                    refused |= set(found)  # the model is as it was: try the others
                    continue
                refused.clear()
                if polish:
                    rec = stage("polish", "[3/5] triangulating and adjusting again with the photos posed densely",
                                lambda rec=rec: _polish(rec, db, colmap_images, num_threads,
                                                        principal_point=pp_mode))
            posed = {n for n, d in dense.items() if d.accepted}
            if _take_out_confirmed(rec, before, set(dropped), posed):
                rec, sigma, confirmed = before, before_sigma, sorted(dropped)
                rec.write(str(sparse_root / best))
                say(f"[3/5] {len(confirmed)} camera(s) taken out were posed again within "
                    f"{100 * CONFIRM_APART:.0f} % of the camera spread of where SfM had them: keeping the model "
                    "with them as SfM posed it")
                used = f"{used} (poorly determined cameras confirmed)"
            elif dropped or posed:
                used = f"{used} + photos posed again"
                rec.write(str(sparse_root / best))
                sigma = stage("uncertainty", "[3/5] camera position uncertainty (bundle adjustment covariance)",
                              lambda: position_uncertainty(rec, num_threads=num_threads))
        loose = sorted((n for n, v in sigma.items() if v > MAX_POSITION_SIGMA), key=lambda n: -sigma[n])
        if loose:
            logger.warning("SfM: the positions of %d camera(s) are poorly determined relative to the best-connected "
                           "ones (%s at %g px of reprojection noise: %s); depth maps and the fused cloud from them "
                           "may be wrong", len(loose), "not determined at all" if math.isinf(sigma[loose[0]]) else
                           f"up to {100 * sigma[loose[0]]:.0f} % of the camera spread", POSITION_NOISE_PX,
                           ", ".join(loose[:5]) + (", ..." if len(loose) > 5 else ""))
        for d in SCRATCH if not keep_candidates else ():
            shutil.rmtree(work_dir / d, ignore_errors=True)
        if num_models > 1:
            logger.warning("SfM split the photos into %d models; keeping one with %d of %d images",
                           num_models, rec.num_reg_images(), len(names))
        model_dir = sparse_root / str(best)
        registered = {im.name for im in rec.images.values() if im.has_pose}
        reasons = _why_unregistered(stats, names, registered, _match_partners(db) if len(registered) < len(names)
                                    else None)
        for n in dropped:
            if n in reasons:
                d = dense.get(n)
                reasons[n] = (f"SfM posed it, but its position was poorly determined ({100 * dropped[n]:.0f} % of the "
                              f"camera spread at {POSITION_NOISE_PX:g} px) and it was taken out; posing it again: "
                              + (d.why if d is not None else "not tried"))
        for n, d in dense.items():
            if n in reasons and n not in dropped and not d.accepted:
                reasons[n] += f"; posing it again: {d.why}"
        unregistered = sorted(reasons)
        for n in unregistered:
            logger.warning("SfM could not register %s: %s", n, reasons[n])
        stage("undistortion", "[4/5] undistorting to pinhole",
              lambda: pycolmap.undistort_images(undist, model_dir, colmap_images))
    conversion = stage("conversion", "[5/5] writing the scene",
                       lambda: colmap_to_scene(undist / "sparse", undist / "images", out_dir, num_depth=num_depth,
                                               num_sources=num_sources, depth_margin=depth_margin))
    return SfmReport(work_dir, model_dir, len(names), rec.num_reg_images(), num_models,
                     float(rec.compute_mean_reprojection_error()), seconds, conversion, unregistered, reasons,
                     attempts, used, {t[0]: v.consistent for t, v in zip(tried, scores, strict=True)},
                     candidates if keep_candidates else {}, consensus,
                     {t[0]: p.matched_all for t, p in zip(tried, photo, strict=False)},
                     {t[0]: p.consistent_all for t, p in zip(tried, photo, strict=False)},  # photo: [] when not run
                     sorted(n for n, d in dense.items() if d.accepted and n not in confirmed), sigma,
                     {n: d.method for n, d in dense.items() if d.accepted and n not in confirmed}, turned_half,
                     confirmed, moved)
