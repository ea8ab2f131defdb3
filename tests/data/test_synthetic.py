"""The synthetic scene generator against independent computations: multi-view consistency of the
GT depths, an analytic plane, brute-force view scores with our own raycasts, exact determinism."""

from __future__ import annotations

import json
import math

import numpy as np
import open3d as o3d
import pytest
import torch

from rmvsnet.cli import main
from rmvsnet.cli.synth import parse_size
from rmvsnet.data import Scene, read_cam, read_image, read_pair, read_pfm
from rmvsnet.data.synthetic import (
    build_scene,
    build_scene_meshes,
    generate_scene,
    make_cameras,
    pinhole_rays,
    random_material,
    render_rays,
    render_view,
)
from rmvsnet.errors import InputError
from rmvsnet.geometry import depth_to_points, project

SIZE = (96, 80)
FAST = {"gt_points": 20_000, "gt_samples": 200_000}


@pytest.fixture(scope="module")
def ring(tmp_path_factory):
    return generate_scene(tmp_path_factory.mktemp("ring"), seed=3, num_views=5, size=SIZE, kind="ring",
                          num_depth=64, **FAST)


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    return generate_scene(tmp_path_factory.mktemp("walk"), seed=4, num_views=4, size=SIZE, kind="walk", **FAST)


@pytest.fixture(scope="module")
def stereo(tmp_path_factory):
    return generate_scene(tmp_path_factory.mktemp("stereo"), seed=5, num_views=3, size=SIZE, kind="stereo", **FAST)


def _views(path, n):
    cams = [read_cam(path / "cams" / f"{v:08d}_cam.txt") for v in range(n)]
    depths = [read_pfm(path / "depths" / f"{v:08d}.pfm") for v in range(n)]
    return cams, depths


def _files(path):
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- layout and determinism


def test_layout_readable_and_valid(ring):
    scene = Scene.from_folder(ring)  # validates cams, images, pair ids
    assert scene.ids == [0, 1, 2, 3, 4]
    lv = scene.load_view(0)
    assert lv.image.shape == (SIZE[1], SIZE[0], 3) and lv.depth.shape == (SIZE[1], SIZE[0])
    for v in range(5):
        cam = read_cam(ring / "cams" / f"{v:08d}_cam.txt")
        assert cam.depth_num == 64
        assert cam.depth_max == pytest.approx(cam.depth_min + cam.depth_interval * 63, rel=1e-6)
        mask = read_image(ring / "masks" / f"{v:08d}.png")[..., 0] > 0.5
        depth = read_pfm(ring / "depths" / f"{v:08d}.pfm")
        np.testing.assert_array_equal(mask, depth > 0)
        assert 0.3 < mask.mean() < 1.0  # surfaces and some background
        assert len(scene.views[v].sources) == 4


def test_deterministic_by_seed(ring, tmp_path):
    again = generate_scene(tmp_path / "again", seed=3, num_views=5, size=SIZE, kind="ring", num_depth=64, **FAST)
    a, b = _files(ring), _files(again)
    assert a.keys() == b.keys()
    for name in a:
        assert a[name] == b[name], name
    other = generate_scene(tmp_path / "other", seed=4, num_views=2, size=SIZE, kind="ring", num_depth=64,
                           gt_points=1000, gt_samples=10_000)
    assert _files(other)["images/00000000.png"] != a["images/00000000.png"]


def test_bad_input_raises(tmp_path):
    with pytest.raises(InputError):
        generate_scene(tmp_path / "x", kind="spiral")
    with pytest.raises(InputError):
        generate_scene(tmp_path / "x", num_views=1)
    with pytest.raises(InputError):
        generate_scene(tmp_path / "x", size=(4, 4))
    with pytest.raises(InputError, match="unknown option"):
        generate_scene(tmp_path / "x", photometric_jiter=0)


# ----------------------------------------------------------------------------- ground truth


