"""COLMAP model → scene conversion and scene → COLMAP dense export, on a model written by hand.

The model: a unit sphere of sparse points seen by a ring of cameras, written as COLMAP text files
by this test (its own quaternions, its own projections) with non-contiguous image ids whose order
differs from the names' order, an image in a sub-folder and one image file the model does not
register.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from rmvsnet.data import CamFile, Scene, read_cam, read_pair, write_cam, write_pfm
from rmvsnet.data.colmap import read_colmap_array, write_colmap_array
from rmvsnet.data.colmap_export import export_colmap_dense
from rmvsnet.data.colmap_import import colmap_to_scene
from rmvsnet.errors import InputError
from rmvsnet.geometry import intrinsics_scale

pycolmap = pytest.importorskip("pycolmap")

W, H = 130, 98  # not multiples of 4: the export must handle the network's crop
# (image id, name, camera id): ids non-contiguous, id order (3, 7, 11, 20, 42) != name order
IMAGES = [(7, "c.png", 1), (3, "b.png", 2), (42, "a.jpg", 1), (11, "sub/d.png", 5), (20, "e.png", 2)]
NAME_ORDER = ["a.jpg", "b.png", "c.png", "e.png", "sub/d.png"]
CAMERAS = {1: ("PINHOLE", [110.0, 112.0, 64.7, 49.3]), 2: ("SIMPLE_PINHOLE", [105.0, 65.0, 48.0]),
           5: ("SIMPLE_RADIAL", [108.0, 66.0, 50.0, 0.0])}  # radial with zero distortion is a pinhole
EXTRA = "zz_extra.png"


def colmap_K(model: str, p: list[float]) -> np.ndarray:
    f = (p[0], p[1]) if model == "PINHOLE" else (p[0], p[0])
    c = p[2:4] if model == "PINHOLE" else p[1:3]
    return np.array([[f[0], 0, c[0]], [0, f[1], c[1]], [0, 0, 1]])


def look_at(center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World→camera (R, t) of a camera at ``center`` looking at the origin, z up."""
    z = -center
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # world -> camera rows
    return R, -R @ center


def quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrix → unit quaternion (w, x, y, z), Shepperd's method."""
    t = np.trace(R)
    if t > 0:
        s = 2 * math.sqrt(1 + t)
        q = [s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * math.sqrt(1 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = s / 4
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    return np.array(q)


def sphere_depth(K: np.ndarray, E: np.ndarray, w: int, h: int) -> np.ndarray:
    """Exact z-depth of the unit sphere at the origin for every pixel (integer pixel centres); 0 = miss."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    r = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d = r @ E[:3, :3]  # world direction with camera-z component 1
    C = -E[:3, :3].T @ E[:3, 3]
    a, b, c = (d * d).sum(-1), 2 * d @ C, C @ C - 1
    disc = b * b - 4 * a * c
    s = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    return np.where(disc > 0, s, 0).astype(np.float32)


@pytest.fixture(scope="module")
def world():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(400, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    cams = {}
    for k, (iid, name, cid) in enumerate(IMAGES):
        a = 2 * math.pi * k / len(IMAGES) + 0.3
        C = np.array([2.8 * math.cos(a), 2.8 * math.sin(a), 0.6 + 0.15 * k])
        R, t = look_at(C)
        cams[iid] = dict(name=name, cid=cid, R=R, t=t, C=C, K=colmap_K(*CAMERAS[cid]))
    # a point is observed when it faces the camera and projects inside the image
    obs = {iid: [] for iid in cams}
    tracks = [[] for _ in pts]
    for iid, c in cams.items():
        for j, X in enumerate(pts):
            x = c["R"] @ X + c["t"]
            uv = (c["K"] @ x)[:2] / x[2]
            if X @ (c["C"] - X) > 0 and 0 <= uv[0] < W and 0 <= uv[1] < H:
                tracks[j].append((iid, len(obs[iid])))
                obs[iid].append((uv, j))
    return dict(points=pts, cams=cams, obs=obs, tracks=tracks)


def write_text_model(folder: Path, world, cameras=CAMERAS) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    lines += [f"{cid} {m} {W} {H} " + " ".join(f"{p:.17g}" for p in ps) for cid, (m, ps) in cameras.items()]
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "# POINTS2D[] as (X, Y, POINT3D_ID)"]
    for iid, c in world["cams"].items():
        q = quat_wxyz(c["R"])
        lines.append(f"{iid} " + " ".join(f"{v:.17g}" for v in (*q, *c["t"])) + f" {c['cid']} {c['name']}")
        lines.append(" ".join(f"{uv[0]:.17g} {uv[1]:.17g} {j + 1}" for uv, j in world["obs"][iid]))
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    lines = ["# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    for j, X in enumerate(world["points"]):
        if len(world["tracks"][j]):
            lines.append(f"{j + 1} " + " ".join(f"{v:.17g}" for v in X) + " 128 128 128 0.5 "
                         + " ".join(f"{i} {k}" for i, k in world["tracks"][j]))
    (folder / "points3D.txt").write_text("\n".join(lines) + "\n")
    return folder


def write_images(folder: Path, world) -> dict[str, bytes]:
    rng = np.random.default_rng(1)
    out = {}
    for c in world["cams"].values():
        p = folder / c["name"]
        p.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(rng.integers(0, 256, (H, W, 3), dtype=np.uint8)).save(p)
        out[c["name"]] = p.read_bytes()
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(folder / EXTRA)
    return out


@pytest.fixture(scope="module")
def converted(world, tmp_path_factory):
    root = tmp_path_factory.mktemp("colmap")
    sparse = write_text_model(root / "sparse", world)
    image_bytes = write_images(root / "images", world)
    report = colmap_to_scene(sparse, root / "images", root / "scene")
    return dict(root=root, sparse=sparse, images=root / "images", scene=root / "scene", report=report,
                image_bytes=image_bytes)


def our_K(c) -> np.ndarray:
    K = c["K"].copy()
    K[:2, 2] -= 0.5  # COLMAP's pixel centres are at +0.5
    return K


def test_views_matched_by_id_and_name(world, converted):
    scene_dir = converted["scene"]
    views = json.loads((scene_dir / "views.json").read_text())
    by_name = {c["name"]: iid for iid, c in world["cams"].items()}
    assert [views[str(v)]["name"] for v in range(len(NAME_ORDER))] == NAME_ORDER
    for v, name in enumerate(NAME_ORDER):
        iid = by_name[name]
        c = world["cams"][iid]
        assert views[str(v)]["colmap_image_id"] == iid and views[str(v)]["camera_id"] == c["cid"]
        cam = read_cam(scene_dir / "cams" / f"{v:08d}_cam.txt")
        np.testing.assert_allclose(cam.extrinsic[:3, :3], c["R"], atol=1e-9)
        np.testing.assert_allclose(cam.extrinsic[:3, 3], c["t"], atol=1e-9)
        np.testing.assert_allclose(cam.intrinsic, our_K(c), atol=1e-9)
        suffix = ".jpg" if name.endswith(".jpg") else ".png"
        assert (scene_dir / "images" / f"{v:08d}{suffix}").read_bytes() == converted["image_bytes"][name]
    # the view showing b.png holds b's pose (the original colmap2mvsnet would give it id 3's slot by folder order)
    v_b = NAME_ORDER.index("b.png")
    cam_b = read_cam(scene_dir / "cams" / f"{v_b:08d}_cam.txt")
    np.testing.assert_allclose(cam_b.extrinsic[:3, :3], world["cams"][3]["R"], atol=1e-9)
    scene = Scene.from_folder(scene_dir)
    assert scene.ids == list(range(len(NAME_ORDER)))


def test_unregistered_image_reported_and_skipped(world, converted, tmp_path, caplog):
    assert converted["report"].unregistered == [EXTRA]
    assert EXTRA in converted["report"].summary()
    assert len(list((converted["scene"] / "images").iterdir())) == len(IMAGES)
    with caplog.at_level(logging.WARNING, logger="rmvsnet.data.colmap_import"):
        colmap_to_scene(converted["sparse"], converted["images"], tmp_path / "again")
    assert any(EXTRA in r.getMessage() and r.levelno == logging.WARNING for r in caplog.records)


def test_depth_ranges_contain_point_depths(world, converted):
    by_name = {c["name"]: iid for iid, c in world["cams"].items()}
    for v, name in enumerate(NAME_ORDER):
        iid = by_name[name]
        c = world["cams"][iid]
        z = np.array([(c["R"] @ world["points"][j] + c["t"])[2] for _, j in world["obs"][iid]])
        cam = read_cam(converted["scene"] / "cams" / f"{v:08d}_cam.txt")
        assert cam.depth_min <= z.min() and z.max() <= cam.depth_max
        # the documented rule: 1st/99th percentile (floor index), widened by 0.25 of the inverse range per side
        zs = np.sort(z)
        lo, hi = zs[int(0.01 * len(zs))], zs[int(0.99 * len(zs))]
        s = 1 / lo - 1 / hi
        assert cam.depth_min == pytest.approx(1 / (1 / lo + 0.25 * s), rel=1e-9)
        assert cam.depth_max == pytest.approx(1 / (1 / hi - 0.25 * s), rel=1e-9)
        # D from the network's output resolution (1/4): pixel neighbours at d_min are d_min / fx apart
        fx = c["K"][0, 0] / 4
        rho = cam.depth_min / fx
        want = (1 / cam.depth_min - 1 / cam.depth_max) / (1 / cam.depth_min - 1 / (cam.depth_min + rho))
        assert cam.depth_num == round(want)
        assert cam.depth_interval == pytest.approx((cam.depth_max - cam.depth_min) / (cam.depth_num - 1), rel=1e-6)


def brute_force_pairs(world, num_sources=10, theta0=5.0, s1=1.0, s2=10.0):
    by_name = {c["name"]: iid for iid, c in world["cams"].items()}
    order = [by_name[n] for n in NAME_ORDER]
    seen = {iid: {j for _, j in world["obs"][iid]} for iid in order}
    pairs = {}
    for a, ia in enumerate(order):
        scores = []
        for b, ib in enumerate(order):
            if a == b:
                continue
            s = 0.0
            for j in seen[ia] & seen[ib]:
                X = world["points"][j]
                r1, r2 = world["cams"][ia]["C"] - X, world["cams"][ib]["C"] - X
                cos = r1 @ r2 / (np.linalg.norm(r1) * np.linalg.norm(r2))
                theta = math.degrees(math.acos(max(-1.0, min(1.0, cos))))
                sigma = s1 if theta <= theta0 else s2
                s += math.exp(-((theta - theta0) ** 2) / (2 * sigma**2))
            if s > 0:
                scores.append((b, s))
        pairs[a] = sorted(scores, key=lambda x: -x[1])[:num_sources]
    return pairs


def test_pair_equals_brute_force(world, converted):
    got = read_pair(converted["scene"] / "pair.txt")
    want = brute_force_pairs(world)
    assert got.keys() == want.keys()
    for v in want:
        assert [s for s, _ in got[v]] == [s for s, _ in want[v]]
        np.testing.assert_allclose([x for _, x in got[v]], [x for _, x in want[v]], rtol=1e-5)
    few = colmap_to_scene(converted["sparse"], converted["images"], converted["root"] / "few", num_sources=2)
    assert all(v.num_sources == 2 for v in few.views)
    got_few = read_pair(converted["root"] / "few" / "pair.txt")
    assert all([s for s, _ in got_few[v]] == [s for s, _ in want[v][:2]] for v in want)


def test_binary_model_converts_the_same(converted, tmp_path):
    rec = pycolmap.Reconstruction(str(converted["sparse"]))
    binary = tmp_path / "sparse" / "0"  # COLMAP's usual layout: sparse/0
    binary.mkdir(parents=True)
    rec.write(str(binary))
    assert (binary / "cameras.bin").exists() and not (binary / "cameras.txt").exists()
    report = colmap_to_scene(tmp_path / "sparse", converted["images"], tmp_path / "scene")
    assert report.model_dir == binary
    a, b = converted["scene"], tmp_path / "scene"
    for f in ["pair.txt", "views.json"] + [f"cams/{v:08d}_cam.txt" for v in range(len(NAME_ORDER))]:
        assert (a / f).read_text() == (b / f).read_text(), f


def test_non_pinhole_camera_rejected(world, converted, tmp_path):
    cams = dict(CAMERAS)
    cams[5] = ("SIMPLE_RADIAL", [108.0, 66.0, 50.0, 0.05])
    sparse = write_text_model(tmp_path / "sparse", world, cams)
    with pytest.raises(InputError, match="undistort") as e:
        colmap_to_scene(sparse, converted["images"], tmp_path / "scene")
    assert e.value.path.endswith("cameras.txt") and "SIMPLE_RADIAL" in str(e.value)
    cams[5] = ("OPENCV_FISHEYE", [108.0, 108.0, 66.0, 50.0, 0.0, 0.0, 0.0, 0.0])  # no distortion, still not pinhole
    sparse = write_text_model(tmp_path / "sparse2", world, cams)
    with pytest.raises(InputError, match="undistort"):
        colmap_to_scene(sparse, converted["images"], tmp_path / "scene")
    assert not (tmp_path / "scene").exists()


def test_input_errors_name_files(world, converted, tmp_path):
    with pytest.raises(InputError, match="sparse folder not found"):
        colmap_to_scene(tmp_path / "nope", converted["images"], tmp_path / "s")
    bad = tmp_path / "bad"
    write_text_model(bad, world)
    (bad / "cameras.txt").write_text("1 PINHOLE 130 98 not numbers\n")
    with pytest.raises(InputError, match="unreadable COLMAP model"):
        colmap_to_scene(bad, converted["images"], tmp_path / "s")
    (bad / "points3D.txt").unlink()
    with pytest.raises(InputError, match="points3D"):
        colmap_to_scene(bad, converted["images"], tmp_path / "s")
    imgs = tmp_path / "imgs"
    write_images(imgs, world)
    (imgs / "c.png").unlink()
    with pytest.raises(InputError, match="missing on disk") as e:
        colmap_to_scene(converted["sparse"], imgs, tmp_path / "s")
    assert e.value.path == str(imgs / "c.png")
    Image.fromarray(np.zeros((H, W + 2, 3), np.uint8)).save(imgs / "c.png")
    with pytest.raises(InputError, match=f"{W + 2}x{H} but its COLMAP camera 1 is {W}x{H}") as e:
        colmap_to_scene(converted["sparse"], imgs, tmp_path / "s")
    assert e.value.path == str(imgs / "c.png")
    assert not (tmp_path / "s").exists()


# ---------------------------------------------------------------------------- export


def test_colmap_array_layout_and_bit_exact_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    depth = rng.normal(size=(5, 7)).astype(np.float32)
    depth[0, 0], depth[1, 2], depth[4, 6] = np.nan, np.inf, -0.0
    write_colmap_array(tmp_path / "d.bin", depth)
    back = read_colmap_array(tmp_path / "d.bin")
    assert back.dtype == np.float32 and back.shape == depth.shape
    assert np.array_equal(back.view(np.uint32), depth.view(np.uint32))
    normals = rng.normal(size=(3, 4, 3)).astype(np.float32)
    write_colmap_array(tmp_path / "n.bin", normals)
    assert np.array_equal(read_colmap_array(tmp_path / "n.bin").view(np.uint32), normals.view(np.uint32))
    # the bytes, element by element, in COLMAP's order: index = slice·W·H + row·W + col
    h, w, c = normals.shape
    vals = [0.0] * (w * h * c)
    for s in range(c):
        for r in range(h):
            for col in range(w):
                vals[s * w * h + r * w + col] = normals[r, col, s]
    assert (tmp_path / "n.bin").read_bytes() == b"4&3&3&" + np.array(vals, dtype="<f4").tobytes()
    (tmp_path / "x.bin").write_bytes(b"4&3&1&" + b"\0" * 8)
    with pytest.raises(InputError, match="data bytes"):
        read_colmap_array(tmp_path / "x.bin")


def test_export_feeds_colmap_fusion(world, converted, tmp_path):
    """Exact sphere depth maps (1/4 resolution after the network's crop, one view at 1/2 as a refined
    map) → COLMAP workspace → pycolmap.stereo_fusion (CPU): the fused points lie on the sphere."""
    scene = Scene.from_folder(converted["scene"])
    depths = tmp_path / "out" / "depths"
    num_valid = 0
    for v in scene.ids:
        # view 1: a refined map at 1/2; view 2: `rmvsnet depth --scale 0.7` (K in OUT/cams); others: 1/4
        lv = scene.load_view(v, scale=0.7 if v == 2 else 1.0, with_depth=False)
        n = 2 if v == 1 else 4
        Wd, Hd = lv.image.shape[1] // n, lv.image.shape[0] // n
        Kd = intrinsics_scale(torch.from_numpy(lv.K), Wd / lv.image.shape[1], Hd / lv.image.shape[0]).numpy()
        if v == 2:
            write_cam(tmp_path / "out" / "cams" / "00000002_cam.txt", CamFile(lv.E, Kd, 1.0, 0.1, 10, 1.9))
        depth = sphere_depth(Kd, lv.E, Wd, Hd)
        num_valid += int((depth > 0).sum())
        write_pfm(depths / f"{v:08d}_{'refined' if v == 1 else 'init'}.pfm", depth)
    write_pfm(depths / "00000001_init.pfm", np.ones((H // 4, W // 4), np.float32))  # refined must win
    ws = tmp_path / "ws"
    report = export_colmap_dense(converted["scene"], tmp_path / "out", ws)
    assert sorted(report.names) == sorted(NAME_ORDER)
    Wc, Hc = W - W % 4, H - H % 4  # the network's crop
    assert report.size["b.png"] == (Wc // 2, Hc // 2) and report.size["a.jpg"] == (Wc // 4, Hc // 4)
    d = read_colmap_array(ws / "stereo" / "depth_maps" / "b.png.geometric.bin")
    assert d.shape == (Hc // 2, Wc // 2)
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    by_name = {im.name: im for im in rec.images.values()}
    assert sorted(by_name) == sorted(NAME_ORDER)
    assert by_name["b.png"].image_id == 3  # COLMAP ids kept from views.json
    cam_b = rec.cameras[by_name["b.png"].camera_id]
    assert (cam_b.width, cam_b.height) == (Wc // 2, Hc // 2)
    np.testing.assert_allclose(by_name["b.png"].cam_from_world().matrix()[:, :3], world["cams"][3]["R"], atol=1e-9)
    assert Image.open(ws / "images" / "sub" / "d.png").size == (Wc // 4, Hc // 4)
    assert (ws / "stereo" / "fusion.cfg").read_text().split() == NAME_ORDER
    assert rec.num_points3D() > 100

    # one pixel per fused point: each is the back-projection of one depth pixel by COLMAP's own code
    opts = pycolmap.StereoFusionOptions()
    opts.min_num_pixels, opts.max_num_pixels, opts.num_threads = 1, 1, 1
    (tmp_path / "single").mkdir()
    fused = pycolmap.stereo_fusion(str(tmp_path / "single"), str(ws), options=opts)
    xyz = np.array([p.xyz for p in fused.points3D.values()])
    assert len(xyz) == num_valid
    # a half-pixel convention slip at this resolution moves points off the sphere by ~0.05
    assert np.abs(np.linalg.norm(xyz, axis=1) - 1).max() < 1e-5
    # COLMAP's default fusion: views found through the sparse points agree with each other
    opts = pycolmap.StereoFusionOptions()
    opts.min_num_pixels, opts.num_threads = 3, 1
    (tmp_path / "fused").mkdir()
    fused = pycolmap.stereo_fusion(str(tmp_path / "fused"), str(ws), options=opts)
    xyz = np.array([p.xyz for p in fused.points3D.values()])
    assert len(xyz) > 20
    assert np.median(np.abs(np.linalg.norm(xyz, axis=1) - 1)) < 2e-3


def test_export_input_errors(converted, tmp_path):
    with pytest.raises(InputError, match="depth folder not found"):
        export_colmap_dense(converted["scene"], tmp_path / "none", tmp_path / "ws")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no depth maps"):
        export_colmap_dense(converted["scene"], tmp_path / "empty", tmp_path / "ws")


def test_cli_colmap_and_export_colmap(converted, tmp_path, capsys):
    from rmvsnet.cli import main

    scene_dir = tmp_path / "scene"
    assert main(["colmap", str(converted["sparse"]), str(converted["images"]), "-o", str(scene_dir),
                 "--num-depth", "32", "--num-sources", "3"]) == 0
    out = capsys.readouterr().out
    assert f"{len(IMAGES)} views written" in out and EXTRA in out
    assert all(read_cam(scene_dir / "cams" / f"{v:08d}_cam.txt").depth_num == 32 for v in range(len(IMAGES)))
    assert max(len(s) for s in read_pair(scene_dir / "pair.txt").values()) == 3
    assert main(["colmap", str(tmp_path / "nope"), str(converted["images"]), "-o", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rmvsnet: error: ") and "nope" in err and "Traceback" not in err

    scene = Scene.from_folder(scene_dir)
    depths = tmp_path / "run" / "depths"
    for v in scene.ids:
        lv = scene.load_view(v, with_depth=False)
        Wd, Hd = lv.image.shape[1] // 4, lv.image.shape[0] // 4
        Kd = intrinsics_scale(torch.from_numpy(lv.K), 0.25).numpy()
        write_pfm(depths / f"{v:08d}_init.pfm", sphere_depth(Kd, lv.E, Wd, Hd))
        prob = np.ones((Hd, Wd), np.float32)
        prob[:, : Wd // 2] = 0.1  # the left half is unsure
        write_pfm(depths / f"{v:08d}_prob.pfm", prob)
    ws = tmp_path / "ws"
    assert main(["export-colmap", str(scene_dir), str(tmp_path / "run"), "-o", str(ws), "--min-prob", "0.3",
                 "--photometric"]) == 0
    assert "stereo_fusion" in capsys.readouterr().out
    for name in NAME_ORDER:
        geo = read_colmap_array(ws / "stereo" / "depth_maps" / f"{name}.geometric.bin")
        assert np.array_equal(geo, read_colmap_array(ws / "stereo" / "depth_maps" / f"{name}.photometric.bin"))
        assert not geo[:, : geo.shape[1] // 2].any() and geo[:, geo.shape[1] // 2 :].any()
        normals = read_colmap_array(ws / "stereo" / "normal_maps" / f"{name}.geometric.bin")
        assert normals.shape == (*geo.shape, 3)
        np.testing.assert_allclose(np.linalg.norm(normals[geo > 0], axis=1), 1, atol=1e-5)
        # against the sphere's true normals: camera-frame R·X/|X| at the back-projected pixels
        im = pycolmap.Reconstruction(str(ws / "sparse")).find_image_with_name(name)
        K = np.asarray(im.camera.calibration_matrix())
        Rt = im.cam_from_world().matrix()
        vv, uu = np.nonzero(geo > 0)
        d = geo[vv, uu]
        X_cam = np.stack([(uu - K[0, 2]) / K[0, 0] * d, (vv - K[1, 2]) / K[1, 1] * d, d], -1)
        X = (X_cam - Rt[:, 3]) @ Rt[:, :3]
        n_true = (X / np.linalg.norm(X, axis=1, keepdims=True)) @ Rt[:, :3].T
        angle = np.degrees(np.arccos(np.clip((normals[vv, uu] * n_true).sum(1), -1, 1)))
        assert np.median(angle) < 3, np.median(angle)  # finite differences on a ~20 px wide sphere
    assert main(["export-colmap", str(scene_dir), str(tmp_path / "run"), "-o", str(ws), "--min-prob", "2"]) == 2
