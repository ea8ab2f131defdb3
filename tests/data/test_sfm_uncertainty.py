"""Camera position uncertainty of an SfM model (:func:`rmvsnet.pipeline.sfm.position_uncertainty`) on models built by
hand: a row of 8 cameras seeing points at 3-20 units (well determined) and the same row seeing only points 100
times further away (moving a camera along the row hardly moves a projection). The near row's predicted standard
deviations are checked against the spread of the centres over repeated bundle adjustments with fresh keypoint
noise (Monte Carlo, the same two cameras held)."""

from __future__ import annotations

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from rmvsnet.pipeline.sfm import (  # noqa: E402
    CONFIRM_APART,
    MAX_POSITION_SIGMA,
    _core_pair,
    _take_out_confirmed,
    position_uncertainty,
)
from tests.data.test_sfm_polish_pp import _row_cameras  # noqa: E402

W, H, F = 640, 512, 400.0
NOISE = 0.3  # px


def _model(points: np.ndarray, rng: np.random.Generator):
    """A model of the row with ``points`` (P, 3) triangulated exactly and their keypoints with NOISE px of noise."""
    cams = _row_cameras()
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model="SIMPLE_PINHOLE", width=W, height=H,
                                                    params=[F, W / 2, H / 2]))
    tracks: dict[int, list[tuple[int, int]]] = {}
    for v, E in enumerate(cams):
        x = (points @ E[:3, :3].T + E[:3, 3]) @ K.T
        uv = x[:, :2] / x[:, 2:]
        ok = np.flatnonzero((x[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H))
        kp = uv[ok] + rng.normal(0, NOISE, (len(ok), 2))
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=f"{v:08d}.png", keypoints=kp, camera_id=1, image_id=v + 1),
            pycolmap.Rigid3d(pycolmap.Rotation3d(E[:3, :3]), E[:3, 3]))
        for i, p in enumerate(ok):
            tracks.setdefault(int(p), []).append((v + 1, i))
    for p, obs in tracks.items():
        if len(obs) >= 2:
            track = pycolmap.Track()
            for image_id, idx in obs:
                track.add_element(image_id, idx)
            rec.add_point3D(points[p], track)
    return rec


def _near(rng):
    return np.c_[rng.uniform(-4, 4, 600), rng.uniform(3, 20, 600), rng.uniform(0, 3, 600)]


def test_a_row_seeing_only_distant_points_is_flagged_and_a_near_one_is_not():
    rng = np.random.default_rng(0)
    near = position_uncertainty(_model(_near(rng), rng), noise_px=NOISE, num_threads=1)
    far_points = _near(rng) * np.array([100.0, 100.0, 100.0]) + np.array([0.0, 0.0, -100.0])
    far = position_uncertainty(_model(far_points, rng), noise_px=NOISE, num_threads=1)
    assert len(near) == len(far) == 6  # 8 cameras, two hold the gauge
    assert max(near.values()) < MAX_POSITION_SIGMA, near
    assert min(far.values()) > MAX_POSITION_SIGMA, far
    assert min(far.values()) > 10 * max(near.values())


def test_predicted_centre_deviation_matches_repeated_adjustments():
    """Predicted σ (root of the trace of each centre's covariance) against the empirical one over 16 bundle
    adjustments of the same row with fresh 0.3 px keypoint noise, each started from the truth with the same two
    two cameras holding the frame: within a factor of 1.6 either way for every camera."""
    rng = np.random.default_rng(1)
    points = _near(rng)
    model = _model(points, rng)
    predicted = position_uncertainty(model, noise_px=NOISE, num_threads=1)
    held = _core_pair(model)  # the same two cameras hold the frame in every run
    assert {model.images[i].name for i in held}.isdisjoint(predicted)
    centres = []
    for _ in range(16):
        rec = _model(points, rng)
        ba = pycolmap.BundleAdjustmentOptions()
        ba.print_summary = False
        ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
        ba.ceres.solver_options.num_threads = 1
        config = pycolmap.BundleAdjustmentConfig()
        for image_id in rec.reg_image_ids():
            config.add_image(image_id)
        for image_id in held:
            config.set_constant_rig_from_world_pose(rec.images[image_id].frame_id)
        pycolmap.create_default_ceres_bundle_adjuster(ba, config, rec).solve()
        centres.append({rec.images[i].name: rec.images[i].projection_center() for i in rec.reg_image_ids()})
    C0 = np.stack([-E[:3, :3].T @ E[:3, 3] for E in _row_cameras()])
    spread = np.linalg.norm(C0 - C0.mean(0), axis=1).mean()
    for name, sigma in predicted.items():
        c = np.stack([run[name] for run in centres])
        empirical = np.sqrt(((c - c.mean(0)) ** 2).sum(1).mean() * 16 / 15) / spread
        assert sigma / 1.6 < empirical < sigma * 1.6, (name, sigma, empirical)