def test_gt_depth_multiview_consistent(ring, walk):
    """Lift view i's GT depth, project into view j, compare with view j's GT depth there."""
    for path, n in ((ring, 5), (walk, 4)):
        cams, depths = _views(path, n)
        checked = 0
        for i in range(n):
            for j in range(n):
                if i == j:
                    continue
                K = lambda c: torch.from_numpy(c.intrinsic)[None]  # noqa: E731
                Ecam = lambda c: torch.from_numpy(c.extrinsic)[None]  # noqa: E731
                d_i = torch.from_numpy(depths[i].astype(np.float64))[None]
                pts = depth_to_points(d_i, K(cams[i]), Ecam(cams[i]))[0][d_i[0] > 0]
                uv, z = project(pts[None], K(cams[j]), Ecam(cams[j]))
                uv, z = uv[0].numpy(), z[0].numpy()
                Hh, Ww = depths[j].shape
                ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < Ww - 1) & (uv[:, 1] >= 0) & (uv[:, 1] < Hh - 1)
                x0, y0 = np.floor(uv[ok, 0]).astype(int), np.floor(uv[ok, 1]).astype(int)
                fx, fy = uv[ok, 0] - x0, uv[ok, 1] - y0
                dj = depths[j].astype(np.float64)
                corners = np.stack([dj[y0, x0], dj[y0, x0 + 1], dj[y0 + 1, x0], dj[y0 + 1, x0 + 1]])
                # inverse depth is affine in pixel coordinates on a plane, so interpolate 1/z (exact on planes)
                inv = 1.0 / np.where(corners > 0, corners, np.inf)
                lin = 1.0 / (inv[0] * (1 - fx) * (1 - fy) + inv[1] * fx * (1 - fy)
                             + inv[2] * (1 - fx) * fy + inv[3] * fx * fy).clip(1e-12)
                rel = np.abs(lin - z[ok]) / z[ok]
                covis = (corners > 0).all(0) & (rel < 0.05)  # not occluded in j, surface there
                if covis.sum() < 200:
                    continue
                frac = (rel[covis] < 1e-3).mean()
                assert frac > 0.9, (path.name, i, j, frac)
                checked += 1
        assert checked >= n


def test_gt_depth_inside_range(ring, walk, stereo):
    for path, n in ((ring, 5), (walk, 4), (stereo, 3)):
        cams, depths = _views(path, n)
        for cam, d in zip(cams, depths, strict=True):
            valid = d[d > 0]
            inside = (valid >= cam.depth_min) & (valid <= cam.depth_max)
            assert inside.mean() >= 0.999
            assert cam.depth_min > 0.5 * valid.min()  # margins are tight, not arbitrary


def test_walk_depth_range_much_wider_than_ring(ring, walk):
    def ratio(path, n):
        return np.median([c.depth_max / c.depth_min for c in _views(path, n)[0]])

    r_ring, r_walk = ratio(ring, 5), ratio(walk, 4)
    assert 1.3 < r_ring < 3.5
    assert r_walk > 3 * r_ring


def test_stereo_is_rectified(stereo):
    cams, _ = _views(stereo, 3)
    R0 = cams[0].extrinsic[:3, :3]
    pts = torch.tensor([[0.3, 4.0, 1.0], [-0.5, 6.0, 0.2]], dtype=torch.float64)[None]
    rows = []
    for c in cams:
        np.testing.assert_allclose(c.extrinsic[:3, :3], R0, atol=1e-9)
        np.testing.assert_allclose(c.intrinsic, cams[0].intrinsic)
        uv, _ = project(pts, torch.from_numpy(c.intrinsic)[None], torch.from_numpy(c.extrinsic)[None])
        rows.append(uv[0, :, 1].numpy())
    np.testing.assert_allclose(rows[1], rows[0], atol=1e-9)  # same image row in every view
    np.testing.assert_allclose(rows[2], rows[0], atol=1e-9)


def test_gt_ply_on_surfaces_and_seen(ring):
    pcd = o3d.io.read_point_cloud(str(ring / "gt.ply"))
    pts = np.asarray(pcd.points)
    cols = np.asarray(pcd.colors)
    assert 5_000 <= len(pts) <= FAST["gt_points"]
    assert cols.shape == pts.shape and cols.min() >= 0 and cols.max() <= 1 and cols.std() > 0.02
    rc = o3d.t.geometry.RaycastingScene()
    for m in build_scene_meshes(3, "ring"):
        rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    dist = rc.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert dist.max() < 1e-5


def _brute_force_scores(path, n, seed, kind):
    """View scores from scratch: our own raycasts for visibility, the MVSNet score in float64 loops."""
    stride = json.loads((path / "synth.json").read_text())["score_point_stride"]
    assert stride == 1  # small scenes score every GT point
    pts = np.asarray(o3d.io.read_point_cloud(str(path / "gt.ply")).points)[::stride]
    cams, _ = _views(path, n)
    W, H = SIZE
    rc = o3d.t.geometry.RaycastingScene()
    for m in build_scene_meshes(seed, kind):
        rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    centers, vis = [], []
    for c in cams:
        R, t = c.extrinsic[:3, :3], c.extrinsic[:3, 3]
        C = -R.T @ t
        cam = (R @ pts.T).T + t
        uv = (c.intrinsic @ cam.T).T
        uv = uv[:, :2] / uv[:, 2:]
        inside = (cam[:, 2] > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < H - 0.5)
        ray = pts - C
        dist = np.linalg.norm(ray, axis=1)
        rays = np.concatenate([np.broadcast_to(C, pts.shape), ray / dist[:, None]], 1).astype(np.float32)
        t_hit = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        vis.append(inside & (t_hit > dist * (1 - 1e-3)))
        centers.append(C)
    scores = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            both = vis[i] & vis[j]
            a, b = pts[both] - centers[i], pts[both] - centers[j]
            cos = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
            theta = np.degrees(np.arccos(np.clip(cos, -1, 1)))
            sigma = np.where(theta <= 5.0, 1.0, 10.0)
            scores[i, j] = np.exp(-((theta - 5.0) ** 2) / (2 * sigma**2)).sum()
    return scores


