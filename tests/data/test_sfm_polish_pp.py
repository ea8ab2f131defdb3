"""The polish's principal point (`run_sfm` with one shared camera), on COLMAP databases written by hand, every
projection a keypoint (0.3 px noise), every shared point a verified match, so nothing here depends on SIFT or a
mapper:
- a row of 8 cameras stepping sideways through a 77° lens whose principal point is about 2 % of the image off centre
  (freed, as through wide lenses; the model starts from the true poses with it at the centre, as COLMAP holds it);
- a ring of 8 cameras around an object through a 40° lens, the principal point 12 px right of the centre (the prior
  at the centre, as through narrow lenses; and a photo turned upside down against the sensor, turned back)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from PIL import Image

pycolmap = pytest.importorskip("pycolmap")

from rmvsnet.pipeline.sfm import (  # noqa: E402
    _apply_half_turns,
    _choose_half_turns,
    _polish,
    _turned_half,
    principal_point_covariance,
    principal_point_map,
)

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


def _write_scene(root, cams, points, f, pp, rng, noise=0.3):
    """The true model of ``cams`` (world→camera (4, 4)) seeing ``points`` (P, 3) through one SIMPLE_RADIAL camera
    (focal length ``f``, principal point ``pp``, no distortion), its keypoints with ``noise`` px of noise, and a
    COLMAP database at ``root`` holding them and every shared point as a verified match; returns the model (no
    points)."""
    K = np.array([[f, 0, pp[0]], [0, f, pp[1]], [0, 0, 1.0]])
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model="SIMPLE_RADIAL", width=W, height=H,
                                                    params=[f, pp[0], pp[1], 0.0]))
    seen = []  # per view: point index → keypoint index
    for v, E in enumerate(cams):
        x = (points @ E[:3, :3].T + E[:3, 3]) @ K.T  # (P, 3)
        uv = x[:, :2] / x[:, 2:]
        ok = np.flatnonzero((x[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H))
        kp = uv[ok] + rng.normal(0, noise, (len(ok), 2))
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
    return rec


@pytest.fixture(scope="module")
def row(tmp_path_factory):
    """The true model and a database holding its noisy keypoints and verified matches."""
    root = tmp_path_factory.mktemp("polish_pp")
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-4, 4, 600), rng.uniform(3, 20, 600), rng.uniform(0, 3, 600)]  # (P, 3)
    cams = _row_cameras()
    return dict(root=root, rec=_write_scene(root, cams, points, F, PP, rng), cams=cams)


def _start(rec, pp=(W / 2, H / 2)):
    """The true model with its principal point moved to ``pp`` (by default the image centre) and no points."""
    out = pycolmap.Reconstruction(rec)
    cam = out.cameras[1]
    cam.params = [cam.params[0], pp[0], pp[1], 0.0]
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
                    principal_point="free")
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
                      principal_point="free", max_pp_offset=0.005)
    assert (guarded.cameras[1].principal_point_x, guarded.cameras[1].principal_point_y) == (W / 2, H / 2)
    np.testing.assert_allclose(guarded.cameras[1].params, held.cameras[1].params, rtol=1e-6)
    for v in range(len(row["cams"])):
        np.testing.assert_allclose(guarded.images[v + 1].projection_center(), held.images[v + 1].projection_center(),
                                   atol=1e-6)
    assert start.cameras[1].principal_point_x == W / 2 and start.num_points3D() == 0


def test_principal_point_map_is_the_maximum_of_the_two_gaussians():
    """Against the information form (Σ⁻¹ + P⁻¹)⁻¹ (Σ⁻¹ m + P⁻¹ c), float64, and a zero gradient of the negative log
    posterior by central differences; a well determined coordinate keeps its estimate, a loose one stays home."""
    size, prior = (640, 512), 0.01
    c = np.array([320.0, 256.0])
    P = np.diag([6.4 ** 2, 5.12 ** 2])
    m = np.array([331.0, 290.0])
    cov = np.array([[2.0 ** 2, 0.3 * 2.0 * 14.0], [0.3 * 2.0 * 14.0, 14.0 ** 2]])
    x = principal_point_map(m, cov, size, prior)
    Si, Pi = np.linalg.inv(cov), np.linalg.inv(P)
    np.testing.assert_allclose(x, np.linalg.solve(Si + Pi, Si @ m + Pi @ c), rtol=0, atol=1e-9)

    def nll(p):
        return 0.5 * (p - m) @ Si @ (p - m) + 0.5 * (p - c) @ Pi @ (p - c)

    h = 1e-4
    grad = [(nll(x + h * e) - nll(x - h * e)) / (2 * h) for e in np.eye(2)]
    np.testing.assert_allclose(grad, 0.0, atol=1e-6)
    # x: σ 2 px against the prior's 6.4 px, most of the estimate kept; y: σ 14 px against 5.12 px, mostly the centre
    assert abs(x[0] - m[0]) < 0.25 * abs(m[0] - c[0]), x
    assert abs(x[1] - c[1]) < 0.25 * abs(m[1] - c[1]), x
    np.testing.assert_allclose(principal_point_map(m, np.eye(2) * 1e-8, size, prior), m, atol=1e-6)
    np.testing.assert_allclose(principal_point_map(m, np.eye(2) * 1e8, size, prior), c, atol=1e-3)


def _ring_cameras(num_views: int = 8, radius: float = 4.0, height: float = 0.6) -> list[np.ndarray]:
    """World→camera (4, 4) of a ring around the origin at about ``radius`` and ``height`` (z up), every camera
    looking near the origin (not exactly: a perfect ring leaves the vertical principal point undetermined)."""
    rng = np.random.default_rng(3)
    out = []
    for v in range(num_views):
        a = 2 * np.pi * v / num_views
        r, h = radius + rng.uniform(-0.3, 0.3), height + rng.uniform(-0.3, 0.3)
        c = np.array([r * np.cos(a), r * np.sin(a), h])
        z = rng.uniform(-0.1, 0.1, 3) - c
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        E = np.eye(4)
        E[:3, :3], E[:3, 3] = R, -R @ c
        out.append(E)
    return out


RING_F = W / (2 * np.tan(np.deg2rad(20.0)))  # a 40° lens, narrower than MIN_PP_FOV
RING_PP = (W / 2 + 12.0, H / 2)  # 12 px right of the centre, as on a tuning ring


@pytest.fixture(scope="module")
def ring(tmp_path_factory):
    root = tmp_path_factory.mktemp("polish_pp_ring")
    rng = np.random.default_rng(2)
    points = rng.uniform([-1.2, -1.2, -0.6], [1.2, 1.2, 0.9], (800, 3))  # (P, 3) an object at the origin
    cams = _ring_cameras()
    return dict(root=root, rec=_write_scene(root, cams, points, RING_F, RING_PP, rng), cams=cams)


def test_around_a_ring_the_vertical_principal_point_is_the_loose_one(ring):
    """The covariance with COLMAP's two-camera gauge: pitching every camera alike trades against the vertical
    coordinate, so its σ is several times the horizontal one's (holding two whole poses would hide that)."""
    start = _polish(_start(ring["rec"], RING_PP), ring["root"] / "database.db", ring["root"] / "images",
                    num_threads=1)
    cov = principal_point_covariance(start, noise_px=1.0, num_threads=1)
    assert cov is not None and cov.shape == (2, 2)
    sx, sy = np.sqrt(np.diag(cov))
    assert sy > 3 * sx, (sx, sy)


