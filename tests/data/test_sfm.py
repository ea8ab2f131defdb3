"""`rmvsnet sfm` on a rendered, textured synthetic ring: pycolmap recovers the cameras (checked after a
similarity alignment of the camera centres to the ground truth), the depth ranges hold the ground-truth
depths, and the chosen source views agree with the ground-truth view scores."""

from __future__ import annotations

import contextlib
import io
import json
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from rmvsnet.cli import main
from rmvsnet.data import Scene, read_pfm
from rmvsnet.geometry import similarity_from_points

pytest.importorskip("pycolmap")
synthetic = pytest.importorskip("rmvsnet.data.synthetic")

NUM_VIEWS = 8
SIZE = (640, 480)


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """:func:`rmvsnet.geometry.similarity_from_points` on one (N, 3) pair, in float64 numpy."""
    s, R, t = similarity_from_points(torch.from_numpy(src)[None].double(), torch.from_numpy(dst)[None].double())
    return float(s[0]), R[0].numpy(), t[0].numpy()


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    src = rng.normal(size=(8, 3))
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 0.5])
    s, R_hat, t = umeyama(src, dst)
    assert s == pytest.approx(2.5, rel=1e-12)
    np.testing.assert_allclose(R_hat, R, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-12)
    # noisy points: the closed form is the least-squares optimum (no small perturbation of s, R, t does better)
    noisy = dst + 0.05 * rng.normal(size=dst.shape)
    s, R_hat, t = umeyama(src, noisy)
    best = ((s * src @ R_hat.T + t - noisy) ** 2).sum()
    for _ in range(20):
        w = 1e-3 * rng.normal(size=3)
        W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        dR = np.linalg.solve(np.eye(3) - W, np.eye(3) + W)  # Cayley: an exact small rotation
        s2, t2 = s * (1 + 1e-3 * rng.normal()), t + 1e-3 * rng.normal(size=3)
        assert ((s2 * src @ (dR @ R_hat).T + t2 - noisy) ** 2).sum() > best


@pytest.fixture(scope="module")
def sfm_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("sfm")
    gt_dir = synthetic.generate_scene(root / "gt", seed=0, num_views=NUM_VIEWS, size=SIZE, kind="ring",
                                      num_depth=128, gt_samples=20000, gt_points=5000, supersample=1)
    photos = root / "photos"
    shutil.copytree(gt_dir / "images", photos)
    Image.fromarray(np.full((SIZE[1], SIZE[0], 3), 128, np.uint8)).save(photos / "zz_blank.png")  # no features
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["sfm", str(photos), "-o", str(root / "scene")])
    assert rc == 0, err.getvalue()
    gt = Scene.from_folder(gt_dir)
    est = Scene.from_folder(root / "scene")
    names = json.loads((root / "scene" / "views.json").read_text())
    to_gt = {v: int(names[str(v)]["name"].split(".")[0]) for v in est.ids}  # GT images are {v:08d}.png
    centers = lambda E: -E[:3, :3].T @ E[:3, 3]  # noqa: E731
    C_est = np.stack([centers(est.views[v].cam.extrinsic) for v in est.ids])
    C_gt = np.stack([centers(gt.views[to_gt[v]].cam.extrinsic) for v in est.ids])
    return dict(root=root, gt=gt, est=est, to_gt=to_gt, align=umeyama(C_est, C_gt), C_est=C_est, C_gt=C_gt,
                stdout=out.getvalue(), stderr=err.getvalue())


def test_sfm_registers_every_view_in_name_order(sfm_run):
    est, to_gt = sfm_run["est"], sfm_run["to_gt"]
    assert est.ids == list(range(NUM_VIEWS))
    assert [to_gt[v] for v in est.ids] == list(range(NUM_VIEWS))  # names sort like the GT ids
    assert (sfm_run["root"] / "scene" / "colmap" / "database.db").exists()
    assert "[1/5]" in sfm_run["stderr"] and "[5/5]" in sfm_run["stderr"]  # stage lines
    assert "fusion.cc" not in sfm_run["stderr"] + sfm_run["stdout"]  # COLMAP's own log stays quiet
    assert "not registered: zz_blank.png (only 0 SIFT features" in sfm_run["stdout"]  # named, with the reason
    assert "(global mapping;" in sfm_run["stdout"]  # the blank photo alone left out: no incremental fallback


