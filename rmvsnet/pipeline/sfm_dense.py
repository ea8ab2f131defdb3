"""Posing the photos SfM leaves out (or takes out), from their SIFT matches with the model or by direct
photometric alignment, then matching them along that pose.

COLMAP registers a photo from its verified SIFT matches with the model. A photo of a smooth or striped surface
can overlap its neighbours well and still have too few matches that pass verification; it is left out. A photo
at the end of a row of cameras seeing distant scenery can be registered wrongly (the few model points it sees pin
its pose poorly) and is then taken out by :func:`rmvsnet.pipeline.sfm.run_sfm` for its position uncertainty.

Each such photo is posed in up to two ways, and each pose is checked before the photo joins the model:

1. From its SIFT matches (putative and verified) with the registered photos (:func:`_sift_pose`): the relative
   pose to each of the photos it matches most, its baseline length set by the model's points, and COLMAP's
   absolute pose from those points, each refined on the points and all its matches together; the fit that
   reprojects the most model points is kept. It is refused when the points pin its position poorly (a standard
   deviation above :data:`rmvsnet.pipeline.sfm.MAX_POSITION_SIGMA` of the camera spread at 1 px) or when another
   pose fits them about as well (:data:`AMBIGUITY`; repeated structure). Then the last three checks below.
2. When that fails: densely (:func:`rmvsnet.geometry.direct_alignment.align_pose`) against the depth maps of
   the registered photos that look most like it (a windowed-ZNCC plane sweep of the model's own photos,
   :func:`rmvsnet.pipeline.sfm_photo.photo_consistency`, at :data:`LONG_SIDE` px), from several starts near each
   of them. All four checks.

The checks:

- (a dense pose) its alignment cost is no worse than :data:`COST_FACTOR` times the worst cost of registered
  photos aligned the same way from their own poses (a leave-one-out calibration on the model itself);
- at that pose its textured pixels match densely (the ZNCC sweep against its nearest registered cameras) at
  least :data:`MIN_MATCHED_FRACTION` as often as the registered photos' do (the median);
- of its own putative SIFT matches (made before any pose, the ones that failed verification), at least
  :data:`MIN_AGREEING` with one registered photo, and :data:`MIN_AGREEING_FRACTION` of them, lie near that pose's
  epipolar lines (a smooth texture can fit a wrong pose densely; it does not move unverified matches onto it);
- SIFT matching along that pose's epipolar lines (:func:`guided_matches`) finds at least :data:`MIN_MATCHES`
  matches with the model's photos; they are written to the COLMAP database as verified pairs, so the polish
  (:func:`rmvsnet.pipeline.sfm._polish`) triangulates them and refines the new pose by bundle adjustment with
  the rest, and the scene conversion gets points (depth range, source views) for the photo.

A photo that fails is left out as before, and the report says which check it failed.

Convention: COLMAP's model (world→camera), pixel centres at 0.5 in COLMAP's keypoints and at integers in the
low-resolution arrays (:func:`rmvsnet.pipeline.sfm_photo.model_views`).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from rmvsnet.geometry import camera_centers, depth_to_points
from rmvsnet.geometry.direct_alignment import align_pose, local_std
from rmvsnet.pipeline.sfm import MAX_POSITION_SIGMA
from rmvsnet.pipeline.sfm_photo import (
    DEPTH_MARGIN,
    DEPTH_PERCENTILES,
    ZNCC_MIN,
    low_res_photo,
    model_views,
    photo_consistency,
)

__all__ = ["DensePose", "guided_matches", "register_densely"]

logger = logging.getLogger(__name__)

LONG_SIDE = 128  # px, working resolution (as the photo-consistency check)
NUM_DEPTH = 48  # planes of the references' depth sweep
NUM_REFERENCES = 3  # registered photos most like the left-out one, posed against jointly
THUMB_SIDE = 32  # px, thumbnails for choosing the references
MAX_SHIFT = 0.3  # of the thumbnail's size: the shifts tried when comparing thumbnails
MIN_CONFIDENCE = 0.5  # a reference pixel's winning ZNCC, to lend its depth
MIN_TEXTURE = 0.04  # a reference pixel's local grey-level standard deviation (flat pixels say nothing)
MAX_POINTS = 4000  # per reference
MIN_INSIDE = 0.5  # of the references' points, in front of the posed photo and inside it
COST_FACTOR = 1.5
MIN_MATCHED_FRACTION = 0.6
MIN_AGREEING = 8  # putative (unverified) SIFT matches with one registered photo that agree with the dense pose
MIN_AGREEING_FRACTION = 0.3  # of that pair's putative matches
MIN_MATCHES = 30  # guided SIFT matches with the model, all pairs together
GUIDED_PX = 3.0  # epipolar distance for a guided match, full-resolution pixels
GUIDED_RATIO = 0.85  # Lowe's ratio among the candidates near the epipolar line
NUM_CALIBRATION = 4  # registered photos aligned from their own poses to set the cost threshold
MAX_TRIES = 2  # photos tried per round by run_sfm: those most like the registered ones
SIFT_PARTNERS = 3  # registered photos a left-out one matches most: each lends a relative-pose candidate
MIN_SUPPORT_POINTS = 8  # model points a SIFT pose must reproject within GUIDED_PX
PROBE_STEPS = (0.5, 1.0, 2.0)  # SIFT pose: starts this many camera steps away, looking for another minimum
AMBIGUITY = 0.2  # ... as good as the best when it reprojects at least 1 - this of the best one's model points


@dataclass
class DensePose:
    """What :func:`register_densely` found for one left-out photo; ``accepted`` when it joined the model,
    else ``why`` names the check it failed."""

    name: str
    accepted: bool
    why: str = ""
    cost: float = float("nan")
    threshold: float = float("nan")
    inside: float = 0.0
    matched: float = 0.0
    matched_median: float = 0.0
    putative: int = 0
    agreeing: int = 0
    matches: int = 0
    references: list[str] = field(default_factory=list)
    cam_from_world: np.ndarray | None = None
    method: str = "dense"  # "SIFT": from its SIFT matches with the model (:func:`_sift_pose`); "dense": aligned
    support: int = 0  # SIFT: model points and putative matches agreeing with the pose
    sigma: float = float("nan")  # SIFT: its position's standard deviation from the model's points, of the spread


class _Depths:
    """The references' depth maps, swept on first use (a sweep costs about 1-2 s per photo at 128 px)."""

    def __init__(self, images, K, E, rng, nb):
        self.images, self.K, self.E, self.rng, self.nb = images, K, E, rng, nb
        self.depth = torch.zeros(images.shape[0], *images.shape[-2:])
        self.best = torch.full_like(self.depth, -1.0)
        self.matched: dict[int, float | None] = {}

    def need(self, views) -> None:
        todo = [v for v in dict.fromkeys(views) if v not in self.matched]
        if not todo:
            return
        nb = torch.full_like(self.nb, -1)
        nb[todo] = self.nb[todo]
        out = photo_consistency(self.images, self.K, self.E, self.rng, nb, num_depth=NUM_DEPTH)
        for v in todo:
            self.depth[v], self.best[v] = out["depth"][v], out["best"][v]
            self.matched[v] = _textured_matched(self.images[v], self.best[v])


