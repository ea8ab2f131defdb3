"""Tanks and Temples' protocol (``rmvsnet evaluate --tanks SCENE_DIR``) on generated data in the benchmark's
file formats (``.log`` trajectories, ``_trans.txt``, SelectionPolygonVolume ``.json``, PLY): a known
similarity recovered from trajectories, the crop against a brute-force point-in-polygon and Open3D's own
crop, precision/recall against brute force, and the whole protocol through the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from rmvsnet.cli import main
from rmvsnet.data.benchmarks import (
    CropVolume,
    read_alignment,
    read_crop_volume,
    read_trajectory_log,
    tanks_files,
)
from rmvsnet.errors import InputError
from rmvsnet.pipeline.evaluation.tanks import (
    crop_mask,
    evaluate_tanks,
    similarity_umeyama,
    trajectory_transform,
    transform_points,
)
from rmvsnet.pipeline.pointcloud import read_ply, write_ply


def similarity(seed: int, scale: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = scale * Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.normal(0, 2, 3)
    return T


def write_log(path, poses: np.ndarray) -> None:
    with open(path, "w") as f:
        for i, P in enumerate(poses):
            f.write(f"{i} {i} 0\n")
            for row in P:
                f.write(" ".join(f"{v:.17g}" for v in row) + "\n")


def write_crop(path, axis: str, lo: float, hi: float, polygon_2d: np.ndarray) -> None:
    a = "XYZ".index(axis)
    others = [i for i in range(3) if i != a]
    poly = np.zeros((len(polygon_2d), 3))
    poly[:, others] = polygon_2d
    poly[:, a] = 0.5 * (lo + hi)
    path.write_text(json.dumps({"axis_max": hi, "axis_min": lo, "bounding_polygon": poly.tolist(),
                                "class_name": "SelectionPolygonVolume", "orthogonal_axis": axis,
                                "version_major": 1, "version_minor": 0}, indent=1))


def star(n: int = 7, r_out: float = 1.0, r_in: float = 0.45) -> np.ndarray:
    ang = np.arange(2 * n) * np.pi / n
    r = np.where(np.arange(2 * n) % 2 == 0, r_out, r_in)
    return np.column_stack([r * np.cos(ang), r * np.sin(ang)])


def inside_polygon_brute(u: float, v: float, poly: np.ndarray) -> bool:
    """Winding number of the polygon around (u, v), ≠ 0 inside (simple polygon)."""
    wn = 0
    for k in range(len(poly)):
        (u1, v1), (u2, v2) = poly[k], poly[(k + 1) % len(poly)]
        cross = (u2 - u1) * (v - v1) - (u - u1) * (v2 - v1)
        if v1 <= v < v2 and cross > 0:
            wn += 1
        elif v2 <= v < v1 and cross < 0:
            wn -= 1
    return wn != 0


@pytest.mark.parametrize("axis", ["X", "Y", "Z"])
def test_crop_matches_brute_force_and_open3d(tmp_path, axis):
    import open3d as o3d

    rng = np.random.default_rng("XYZ".index(axis))
    pts = rng.uniform(-1.3, 1.3, (4000, 3))
    write_crop(tmp_path / "c.json", axis, -0.6, 0.8, star())
    vol = read_crop_volume(tmp_path / "c.json")
    got = crop_mask(pts, vol)
    a = "XYZ".index(axis)
    o = [i for i in range(3) if i != a]
    want = np.array([-0.6 <= p[a] <= 0.8 and inside_polygon_brute(p[o[0]], p[o[1]], vol.polygon) for p in pts])
    # compared exactly because no point lies within rounding of the slab's bounds
    assert (np.abs(pts[:, a] + 0.6) > 1e-9).all() and (np.abs(pts[:, a] - 0.8) > 1e-9).all()
    assert np.array_equal(got, want)
    assert 0.1 < got.mean() < 0.5
    o3d_vol = o3d.visualization.read_selection_polygon_volume(str(tmp_path / "c.json"))
    cropped = np.asarray(o3d_vol.crop_point_cloud(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))).points)
    order = lambda x: x[np.lexsort(x.T[::-1])]  # noqa: E731
    assert np.allclose(order(cropped), order(pts[got]), atol=0)


def test_umeyama_recovers_a_similarity():
    T = similarity(3, 1.7)
    src = np.random.default_rng(0).normal(size=(20, 3))
    assert np.allclose(similarity_umeyama(src, transform_points(src, T)), T, atol=1e-10)


def camera_poses(n: int, seed: int) -> np.ndarray:
    """Camera-to-world poses on a noisy ring around the origin (the reference COLMAP frame)."""
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    P = np.tile(np.eye(4), (n, 1, 1))
    ring = np.column_stack([3 * np.cos(ang), 3 * np.sin(ang), 0.5 * np.sin(3 * ang)])
    P[:, :3, 3] = ring + rng.normal(0, 0.1, (n, 3))
    P[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    return P


def test_trajectory_registration_recovers_the_similarity_despite_outliers(tmp_path):
    ref = camera_poses(60, 1)  # reference COLMAP frame
    align = similarity(2, 0.8)  # reference COLMAP → GT
    pred_from_colmap = similarity(4, 2.5)  # the reconstruction's own frame = this × COLMAP frame
    pred = np.einsum("ij,njk->nik", pred_from_colmap, ref)
    pred[[5, 17, 33], :3, 3] += [[1.0, 0, 0], [0, -2, 0], [0, 0, 1.5]]  # three badly placed cameras
    write_log(tmp_path / "pred.log", pred)
    write_log(tmp_path / "ref.log", ref)
    (tmp_path / "trans.txt").write_text("\n".join(" ".join(f"{v:.17g}" for v in r) for r in align))
    T, inliers = trajectory_transform(read_trajectory_log(tmp_path / "pred.log"),
                                      read_trajectory_log(tmp_path / "ref.log"), read_alignment(tmp_path / "trans.txt"))
    want = align @ np.linalg.inv(pred_from_colmap)  # reconstruction → GT
    assert np.allclose(T, want, atol=1e-9)
    assert inliers == 57
    with pytest.raises(InputError, match="59 cameras"):
        trajectory_transform(pred[:59], ref, align)


def voxel_centroids(pts: np.ndarray, v: float) -> np.ndarray:
    """Open3D's voxel grid (origin half a voxel below the minimum corner), by hand."""
    keys = np.floor((pts - (pts.min(0) - v / 2)) / v).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    return np.stack([np.bincount(inv, weights=pts[:, c]) for c in range(3)], 1) / np.bincount(inv)[:, None]


