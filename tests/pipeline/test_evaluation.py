"""Point-cloud and depth-map evaluation against brute force, PLY I/O, and ``rmvsnet evaluate``."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from rmvsnet.cli import main
from rmvsnet.data.io import CamFile, write_cam, write_image, write_pair, write_pfm
from rmvsnet.errors import InputError
from rmvsnet.pipeline.evaluation import (
    default_tau,
    depth_metrics,
    evaluate_clouds,
    evaluate_depth_folder,
    nearest_distances,
    voxel_downsample,
)
from rmvsnet.pipeline.pointcloud import read_ply, write_ply


def brute_force(pred: np.ndarray, gt: np.ndarray, tau: float, max_dist: float | None) -> dict:
    d = torch.cdist(torch.from_numpy(pred), torch.from_numpy(gt))  # float64
    d_pg, d_gp = d.min(1).values.numpy(), d.min(0).values.numpy()
    cap = np.inf if max_dist is None else max_dist
    acc, comp = d_pg[d_pg < cap].mean(), d_gp[d_gp < cap].mean()
    p, r = (d_pg < tau).mean(), (d_gp < tau).mean()
    return {"accuracy": acc, "completeness": comp, "overall": (acc + comp) / 2, "precision": p, "recall": r,
            "fscore": 2 * p * r / (p + r) if p + r else 0.0}


@pytest.fixture
def clouds():
    rng = np.random.default_rng(1)
    gt = rng.random((700, 3))
    pred = np.concatenate([gt[:400] + rng.normal(0, 0.02, (400, 3)), rng.random((100, 3)) * 3])  # + outliers
    return pred, gt


@pytest.mark.parametrize("max_dist", [None, 0.1])
def test_evaluate_clouds_matches_brute_force(clouds, max_dist):
    pred, gt = clouds
    got = evaluate_clouds(pred, gt, tau=0.03, max_dist=max_dist)
    want = brute_force(pred, gt, 0.03, max_dist)
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
    assert got["n_pred"] == 500 and got["n_gt"] == 700
    if max_dist is not None:
        assert got["n_pred_used"] < 500  # the far outliers are left out of accuracy
    assert 0 < got["precision"] < 1 and 0 < got["recall"] < 1


def test_evaluate_clouds_accepts_tensors_and_edge_cases():
    a = torch.tensor([[0.0, 0, 0], [1, 0, 0]])
    r = evaluate_clouds(a, a.numpy(), tau=0.1)
    assert r["accuracy"] == 0 and r["fscore"] == 1
    far = evaluate_clouds(np.array([[10.0, 0, 0]]), np.array([[0.0, 0, 0]]), tau=1, max_dist=5)
    assert far["fscore"] == 0 and math.isnan(far["accuracy"]) and far["n_pred_used"] == 0
    with pytest.raises(InputError):
        evaluate_clouds(np.zeros((0, 3)), np.zeros((1, 3)), tau=1)
    with pytest.raises(InputError):
        evaluate_clouds(np.zeros((1, 3)), np.zeros((1, 3)), tau=0)


def test_voxel_downsample_is_voxel_centroids():
    rng = np.random.default_rng(2)
    pts = rng.random((3000, 3))
    v = 0.1
    got = voxel_downsample(pts, v)
    # independent: voxel keys on the grid that starts half a voxel below the minimum corner
    keys = np.floor((pts - (pts.min(0) - v / 2)) / v).astype(np.int64)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    want = np.stack([np.bincount(inv, weights=pts[:, c]) for c in range(3)], 1) / np.bincount(inv)[:, None]
    assert len(got) == len(uniq)
    order = lambda a: a[np.lexsort(a.T[::-1])]  # noqa: E731
    assert np.allclose(order(got), order(want), atol=1e-12)


def test_evaluate_with_downsampling_uses_the_downsampled_prediction(clouds):
    pred, gt = clouds
    dense = np.repeat(pred, 3, axis=0) + np.random.default_rng(3).normal(0, 1e-4, (3 * len(pred), 3))
    got = evaluate_clouds(dense, gt, tau=0.03, downsample=0.01)
    ds = voxel_downsample(dense, 0.01)
    want = brute_force(ds, gt, 0.03, None)
    assert got["n_pred"] == len(ds) < len(dense)
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-9), k
    both = evaluate_clouds(dense, gt, tau=0.03, downsample=0.05, downsample_gt=True)
    assert both["n_gt"] == len(voxel_downsample(gt, 0.05)) < len(gt)


def test_nearest_distances_brute_force():
    rng = np.random.default_rng(4)
    q, r = rng.random((300, 3)), rng.random((200, 3))
    want = torch.cdist(torch.from_numpy(q), torch.from_numpy(r)).min(1).values.numpy()
    assert np.allclose(nearest_distances(q, r), want, atol=1e-12)


def test_depth_metrics_hand_computed():
    gt = np.array([[10.0, 10.0, 10.0], [20.0, 20.0, 0.0]])
    pred = np.array([[10.5, 12.5, 0.0], [23.0, 20.0, 5.0]])
    m = depth_metrics(pred, gt, depth_interval=1.0, depth_range=(0.0, 100.0))
    # valid GT: 5 pixels; predicted among them: 4 with errors 0.5, 2.5, 3.0, 0.0
    assert m["n_valid"] == 5 and m["n_predicted"] == 4
    assert m["mae"] == pytest.approx(6.0 / 4)
    assert m["completeness"] == pytest.approx(4 / 5)
    assert m["within_1_interval"] == pytest.approx(2 / 5)  # 0.5, 0.0 (the missing pixel counts as a failure)
    assert m["within_2_interval"] == pytest.approx(2 / 5)
    assert m["within_4_interval"] == pytest.approx(4 / 5)
    assert m["within_1pct_range"] == pytest.approx(2 / 5)  # threshold 1.0
    t = depth_metrics(torch.from_numpy(pred), torch.from_numpy(gt))
    assert "within_1_interval" not in t and t["mae"] == pytest.approx(1.5)
    with pytest.raises(InputError):
        depth_metrics(pred, gt[:1])


def test_ply_roundtrip_and_errors(tmp_path):
    pts = np.random.default_rng(5).random((50, 3))
    cols = np.random.default_rng(6).random((50, 3))
    normals = np.tile([0.0, 0.0, 1.0], (50, 1))
    p = tmp_path / "sub" / "c.ply"
    write_ply(p, torch.from_numpy(pts), cols, normals)
    got, gcol = read_ply(p)
    assert np.allclose(got, pts, atol=1e-6)  # float32 on disk
    assert np.abs(gcol - cols).max() <= 0.5 / 255 + 1e-9
    assert p.read_bytes().startswith(b"ply\nformat binary_little_endian")
    assert sorted(x.name for x in p.parent.iterdir()) == ["c.ply"]  # no temp file left
    nocol = tmp_path / "n.ply"
    write_ply(nocol, pts)
    assert read_ply(nocol)[1] is None
    with pytest.raises(InputError, match="missing.ply"):
        read_ply(tmp_path / "missing.ply")
    (tmp_path / "junk.ply").write_text("not a ply")
    with pytest.raises(InputError, match="junk.ply"):
        read_ply(tmp_path / "junk.ply")
    bad = pts.copy()
    bad[3, 1] = np.nan
    write_ply(tmp_path / "nan.ply", bad)
    with pytest.raises(InputError, match="non-finite"):
        read_ply(tmp_path / "nan.ply")


def test_default_tau():
    assert default_tau(np.array([[0.0, 0, 0], [30, 40, 0]])) == pytest.approx(0.25)


def test_cli_json(tmp_path, capsys, clouds):
    pred, gt = clouds
    write_ply(tmp_path / "pred.ply", pred, np.ones_like(pred))
    write_ply(tmp_path / "gt.ply", gt)
    assert main(["evaluate", str(tmp_path / "pred.ply"), str(tmp_path / "gt.ply"), "--tau", "0.1", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    res = json.loads(out[-1])
    want = brute_force(pred.astype(np.float32).astype(np.float64), gt.astype(np.float32).astype(np.float64), 0.1, None)
    for k in ("fscore", "precision", "recall", "accuracy", "completeness", "overall"):
        assert res[k] == pytest.approx(want[k], rel=1e-6), k
    assert any("accuracy" in line for line in out[:-1])  # the table for people


def test_cli_missing_file(tmp_path, capsys):
    write_ply(tmp_path / "gt.ply", np.eye(3))
    rc = main(["evaluate", str(tmp_path / "nothere.ply"), str(tmp_path / "gt.ply")])
    assert rc == 2
    assert "nothere.ply" in capsys.readouterr().err
    (tmp_path / "empty.ply").write_bytes(b"")
    assert main(["evaluate", str(tmp_path / "gt.ply"), str(tmp_path / "empty.ply")]) == 2
    assert "empty.ply" in capsys.readouterr().err


def _tiny_scene(root, H=16, W=20):
    """Two views with GT depth at image resolution (plain layout)."""
    K = np.array([[20.0, 0, 9.5], [0, 20.0, 7.5], [0, 0, 1]])
    gts = {}
    for v in (0, 1):
        E = np.eye(4)
        E[0, 3] = -0.1 * v
        write_cam(root / "cams" / f"{v:08d}_cam.txt", CamFile(E, K, 1.0, 0.05, 40, 1.0 + 0.05 * 39))
        write_image(root / "images" / f"{v:08d}.png", np.full((H, W, 3), 0.5))
        gt = np.full((H, W), 2.0 + v, np.float32)
        write_pfm(root / "depths" / f"{v:08d}.pfm", gt)
        gts[v] = gt
    write_pair(root / "pair.txt", {0: [(1, 1.0)], 1: [(0, 1.0)]})
    return gts


def test_depth_folder_and_cli_depths(tmp_path, capsys):
    scene = tmp_path / "scene"
    _tiny_scene(scene)
    out = tmp_path / "out" / "depths"
    pred0 = np.full((4, 5), 2.04, np.float32)  # 1/4 resolution, within one interval (0.05)
    pred0[0, 0] = 0
    write_pfm(out / "00000000_init.pfm", pred0)
    write_pfm(out / "00000000_refined.pfm", np.full((4, 5), 2.0, np.float32))  # preferred over _init
    write_pfm(out / "00000001_init.pfm", np.full((4, 5), 3.1, np.float32))
    res = evaluate_depth_folder(out, scene)
    assert res["views"][0]["mae"] == pytest.approx(0.0, abs=1e-6)
    assert res["views"][1]["mae"] == pytest.approx(0.1, abs=1e-5)
    assert res["views"][1]["within_1_interval"] == 0 and res["views"][1]["within_4_interval"] == 1
    assert res["mean"]["mae"] == pytest.approx(0.05, abs=1e-5) and res["missing"] == []
    write_ply(tmp_path / "c.ply", np.eye(3))
    argv = ["evaluate", str(tmp_path / "c.ply"), str(tmp_path / "c.ply"), "--json", "--depths", str(out),
            "--scene", str(scene)]
    assert main(argv) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["depth"]["views"]["1"]["mae"] == pytest.approx(0.1, abs=1e-5) and last["fscore"] == 1
    assert main(argv[:-2]) == 2  # --depths without --scene