def test_sfm_recovers_the_cameras(sfm_run):
    """Centres after the Umeyama similarity; rotations gauge-free (relative rotations) and after the
    best global rotation. (The centres of a ring lie on a short arc, so their alignment pins the
    rotation about the arc's chord only to ~1°: measured 0.2–0.95° between runs, more than the SfM
    error itself, which is why the rotations are not judged in the centres' frame.)"""
    est, gt, to_gt = sfm_run["est"], sfm_run["gt"], sfm_run["to_gt"]
    s, R, t = sfm_run["align"]
    C_gt = sfm_run["C_gt"]
    spread = np.sqrt(((C_gt - C_gt.mean(0)) ** 2).sum(1).mean())  # RMS distance of the centres to their mean
    centre_err = np.linalg.norm(s * sfm_run["C_est"] @ R.T + t - C_gt, axis=1)
    assert centre_err.max() < 0.01 * spread, centre_err / spread
    R_est = [est.views[v].cam.extrinsic[:3, :3] for v in est.ids]
    R_gt = [gt.views[to_gt[v]].cam.extrinsic[:3, :3] for v in est.ids]
    for i in range(len(R_est)):
        for j in range(i + 1, len(R_est)):
            rel = (R_est[i] @ R_est[j].T) @ (R_gt[i] @ R_gt[j].T).T
            assert rotation_angle_deg(rel) < 1.0, (i, j)
    U, _, Vt = np.linalg.svd(sum(g.T @ e for g, e in zip(R_gt, R_est, strict=True)))  # R_gt ≈ R_est·A
    A = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    errors = [rotation_angle_deg(g @ (e @ A.T).T) for g, e in zip(R_gt, R_est, strict=True)]
    assert max(errors) < 1.0, errors


def test_sfm_runs_again_give_the_same_cameras(sfm_run):
    """The default run (all cores, ``repeatable``) again on the same photos gives the same cameras: the photos enter
    the database in name order whatever order the extraction threads finish in, and matching, mapping and the
    adjustments run on one thread. (Before, two runs of an 8-view wide row ended 0.6 % and 1.5 % of the camera
    spread off.) Same code, same machine: equal to 1e-9, the cam files' printed precision aside."""
    root = sfm_run["root"]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert main(["sfm", str(root / "photos"), "-o", str(root / "scene_again")]) == 0
    again, est = Scene.from_folder(root / "scene_again"), sfm_run["est"]
    assert again.ids == est.ids
    for v in est.ids:
        np.testing.assert_allclose(again.views[v].cam.extrinsic, est.views[v].cam.extrinsic, rtol=0, atol=1e-9)
        np.testing.assert_allclose(again.views[v].cam.intrinsic, est.views[v].cam.intrinsic, rtol=0, atol=1e-9)


def test_depth_ranges_hold_the_gt_depths(sfm_run):
    est, gt, to_gt = sfm_run["est"], sfm_run["gt"], sfm_run["to_gt"]
    s = sfm_run["align"][0]
    for v in est.ids:
        d = read_pfm(gt.views[to_gt[v]].depth_path)
        z = d[d > 0] / s  # in the SfM model's units
        cam = est.views[v].cam
        inside = ((z >= cam.depth_min) & (z <= cam.depth_max)).mean()
        assert inside >= 0.98, (v, inside)


def test_source_views_agree_with_gt_scores(sfm_run):
    est, gt, to_gt = sfm_run["est"], sfm_run["gt"], sfm_run["to_gt"]
    same = 0
    for v in est.ids:
        ours = {to_gt[s] for s, _ in est.views[v].sources[:2]}
        theirs = {s for s, _ in gt.views[to_gt[v]].sources[:2]}
        assert ours & theirs, (v, ours, theirs)
        same += ours == theirs
    assert same >= 0.75 * NUM_VIEWS