def box_surface(n: int, rng, size=(2.0, 1.5, 1.0)) -> np.ndarray:
    """Points on the faces of an axis-aligned box centred at the origin."""
    face = rng.integers(0, 6, n)
    p = rng.uniform(-0.5, 0.5, (n, 3))
    axis = face // 2
    p[np.arange(n), axis] = np.where(face % 2 == 0, -0.5, 0.5)
    return p * np.array(size)


def test_precision_recall_match_brute_force():
    rng = np.random.default_rng(5)
    gt = box_surface(6000, rng)
    pred = np.concatenate([gt[:4000] + rng.normal(0, 0.01, (4000, 3)), rng.uniform(-1.5, 1.5, (300, 3))])
    vol = CropVolume(2, -0.45, 0.6, np.array([[-0.9, -0.7], [0.9, -0.7], [0.9, 0.7], [0.0, 0.2], [-0.9, 0.7]]))
    T = similarity(6, 1.1)
    tau = 0.02
    got = evaluate_tanks(transform_points(pred, np.linalg.inv(T)), gt, vol, tau, transform=T)
    p = pred[crop_mask(pred, vol)]
    g = gt[crop_mask(gt, vol)]
    p, g = voxel_centroids(p, tau / 2), voxel_centroids(g, tau / 2)
    d = torch.cdist(torch.from_numpy(p), torch.from_numpy(g)).numpy()
    prec, rec = (d.min(1) < tau).mean(), (d.min(0) < tau).mean()
    assert got["n_pred"] == len(p) and got["n_gt"] == len(g)
    assert got["precision"] == pytest.approx(prec, abs=1e-3) and got["recall"] == pytest.approx(rec, abs=1e-3)
    assert got["fscore"] == pytest.approx(2 * prec * rec / (prec + rec), abs=1e-3)
    assert 0.3 < prec < 0.95 and 0.3 < rec < 0.95


