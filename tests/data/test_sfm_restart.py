"""Second starts for the least determined cameras of an SfM model (:func:`rmvsnet.pipeline.sfm._restart_weak`) and the
matches' robust cost it compares models by (:func:`rmvsnet.pipeline.sfm.match_cost`), on models built by hand: the
row of 8 cameras of ``test_sfm_uncertainty`` seeing points at 3-20 units, keypoints with 0.3 px of noise, and a
database whose verified matches are the row's true correspondences. The cost is checked against the Sampson distance
computed independently from the fundamental matrix in pixels; the restarts against a camera left out of place (it
is brought back) and a model left as it was (nothing moves)."""

from __future__ import annotations

import math

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from rmvsnet.pipeline.sfm import (  # noqa: E402
    MAX_POSITION_SIGMA,
    RESTART_SIGMA,
    _restart_weak,
    _robust_adjustment,
    match_cost,
)
from tests.data.test_sfm_uncertainty import F, H, W, _model, _near  # noqa: E402


def _with_database(tmp_path, seed: int = 0):
    """(model of the row, database path): every pair's true correspondences written as its verified inliers."""
    rng = np.random.default_rng(seed)
    rec = _model(_near(rng), rng)
    db_path = tmp_path / "database.db"
    db = pycolmap.Database.open(str(db_path))
    try:
        for cam in rec.cameras.values():
            db.write_camera(cam, use_camera_id=True)
        for im in rec.images.values():
            db.write_image(pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id),
                           use_image_id=True)
            db.write_keypoints(im.image_id, np.array([p.xy for p in im.points2D], dtype=np.float32))
        ids = sorted(rec.reg_image_ids())
        for i, a in enumerate(ids):
            for b in ids[i + 1:]:
                m = []
                for point in rec.points3D.values():
                    obs = {el.image_id: el.point2D_idx for el in point.track.elements}
                    if a in obs and b in obs:
                        m.append((obs[a], obs[b]))
                if len(m) < 8:
                    continue
                tvg = pycolmap.TwoViewGeometry()
                tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
                tvg.inlier_matches = np.array(m, dtype=np.uint32)
                db.write_matches(a, b, tvg.inlier_matches)
                db.write_two_view_geometry(a, b, tvg)
    finally:
        db.close()
    return rec, db_path


def _moved(rec, name: str, offset: np.ndarray):
    """A copy of ``rec`` with photo ``name``'s centre moved by ``offset`` (world units), its rotation kept."""
    out = pycolmap.Reconstruction(rec)
    im = next(im for im in out.images.values() if im.name == name)
    R, C = im.cam_from_world().rotation.matrix(), im.projection_center()
    out.frame(im.frame_id).set_cam_from_world(im.camera_id, pycolmap.Rigid3d(np.c_[R, -R @ (C + offset)]))
    return out


def _centre(rec, name: str) -> np.ndarray:
    return next(im for im in rec.images.values() if im.name == name).projection_center()


def _brute_cost(rec, db_path) -> float:
    """match_cost computed independently: the fundamental matrix in pixels, F = K⁻ᵀ [t]ₓ R K⁻¹, and Sampson's
    distance of the raw keypoints (the cameras are pinhole, so no undistortion)."""
    db = pycolmap.Database.open(str(db_path))
    try:
        K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
        Ki = np.linalg.inv(K)
        total, count = 0.0, 0
        for pair_id, tvg in zip(*db.read_two_view_geometries(), strict=False):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            Ea = np.r_[rec.images[a].cam_from_world().matrix(), [[0, 0, 0, 1]]]
            Eb = np.r_[rec.images[b].cam_from_world().matrix(), [[0, 0, 0, 1]]]
            T = Eb @ np.linalg.inv(Ea)
            t = T[:3, 3]
            Fm = Ki.T @ np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ T[:3, :3] @ Ki
            m = np.asarray(tvg.inlier_matches)
            x1 = np.c_[db.read_keypoints(a)[m[:, 0], :2], np.ones(len(m))].astype(np.float64)
            x2 = np.c_[db.read_keypoints(b)[m[:, 1], :2], np.ones(len(m))].astype(np.float64)
            l2, l1 = x1 @ Fm.T, x2 @ Fm
            d = np.abs((x2 * l2).sum(1)) / np.sqrt(l2[:, 0] ** 2 + l2[:, 1] ** 2 + l1[:, 0] ** 2 + l1[:, 1] ** 2)
            total += float(np.log1p(d ** 2).sum())
            count += len(m)
        return total / count
    finally:
        db.close()


def test_match_cost_agrees_with_a_brute_force_sampson_cost_and_rises_when_a_camera_moves(tmp_path):
    rec, db = _with_database(tmp_path)
    last = max(rec.images.values(), key=lambda im: im.image_id).name
    true = match_cost(rec, db)
    assert true == pytest.approx(_brute_cost(rec, db), rel=1e-6)
    assert 0 < true < 0.3  # 0.3 px of keypoint noise: Sampson distances of a few tenths of a pixel
    step = float(np.linalg.norm(_centre(rec, last) - _centre(rec, "00000006.png")))
    # 0.3 camera steps forward (the row looks along +y: the matches' epipolar lines hardly turn) and up (they do);
    # measured 1.33 and 5.9 times the cost at the true poses
    for offset, factor in ((np.array([0.0, 0.3 * step, 0.0]), 1.2), (np.array([0.0, 0.0, 0.3 * step]), 3.0)):
        moved = _moved(rec, last, offset)
        assert match_cost(moved, db) == pytest.approx(_brute_cost(moved, db), rel=1e-6)
        assert match_cost(moved, db) > factor * true


def test_restarts_bring_a_misplaced_camera_back_and_leave_a_good_model_alone(tmp_path):
    rec, db = _with_database(tmp_path, seed=1)
    last = max(rec.images.values(), key=lambda im: im.image_id).name
    truth = _centre(rec, last)
    step = float(np.linalg.norm(truth - _centre(rec, "00000006.png")))
    calls = []

    def polish(r):
        calls.append(1)
        return _robust_adjustment(r, 1, False)

    def cost(r):
        return match_cost(r, db)

    sigma = {last: 0.02, "00000003.png": RESTART_SIGMA / 2, "00000004.png": 2 * MAX_POSITION_SIGMA}
    # left 0.6 camera steps back along its optical axis, its points as they were: the starts' polished models
    # explain the matches better, and the best one is within 2 % of a step of the truth
    axis = next(im for im in rec.images.values() if im.name == last).cam_from_world().rotation.matrix()[2]
    off = _moved(rec, last, -0.6 * step * axis)
    out, tried = _restart_weak(off, sigma, polish, cost)
    assert list(tried) == [last]  # the others are below RESTART_SIGMA, or above MAX_POSITION_SIGMA (taken out)
    assert tried[last] > 0.5  # more than half the cost gone
    assert out is not off and np.linalg.norm(_centre(out, last) - truth) < 0.02 * step
    assert len(calls) == 8  # four steps, two directions
    # an adjusted model (the true one is not a minimum: its keypoints are noisy): every start polishes back to it,
    # no cost falls by RESTART_MARGIN, nothing moves
    good = polish(rec)
    out, tried = _restart_weak(good, sigma, polish, cost)
    assert tried == {last: 0.0}
    assert out is good
    assert not math.isinf(cost(out))