def test_sfm_input_errors(tmp_path, capsys):
    (tmp_path / "one").mkdir()
    Image.fromarray(np.zeros((16, 16, 3), np.uint8)).save(tmp_path / "one" / "a.png")
    assert main(["sfm", str(tmp_path / "one"), "-o", str(tmp_path / "s")]) == 2
    assert "at least 2" in capsys.readouterr().err
    Image.fromarray(np.zeros((16, 16, 3), np.uint8)).save(tmp_path / "one" / "b.png")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    assert main(["sfm", str(tmp_path / "one"), "-o", str(tmp_path / "s"), "--work-dir", str(tmp_path / "mine")]) == 2
    assert "not made by rmvsnet sfm" in capsys.readouterr().err
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_photos_without_features_or_matches_do_not_count_as_left_out():
    """The incremental fallback and the relaxed retry run only when the model misses photos a mapper could
    have registered; the reasons name the three cases."""
    from rmvsnet.pipeline.sfm import MIN_FEATURES, _registrable, _why_unregistered

    keypoints = {"a.png": 900, "b.png": 800, "c.png": MIN_FEATURES - 1, "d.png": 700, "e.png": 650}
    best = {"a.png": (300, "b.png"), "b.png": (300, "a.png"), "c.png": (12, "a.png"), "e.png": (40, "a.png")}
    names = sorted(keypoints)
    assert _registrable((keypoints, best), names) == 3  # c: too few features; d: no verified match
    why = _why_unregistered((keypoints, best), names, {"a.png", "b.png"})
    assert sorted(why) == ["c.png", "d.png", "e.png"]
    assert why["c.png"].startswith(f"only {MIN_FEATURES - 1} SIFT features")
    assert "no geometrically verified match" in why["d.png"]
    assert "best 40 verified matches (with a.png)" in why["e.png"]
    # e's only verified pair is with a: with a left out too, the pair is a group the model has no overlap with
    partners = {"a.png": {"b.png", "c.png", "e.png"}, "b.png": {"a.png"}, "c.png": {"a.png"}, "e.png": {"a.png"}}
    why = _why_unregistered((keypoints, best), names, {"b.png"}, partners)
    assert sorted(why) == ["a.png", "c.png", "d.png", "e.png"]
    assert "best 300 verified matches (with b.png), but no pose" in why["a.png"]  # matched with the model
    assert why["e.png"] == ("650 features, verified matches only with photos that are not registered either "
                            "(a.png; best 40): no overlap with the model")


def test_sampson_distance_on_a_rectified_pair():
    """Cameras side by side (R = I, t along x): epipolar lines are rows, and the closest consistent pair of
    points moves each point half the row difference, so the distance is |y1 − y2| / √2 (times f in pixels)."""
    from rmvsnet.pipeline.sfm import _sampson_px

    rng = np.random.default_rng(1)
    E = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # [t]x with t = (1, 0, 0), R = I
    x1 = rng.uniform(-0.5, 0.5, size=(50, 2))
    x2 = x1 + np.c_[rng.uniform(-0.3, 0.3, 50), rng.normal(0, 0.01, 50)]  # any disparity, some row offset
    d = _sampson_px(E, x1, x2, f=800.0)
    np.testing.assert_allclose(d, 800.0 * np.abs(x1[:, 1] - x2[:, 1]) / np.sqrt(2), rtol=1e-10)
    np.testing.assert_allclose(_sampson_px(E.T, x2, x1, f=800.0), d, rtol=1e-10)  # symmetric in the two views