def _turned_start(rec, dx: float, f: float):
    """:func:`_start` with every camera turned about its own y axis by atan(dx / f), so that its poses absorb a
    principal point ``dx`` px right of the centre (as the mapper's poses do when it holds the point at the centre;
    the true poses with a wrong principal point would leave too few points triangulated)."""
    out = _start(rec)
    t = np.arctan2(dx, f)
    Q = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    for im in out.images.values():
        E = im.cam_from_world().matrix()
        out.frame(im.frame_id).set_cam_from_world(im.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(Q @ E[:, :3]),
                                                                                 Q @ E[:, 3]))
    return out


def test_polish_with_the_prior_recovers_the_determined_coordinate(ring):
    """From poses that absorb the offset, the principal point at the centre: the prior polish finds the horizontal
    offset (12 px) within a third, keeps the vertical coordinate near the centre (the truth) and places the cameras
    better than the polish holding it at the centre."""
    start = _turned_start(ring["rec"], RING_PP[0] - W / 2, RING_F)
    db, images = ring["root"] / "database.db", ring["root"] / "images"
    held = _polish(start, db, images, num_threads=1)
    prior = _polish(start, db, images, num_threads=1, principal_point="prior")
    cam = prior.cameras[1]
    # measured (332.05, 256.55) px; centres 0.018 % of the spread off against 0.042 % held
    assert abs(cam.principal_point_x - RING_PP[0]) < abs(RING_PP[0] - W / 2) / 3, cam.params
    assert abs(cam.principal_point_y - RING_PP[1]) < 3.0, cam.params
    assert prior.num_reg_images() == len(ring["cams"])
    e_held, e_prior = _centre_error(held, ring["cams"]), _centre_error(prior, ring["cams"])
    assert e_prior < e_held, (e_prior, e_held)


def test_a_photo_upside_down_against_the_sensor_is_turned_back(ring, tmp_path):
    """A photo turned 180° against the sensor (as an untagged portrait file turned back the other way reaches SfM)
    has its principal point mirrored through the centre: the model with it turned back fits the shared camera
    better and is chosen; the right model is left alone. Turning it applies to the file and the database too."""
    db, images = ring["root"] / "database.db", ring["root"] / "images"
    model = _polish(_start(ring["rec"], RING_PP), db, images, num_threads=1)
    name = "00000003.png"
    upside_down = _turned_half(model, name)
    assert _choose_half_turns(upside_down, [name], num_threads=1) == [name]
    assert _choose_half_turns(model, [name], num_threads=1) == []

    shutil.copy(db, tmp_path / "database.db")
    (tmp_path / "images").mkdir()
    pixels = np.random.default_rng(4).integers(0, 255, (H, W, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(tmp_path / "images" / name)
    back = _apply_half_turns(upside_down, [name], tmp_path / "database.db", tmp_path / "images")
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "images" / name)), pixels[::-1, ::-1])
    d0, d1 = pycolmap.Database.open(str(db)), pycolmap.Database.open(str(tmp_path / "database.db"))
    try:
        k0, k1 = d0.read_keypoints(4), d1.read_keypoints(4)
    finally:
        d0.close()
        d1.close()
    np.testing.assert_allclose(k1[:, :2], np.array([W, H]) - k0[:, :2], atol=1e-3)
    im_back, im_model = (next(i for i in m.images.values() if i.name == name) for m in (back, model))
    np.testing.assert_allclose(np.stack([p.xy for p in im_back.points2D]),
                               np.stack([p.xy for p in im_model.points2D]), atol=1e-9)
    np.testing.assert_allclose(im_back.cam_from_world().matrix(), im_model.cam_from_world().matrix(), atol=1e-12)