def _textured_matched(image: torch.Tensor, best: torch.Tensor) -> float | None:
    """The fraction of the textured pixels of ``image`` (3, h, w) (local grey-level deviation at least
    :data:`MIN_TEXTURE`) whose best ZNCC ``best`` (h, w) reaches ``ZNCC_MIN``: flat pixels (a sky, a smooth wall)
    cannot match at any pose, so they are left out of both counts. None when no pixel is textured."""
    textured = local_std(image[None])[0, 0] >= MIN_TEXTURE
    if not bool(textured.any()):
        return None
    return float((best[textured] >= ZNCC_MIN).float().mean())


def _thumb(image: torch.Tensor) -> torch.Tensor:
    """(h, w) grey thumbnail, longer side :data:`THUMB_SIDE`."""
    _, H, W = image.shape
    s = THUMB_SIDE / max(H, W)
    return F.interpolate(image.mean(0)[None, None], size=(max(4, round(H * s)), max(4, round(W * s))),
                         mode="area")[0, 0]


def _similarity(q: torch.Tensor, refs: torch.Tensor) -> torch.Tensor:
    """(R,) the best ZNCC of thumbnail ``q`` (h, w) with each of ``refs`` (R, h, w) over shifts up to
    :data:`MAX_SHIFT` of the size (the overlap at least half the thumbnail)."""
    h, w = q.shape
    best = torch.full((refs.shape[0],), -1.0)
    for dy in range(-int(MAX_SHIFT * h), int(MAX_SHIFT * h) + 1):
        for dx in range(-int(MAX_SHIFT * w), int(MAX_SHIFT * w) + 1):
            a = q[max(0, dy): h + min(0, dy), max(0, dx): w + min(0, dx)]
            b = refs[:, max(0, -dy): h + min(0, -dy), max(0, -dx): w + min(0, -dx)]
            a = (a - a.mean()) / a.std().clamp_min(1e-6)
            b = (b - b.mean((1, 2), keepdim=True)) / b.std((1, 2), keepdim=True).clamp_min(1e-6)
            best = torch.maximum(best, (a * b).mean((1, 2)))
    return best


def _starts(E_ref: torch.Tensor, step: float) -> torch.Tensor:
    """(5, 4, 4): the reference pose, and its camera moved by ``step`` left, right, up and down."""
    out = E_ref[None].repeat(5, 1, 1)
    for k, (ax, sign) in enumerate(((0, 1), (0, -1), (1, 1), (1, -1)), start=1):
        out[k, ax, 3] -= sign * step  # centre C + s·(camera axis) ⇒ t − s·e_axis
    return out


def _world_points(depth: torch.Tensor, K: torch.Tensor, E: torch.Tensor) -> torch.Tensor:
    """(H, W, 3) float64 world points of a view's depth map (H, W) with intrinsics K (3, 3) and world→camera E."""
    return depth_to_points(depth.double()[None], K.double()[None], E.double()[None])[0]