def test_model_score_ranks_a_moved_camera_below_the_model(sfm_run):
    """The GT-free score of the kept model against the database's verified matches drops when one camera is
    moved (a tenth of the camera spread, sideways) or turned (2°), most of all for that photo, and the
    model choice keeps the intact model whichever order the two are listed in."""
    import pycolmap

    from rmvsnet.pipeline.sfm import _choose, score_model

    work = sfm_run["root"] / "scene" / "colmap"
    db = work / "database.db"
    rec = pycolmap.Reconstruction(str(work / "sparse" / "0"))
    good = score_model(rec, db)
    assert 0.5 < good.consistent <= 1.0
    ims = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    C = np.stack([im.projection_center() for im in ims])
    spread = np.linalg.norm(C - C.mean(0), axis=1).mean()
    victim = ims[3]
    pose = victim.cam_from_world()
    R, t = pose.rotation.matrix(), pose.translation
    side = R.T @ np.array([1.0, 0.0, 0.0])  # the camera's x axis in the world
    moved = pycolmap.Reconstruction(rec)
    # centre C → C + δ: t = −R C becomes t − R δ
    moved.images[victim.image_id].frame.set_cam_from_world(
        victim.camera_id, pycolmap.Rigid3d(pose.rotation, t - R @ (0.1 * spread * side)))
    a = np.radians(2.0)
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    turned = pycolmap.Reconstruction(rec)
    turned.images[victim.image_id].frame.set_cam_from_world(
        victim.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(Rz @ R), Rz @ t))  # turned about its centre
    for bad in (score_model(moved, db), score_model(turned, db)):
        assert bad.consistent < good.consistent - 0.02, (bad.consistent, good.consistent)
        assert bad.per_image[victim.name] < good.per_image[victim.name] - 0.1
        assert bad.worst[0] == victim.name
        assert _choose([bad, good]) == 1
        assert _choose([good, bad]) == 0


def test_model_choice_passes_over_a_model_only_for_a_photo_it_explains_far_worse():
    from rmvsnet.pipeline.sfm import MAX_PHOTO_DROP, ModelScore, _choose

    def score(*per):
        return ModelScore(float(np.mean(per)), {f"{i}.png": v for i, v in enumerate(per)}, 2.0)

    preferred = score(0.93, 0.95, 0.92, 0.95)
    slightly_better = score(0.93, 0.97, 0.97, 0.99)  # more overall, no photo far better explained
    assert _choose([preferred, slightly_better]) == 0
    assert _choose([preferred, score(1.0, 1.0, 1.0, 1.0)]) == 0  # evenly better: not a misplaced camera
    assert _choose([score(0.5, 0.5, 0.5, 0.5), score(1.0, 1.0, 1.0, 1.0)]) == 1  # far better overall
    misplaced = score(0.07, 0.05, 0.77, 0.72)  # two cameras lose most of their matches
    right = score(0.59, 0.76, 0.77, 0.73)
    assert _choose([misplaced, right]) == 1 and _choose([right, misplaced]) == 0
    fewer = score(0.0, 0.9, 0.9, 0.9)  # a photo left out counts as 0 % explained
    assert _choose([fewer, score(0.8, 0.9, 0.9, 0.9)]) == 1
    assert _choose([fewer, score(MAX_PHOTO_DROP / 2, 0.9, 0.9, 0.9)]) == 0  # the photo barely placed elsewhere


