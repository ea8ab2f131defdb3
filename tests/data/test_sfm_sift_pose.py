"""Posing a left-out photo from its SIFT matches with the model (:func:`rmvsnet.pipeline.sfm_dense._sift_pose`) on
models built by hand: the row of 8 cameras of ``test_sfm_uncertainty``, the last one taken out, its keypoints
matched to the others' by construction (0.3 px of noise, a fifth of the matches wrong). Seeing points at 3-20 units
it is posed near its true pose and its position is well determined; seeing only points 100 times further away its
position along the row is not (moving it along the row hardly moves a projection), which the returned sigma says."""

from __future__ import annotations

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from rmvsnet.pipeline.sfm import MAX_POSITION_SIGMA  # noqa: E402
from rmvsnet.pipeline.sfm_dense import _sift_pose  # noqa: E402
from tests.data.test_sfm_uncertainty import _model, _near  # noqa: E402

WRONG = 0.2  # of each pair's matches: keypoints paired at random


def _left_out(points: np.ndarray, tmp_path, rng: np.random.Generator):
    """(model without its last photo, database with every photo's keypoints and its matches, that photo's id)."""
    rec = _model(points, rng)
    query = max(rec.reg_image_ids())
    db = pycolmap.Database.open(str(tmp_path / "database.db"))
    try:
        for cam in rec.cameras.values():
            db.write_camera(cam, use_camera_id=True)
        for im in rec.images.values():
            db.write_image(pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id),
                           use_image_id=True)
            db.write_keypoints(im.image_id, np.array([p.xy for p in im.points2D], dtype=np.float32))
        for other in rec.images.values():
            if other.image_id == query:
                continue
            shared = {}
            for point in rec.points3D.values():
                ids = {el.image_id: el.point2D_idx for el in point.track.elements}
                if query in ids and other.image_id in ids:
                    shared[ids[query]] = ids[other.image_id]
            m = np.array(sorted(shared.items()), dtype=np.uint32).reshape(-1, 2)
            wrong = rng.random(len(m)) < WRONG
            m[wrong, 1] = rng.integers(0, other.num_points2D(), int(wrong.sum()))
            db.write_matches(query, other.image_id, m)
    finally:
        db.close()
    truth = rec.images[query].cam_from_world().matrix().copy()
    rec.deregister_frame(rec.images[query].frame_id)
    return rec, tmp_path / "database.db", query, truth


def _pose(rec, db_path, query):
    db = pycolmap.Database.open(str(db_path))
    try:
        kp = np.asarray(db.read_keypoints(query))
        return _sift_pose(db, rec, query, kp, rec.cameras[rec.images[query].camera_id], seed=0)
    finally:
        db.close()


def _spread(rec) -> float:
    C = np.stack([im.projection_center() for im in rec.images.values() if im.has_pose])
    return float(np.linalg.norm(C - C.mean(0), axis=1).mean())


def test_a_photo_seeing_near_points_is_posed_and_well_determined(tmp_path):
    rng = np.random.default_rng(0)
    rec, db, query, truth = _left_out(_near(rng), tmp_path, rng)
    found = _pose(rec, db, query)
    assert found is not None
    E, _where, support, sigma, rival = found
    R_err = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3] @ truth[:3, :3].T) - 1) / 2, -1, 1)))
    c, c_true = -E[:3, :3].T @ E[:3, 3], -truth[:3, :3].T @ truth[:3, 3]
    assert R_err < 0.1, R_err
    assert np.linalg.norm(c - c_true) / _spread(rec) < 0.01
    assert support > 100  # its model points and its correct matches
    assert sigma < MAX_POSITION_SIGMA / 3, sigma
    assert rival == 0.0, rival  # the no-rival sentinel, not a computed value


def test_a_photo_seeing_only_distant_points_is_poorly_determined(tmp_path):
    rng = np.random.default_rng(0)
    far = _near(rng) * 100.0 + np.array([0.0, 0.0, -100.0])
    rec, db, query, _truth = _left_out(far, tmp_path, rng)
    found = _pose(rec, db, query)
    assert found is None or found[3] > MAX_POSITION_SIGMA, found