def _reference_points(v: int, images: torch.Tensor, K: torch.Tensor, E: torch.Tensor, depths: _Depths,
                      generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """World points (N, 3) and their pixels (N, 2) of view ``v``'s confident, textured depths."""
    depths.need([v])
    depth, best = depths.depth, depths.best
    ok = (depth[v] > 0) & (best[v] >= MIN_CONFIDENCE) & (local_std(images[v][None])[0, 0] >= MIN_TEXTURE)
    vv, uu = torch.nonzero(ok, as_tuple=True)
    if len(vv) > MAX_POINTS:
        keep = torch.randperm(len(vv), generator=generator)[:MAX_POINTS]
        vv, uu = vv[keep], uu[keep]
    P = _world_points(depth[v], K[v], E[v])[vv, uu]
    return P, torch.stack([uu, vv], -1).double()


def _align(target: torch.Tensor, K_t: torch.Tensor, refs: list[int], starts: torch.Tensor, images, K, E,
           depths: _Depths, generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    depths.need(refs)
    pts, uvs = zip(*(_reference_points(r, images, K, E, depths, generator) for r in refs), strict=True)
    return align_pose(target, K_t.double(), torch.cat(pts), [images[r] for r in refs], list(uvs),
                      [K[r].double() for r in refs], starts.double())


def _nearest(E_q: torch.Tensor, E: torch.Tensor, k: int, exclude: int | None = None) -> list[int]:
    """The ``k`` views of ``E`` (V, 4, 4) nearest to ``E_q``'s centre whose optical axes are within 60° of its."""
    C = camera_centers(E.double())
    c = camera_centers(E_q.double()[None])[0]
    axis = E[:, 2, :3].double()
    cos = axis @ E_q[2, :3].double()
    d = (C - c).norm(dim=-1)
    order = [int(i) for i in torch.argsort(d) if float(cos[i]) > 0.5 and int(i) != exclude]
    return order[:k]


def _essential(E_a: np.ndarray, E_b: np.ndarray) -> np.ndarray:
    """(…, 3, 3) essential matrix [t]ₓR of camera a → camera b (x_bᵀ E x_a = 0 in normalised coordinates), for
    world→camera poses ``E_a``, ``E_b`` (…, 4, 4) (leading axes broadcast)."""
    T = E_b @ np.linalg.inv(E_a)
    t = T[..., :3, 3]
    z = np.zeros_like(t[..., 0])
    tx = np.stack([z, -t[..., 2], t[..., 1], t[..., 2], z, -t[..., 0], -t[..., 1], t[..., 0], z], -1)
    return tx.reshape(*t.shape[:-1], 3, 3) @ T[..., :3, :3]


def guided_matches(kp_a: np.ndarray, desc_a: np.ndarray, cam_a, E_a: np.ndarray, kp_b: np.ndarray,
                   desc_b: np.ndarray, cam_b, E_b: np.ndarray, max_px: float = GUIDED_PX,
                   ratio: float = GUIDED_RATIO) -> np.ndarray:
    """SIFT matches (M, 2) between photos a and b along the epipolar geometry of their poses.

    Args:
        kp_a, kp_b: (N, ≥2) keypoints in COLMAP's pixels (centres at 0.5), as in the database.
        desc_a, desc_b: (N, 128) descriptors. cam_a, cam_b: their pycolmap cameras (distortion included).
        E_a, E_b: (4, 4) world→camera. max_px: distance to the epipolar line, in b's pixels (and a's: the match is
            kept only when both ways are within it). ratio: Lowe's ratio between the best and second-best
            descriptor distance among b's keypoints near a keypoint's line.

    Returns:
        (M, 2) uint32 indices (a, b), each keypoint used once (mutual best among the candidates).
    """
    if len(kp_a) == 0 or len(kp_b) == 0:
        return np.zeros((0, 2), np.uint32)
    xa = np.asarray(cam_a.cam_from_img(kp_a[:, :2].astype(np.float64)))  # (N, 2) normalised, undistorted
    xb = np.asarray(cam_b.cam_from_img(kp_b[:, :2].astype(np.float64)))
    Ess = _essential(E_a, E_b)
    ha = np.c_[xa, np.ones(len(xa))]
    hb = np.c_[xb, np.ones(len(xb))]
    lb = ha @ Ess.T  # lines in b: l = E x_a
    la = hb @ Ess  # lines in a: l = Eᵀ x_b
    num = hb @ lb.T  # (Nb, Na): x_bᵀ E x_a
    dist_b = np.abs(num) / np.linalg.norm(lb[:, :2], axis=1).clip(1e-12)[None] * cam_b.mean_focal_length()
    dist_a = np.abs(num) / np.linalg.norm(la[:, :2], axis=1).clip(1e-12)[:, None] * cam_a.mean_focal_length()
    near = (dist_b <= max_px) & (dist_a <= max_px)  # (Nb, Na)
    da = desc_a.astype(np.float32)
    db = desc_b.astype(np.float32)
    da /= np.linalg.norm(da, axis=1, keepdims=True).clip(1e-12)
    db /= np.linalg.norm(db, axis=1, keepdims=True).clip(1e-12)
    dist = np.sqrt(np.clip(2 - 2 * db @ da.T, 0, None))  # (Nb, Na)
    dist = np.where(near, dist, np.inf)
    best_b = np.argmin(dist, axis=0)  # per a
    srt = np.sort(dist, axis=0)
    ok_a = np.isfinite(srt[0]) & (srt[0] < ratio * srt[1])
    best_a = np.argmin(dist, axis=1)  # per b
    pairs = [(i, int(best_b[i])) for i in np.flatnonzero(ok_a) if best_a[best_b[i]] == i]
    return np.asarray(pairs, dtype=np.uint32).reshape(-1, 2)


def _write_pair(db, id_a: int, id_b: int, matches: np.ndarray, E_a: np.ndarray, E_b: np.ndarray) -> None:
    """Matches of images ``id_a``/``id_b`` written to the database as a verified (calibrated) pair, replacing
    what it held for the pair."""
    import pycolmap

    if id_a > id_b:
        id_a, id_b, E_a, E_b, matches = id_b, id_a, E_b, E_a, matches[:, ::-1]
    matches = np.ascontiguousarray(matches, dtype=np.uint32)
    if db.exists_matches(id_a, id_b):
        db.delete_matches(id_a, id_b)
    db.write_matches(id_a, id_b, matches)
    T = E_b @ np.linalg.inv(E_a)
    tvg = pycolmap.TwoViewGeometry()
    tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
    tvg.cam2_from_cam1 = pycolmap.Rigid3d(T[:3])
    tvg.inlier_matches = matches
    if db.exists_two_view_geometry(id_a, id_b):
        db.delete_two_view_geometry(id_a, id_b)
    db.write_two_view_geometry(id_a, id_b, tvg)


def register_densely(rec, db_path: str | os.PathLike, image_dir: str | os.PathLike, left_out: list[str],
                     progress=None, seed: int = 0, max_tries: int | None = None,
                     sift: bool = True) -> dict[str, DensePose]:
    """Pose the ``left_out`` photos (names in ``image_dir``), first from their SIFT matches with the model
    (:func:`_sift_pose`, with ``sift``), else densely, and add those that pass the checks to the pycolmap model
    ``rec`` (in place), their guided matches to the database at ``db_path`` (module docstring).
    Only photos whose camera (intrinsics) is shared with a registered photo are tried; with ``max_tries``, only that
    many, those whose thumbnails are most like a registered one's. Each is posed against the model as it is passed
    in (:func:`rmvsnet.pipeline.sfm.run_sfm` calls it again after polishing in the photos it added).

    Returns: per tried photo, a :class:`DensePose`.
    """
    import pycolmap

    say = progress or logger.info
    generator = torch.Generator().manual_seed(seed)
    db = pycolmap.Database.open(str(db_path))
    try:
        db_images = {im.name: im for im in db.read_all_images()}
        registered_cams = {im.camera_id for im in rec.images.values() if im.has_pose}
        out: dict[str, DensePose] = {}
        todo = []
        for n in left_out:
            im = db_images.get(n)
            if im is None:
                continue
            if im.camera_id not in registered_cams:
                out[n] = DensePose(n, False, "its camera is its own (no registered photo shares its intrinsics)")
                continue
            todo.append(n)
        if not todo:
            return out
        names, images, K, E, rng, nb = model_views(rec, image_dir, LONG_SIDE)
        for i in range(len(names)):  # a photo sharing too few points with the others: neighbours by pose
            if int(nb[i, 0]) < 0:
                picks = _nearest(E[i], E, nb.shape[1], exclude=i)
                nb[i] = -1
                nb[i, : len(picks)] = torch.tensor(picks, dtype=torch.long)
        depths = _Depths(images, K, E, rng, nb)
        thumbs = torch.stack([_thumb(x) for x in images])
        targets, similar, likeness = {}, {}, {}
        for n in todo:
            cam = rec.cameras[db_images[n].camera_id]
            targets[n] = low_res_photo(cam, Path(image_dir) / n, LONG_SIDE)
            sim = _similarity(_thumb(targets[n][0]), thumbs)
            similar[n] = [int(i) for i in torch.argsort(sim, descending=True)[:NUM_REFERENCES]]
            likeness[n] = float(sim.max())
        # with max_tries, the photos most like a registered one first
        tries = list(todo) if max_tries is None else sorted(todo, key=lambda n: -likeness[n])[:max_tries]
        # the cost threshold, from the references themselves aligned from their own poses
        calibration = list(dict.fromkeys(r for n in tries for r in similar[n]))[:NUM_CALIBRATION]
        threshold = _calibrate(calibration, images, K, E, depths, thumbs, generator)
        matched_median = float(np.median([m for m in depths.matched.values() if m is not None] or [0.0]))
        for n in tries:
            im_db = db_images[n]
            cam = rec.cameras[im_db.camera_id]
            target, K_t = targets[n]
            kp_q, desc_q = db.read_keypoints(im_db.image_id), db.read_descriptors(im_db.image_id).data
            others = [(db_images[names[r]].image_id, rec.cameras[db_images[names[r]].camera_id], E[r].double().numpy())
                      for r in range(len(names))]
            found = _sift_pose(db, rec, im_db.image_id, kp_q, cam, seed) if sift else None
            if found is not None:  # from its SIFT matches with the model first: no photometric ambiguity along the row
                E_s, partner, support, sigma, rival = found
                E_q = torch.from_numpy(E_s)
                near = _nearest(E_q, E, NUM_REFERENCES)
                res = DensePose(n, False, method="SIFT", support=support, matched_median=matched_median,
                                references=[names[r] for r in near], cam_from_world=E_s[:3].copy(), sigma=sigma)
                out[n] = res
                say(f"[3/5] posing {n} from its SIFT matches with the model ({partner}: {support} agree)")
                if not sigma <= MAX_POSITION_SIGMA:  # also refuses NaN
                    res.why = (f"its position is poorly determined by the model's points ({100 * sigma:.0f} % of the "
                               f"camera spread at 1 px)")
                elif rival:
                    res.why = (f"another pose {100 * rival:.0f} % of the camera spread away fits the model's points "
                               f"about as well (at least {100 * (1 - AMBIGUITY):.0f} % as many; repeated structure?)")
                elif _confirm(res, db, rec, n, im_db, kp_q, desc_q, cam, E_q, near, target, K_t, others, images, K,
                              E, names, db_images, depths):
                    continue
                sift_why = f"from its SIFT matches with the model ({partner}), {res.why}"
            else:
                sift_why = "its SIFT matches with the model give no pose" if sift else ""
            refs = similar[n]
            C = camera_centers(E.double())
            gaps = torch.cdist(C, C) + torch.eye(len(C), dtype=C.dtype) * 1e30
            step = float(gaps.min(1).values.median())  # the typical distance to the nearest camera
            starts = torch.cat([_starts(E[r].double(), step) for r in refs])
            say(f"[3/5] posing {n} densely against {', '.join(names[r] for r in refs)}")
            Es, cost, inside = _align(target, K_t, refs, starts, images, K, E, depths, generator)
            k = int(torch.argmin(cost))
            E_q = Es[k]
            near = _nearest(E_q, E, NUM_REFERENCES)  # refine against the nearest registered cameras
            Es2, cost2, inside2 = _align(target, K_t, near, E_q[None], images, K, E, depths, generator)
            E_q, c, ins = Es2[0], float(cost2[0]), float(inside2[0])
            res = DensePose(n, False, cost=c, threshold=threshold, inside=ins, matched_median=matched_median,
                            references=[names[r] for r in near], cam_from_world=E_q[:3].numpy().copy())
            out[n] = res
            if not (ins >= MIN_INSIDE and c <= threshold):  # also refuses NaN (references that lend no point)
                res.why = (f"dense alignment did not converge (cost {c:.3f}, threshold {threshold:.3f}; "
                           f"{100 * ins:.0f} % of the reference points inside)")
            elif not _confirm(res, db, rec, n, im_db, kp_q, desc_q, cam, E_q, near, target, K_t, others, images, K,
                              E, names, db_images, depths):
                res.why = f"dense alignment: {res.why}"
            if not res.accepted and sift_why:
                res.why = f"{sift_why}; {res.why}"
    finally:
        db.close()
    return out


def _matches_with(db, id_q: int, id_o: int) -> np.ndarray:
    """(M, 2) keypoint indices (photo ``id_q``, photo ``id_o``): its putative matches and the verified (guided)
    ones of the pair, without repeats; (0, 2) when the pair has none."""
    parts = []
    if db.exists_matches(id_q, id_o):
        parts.append(np.asarray(db.read_matches(id_q, id_o)).reshape(-1, 2))
    if db.exists_two_view_geometry(id_q, id_o):
        parts.append(np.asarray(db.read_two_view_geometry(id_q, id_o).inlier_matches).reshape(-1, 2))
    if not parts:
        return np.zeros((0, 2), dtype=np.int64)
    return np.unique(np.concatenate(parts).astype(np.int64), axis=0)


def _sift_pose(db, rec, id_q: int, kp_q: np.ndarray, cam,
               seed: int) -> tuple[np.ndarray, str, int, float, float] | None:
    """A pose of photo ``id_q`` (not in ``rec``'s registered photos; keypoints ``kp_q``, camera ``cam``) from its
    SIFT matches with the registered photos, or None: (world→camera (4, 4), where it came from, support, position
    sigma, rival).

    Candidates: COLMAP's absolute pose (P3P, LO-RANSAC, refined) from the 2D–3D correspondences its matches give
    with the model's points; and, for each of the :data:`SIFT_PARTNERS` registered photos it matches most, the
    relative pose of the pair (LO-RANSAC on the tangent Sampson error) with its baseline length set by the model's
    points (the length that reprojects the most of them within :data:`GUIDED_PX`). Along a row of cameras seeing
    distant scenery few model points link a photo to the model, and the absolute pose from them alone is often
    wrong (on a tuning row 160 % of the camera spread off); the relative pose takes five of the six degrees of
    freedom from all the pair's matches, the points only the length. Each candidate is then refined on all the
    evidence together, the points and every match with a registered photo (:func:`_refine_on_matches`), and the
    one that reprojects the most model points within :data:`GUIDED_PX` is kept (the robust cost breaks ties: it is
    dominated by the many matches, which do not fix the distance along a row). Support: the points and matches
    within :data:`GUIDED_PX` of it.
    Position sigma: the standard deviation of its camera centre from that fit's covariance, at 1 px of noise, over
    the camera spread. The matches with one partner fix the direction from it but not the distance, and along a
    row of cameras no second partner fixes it either (their epipoles coincide), so the distance rests on the
    points, which this measures. Rival: 0, or how far (of the spread) the furthest other minimum lies that is more
    than :data:`MAX_POSITION_SIGMA` away and reprojects at least 1 - :data:`AMBIGUITY` as many of the model points
    that tell the two apart (those the two poses project more than :data:`GUIDED_PX` apart; distant points fit both)
    (found from the other candidates, and from starts :data:`PROBE_STEPS` camera steps from the best pose towards
    the nearest registered camera and along the optical axis, both ways). None when no candidate reprojects
    :data:`MIN_SUPPORT_POINTS` model points within :data:`GUIDED_PX`."""
    import pycolmap

    f_q = cam.mean_focal_length()
    x_q = np.asarray(cam.cam_from_img(kp_q[:, :2].astype(np.float64)))
    pairs, X, x = [], [], []
    for im in rec.images.values():
        if not im.has_pose or im.image_id == id_q:
            continue
        m = _matches_with(db, id_q, im.image_id)
        if not len(m):
            continue
        cam_o = rec.cameras[im.camera_id]
        kp_o = np.asarray(db.read_keypoints(im.image_id))[:, :2].astype(np.float64)
        E_o = np.r_[im.cam_from_world().matrix(), [[0, 0, 0, 1.0]]]
        pairs.append((im, cam_o, kp_o, E_o, m))
        for a, b in m:
            p2 = im.points2D[int(b)]
            if p2.has_point3D():
                X.append(rec.points3D[p2.point3D_id].xyz)
                x.append(kp_q[a, :2])
    if len(X) < MIN_SUPPORT_POINTS:
        return None
    corr = np.unique(np.c_[np.asarray(X), np.asarray(x)], axis=0)  # a point seen through several partners once
    X, x = corr[:, :3], corr[:, 3:]
    x_n = np.asarray(cam.cam_from_img(x.astype(np.float64)))

    def projected(E4: np.ndarray) -> np.ndarray:  # (N, 2) normalised; inf behind the camera
        Xc = X @ E4[:3, :3].T + E4[:3, 3]
        out = np.full((len(X), 2), np.inf)
        ok = Xc[:, 2] > 1e-9
        out[ok] = Xc[ok, :2] / Xc[ok, 2:]
        return out

    def reprojected(E4: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            return np.linalg.norm(projected(E4) - x_n, axis=1) * f_q <= GUIDED_PX

    # every match with a registered photo, stacked: its normalised keypoint, the partner's, the partner's pose and
    # focal length
    matches = (np.concatenate([x_q[m[:, 0]] for *_, m in pairs]),
               np.concatenate([np.asarray(cam_o.cam_from_img(kp_o[m[:, 1]])) for _im, cam_o, kp_o, _E, m in pairs]),
               np.concatenate([np.repeat(E_o[None], len(m), 0) for *_, E_o, m in pairs]),
               np.concatenate([np.full(len(m), cam_o.mean_focal_length()) for _im, cam_o, _kp, _E, m in pairs]))

    def support(E4: np.ndarray) -> int:
        x_a, x_b, E_b, f_b = matches
        return int(reprojected(E4).sum()) + int((_epipolar_px(x_a, x_b, E4, E_b, f_q, f_b) <= GUIDED_PX).sum())

    def pose4(rigid) -> np.ndarray:
        return np.r_[rigid.matrix(), [[0, 0, 0, 1.0]]]

    candidates: list[tuple[np.ndarray, str]] = []
    absolute = pycolmap.AbsolutePoseEstimationOptions()
    absolute.ransac.max_error = GUIDED_PX
    absolute.ransac.random_seed = seed
    pnp = pycolmap.estimate_and_refine_absolute_pose(x, X, cam, absolute)
    if pnp is not None:
        candidates.append((pose4(pnp["cam_from_world"]), "absolute pose from the model's points"))
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = GUIDED_PX
    ransac.random_seed = seed
    for im, cam_o, kp_o, E_o, m in sorted(pairs, key=lambda t: -len(t[4]))[:SIFT_PARTNERS]:
        if len(m) < MIN_AGREEING:
            continue
        rel = pycolmap.estimate_relative_pose(cam_o, kp_o[m[:, 1]], cam, kp_q[m[:, 0], :2].astype(np.float64), ransac)
        if rel is None:
            continue
        R_rel = rel["cam2_from_cam1"].rotation.matrix()
        t_dir = np.asarray(rel["cam2_from_cam1"].translation)
        R, t0 = R_rel @ E_o[:3, :3], R_rel @ E_o[:3, 3]  # this photo's camera = R X + t0 + λ t_dir
        h = np.c_[x_n, np.ones(len(x_n))]
        a, b = np.cross(h, X @ R.T + t0), np.cross(h, np.broadcast_to(t_dir, h.shape))
        bb = (b * b).sum(1)
        lam = -(a * b).sum(1)[bb > 1e-12] / bb[bb > 1e-12]  # each point's own baseline length
        best, best_n = None, 0
        for lam_k in np.unique(lam[lam > 0]):
            E4 = np.eye(4)
            E4[:3, :3], E4[:3, 3] = R, t0 + lam_k * t_dir
            k = int(reprojected(E4).sum())
            if k > best_n:
                best, best_n = E4, k
        if best is None:
            continue
        candidates.append((best, im.name))
    fits = []  # each candidate refined on all the evidence
    for E4, where in candidates:
        if reprojected(E4).sum() >= MIN_SUPPORT_POINTS:
            E_r, cov_r, c = _refine_on_matches(E4, X, x_n, f_q, matches)
            if reprojected(E_r).sum() >= MIN_SUPPORT_POINTS:
                fits.append((c, E_r, cov_r, where))
    if not fits:
        return None
    _cost, E4, cov_c, where = max(fits, key=lambda t: (int(reprojected(t[1]).sum()), -t[0]))  # most points, then cost
    C = np.stack([im.projection_center() for im in rec.images.values() if im.has_pose])
    spread = float(np.linalg.norm(C - C.mean(0), axis=1).mean())
    sigma = float(np.sqrt(max(np.trace(cov_c), 0.0))) / max(spread, 1e-12)
    # another minimum about as good, elsewhere: from the other candidates and from starts moved along the
    # direction to the nearest registered camera and along the optical axis (repeated structure, e.g. fence posts
    # along a row, fits a pose shifted by a period about as well as the true one)
    c_best = -E4[:3, :3].T @ E4[:3, 3]
    gaps = np.linalg.norm(C - c_best, axis=1)
    step = float(gaps.min())
    toward = (C[int(np.argmin(gaps))] - c_best) / max(step, 1e-12)
    probes = []
    for axis in (toward, E4[2, :3]):
        for k in PROBE_STEPS:
            for sign in (1.0, -1.0):
                S = E4.copy()
                S[:3, 3] = -E4[:3, :3] @ (c_best + sign * k * step * axis)
                probes.append(_refine_on_matches(S, X, x_n, f_q, matches)[0])
    rival, best_in, best_xy = 0.0, reprojected(E4), projected(E4)
    for E_o in [f[1] for f in fits] + probes:
        apart = float(np.linalg.norm(-E_o[:3, :3].T @ E_o[:3, 3] - c_best)) / max(spread, 1e-12)
        if apart <= MAX_POSITION_SIGMA:
            continue
        # only the points the two poses project apart can tell them apart (distant points fit both)
        with np.errstate(invalid="ignore"):
            telling = ~(np.linalg.norm(projected(E_o) - best_xy, axis=1) * f_q <= GUIDED_PX)
        if (reprojected(E_o) & telling).sum() >= (1 - AMBIGUITY) * (best_in & telling).sum():
            rival = max(rival, apart)
    return E4, where, support(E4), sigma, rival


def _refine_on_matches(E4: np.ndarray, X: np.ndarray, x_n: np.ndarray, f_q: float, matches: tuple,
                       iterations: int = 15) -> tuple[np.ndarray, np.ndarray, float]:
    """Photo pose ``E4`` (4, 4, world→camera) refined on both kinds of evidence, the 3×3 covariance of its camera
    centre at 1 px of noise, and the final robust cost: the reprojection errors (px) of model points ``X`` (N, 3)
    at their normalised keypoints ``x_n`` (N, 2), and the epipolar distances (as :func:`_epipolar_px`) of its
    matches with registered photos, ``matches``: (its normalised keypoints (M, 2), the partners', the partners' E
    (M, 4, 4), their focal lengths (M,)). Levenberg-Marquardt on (rotation increment, centre), Cauchy weights of
    1 px (wrong matches weigh little), Jacobians by central differences. The matches fix its rotation and the
    directions to its partners, the points the rest (along a row of cameras, its position along the row)."""
    R0, C0 = E4[:3, :3], -E4[:3, :3].T @ E4[:3, 3]
    xa, xb, Eb, fb = matches

    def pose(p: np.ndarray) -> np.ndarray:
        R = axis_angle_to_rotation_matrix(torch.from_numpy(p[:3])[None])[0].numpy() @ R0
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = R, -R @ (C0 + p[3:])
        return out

    def residuals(p: np.ndarray) -> np.ndarray:
        E = pose(p)
        Xc = X @ E[:3, :3].T + E[:3, 3]
        reproj = ((Xc[:, :2] / np.clip(Xc[:, 2:], 1e-9, None)) - x_n).ravel() * f_q
        return np.concatenate([reproj, _epipolar_px(xa, xb, E, Eb, f_q, fb)])

    def jacobian(p: np.ndarray) -> np.ndarray:
        h = 1e-6 * max(1.0, float(np.linalg.norm(C0)))
        cols = []
        for k in range(6):
            d = np.zeros(6)
            d[k] = 1e-7 if k < 3 else h
            cols.append((residuals(p + d) - residuals(p - d)) / (2 * d[k]))
        return np.stack(cols, 1)

    p, damping = np.zeros(6), 1e-3
    cost = lambda r: float(np.log1p(r * r).sum())  # noqa: E731  Cauchy, 1 px
    r = residuals(p)
    for _ in range(iterations):
        w = 1.0 / (1.0 + r * r)
        J = jacobian(p)
        A, g = J.T @ (J * w[:, None]), J.T @ (w * r)
        step = -np.linalg.solve(A + damping * np.diag(np.diag(A) + 1e-12), g)
        r_new = residuals(p + step)
        if cost(r_new) < cost(r):
            p, r, damping = p + step, r_new, damping / 3
        else:
            damping *= 10
        if np.abs(step).max() < 1e-10:
            break
    w = 1.0 / (1.0 + r * r)
    J = jacobian(p)
    cov = np.linalg.pinv(J.T @ (J * w[:, None]))
    return pose(p), cov[3:, 3:], cost(r)

def _confirm(res: DensePose, db, rec, n: str, im_db, kp_q, desc_q, cam, E_q: torch.Tensor, near: list[int], target,
             K_t, others, images, K, E, names, db_images, depths: _Depths) -> bool:
    """The checks after the pose (module docstring, the last three) of photo ``n`` at ``E_q`` (4, 4), filled into
    ``res``; when all pass, its guided matches go into the database and the photo into ``rec``."""
    res.matched = _matched_at(target, K_t, E_q, near, images, K, E, depths)
    if res.matched is None:
        res.matched = 0.0
        res.why = f"no textured pixels at {LONG_SIDE} px (a smooth surface cannot be posed densely)"
        return False
    if res.matched < MIN_MATCHED_FRACTION * res.matched_median:
        res.why = (f"at that pose {100 * res.matched:.0f} % of its textured pixels match, against a "
                   f"median {100 * res.matched_median:.0f} % for the registered photos")
        return False
    E_q4 = np.r_[E_q[:3].double().numpy(), [[0, 0, 0, 1.0]]]
    # the photo's own putative SIFT matches (made before any pose, unverified) must agree with the pose
    res.putative, res.agreeing = _putative_agreement(db, im_db.image_id, kp_q, cam, E_q4, others)
    if res.putative == 0:
        res.why = "it has no putative SIFT match with a registered photo to confirm the pose"
        return False
    if res.agreeing < MIN_AGREEING or res.agreeing < MIN_AGREEING_FRACTION * res.putative:
        res.why = (f"only {res.agreeing} of its {res.putative} putative SIFT matches with its best registered "
                   f"partner agree with that pose (want {MIN_AGREEING} and {100 * MIN_AGREEING_FRACTION:.0f} %)")
        return False
    pairs = []
    for r in _nearest(E_q, E, 2 * NUM_REFERENCES):
        other = db_images[names[r]]
        m = guided_matches(kp_q, desc_q, cam, E_q4, db.read_keypoints(other.image_id),
                           db.read_descriptors(other.image_id).data, rec.cameras[other.camera_id],
                           E[r].double().numpy())
        pairs.append((other.image_id, m, E[r].double().numpy()))
    res.matches = int(sum(len(m) for _, m, _ in pairs))
    if res.matches < MIN_MATCHES:
        res.why = f"only {res.matches} SIFT matches along that pose with the model (want {MIN_MATCHES})"
        return False
    for other_id, m, E_r in pairs:
        if len(m):
            _write_pair(db, im_db.image_id, other_id, m, E_q4, E_r)
    _add(rec, n, im_db, kp_q, E_q4)
    res.cam_from_world = E_q4[:3].copy()
    res.accepted = True
    res.why = ""
    return True


def _epipolar_px(x_a: np.ndarray, x_b: np.ndarray, E_a: np.ndarray, E_b: np.ndarray, f_a: float,
                 f_b: float | np.ndarray) -> np.ndarray:
    """(M,) the larger of the two point-to-epipolar-line distances, in pixels, of normalised (undistorted)
    correspondences ``x_a`` ↔ ``x_b`` (M, 2) under poses ``E_a``, ``E_b`` (4, 4, world→camera; either may also be
    one pose per correspondence, (M, 4, 4), with ``f_b`` then (M,) too)."""
    Ess = _essential(E_a, E_b)
    ha, hb = np.c_[x_a, np.ones(len(x_a))], np.c_[x_b, np.ones(len(x_b))]
    lb, la = (Ess @ ha[:, :, None])[:, :, 0], (hb[:, None, :] @ Ess)[:, 0]
    num = np.abs((hb * lb).sum(1))
    return np.maximum(num / np.linalg.norm(lb[:, :2], axis=1).clip(1e-12) * f_b,
                      num / np.linalg.norm(la[:, :2], axis=1).clip(1e-12) * f_a)


def _putative_agreement(db, image_id: int, kp: np.ndarray, cam, E_q: np.ndarray, others) -> tuple[int, int]:
    """(putative, agreeing): over the registered photos ``others`` ((image id, camera, E (4, 4))), the putative
    (unverified) SIFT matches of image ``image_id`` with the photo it has most agreeing ones with, and how many
    of them lie within :data:`GUIDED_PX` of the epipolar lines of pose ``E_q``; when none agrees, (the largest
    pair's putative matches, 0)."""
    x_q = np.asarray(cam.cam_from_img(kp[:, :2].astype(np.float64)))
    best, most = (0, 0), 0
    for other_id, cam_o, E_o in others:
        if other_id == image_id or not db.exists_matches(image_id, other_id):
            continue
        m = db.read_matches(image_id, other_id)
        if len(m) == 0:
            continue
        kp_o = db.read_keypoints(other_id)
        x_o = np.asarray(cam_o.cam_from_img(kp_o[m[:, 1], :2].astype(np.float64)))
        d = _epipolar_px(x_q[m[:, 0]], x_o, E_q, E_o, cam.mean_focal_length(), cam_o.mean_focal_length())
        agree = int((d <= GUIDED_PX).sum())
        most = max(most, len(m))
        if agree > best[1]:
            best = (len(m), agree)
    return best if best[1] else (most, 0)


def _add(rec, name: str, im_db, keypoints: np.ndarray, E_q: np.ndarray) -> None:
    """Photo ``name`` (its database record ``im_db``) registered in ``rec`` with pose ``E_q`` (4, 4)."""
    import pycolmap

    pose = pycolmap.Rigid3d(E_q[:3])
    if rec.exists_image(im_db.image_id):  # in the model but left out
        im = rec.images[im_db.image_id]
        frame = rec.frame(im.frame_id)
        frame.set_cam_from_world(im.camera_id, pose)
        rec.register_frame(im.frame_id)
        return
    image = pycolmap.Image(name=name, keypoints=keypoints[:, :2].astype(np.float64), camera_id=im_db.camera_id,
                           image_id=im_db.image_id)
    rec.add_image_with_trivial_frame(image, pose)


def _calibrate(views: list[int], images, K, E, depths: _Depths, thumbs, generator) -> float:
    """:data:`COST_FACTOR` times the worst alignment cost of the registered ``views``, each aligned from its own
    pose against its most similar other photos (as a left-out photo is)."""
    costs = []
    for v in views:
        sim = _similarity(thumbs[v], thumbs)
        sim[v] = -2
        refs = [int(i) for i in torch.argsort(sim, descending=True)[:NUM_REFERENCES]]
        _, cost, _ = _align(images[v], K[v], refs, E[v][None].double(), images, K, E, depths, generator)
        costs.append(float(cost[0]))
    return COST_FACTOR * max(costs)


def _matched_at(target, K_t, E_q, near, images, K, E, depths: _Depths) -> float | None:
    """:func:`_textured_matched` of the posed photo swept with the ZNCC sweep against its nearest registered cameras,
    on planes spanning the depths those cameras lend it; 0 when they lend none."""
    depths.need(near)
    depth, best = depths.depth, depths.best
    z = []
    for r in near:  # the depths its references lend, seen from the new pose
        ok = (depth[r] > 0) & (best[r] >= MIN_CONFIDENCE)
        P = _world_points(depth[r], K[r], E[r])[ok]
        zc = P @ E_q[2, :3].double() + E_q[2, 3].double()
        z.append(zc[zc > 0])
    z = torch.cat(z) if z else torch.zeros(0)
    if len(z) < 2:
        return 0.0
    lo = float(torch.quantile(z, DEPTH_PERCENTILES[0] / 100)) / DEPTH_MARGIN  # as model_views spans a photo's points
    hi = float(torch.quantile(z, DEPTH_PERCENTILES[1] / 100)) * DEPTH_MARGIN
    if images.shape[-2:] != target.shape[-2:]:  # photos of several sizes (padded): not matched here
        return 0.0
    imgs = torch.cat([target[None], images[near]])
    Ks = torch.cat([K_t[None].float(), K[near]])
    Es = torch.cat([E_q[None].float(), E[near]])
    rng = torch.tensor([[lo, hi]] * len(imgs), dtype=torch.float32)
    nb = torch.full((len(imgs), len(near)), -1, dtype=torch.long)
    nb[0] = torch.arange(1, len(imgs))
    res = photo_consistency(imgs, Ks, Es, rng, nb, num_depth=NUM_DEPTH)
    return _textured_matched(target, res["best"][0])