def test_a_block_joined_by_few_points_is_flagged_and_the_rest_is_not():
    """The near row with cameras 6 and 7 joined to cameras 0-5 by only 4 points (every other point they share with
    0-5 loses its observations in 6 and 7): 6 and 7 are above ``MAX_POSITION_SIGMA`` (measured 12-13 %), the others
    are not (at most 0.5 %)."""
    rng = np.random.default_rng(2)
    rec = _model(_near(rng), rng)
    block, rest = {7, 8}, {1, 2, 3, 4, 5, 6}  # image ids of cameras 6-7 and 0-5
    kept = 0
    for pid in list(rec.point3D_ids()):
        ids = {el.image_id for el in rec.points3D[pid].track.elements}
        if ids & block and ids & rest:
            if kept < 4:
                kept += 1
                continue
            for el in list(rec.points3D[pid].track.elements):
                if el.image_id in block:
                    rec.delete_observation(el.image_id, el.point2D_idx)
                    if pid not in rec.points3D:  # the track fell under two observations
                        break
    sigma = position_uncertainty(rec, noise_px=NOISE, num_threads=1)
    assert sigma["00000006.png"] > MAX_POSITION_SIGMA and sigma["00000007.png"] > MAX_POSITION_SIGMA, sigma
    assert max(v for n, v in sigma.items() if n not in ("00000006.png", "00000007.png")) < MAX_POSITION_SIGMA, sigma


def test_a_model_with_a_photo_taken_out_still_gets_its_uncertainty():
    """A photo deregistered from the model (as run_sfm takes a poorly determined one out) is not listed, and the
    others keep their values (the same problem without that photo's observations: within 25 %)."""
    rng = np.random.default_rng(0)
    rec = _model(_near(rng), rng)
    before = position_uncertainty(rec, noise_px=NOISE, num_threads=1)
    rec.deregister_frame(rec.images[8].frame_id)  # camera 7, at the end of the row
    after = position_uncertainty(rec, noise_px=NOISE, num_threads=1)
    assert "00000007.png" not in after and set(after) == set(before) - {"00000007.png"}
    for name, value in after.items():
        assert value == pytest.approx(before[name], rel=0.25), (name, value, before[name])


def _moved(rec, name: str, offset: np.ndarray):
    """A copy of ``rec`` with photo ``name``'s camera centre moved by ``offset`` (world units), its rotation kept."""
    out = pycolmap.Reconstruction(rec)
    im = next(i for i in out.images.values() if i.name == name)
    E = im.cam_from_world().matrix()
    R, c = E[:, :3], -E[:, :3].T @ E[:, 3]
    out.frame(im.frame_id).set_cam_from_world(im.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(R),
                                                                             -R @ (c + offset)))
    return out


def test_a_take_out_is_confirmed_only_when_every_camera_comes_back_where_sfm_had_it():
    """run_sfm takes poorly determined cameras out and poses them again from the rest; the model before stands
    only when every one of them came back (and no other photo) within ``CONFIRM_APART`` of the camera spread."""
    rng = np.random.default_rng(3)
    before = _model(_near(rng), rng)
    C = np.stack([im.projection_center() for im in before.images.values()])
    spread = np.linalg.norm(C - C.mean(0), axis=1).mean()
    end = "00000007.png"
    near = _moved(before, end, np.array([0.0, 0.3, 0.1]) * CONFIRM_APART * spread)  # 0.32 × the margin away
    far = _moved(before, end, np.array([0.0, 1.0, 0.0]) * 4 * CONFIRM_APART * spread)
    assert _take_out_confirmed(near, before, {end}, {end})
    assert _take_out_confirmed(before, before, {end, "00000006.png"}, {end, "00000006.png"})
    assert not _take_out_confirmed(far, before, {end}, {end})  # posed again elsewhere: the new model stands
    assert not _take_out_confirmed(near, before, {end, "00000006.png"}, {end})  # one not posed again
    assert not _take_out_confirmed(near, before, {end}, {end, "00000003.png"})  # another photo joined too
    assert not _take_out_confirmed(before, before, set(), set())  # nothing taken out