@pytest.mark.parametrize("which", ["ring", "walk"])
def test_pair_order_matches_brute_force(which, ring, walk):
    path, n, seed = (ring, 5, 3) if which == "ring" else (walk, 4, 4)
    scores = _brute_force_scores(path, n, seed, which)
    pairs = read_pair(path / "pair.txt")
    assert sorted(pairs) == list(range(n))
    for ref, srcs in pairs.items():
        ids = [s for s, _ in srcs]
        expect = [j for j in np.argsort(-scores[ref], kind="stable") if j != ref and scores[ref, j] > 0][:10]
        assert sorted(ids) == sorted(int(j) for j in expect)
        bf = scores[ref, ids]
        np.testing.assert_allclose([sc for _, sc in srcs], bf, rtol=2e-3)
        assert all(bf[k] >= bf[k + 1] * (1 - 1e-3) for k in range(len(bf) - 1)), (ref, ids, bf)


# ----------------------------------------------------------------------------- pixel-centre convention


def test_rays_pixel_centre_convention():
    K = np.array([[80.0, 0, 31.0], [0, 75.0, 22.0], [0, 0, 1]])
    E = np.eye(4)
    E[:3, :3] = np.array([[1.0, 0, 0], [0, 0.8, -0.6], [0, 0.6, 0.8]])
    E[:3, 3] = [0.1, -0.2, 2.0]
    W, H = 64, 48
    rays = pinhole_rays(K, E, W, H).astype(np.float64)
    R, t = E[:3, :3], E[:3, 3]
    np.testing.assert_allclose(rays[..., :3], np.broadcast_to(-R.T @ t, (H, W, 3)), atol=1e-6)
    u, v = 37, 11  # the ray of pixel (u, v) projects back onto the integer pixel (u, v)
    X = rays[v, u, :3] + 3.0 * rays[v, u, 3:]
    x = K @ (R @ X + t)
    np.testing.assert_allclose(x[:2] / x[2], [u, v], atol=1e-5)
    assert (R @ rays[..., 3:].reshape(-1, 3).T)[2] == pytest.approx(1.0, abs=1e-6)  # unit z: t_hit is z-depth
    # Open3D's create_rays_pinhole puts pixel (u, v) at (u + 0.5, v + 0.5): equal to ours only with c + 0.5
    Ks = K.copy()
    Ks[:2, 2] += 0.5
    o3d_rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3d.core.Tensor(Ks), o3d.core.Tensor(E), W, H)
    np.testing.assert_allclose(o3d_rays.numpy(), rays, atol=1e-5)
    o3d_plain = o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(E), W, H)
    assert np.abs(o3d_plain.numpy()[..., 3:] - rays[..., 3:]).max() > 1e-3


def test_rendered_depth_matches_analytic_plane():
    """Table-top pixels: GT depth equals the float64 ray-plane intersection at the integer pixel centre."""
    scene = build_scene(3, "ring")
    K, E = make_cameras(scene, 2, SIZE)
    r = render_view(scene, scene.raycasting_scene(), K, E[1], SIZE, supersample=1, shadows=False)
    R, t = E[1][:3, :3], E[1][:3, 3]
    C = -R.T @ t
    uu, vv = np.meshgrid(np.arange(SIZE[0]), np.arange(SIZE[1]))
    d = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T @ R  # world rays, camera z = 1
    z_plane = -C[2] / d[..., 2]  # the table top is the plane z = 0
    table = r.geometry_ids == 0
    assert scene.objects[0].name == "table" and table.mean() > 0.2
    on_top = table & (np.abs(r.depth - z_plane) < 1e-4 * z_plane)
    assert on_top.sum() > 0.7 * table.sum()  # the rest is the table's rim
    rel = np.abs(r.depth[on_top] - z_plane[on_top]) / z_plane[on_top]
    assert rel.max() < 2e-6
    # a half-pixel shift (Open3D's convention) would put those depths far off
    z_shift = -C[2] / (np.stack([uu + 0.5, vv + 0.5, np.ones_like(uu)], -1) @ np.linalg.inv(K).T @ R)[..., 2]
    assert np.median(np.abs(r.depth[on_top] - z_shift[on_top]) / z_plane[on_top]) > 1e-3