def make_scene(root, name="Barn"):
    """A Tanks-and-Temples-style scene folder, and a reconstruction in its own frame with its trajectory
    (slightly misplaced cameras, so the ICP stages have work to do)."""
    rng = np.random.default_rng(11)
    root.mkdir()
    size = (0.8, 0.6, 0.4)  # 2 m² of surface: GT points about 6 mm apart, finer than τ = 1 cm
    gt = box_surface(60000, rng, size)
    write_ply(root / f"{name}.ply", gt)
    write_crop(root / f"{name}.json", "Z", -0.15, 0.6, np.array([[-0.6, -0.5], [0.3, -0.5], [0.3, 0.5], [-0.6, 0.5]]))
    align = similarity(7, 0.9)  # COLMAP → GT
    (root / f"{name}_trans.txt").write_text("\n".join(" ".join(f"{v:.17g}" for v in r) for r in align))
    ref = camera_poses(40, 3)
    write_log(root / f"{name}_COLMAP_SfM.log", ref)
    own = similarity(8, 1.8)  # the reconstruction's frame = own × COLMAP frame
    true = align @ np.linalg.inv(own)  # reconstruction → GT
    pred = transform_points(box_surface(40000, rng, size) + rng.normal(0, 0.002, (40000, 3)), np.linalg.inv(true))
    traj = np.einsum("ij,njk->nik", own, ref)
    traj[:, :3, 3] += rng.normal(0, 0.08, (40, 3))  # SfM noise: the pre-registration is off by about τ
    write_ply(root / "pred.ply", pred)
    write_log(root / "pred.log", traj)
    return true


def test_tanks_protocol_through_the_cli(tmp_path, capsys):
    scene = tmp_path / "Barn"
    true = make_scene(scene)
    rc = main(["evaluate", str(scene / "pred.ply"), "--tanks", str(scene), "--trajectory", str(scene / "pred.log"),
               "--json"])
    assert rc == 0
    got = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert got["protocol"] == "tanks" and got["scene"] == "Barn" and got["tau"] == 0.01  # the toolbox's Barn τ
    assert got["registration_inliers"] == 40
    pred, _ = read_ply(scene / "pred.ply")
    gt, _ = read_ply(scene / "Barn.ply")
    vol = read_crop_volume(scene / "Barn.json")
    T = np.array(got["transform"])
    err = np.linalg.norm(transform_points(pred, T) - transform_points(pred, true), axis=1)
    assert err.max() < 0.002  # the refined alignment is within a fifth of τ everywhere
    init, _ = trajectory_transform(read_trajectory_log(scene / "pred.log"),
                                   read_trajectory_log(scene / "Barn_COLMAP_SfM.log"),
                                   read_alignment(scene / "Barn_trans.txt"))
    err0 = np.linalg.norm(transform_points(pred, init) - transform_points(pred, true), axis=1)
    assert err0.max() > 0.005 and err0.max() > 5 * err.max()  # the ICP stages fixed what the trajectories left
    want = evaluate_tanks(pred, gt, vol, 0.01, true)
    for k in ("precision", "recall", "fscore"):
        assert got[k] == pytest.approx(want[k], abs=0.02), k
    assert got["fscore"] > 0.9


def test_tanks_files_and_errors(tmp_path, capsys):
    scene = tmp_path / "Barn"
    make_scene(scene)
    f = tanks_files(scene)
    assert f.name == "Barn" and f.mapping is None
    pred = str(scene / "pred.ply")
    (scene / "bad.log").write_text("0 0 0\n1 0 0 0\n0 1 0 0\n")
    (scene / "Odd").mkdir()
    cases = [
        (["--tanks", str(scene), "--trajectory", str(scene / "bad.log")], "bad.log"),
        (["--tanks", str(scene), "--trajectory", str(scene / "missing.log")], "missing.log"),
        (["--tanks", str(scene / "Odd")], "Odd.ply"),
        (["--tanks", str(scene), "--name", "Ship"], "Ship.ply"),
        (["--tanks", str(scene), "--scan", "3"], "--scan"),
    ]
    for extra, needle in cases:
        capsys.readouterr()
        assert main(["evaluate", pred, *extra]) == 2, extra
        err = capsys.readouterr().err
        assert needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (extra, err)
    (scene / "Barn.json").write_text('{"class_name": "SelectionPolygonVolume", "orthogonal_axis": "W"}')
    with pytest.raises(InputError, match="Barn.json.*orthogonal_axis"):
        read_crop_volume(scene / "Barn.json")
    (scene / "Barn_trans.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(InputError, match="Barn_trans.txt.*6 numbers"):
        read_alignment(scene / "Barn_trans.txt")
