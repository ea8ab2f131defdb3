"""The polish with the principal point freed (`run_sfm` through a wide lens, one shared camera), on a COLMAP
database written by hand: a row of 8 cameras stepping sideways through a 77° lens whose principal point is
about 2 % of the image off centre, 600 points, every projection a keypoint (0.3 px noise), every shared point
a verified match. The model starts from the true poses with the principal point at the image centre, as
COLMAP holds it; the truth is known exactly, so nothing here depends on SIFT or a mapper."""

from __future__ import annotations

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from rmvsnet.pipeline.sfm import _polish  # noqa: E402

W, H, F = 640, 512, 400.0
PP = (W / 2 + 13.0, H / 2 - 10.0)  # COLMAP's convention: the image centre is (W/2, H/2)


def _row_cameras(num_views: int = 8) -> list[np.ndarray]:
    """World→camera (4, 4) of a row stepping along x (0.25 apart), looking along +y, a little yawed."""
    rng = np.random.default_rng(1)
    out = []
    for v in range(num_views):
        yaw = np.deg2rad(rng.normal(0, 2.0))
        c = np.array([0.25 * (v - (num_views - 1) / 2), 0.05 * v, 1.5 + rng.normal(0, 0.02)])
        fwd = np.array([np.sin(yaw), np.cos(yaw), -0.1])
        z = fwd / np.linalg.norm(fwd)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])  # rows: camera x (right), y (down), z (forward) in the world
        E = np.eye(4)
        E[:3, :3], E[:3, 3] = R, -R @ c
        out.append(E)
    return out


@pytest.fixture(scope="module")
def row(tmp_path_factory):
    """The true model (points included) and a database holding its noisy keypoints and verified matches."""
    root = tmp_path_factory.mktemp("polish_pp")
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-4, 4, 600), rng.uniform(3, 20, 600), rng.uniform(0, 3, 600)]  # (P, 3)
    cams = _row_cameras()
    K = np.array([[F, 0, PP[0]], [0, F, PP[1]], [0, 0, 1.0]])
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model="SIMPLE_RADIAL", width=W, height=H,
                                                    params=[F, PP[0], PP[1], 0.0]))
    seen = []  # per view: point index → keypoint index
    for v, E in enumerate(cams):
        x = (points @ E[:3, :3].T + E[:3, 3]) @ K.T  # (P, 3)
        uv = x[:, :2] / x[:, 2:]
        ok = np.flatnonzero((x[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H))
        kp = uv[ok] + rng.normal(0, 0.3, (len(ok), 2))
        seen.append({int(p): i for i, p in enumerate(ok)})
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=f"{v:08d}.png", keypoints=kp, camera_id=1, image_id=v + 1),
            pycolmap.Rigid3d(pycolmap.Rotation3d(E[:3, :3]), E[:3, 3]))
    db = pycolmap.Database.open(str(root / "database.db"))
    try:
        for cam in rec.cameras.values():
            db.write_camera(cam, use_camera_id=True)
        for rig in rec.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for frame in rec.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for im in rec.images.values():
            db.write_image(im, use_image_id=True)
            db.write_keypoints(im.image_id, np.stack([p.xy for p in im.points2D]).astype(np.float32))
        for a in range(len(cams)):
            for b in range(a + 1, len(cams)):
                common = sorted(set(seen[a]) & set(seen[b]))
                m = np.array([[seen[a][p], seen[b][p]] for p in common], np.uint32).reshape(-1, 2)
                db.write_matches(a + 1, b + 1, m)
                db.write_two_view_geometry(a + 1, b + 1, pycolmap.TwoViewGeometry(
                    config=pycolmap.TwoViewGeometryConfiguration.CALIBRATED, inlier_matches=m))
    finally:
        db.close()
    (root / "images").mkdir()
    return dict(root=root, rec=rec, cams=cams)


def _start(rec, pp=(W / 2, H / 2)):
    """The true model with its principal point moved to ``pp`` (by default the image centre) and no points."""
    out = pycolmap.Reconstruction(rec)
    cam = out.cameras[1]
    cam.params = [F, pp[0], pp[1], 0.0]
    return out


def _centre_error(model, cams) -> float:
    """Max camera centre error over the spread after the least-squares similarity (float64, numpy)."""
    C = np.stack([model.images[v + 1].projection_center() for v in range(len(cams))])
    G = np.stack([-E[:3, :3].T @ E[:3, 3] for E in cams])
    mc, mg = C.mean(0), G.mean(0)
    U, S, Vt = np.linalg.svd((G - mg).T @ (C - mc))
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / ((C - mc) ** 2).sum()
    err = np.linalg.norm(s * (C - mc) @ R.T + mg - G, axis=1)
    return float(err.max() / np.linalg.norm(G - mg, axis=1).mean())


def test_polish_with_the_principal_point_recovers_it_and_the_row(row):
    """Held at the centre, the principal point's 13 / 10 px offset bends the poses; freed, the polish finds it
    within a third of its offset and the centres within half of the held polish's error."""
    start = _start(row["rec"])
    held = _polish(start, row["root"] / "database.db", row["root"] / "images", num_threads=1)
    freed = _polish(start, row["root"] / "database.db", row["root"] / "images", num_threads=1,
                    refine_principal_point=True)
    cam = freed.cameras[1]
    # measured 3.2 / 2.8 px off (focal length and principal point trade a little along a row), from 13 / 10 px
    assert abs(cam.principal_point_x - PP[0]) < abs(W / 2 - PP[0]) / 3, cam.params
    assert abs(cam.principal_point_y - PP[1]) < abs(H / 2 - PP[1]) / 3, cam.params
    assert (held.cameras[1].principal_point_x, held.cameras[1].principal_point_y) == (W / 2, H / 2)
    e_held, e_freed = _centre_error(held, row["cams"]), _centre_error(freed, row["cams"])
    assert e_freed < e_held / 2, (e_freed, e_held)  # measured 0.49 % against 1.25 % of the spread
    assert freed.num_reg_images() == len(row["cams"])


def test_polish_rejects_a_principal_point_beyond_the_guard(row):
    """A principal point that leaves the allowed offset (here 0.5 % of the image, the truth is 2 %) is not
    kept: the result is the polish with it held, and the model passed in is unchanged."""
    start = _start(row["rec"])
    held = _polish(start, row["root"] / "database.db", row["root"] / "images", num_threads=1)
    guarded = _polish(start, row["root"] / "database.db", row["root"] / "images", num_threads=1,
                      refine_principal_point=True, max_pp_offset=0.005)
    assert (guarded.cameras[1].principal_point_x, guarded.cameras[1].principal_point_y) == (W / 2, H / 2)
    np.testing.assert_allclose(guarded.cameras[1].params, held.cameras[1].params, rtol=1e-6)
    for v in range(len(row["cams"])):
        np.testing.assert_allclose(guarded.images[v + 1].projection_center(), held.images[v + 1].projection_center(),
                                   atol=1e-6)
    assert start.cameras[1].principal_point_x == W / 2 and start.num_points3D() == 0