def test_appearance_view_consistent():
    """A surface point seen from two cameras gets the same colour (Lambertian shading, shadows, textures
    depend on the point only): shoot view 0's pixel rays, then rays from camera 1 at the same points."""
    scene = build_scene(2, "ring")
    rc = scene.raycasting_scene()
    K, E = make_cameras(scene, 2, SIZE)
    rays0 = pinhole_rays(K, E[0], *SIZE).reshape(-1, 6)
    col0, t0, gid0 = render_rays(scene, rc, rays0)
    hit = np.isfinite(t0)
    X = rays0[hit, :3].astype(np.float64) + t0[hit, None] * rays0[hit, 3:].astype(np.float64)
    C1 = -E[1][:3, :3].T @ E[1][:3, 3]
    rays1 = np.concatenate([np.broadcast_to(C1, X.shape), X - C1], 1).astype(np.float32)
    col1, t1, gid1 = render_rays(scene, rc, rays1)
    seen = np.abs(t1 - 1.0) < 1e-4  # camera 1 sees the same point (not occluded)
    assert seen.mean() > 0.5 and (gid1[seen] == gid0[hit][seen]).all()
    diff = np.abs(col1[seen] - col0[hit][seen]).max(1)
    assert np.median(diff) < 1e-5
    assert (diff > 2e-3).mean() < 1e-3  # a few points right on a shadow boundary may flip
    assert col0[hit].std() > 0.05  # and the scene is not flat


def test_texture_filter_removes_subpixel_detail():
    """The pixel-footprint low-pass keeps the mean and removes variance as the footprint grows."""
    scene = build_scene(0, "ring")
    rng = np.random.default_rng(0)
    q = rng.uniform(-0.3, 0.3, (20_000, 3))
    n = np.tile([0.0, 0.0, 1.0], (len(q), 1))
    for kind in ("noise", "stripes", "checker", "photo"):
        m = random_material(np.random.default_rng(1), kind=kind)
        stds, means = [], []
        # a photo spans the whole period (hundreds of texels); the others vary within a tenth of it
        unit = m.period / 100 if kind == "photo" else m.period
        for fp in (None, 0.1 * unit, 0.5 * unit, 3.0 * unit):
            a = m.albedo(q, n, scene.noise, None if fp is None else np.full(len(q), fp)).mean(1)
            stds.append(a.std())
            means.append(a.mean())
        assert stds[0] >= stds[1] * 0.98 and stds[1] > stds[2] > stds[3], (kind, stds)
        assert abs(means[3] - means[0]) < 0.1, (kind, means)


def test_unit_scale_scales_depth_only(tmp_path):
    kw = dict(seed=6, num_views=2, size=(64, 48), kind="walk", gt_points=1000, gt_samples=20_000)
    a = generate_scene(tmp_path / "m", **kw)
    b = generate_scene(tmp_path / "mm", unit_scale=1000.0, **kw)
    da, db = read_pfm(a / "depths" / "00000001.pfm"), read_pfm(b / "depths" / "00000001.pfm")
    np.testing.assert_array_equal(da > 0, db > 0)
    np.testing.assert_allclose(db[da > 0], 1000 * da[da > 0], rtol=1e-5)
    ia, ib = read_image(a / "images" / "00000001.png"), read_image(b / "images" / "00000001.png")
    assert np.abs(ia - ib).mean() < 2e-3


# ----------------------------------------------------------------------------- CLI


def test_cli_synth(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["synth", str(out), "--seed", "1", "--views", "3", "--size", "64x48", "--kind", "walk", "--jpg",
                 "--num-depth", "32", "--gt-points", "2000", "--unit-scale", "1000"]) == 0
    line = capsys.readouterr().out.strip()
    assert str(out) in line and "3 views" in line and "depth" in line
    assert (out / "images" / "00000000.jpg").exists() and (out / "gt.ply").exists()
    cam = read_cam(out / "cams" / "00000002_cam.txt")
    assert cam.depth_num == 32 and cam.depth_min > 500  # walk depths start around 2 units, here in "mm"
    Scene.from_folder(out)


def test_cli_bad_size(tmp_path, capsys):
    with pytest.raises(InputError):
        parse_size("64by48")
    assert parse_size("322x250") == (322, 250)  # multiples of 4 are not required
    assert main(["synth", str(tmp_path / "s"), "--size", "64"]) == 2
    assert "--size" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_default_size_matches_contract():
    """The contract checker's 320x256 ring: sizes in the cams and a sane focal length."""
    scene = build_scene(1, "ring")
    K, E = make_cameras(scene, 5, (320, 256))
    assert E.shape == (5, 4, 4)
    hfov = 2 * math.degrees(math.atan(160 / K[0, 0]))
    assert 30 < hfov < 60
