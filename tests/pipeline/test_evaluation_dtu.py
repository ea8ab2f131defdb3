"""DTU's official protocol (``rmvsnet evaluate --dtu ROOT --scan N``) on data written in DTU's own file
formats (``scipy.io.savemat`` of ObsMask/BB/Res and P, PLY points), against a brute-force re-implementation
of the MATLAB script (sequential thinning loop, per-point voxel lookup, O(N·M) float64 distances)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.io
import torch

from rmvsnet.cli import main
from rmvsnet.data.benchmarks import ObservationMask, dtu_files, read_dtu_obsmask, read_dtu_plane
from rmvsnet.errors import InputError
from rmvsnet.pipeline.evaluation.dtu import evaluate_dtu, greedy_downsample
from rmvsnet.pipeline.pointcloud import read_ply, write_ply


def sequential_thinning(points: np.ndarray, spacing: float, seed: int) -> np.ndarray:
    """MATLAB's reducePts_haa as a plain loop: visit in the seeded order; a present point removes its
    neighbours within ``spacing`` (≤) and stays."""
    n = len(points)
    d = torch.cdist(torch.from_numpy(points), torch.from_numpy(points)).numpy()
    present = np.ones(n, dtype=bool)
    for o in np.random.default_rng(seed).permutation(n):
        if present[o]:
            present[d[o] <= spacing] = False
            present[o] = True
    return np.flatnonzero(present)


def clustered_cloud(seed: int, n: int = 1500) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.random((30, 3)) * 4
    pts = centres[rng.integers(0, 30, n)] + rng.normal(0, 0.15, (n, 3))
    pts[-20:] = pts[:20]  # exact duplicates (distance 0)
    return pts


@pytest.mark.parametrize("seed", [0, 7])
def test_greedy_downsample_equals_the_sequential_loop_and_keeps_its_spacing(seed):
    pts = clustered_cloud(seed)
    keep = greedy_downsample(pts, 0.2, seed=seed)
    assert np.array_equal(keep, sequential_thinning(pts, 0.2, seed))
    d = torch.cdist(torch.from_numpy(pts), torch.from_numpy(pts)).numpy()
    # the kept sets are compared exactly because no pair lies within rounding of the 0.2 threshold
    assert (np.abs(d - 0.2) > 1e-9).all()
    kk = d[np.ix_(keep, keep)]
    assert (kk[~np.eye(len(keep), dtype=bool)] > 0.2).all()  # no two kept points within 0.2
    removed = np.setdiff1d(np.arange(len(pts)), keep)
    assert len(removed) > len(pts) // 2
    assert (d[np.ix_(removed, keep)].min(1) <= 0.2).all()  # every removed point has a kept one within 0.2


def test_greedy_downsample_order_depends_on_the_seed():
    pts = clustered_cloud(1)
    a, b = greedy_downsample(pts, 0.2, seed=1), greedy_downsample(pts, 0.2, seed=2)
    assert not np.array_equal(a, b)
    assert np.array_equal(a, greedy_downsample(pts, 0.2, seed=1))
    with pytest.raises(InputError):
        greedy_downsample(pts, 0.0)


# ---- a generated scan in DTU's layout ------------------------------------------------------------------

SCAN = 3
BB = np.array([[-30.0, -30.0, -5.0], [30.0, 30.0, 45.0]])
RES = 4.0
PLANE = np.array([0.02, -0.01, 1.0, -1.0])  # ground: z ≈ 1; GT points with [x 1]·P > 0 are used


def surface(n: int, rng) -> np.ndarray:
    xy = rng.uniform(-28, 28, (n, 2))
    z = 6 + 4 * np.sin(xy[:, 0] / 7) * np.cos(xy[:, 1] / 9)
    return np.column_stack([xy, z])


def write_dtu(root, seed: int = 0):
    """GT (object + ground points below the plane), observation mask with an unobserved slab, the plane,
    and a prediction: noisy object points, a dense duplicate patch, outliers > 20 mm, points outside
    BB and in the unobserved slab."""
    rng = np.random.default_rng(seed)
    obj = surface(2500, rng)
    ground = np.column_stack([rng.uniform(-28, 28, (600, 2)), rng.uniform(-3, 0.5, 600)])
    beyond = surface(40, rng) * [0.1, 1, 1] + [-33, 0, 0]  # above the plane but left of BB: outside MaxDistCP's grid
    gt = np.concatenate([obj, ground, beyond])
    shape = tuple((np.floor((BB[1] - BB[0]) / RES) + 1).astype(int))
    mask = np.ones(shape, dtype=bool)
    mask[: shape[0] // 4] = False  # x < about -16 mm unobserved
    pred = np.concatenate([
        obj[:1800] + rng.normal(0, 0.4, (1800, 3)),
        obj[:200] + rng.normal(0, 0.05, (200, 3)),  # a dense patch the thinning must reduce
        surface(80, rng) + [0, 0, 30],  # 30 mm above the surface, inside BB: outliers (>= 20 mm), excluded
        surface(60, rng) + [0, 0, 14],  # 8-18 mm above the surface: inside BB, kept
        rng.uniform(-10, 10, (40, 3)) + [70, 0, 5],  # outside BB
    ])
    (root / "Points" / "stl").mkdir(parents=True)
    (root / "ObsMask").mkdir()
    write_ply(root / "Points" / "stl" / f"stl{SCAN:03d}_total.ply", gt)
    scipy.io.savemat(root / "ObsMask" / f"ObsMask{SCAN}_10.mat", {"ObsMask": mask, "BB": BB, "Res": RES})
    scipy.io.savemat(root / "ObsMask" / f"Plane{SCAN}.mat", {"P": PLANE.reshape(4, 1)})
    write_ply(root / "pred.ply", pred)
    return root / "pred.ply"


def matlab_round(v: float) -> float:
    return math.copysign(math.floor(abs(v) + 0.5), v)


def brute_force_dtu(pred, gt, mask, bb, res, plane, seed, spacing=0.2, max_dist=20.0, cell=60.0):
    """The MATLAB scripts, step by step, with loops and O(N·M) distances."""
    q = pred[sequential_thinning(pred, spacing, seed)]
    in_mask = np.zeros(len(q), dtype=bool)
    for k, x in enumerate(q):
        i1 = [int(matlab_round((x[a] - bb[0, a]) / res)) + 1 for a in range(3)]  # MATLAB 1-based voxel
        if all(1 <= i1[a] <= mask.shape[a] for a in range(3)):
            in_mask[k] = bool(mask[i1[0] - 1, i1[1] - 1, i1[2] - 1])
    rng = np.floor((bb[1] - bb[0]) / cell)

    def in_grid(x):  # MaxDistCP visits cells x = 0..Range with Low = BB(1) + x·60 <= p < Low + 60
        return all(any(bb[0, a] + c * cell <= x[a] < bb[0, a] + (c + 1) * cell for c in range(int(rng[a]) + 1))
                   for a in range(3))

    d = torch.cdist(torch.from_numpy(q), torch.from_numpy(gt)).numpy()
    d_data = np.where([in_grid(x) for x in q], d.min(1), cell)
    d_stl = np.where([in_grid(x) for x in gt], d.min(0), cell)
    above = np.array([x @ plane[:3] + plane[3] > 0 for x in gt])
    dd = d_data[in_mask]
    dd = dd[dd < max_dist]
    ds = d_stl[above]
    ds = ds[ds < max_dist]
    return {"accuracy": dd.mean(), "completeness": ds.mean(), "overall": (dd.mean() + ds.mean()) / 2,
            "accuracy_median": np.median(dd), "completeness_median": np.median(ds),
            "n_pred_reduced": len(q), "n_pred_in_mask": int(in_mask.sum()), "n_pred_used": len(dd),
            "n_gt_used": len(ds), "n_above": int(above.sum())}


def test_dtu_protocol_matches_the_brute_force_script(tmp_path, capsys):
    pred_path = write_dtu(tmp_path)
    rc = main(["evaluate", str(pred_path), "--dtu", str(tmp_path), "--scan", str(SCAN), "--seed", "5", "--json"])
    assert rc == 0
    got = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    pred, _ = read_ply(pred_path)  # the same float32-rounded points the CLI read
    gt, _ = read_ply(tmp_path / "Points" / "stl" / f"stl{SCAN:03d}_total.ply")
    obs = read_dtu_obsmask(tmp_path / "ObsMask" / f"ObsMask{SCAN}_10.mat")
    want = brute_force_dtu(pred, gt, obs.mask, obs.bb, obs.res, PLANE, seed=5)
    for k in ("accuracy", "completeness", "overall", "accuracy_median", "completeness_median"):
        assert got[k] == pytest.approx(want[k], rel=1e-9), k
    for k in ("n_pred_reduced", "n_pred_in_mask", "n_pred_used", "n_gt_used"):
        assert got[k] == want[k], k
    assert got["protocol"] == "dtu" and got["scan"] == SCAN and got["n_pred"] == len(pred)
    # every filter mattered: thinning, the mask, the outlier exclusion, the plane
    assert got["n_pred_reduced"] < got["n_pred"]
    assert got["n_pred_in_mask"] < got["n_pred_reduced"]
    assert got["n_pred_used"] < got["n_pred_in_mask"]
    assert want["n_above"] == got["n_gt_above_plane"] < got["n_gt"]
    assert got["n_gt_used"] <= got["n_gt_above_plane"] - 40  # the 40 GT points left of BB are not searched
    assert 0 < got["accuracy"] < 20 and 0 < got["completeness"] < 20


def test_dtu_outliers_are_excluded_not_clamped():
    gt = np.column_stack([np.linspace(-10, 10, 201), np.zeros(201), np.full(201, 5.0)])
    near = gt[::10] + [0, 0, 1.0]  # 1 mm off
    far = gt[::50] + [0, 0, 25.0]  # 25 mm off: excluded from accuracy
    obs = ObservationMask(np.ones((16, 16, 16), bool), np.array([[-30.0, -30, -30], [30, 30, 30]]), 4.0)
    r = evaluate_dtu(np.concatenate([near, far]), gt, obs, np.array([0.0, 0, 1, 0]))
    assert r["accuracy"] == pytest.approx(1.0, abs=1e-9)  # a clamp would give (21·1 + 5·20) / 26
    assert r["n_pred_used"] == len(near) and r["n_pred_in_mask"] == len(near) + len(far)


def test_dtu_files_and_readers_fail_with_one_line(tmp_path, capsys):
    write_dtu(tmp_path)
    f = dtu_files(tmp_path, SCAN)
    assert read_dtu_plane(f.plane).tolist() == pytest.approx(PLANE.tolist())
    bad = tmp_path / "bad.mat"
    scipy.io.savemat(bad, {"ObsMask": np.ones((2, 2, 2), bool), "BB": np.zeros((3, 3)), "Res": 1.0})
    with pytest.raises(InputError, match="bad.mat.*BB"):
        read_dtu_obsmask(bad)
    scipy.io.savemat(bad, {"BB": BB, "Res": 1.0})
    with pytest.raises(InputError, match="missing variable.*ObsMask"):
        read_dtu_obsmask(bad)
    scipy.io.savemat(bad, {"P": np.ones(3)})
    with pytest.raises(InputError, match="bad.mat.*4"):
        read_dtu_plane(bad)
    bad.write_bytes(b"not a mat file at all")
    with pytest.raises(InputError, match="bad.mat"):
        read_dtu_plane(bad)

    pred = str(tmp_path / "pred.ply")
    (tmp_path / "ObsMask" / f"Plane{SCAN}.mat").unlink()
    cases = [
        (["--dtu", str(tmp_path), "--scan", str(SCAN)], f"Plane{SCAN}.mat"),
        (["--dtu", str(tmp_path), "--scan", "99"], "stl099_total.ply"),
        (["--dtu", str(tmp_path)], "--scan"),
        (["--dtu", str(tmp_path / "nowhere"), "--scan", "1"], "nowhere"),
        ([str(tmp_path / "Points" / "stl" / f"stl{SCAN:03d}_total.ply"), "--dtu", str(tmp_path), "--scan", "3"],
         "leave out GT.ply"),
        ([], "GT.ply"),
    ]
    for extra, needle in cases:
        capsys.readouterr()
        assert main(["evaluate", pred, *extra]) == 2, extra
        err = capsys.readouterr().err
        assert needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (extra, err)