def test_disagreement_is_gauge_free_and_finds_one_camera_moved(sfm_run):
    """Two models the same up to a similarity (scale 3, a rotation, a shift) agree (0); moving one camera by
    a tenth of the spread gives a disagreement near a tenth (the alignment spreads a little of it over the
    others), the quantity the consensus vote between global and incremental models thresholds."""
    import pycolmap

    from rmvsnet.pipeline.sfm import _disagreement

    rec = pycolmap.Reconstruction(str(sfm_run["root"] / "scene" / "colmap" / "sparse" / "0"))
    q, _ = np.linalg.qr(np.random.default_rng(2).normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    other = pycolmap.Reconstruction(rec)
    other.transform(pycolmap.Sim3d(3.0, pycolmap.Rotation3d(q), np.array([1.0, -2.0, 0.5])))
    assert _disagreement(rec, other) < 1e-9
    ims = sorted((im for im in other.images.values() if im.has_pose), key=lambda im: im.name)
    C = np.stack([im.projection_center() for im in ims])
    spread = np.linalg.norm(C - C.mean(0), axis=1).mean()
    victim = ims[2]
    pose = victim.cam_from_world()
    R = pose.rotation.matrix()
    other.images[victim.image_id].frame.set_cam_from_world(
        victim.camera_id, pycolmap.Rigid3d(pose.rotation, pose.translation - R @ np.array([0.1 * spread, 0.0, 0.0])))
    assert 0.07 < _disagreement(rec, other) < 0.1


def test_polish_pulls_a_moved_camera_back_and_keeps_two_view_tracks(sfm_run):
    """The polish (every verified match triangulated from the poses, a Cauchy-loss bundle adjustment) of the kept
    model with one camera moved sideways by 2 % of the camera spread: the polished model's centres lie within
    0.6 % of the spread of the GT ones after the similarity (that camera included), it holds points seen in two
    photos only, none reprojects further than the drop threshold, and the model passed in is left as it was."""
    import pycolmap

    from rmvsnet.pipeline.sfm import POLISH_MAX_ERROR_PX, _max_reprojection_px, _polish

    work = sfm_run["root"] / "scene" / "colmap"
    rec = pycolmap.Reconstruction(str(work / "sparse" / "0"))
    ims = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    C_gt = np.stack([sfm_run["C_gt"][list(sfm_run["to_gt"].values()).index(int(im.name.split(".")[0]))]
                     for im in ims])

    def centre_error(model) -> float:  # max over the photos, over the GT spread, after the similarity
        C = np.stack([model.images[im.image_id].projection_center() for im in ims])
        s, R, t = umeyama(C, C_gt)
        return float(np.linalg.norm(s * C @ R.T + t - C_gt, axis=1).max()
                     / np.linalg.norm(C_gt - C_gt.mean(0), axis=1).mean())

    C = np.stack([im.projection_center() for im in ims])
    spread = np.linalg.norm(C - C.mean(0), axis=1).mean()
    victim = ims[3]
    pose = victim.cam_from_world()
    R = pose.rotation.matrix()
    moved = pycolmap.Reconstruction(rec)
    moved.images[victim.image_id].frame.set_cam_from_world(
        victim.camera_id, pycolmap.Rigid3d(pose.rotation, pose.translation - R @ np.array([0.02 * spread, 0.0, 0.0])))
    before = centre_error(moved)
    points_before = moved.num_points3D()
    polished = _polish(moved, work / "database.db", sfm_run["root"] / "photos", num_threads=1)
    assert before > 0.012, before  # the move shows against the GT
    assert centre_error(polished) < 0.006, (centre_error(polished), before)  # measured 0.38 % (1.73 % moved)
    assert polished.num_reg_images() == moved.num_reg_images()
    lengths = [p.track.length() for p in polished.points3D.values()]
    assert min(lengths) == 2 and polished.num_points3D() > 0.5 * points_before
    assert max(_max_reprojection_px(polished, i) for i in polished.point3D_ids()) <= POLISH_MAX_ERROR_PX
    assert moved.num_points3D() == points_before  # the input model is not changed
    assert centre_error(moved) == pytest.approx(before, rel=1e-12)


def test_registration_poses_a_left_out_photo_and_rejects_a_mirrored_one(sfm_run, tmp_path):
    """Leave one photo out of the kept model (its frame deregistered, the database copied, its verified pairs
    deleted, as for a photo whose pairs all failed verification). Posed again, by dense photometric alignment
    (``sift=False``) and from its putative SIFT matches with the model (``sift=True``, the relative pose to a partner
    scaled by the model's points), it lands within 0.3° and 1 % of the camera spread of where SfM had it (dense:
    measured 0.06° / 0.3 % on tuning rows; here at 640×480 through the ring's lens), at least ``MIN_MATCHES`` SIFT
    matches are found along that pose, and it is registered in the model; the same photo mirrored left-right is
    refused and the model keeps its registered photos."""
    import pycolmap

    from rmvsnet.pipeline.sfm_dense import MIN_MATCHES, register_densely

    work = sfm_run["root"] / "scene" / "colmap"
    photos = sfm_run["root"] / "photos"
    for sift, mirrored in ((False, False), (True, False), (True, True)):
        rec = pycolmap.Reconstruction(str(work / "sparse" / "0"))
        ims = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
        victim = ims[3]
        E0 = victim.cam_from_world().matrix().copy()
        C = np.stack([im.projection_center() for im in ims])
        spread = np.linalg.norm(C - C.mean(0), axis=1).mean()
        rec.deregister_frame(victim.frame_id)
        db = tmp_path / f"database_{sift}_{mirrored}.db"
        shutil.copyfile(work / "database.db", db)
        handle = pycolmap.Database.open(str(db))  # as for a photo whose pairs all failed verification
        try:
            for other in ims:
                if other.image_id != victim.image_id and handle.exists_two_view_geometry(victim.image_id,
                                                                                          other.image_id):
                    handle.delete_two_view_geometry(victim.image_id, other.image_id)
        finally:
            handle.close()
        image_dir = photos
        if mirrored:
            image_dir = tmp_path / f"mirrored_{sift}"
            shutil.copytree(photos, image_dir)
            Image.open(photos / victim.name).transpose(Image.Transpose.FLIP_LEFT_RIGHT).save(image_dir / victim.name)
        res = register_densely(rec, db, image_dir, [victim.name], progress=lambda _: None, sift=sift)[victim.name]
        if mirrored:
            assert not res.accepted and res.why, res
            assert rec.num_reg_images() == len(ims) - 1
            continue
        assert res.accepted, res.why
        assert res.method == ("SIFT" if sift else "dense"), res
        assert res.matches >= MIN_MATCHES
        assert rec.num_reg_images() == len(ims)
        E1 = rec.images[victim.image_id].cam_from_world().matrix()
        assert rotation_angle_deg(E1[:3, :3] @ E0[:3, :3].T) < 0.3
        c0, c1 = -E0[:3, :3].T @ E0[:3, 3], -E1[:3, :3].T @ E1[:3, 3]
        assert np.linalg.norm(c1 - c0) / spread < 0.01
        handle = pycolmap.Database.open(str(db))  # the guided matches are in the database as verified pairs
        try:
            written = sum(handle.read_two_view_geometry(victim.image_id, other.image_id).inlier_matches.shape[0]
                          for other in ims if other.image_id != victim.image_id
                          and handle.exists_two_view_geometry(victim.image_id, other.image_id))
        finally:
            handle.close()
        assert written >= MIN_MATCHES


def test_leave_one_out_moves_a_camera_in_a_second_minimum_and_leaves_a_right_one(sfm_run, tmp_path):
    """:func:`rmvsnet.pipeline.sfm._leave_one_out` on the kept model: a camera SfM posed right is posed again from the
    rest within ``CONFIRM_APART``, so the model (the same object) and the database (byte for byte) stay as they were;
    the same camera moved 8 % of the camera spread along its optical axis (as a second minimum of the bundle
    adjustment puts an end camera of a row) is posed again from the rest and moved back, within 1 % of the spread of
    where SfM had it (measured 0.28 %, the models 6.6 % apart before); cameras outside (PROBE_SIGMA,
    MAX_POSITION_SIGMA] are not tried."""
    import pycolmap

    from rmvsnet.pipeline.sfm import MAX_POSITION_SIGMA, PROBE_SIGMA, _disagreement, _leave_one_out

    work = sfm_run["root"] / "scene" / "colmap"
    photos = sfm_run["root"] / "photos"
    rec = pycolmap.Reconstruction(str(work / "sparse" / "0"))
    ims = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    victim = ims[3]
    db = tmp_path / "database.db"
    shutil.copyfile(work / "database.db", db)
    original = db.read_bytes()
    for sigma in (0.5 * PROBE_SIGMA, 1.5 * MAX_POSITION_SIGMA):  # not tried: nothing to do
        out, moved = _leave_one_out(rec, {victim.name: sigma}, db, photos, 1, "held")
        assert out is rec and moved == {}
    out, moved = _leave_one_out(rec, {victim.name: 0.02}, db, photos, 1, "held")
    assert out is rec and moved == {}, moved
    assert db.read_bytes() == original  # the re-pose's guided matches were not kept

    C = np.stack([im.projection_center() for im in ims])
    spread = np.linalg.norm(C - C.mean(0), axis=1).mean()
    pose = victim.cam_from_world()
    wrong = pycolmap.Reconstruction(rec)
    wrong.images[victim.image_id].frame.set_cam_from_world(
        victim.camera_id, pycolmap.Rigid3d(pose.rotation, pose.translation - np.array([0.0, 0.0, 0.08 * spread])))
    assert _disagreement(wrong, rec) > 0.03
    out, moved = _leave_one_out(wrong, {victim.name: 0.02}, db, photos, 1, "held")
    assert list(moved) == [victim.name] and moved[victim.name] > 0.03, moved
    assert out.num_reg_images() == rec.num_reg_images()
    assert _disagreement(out, rec) < 0.01, _disagreement(out, rec)
